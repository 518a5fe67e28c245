"""Logger configs: CSV scalars (loss terms, predicted K with its GT), the progress bar's loss,
W&B offline without network, TensorBoard when installed."""

import csv
from pathlib import Path

import pytest
import torch
from config_helpers import CONF_DIR, compose_train
from hydra.utils import instantiate
from omegaconf import OmegaConf, open_dict

from endosfm3d.train import instantiate_group, train

TINY_RUN = [
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=1",
    "trainer.log_every_n_steps=1",
    "validate_before_training=false",
]
# nothing here reads checkpoints (and Lightning would add its own once ours are removed)
NO_CHECKPOINTS = ["+trainer.enable_checkpointing=false"]


def _without_checkpoints_with_images(cfg):
    """The run's callbacks minus checkpointing, plus the image callback."""
    with open_dict(cfg):
        cfg.callbacks = {
            k: v for k, v in cfg.callbacks.items() if not v._target_.endswith("ModelCheckpoint")
        }
        cfg.callbacks.merge_with(OmegaConf.load(Path(CONF_DIR) / "callbacks" / "images.yaml"))
        cfg.callbacks.images.every_n_steps = 1
    return cfg


def test_csv_logs_loss_terms_and_predicted_intrinsics_beside_their_ground_truth(tmp_path):
    torch.set_num_threads(1)
    cfg = compose_train(["model/intrinsics=predicted", *TINY_RUN], tmp_path)
    model = instantiate(cfg.model, _convert_="partial")
    trainer = instantiate(
        cfg.trainer, logger=instantiate_group(cfg.logger), enable_checkpointing=False, callbacks=[]
    )
    datamodule = instantiate(cfg.data)
    trainer.fit(model, datamodule)
    # what the (rich) progress bar shows
    assert "train/loss" in trainer.progress_bar_metrics
    with open(tmp_path / "csv" / "version_0" / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["train/loss"]]
    assert len(rows) == 2
    for name in ("fx", "fy", "cx", "cy"):
        assert all(r[f"train/K_{name}"] and r[f"train/K_{name}_gt"] for r in rows)
    fx_gt = float(datamodule.dataset("train")[0]["K"][0, 0, 0])
    assert float(rows[0]["train/K_fx_gt"]) == pytest.approx(fx_gt)
    assert rows[0]["train/photometric"] and rows[0]["train/disparity_smoothness"]


@pytest.fixture
def offline_wandb(tmp_path, monkeypatch):
    """W&B confined to tmp_path, no WANDB_MODE (the config alone must keep it offline), the
    environment restored and the run and service ended afterwards."""
    wandb = pytest.importorskip("wandb")
    # set then delete, so teardown restores the variable WandbLogger(offline=True) sets
    for var in ("WANDB_MODE", "WANDB_OFFLINE"):
        monkeypatch.setenv(var, "")
        monkeypatch.delenv(var)
    monkeypatch.setenv("WANDB_SILENT", "true")
    for var in ("WANDB_CONFIG_DIR", "WANDB_CACHE_DIR", "WANDB_DATA_DIR", "WANDB_ARTIFACT_DIR"):
        monkeypatch.setenv(var, str(tmp_path / "wandb_home"))
    yield
    wandb.finish()
    wandb.teardown()


def test_wandb_logs_offline_into_the_run_folder(tmp_path, offline_wandb):
    torch.set_num_threads(1)
    cfg = _without_checkpoints_with_images(
        compose_train(["logger=wandb", *TINY_RUN, *NO_CHECKPOINTS], tmp_path / "run")
    )
    train(cfg)
    (run_dir,) = (tmp_path / "run" / "wandb").glob("offline-run-*")
    assert list(run_dir.glob("run-*.wandb"))
    media = {
        p.relative_to(run_dir / "files/media/images").parent.as_posix() + "/" + p.name.split("_")[0]
        for p in run_dir.glob("files/media/images/**/*.png")
    }
    assert media == {"train/images", "val/depth", "val/trajectory"}


def test_tensorboard_writes_scalars_and_images(tmp_path):
    pytest.importorskip(
        "tensorboard", reason="tensorboard is not installed: pip install -e '.[dev]'"
    )
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    torch.set_num_threads(1)
    train(
        _without_checkpoints_with_images(
            compose_train(["logger=tensorboard", *TINY_RUN, *NO_CHECKPOINTS], tmp_path)
        )
    )
    scalars, images = set(), set()
    # fit and the final validate each write an event file
    for events in (tmp_path / "tensorboard").glob("version_0/events.out.tfevents.*"):
        accumulator = EventAccumulator(str(events), size_guidance={"images": 0})
        accumulator.Reload()
        scalars |= set(accumulator.Tags()["scalars"])
        images |= set(accumulator.Tags()["images"])
    assert "train/loss" in scalars
    assert {"train/images", "val/depth", "val/trajectory"} <= images
