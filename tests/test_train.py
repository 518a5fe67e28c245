"""End-to-end training on tiny synthetic data through the real configs."""

import json
from pathlib import Path

import pytest
import torch
from config_helpers import CONF_DIR, compose_train
from hydra.utils import instantiate

from endosfm3d.checkpoint import load_model
from endosfm3d.train import train

EXPERIMENTS = sorted(p.stem for p in (Path(CONF_DIR) / "experiment").glob("*.yaml"))


def _tiny_depth(experiment: str) -> list[str]:
    cfg_file = (Path(CONF_DIR) / "experiment" / f"{experiment}.yaml").read_text()
    return ["model/depth=da2_tiny"] if "da2_" in cfg_file else []


@pytest.mark.parametrize("experiment", [e for e in EXPERIMENTS if e != "quickstart"])
def test_one_training_step_per_experiment(experiment, tmp_path):
    cfg = compose_train(
        [
            f"+experiment={experiment}",
            *_tiny_depth(experiment),
            "data=synthetic",
            "trainer.max_steps=1",
            "trainer.limit_val_batches=1",
            "validate_before_training=false",
        ],
        tmp_path,
    )
    torch.manual_seed(0)
    model = instantiate(cfg.model, _convert_="partial")
    before = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    datamodule = instantiate(cfg.data)
    trainer = instantiate(cfg.trainer, logger=False, enable_checkpointing=False, callbacks=[])
    trainer.fit(model, datamodule)
    changed = [
        n for n, p in model.named_parameters() if p.requires_grad and not torch.equal(p, before[n])
    ]
    assert changed, "no trainable parameter moved in one step"
    assert all(model.get_parameter(n).grad is None for n in frozen)
    if cfg.model.intrinsics == "fixed":
        assert all(
            p.grad is None or p.grad.abs().sum() == 0
            for p in model.pose.intrinsics_head.parameters()
        )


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
