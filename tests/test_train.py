"""End-to-end training on tiny synthetic data through the real configs."""

import json
import re
from pathlib import Path

import pytest
import torch
from config_helpers import CONF_DIR, compose_train
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate

from endosfm3d.checkpoint import load_model
from endosfm3d.train import train

# the residual unit of DA2's coarsest fusion stage, which has no skip input to refine
UNUSED = re.compile(r"depth\.model\.neck\.fusion_stage\.layers\.0\.residual_layer1\.")
# the attention's key biases: they shift all of a query's logits alike, which the softmax
# cancels, so their gradient is zero up to rounding, and Adam turns rounding into a full step
SOFTMAX_INVARIANT = re.compile(r"pose\.attention\..*\.key\.bias$")
EXPERIMENTS = sorted(p.stem for p in (Path(CONF_DIR) / "experiment").glob("*.yaml"))
# The default suite trains the rows that together hold every design axis: the full method
# (DA2 + DoRA, MHA pose, predicted K, flow), DARES (vector-LoRA, fixed K) and AF-SfMLearner
# (ResNet-18 depth trained in full, flow, fixed K). The other rows only recombine those axes,
# and tests/models/test_adapters.py::test_only_trainable_parameters_receive_gradients covers
# each adapter's frozen and trainable parameters; they run in make test-full.
SLOW_ROWS = {
    "dora_mha_fixedK",
    "endodac",
    "lora_mha_fixedK",
    "lora_resnet_fixedK",
    "lora_resnet_predK",
    "monodepth2",
    "synthetic_bench",
    "synthetic_bench_quick",
}


def _tiny_depth(experiment: str) -> list[str]:
    cfg_file = (Path(CONF_DIR) / "experiment" / f"{experiment}.yaml").read_text()
    return ["model/depth=da2_tiny"] if "da2_" in cfg_file else []


@pytest.mark.parametrize(
    "experiment",
    [
        pytest.param(e, marks=pytest.mark.slow) if e in SLOW_ROWS else e
        for e in EXPERIMENTS
        if e != "quickstart"
    ],
)
def test_training_steps_move_the_trainable_weights_only(experiment, tmp_path):
    # Two steps: on the first, factors multiplied by a zero-initialised one (LoRA's A under
    # B = 0, the attention behind its zero-initialised output projection) get no gradient.
    cfg = compose_train(
        [
            f"+experiment={experiment}",
            *_tiny_depth(experiment),
            "data=synthetic",
            "trainer.max_epochs=1",
            "trainer.limit_train_batches=2",
            "trainer.limit_val_batches=1",
            "validate_before_training=false",
        ],
        tmp_path,
    )
    torch.manual_seed(0)
    model = instantiate(cfg.model, _convert_="partial")
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    # trainable yet in no loss, so they must stay: the intrinsics head unless its K warps
    idle = {n for n in trainable if UNUSED.match(n)} | {
        f"pose.intrinsics_head.{n}"
        for n, _ in model.pose.intrinsics_head.named_parameters()
        if cfg.model.intrinsics != "predicted"
    }
    unchecked = {n for n in trainable if SOFTMAX_INVARIANT.match(n)}
    datamodule = instantiate(cfg.data)
    trainer = instantiate(cfg.trainer, logger=False, enable_checkpointing=False, callbacks=[])
    trainer.fit(model, datamodule)
    moved = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert moved & trainable, "no trainable parameter moved"
    assert sorted(trainable - idle - unchecked - moved) == [], "trainable parameters that stayed"
    assert sorted(moved - trainable) == [], "frozen parameters that moved"
    assert sorted(moved & idle) == [], "parameters in no loss that moved"


def test_fast_dev_run_writes_metrics_and_checkpoint(tmp_path):
    cfg = compose_train(
        ["trainer.max_epochs=1", "trainer.limit_train_batches=2", "trainer.limit_val_batches=2"],
        tmp_path,
    )
    results = train(cfg)
    assert "val/abs_rel" in results["val_after"] and "val/abs_rel" in results["val_before"]
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["val_after"]["val/abs_rel"] == pytest.approx(results["val_after"]["val/abs_rel"])
    model, config = load_model(tmp_path / "checkpoints" / "last.ckpt")
    assert config["model"]["_target_"] == "endosfm3d.lit_module.SfMLitModule"
    assert isinstance(model.depth, torch.nn.Module)


