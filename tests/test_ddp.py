"""Beyond one process: DDP on CPU (gloo), bf16 mixed precision, gradient accumulation."""

import os
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch
from config_helpers import TINY_OVERRIDES, compose_train
from hydra.utils import instantiate
from lightning.pytorch.utilities.exceptions import MisconfigurationException

from endosfm3d.batch import Batch
from endosfm3d.geometry import warp_image

TESTS_DIR = Path(__file__).resolve().parent


class RecordRank(L.Callback):
    """Writes, per rank, the sample indices it trained on and summaries of its trainable
    parameters before and after training (exact per-tensor sums, cheap to compare)."""

    def __init__(self, out: str):
        self.out = Path(out)
        self.indices: list[int] = []

    @staticmethod
    def _summary(pl_module) -> dict[str, torch.Tensor]:
        return {
            n: torch.stack([p.double().sum(), p.double().square().sum()])
            for n, p in pl_module.named_parameters()
            if p.requires_grad
        }

    def on_fit_start(self, trainer, pl_module):
        self.initial = self._summary(pl_module)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.indices += batch["index"].tolist()

    def on_train_end(self, trainer, pl_module):
        self.out.mkdir(parents=True, exist_ok=True)
        torch.save(
            {
                "world_size": trainer.world_size,
                "indices": self.indices,
                "initial": self.initial,
                "final": self._summary(pl_module),
            },
            self.out / f"rank{trainer.global_rank}.pt",
        )


@pytest.mark.slow
def test_ddp_on_cpu_keeps_two_processes_in_step_on_disjoint_data(tmp_path):
    """Two gloo processes, the alternating flow/main optimisers: both ranks end with identical
    weights (gradients were averaged) that moved, having seen different samples. Each batch
    makes two optimiser steps, so fast_dev_run=2 (two steps) trains one batch per rank."""
    command = [
        sys.executable,
        "-m",
        "endosfm3d.train",
        *TINY_OVERRIDES,
        "model/depth=da2_tiny",
        "model/flow=af",
        "trainer=ddp",
        "trainer.accelerator=cpu",
        "trainer.devices=2",
        "trainer.sync_batchnorm=false",
        "trainer.fast_dev_run=2",
        f"hydra.run.dir={tmp_path / 'run'}",
        f"data.cache_dir={tmp_path / 'cache'}",
        f"+callbacks.record._target_={__name__}.RecordRank",
        f"+callbacks.record.out={tmp_path / 'ranks'}",
    ]
    env = dict(
        os.environ,
        OMP_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
        PYTHONPATH=os.pathsep.join(filter(None, [str(TESTS_DIR), os.environ.get("PYTHONPATH")])),
    )
    done = subprocess.run(
        command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = [torch.load(tmp_path / "ranks" / f"rank{r}.pt") for r in (0, 1)]
    assert [r["world_size"] for r in ranks] == [2, 2]
    assert len(ranks[0]["indices"]) == len(ranks[1]["indices"]) == 2
    assert not set(ranks[0]["indices"]) & set(ranks[1]["indices"])
    assert all(torch.equal(ranks[0]["final"][n], ranks[1]["final"][n]) for n in ranks[0]["final"])
    moved = [
        n
        for n in ranks[0]["final"]
        if not torch.equal(ranks[0]["final"][n], ranks[0]["initial"][n])
    ]
    assert any(n.startswith("flow.position") for n in moved) and any(
        n.startswith("depth") for n in moved
    )
    assert (tmp_path / "run" / "metrics.json").is_file()


def _model_and_batch(tmp_path, overrides=()):
    cfg = compose_train(["model/depth=da2_tiny", "data.augment=false", *overrides], tmp_path)
    torch.manual_seed(0)
    model = instantiate(cfg.model, _convert_="partial")
    datamodule = instantiate(cfg.data)
    datamodule.setup("fit")
    return cfg, model, datamodule, Batch.from_dict(next(iter(datamodule.train_dataloader())))


def test_bf16_mixed_precision_trains_with_manual_optimisation_on_cpu(tmp_path):
    torch.set_num_threads(1)
    cfg, model, datamodule, _ = _model_and_batch(
        tmp_path, ["trainer.precision=bf16-mixed", "trainer.max_steps=2"]
    )
    before = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
    trainer = instantiate(cfg.trainer, logger=False, enable_checkpointing=False, callbacks=[])
    trainer.fit(model, datamodule)
    assert trainer.global_step == 2 and torch.isfinite(trainer.callback_metrics["train/loss"])
    # the weights stay float32 (autocast only lowers the matmuls and convolutions)
    assert all(p.dtype == torch.float32 and torch.isfinite(p).all() for p in model.parameters())
    assert any(
        not torch.equal(p, before[n]) for n, p in model.named_parameters() if p.requires_grad
    )


def test_bf16_autocast_keeps_the_warp_in_float32(tmp_path):
    torch.set_num_threads(1)
    _, model, _, batch = _model_and_batch(tmp_path)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model.eval()(batch)
    for i, offset in enumerate(model.frame_ids[1:], start=1):
        reference, _ = warp_image(
            batch.frames[:, i], out.depths[0].float(), out.poses[offset].float(), out.K.float()
        )
        assert (out.warped[(offset, 0)].float() - reference).abs().max() < 1e-4


def test_trainer_gradient_accumulation_is_refused_under_manual_optimisation(tmp_path):
    cfg, model, datamodule, _ = _model_and_batch(
        tmp_path, ["+trainer.accumulate_grad_batches=2", "trainer.max_steps=1"]
    )
    trainer = instantiate(cfg.trainer, logger=False, enable_checkpointing=False, callbacks=[])
    with pytest.raises(
        MisconfigurationException,
        match=r"gradient accumulation is not supported for manual optimization.*"
        r"accumulate_grad_batches=2",
    ):
        trainer.fit(model, datamodule)