@pytest.mark.parametrize("experiment", ["synthetic_bench", "synthetic_bench_quick"])
def test_benchmark_fits_the_translation_length_from_half_its_training(experiment):
    """The benchmark switches the translation-length fit on after 2 of its 4 epochs (README,
    "What holds the lumen's rim too far"), whatever its number of training videos: 456 steps
    at 24 videos of 38 targets and batch 4, 228 at the quick variant's 12."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[f"+experiment={experiment}"])
    data = cfg.data
    targets = data.frames_per_sequence - (max(data.frame_ids) - min(data.frame_ids))
    steps_per_epoch = data.num_train_sequences * targets // data.batch_size
    assert cfg.model.fit_translation_length
    assert cfg.trainer.max_epochs == 4
    assert cfg.model.fit_translation_length_after == 2 * steps_per_epoch


@pytest.mark.parametrize("experiment", ["synthetic_bench", "synthetic_bench_quick"])
def test_the_benchmark_s_uncalibrated_row_calibrates_after_every_epoch_from_the_first(experiment):
    """The shipped self-calibration runs a round after each of the benchmark's 4 epochs, every
    identifiable fit moving its camera and the others pooled (README, "Self-calibration
    rounds: early and often")."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(
            "train", overrides=[f"+experiment={experiment}", "model/intrinsics=uncalibrated"]
        )
    rounds = instantiate(cfg.model.calibration)
    epochs = cfg.trainer.max_epochs
    assert [e for e in range(1, epochs + 1) if rounds.due(e, epochs)] == [1, 2, 3, 4]
    assert (rounds.update, rounds.undetermined, rounds.max_change) == ("identifiable", "pool", 1.25)


def test_a_zoom_tracking_training_round_fills_each_camera_s_per_frame_zoom(tmp_path, monkeypatch):
    """``model.calibration.zoom_knots`` with ``model.camera.zoom_frames``: the training's
    calibration round fits each training video's zoom profile into its camera, records it in
    ``calibration.json``, and the checkpoint keeps it; without the table the round refuses.

    A one-step model's fits are no measurements, and only a measured fit sets a zoom (tested
    in tests/test_calibration.py), so here every fit counts as one, its focal unchanged."""
    from endosfm3d.callbacks.calibration import CameraCalibration

    monkeypatch.setattr(
        CameraCalibration,
        "decide",
        lambda self, current, fits: {c: (focal, "measured") for c, focal in current.items()},
    )
    overrides = [
        "model/intrinsics=uncalibrated",
        "data.cameras=per_sequence",
        "data.intrinsics=zoom",
        "data.frames_per_sequence=8",
        "model.camera.zoom_frames=10",
        "model.calibration.zoom_knots=2",
        "model.calibration.start=0",
        "+model.calibration.max_pairs=4",
        "trainer.max_epochs=1",
        "trainer.limit_train_batches=1",
        "trainer.limit_val_batches=0",
        "validate_before_training=false",
        "~callbacks.images",
    ]
    torch.manual_seed(0)
    train(compose_train(overrides, tmp_path))
    (path,) = tmp_path.rglob("calibration.json")
    cameras = json.loads(path.read_text())[0]["cameras"]
    model, _ = load_model(tmp_path / "checkpoints" / "last.ckpt")
    table = model.camera.frame_log_zoom
    assert table.shape == (2, 10)
    for camera_id in (0, 1):
        percent = torch.tensor(cameras[str(camera_id)]["zoom_percent"])
        assert len(percent) == 8 and bool(torch.isfinite(percent).all())
        torch.testing.assert_close(table[camera_id, :8], torch.log1p(percent / 100))
        assert bool((table[camera_id, 8:] == 0).all())
        assert "zoom_error_percent" in cameras[str(camera_id)]
    assert bool(table[:, :8].abs().sum() > 0)
    refused = compose_train(
        [o for o in overrides if not o.startswith("model.camera.zoom_frames")],
        tmp_path / "refused",
    )
    with pytest.raises(ValueError, match="set model.camera.zoom_frames"):
        train(refused)
