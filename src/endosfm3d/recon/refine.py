"""Test-time refinement: a few self-supervised steps on the video being reconstructed.

A pool of frame samples (target and neighbours at the predictor's ``frame_ids``, spaced by
the frame selection's stride) is read once, spread evenly over the selection, and kept in
memory as uint8 (bounded by ``pool_size``). Each step draws a batch from the pool, builds
the batch dict of :mod:`endosfm3d.batch` (no augmentation) and takes an Adam step on the
predictor's own loss over the parameters it exposes (``predictor.refining()``): for the
networks, the pose-intrinsics net and the depth adapter. This is how an uncalibrated (or
zooming) endoscope gets its own intrinsics, when the model predicts them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from endosfm3d import batch as keys
from endosfm3d.geometry import intrinsics_pyramid
from endosfm3d.progress import progress_bar

log = logging.getLogger(__name__)


@dataclass
class RefineReport:
    """Losses of every refinement step and the samples it used."""

    losses: list[float] = field(default_factory=list)
    pool_targets: list[int] = field(default_factory=list)

    def to_dict(self) -> dict:
        first = self.losses[: max(1, len(self.losses) // 10)]
        last = self.losses[-max(1, len(self.losses) // 10) :]
        return {
            "steps": len(self.losses),
            "pool_targets": self.pool_targets,
            "loss_first": sum(first) / len(first) if first else None,
            "loss_last": sum(last) / len(last) if last else None,
        }


def sample_pool(num_positions: int, frame_ids: Sequence[int], pool_size: int) -> list[int]:
    """Target positions (into the frame selection) whose neighbours all exist, evenly spread."""
    low, high = -min(frame_ids), num_positions - max(frame_ids)
    if high <= low:
        raise ValueError(
            f"test-time refinement needs samples of frame ids {list(frame_ids)}, "
            f"but only {num_positions} frames are selected"
        )
    count = min(pool_size, high - low)
    return torch.linspace(low, high - 1, count).round().long().unique().tolist()


def refine(
    predictor,
    read: Callable[[int], Tensor],
    num_positions: int,
    K: Tensor,
    steps: int,
    fixed_K: bool = False,
    lr: float = 1e-4,
    batch_size: int = 4,
    pool_size: int = 64,
    num_scales: int = 4,
    device: torch.device | str = "cpu",
    seed: int = 0,
    progress: bool = True,
) -> RefineReport:
    """Optimise the predictor's trainable parameters on samples of one video.

    Args:
        predictor: has ``frame_ids``, ``refining(fixed_K)`` (a context yielding the
            parameters to optimise) and ``refinement_loss(batch_dict) -> scalar``.
        read: position in the frame selection -> frame (3, H, W) in [0, 1] at the
            network's input size.
        num_positions: frames in the selection.
        K: (3, 3) intrinsics at the input size (the batch's K; used for warping when the
            model does not predict K, or with ``fixed_K``).
        steps: optimiser steps.
        fixed_K: warp with ``K`` even if the model predicts K (the user gave K).
        lr: Adam learning rate.
        batch_size: samples per step.
        pool_size: at most this many distinct samples are read.
        num_scales: K pyramid levels in the batch.
        device: where the batch goes.
        seed: draws of the batches.
        progress: show a progress bar.
    """
    frame_ids = tuple(predictor.frame_ids)
    targets = sample_pool(num_positions, frame_ids, pool_size)
    report = RefineReport(pool_targets=targets)
    if steps <= 0:
        return report
    needed = sorted({t + o for t in targets for o in frame_ids})
    # uint8 keeps the pool at a quarter of the float size; frames come from 8-bit sources
    frames = {p: (read(p) * 255.0).round().to(torch.uint8) for p in needed}
    Ks, inv_Ks = intrinsics_pyramid(K.float(), num_scales)
    generator = torch.Generator().manual_seed(seed)
    with predictor.refining(fixed_K) as parameters:
        if not parameters:
            log.warning("the predictor exposes no trainable parameters; skipping refinement")
            return report
        optimizer = torch.optim.Adam(parameters, lr=lr)
        for _ in progress_bar(
            range(steps), desc="refine", unit="step", disable=not progress, leave=False
        ):
            chosen = torch.randint(
                len(targets), (min(batch_size, len(targets)),), generator=generator
            )
            samples = (
                torch.stack(
                    [
                        torch.stack([frames[targets[i] + o] for o in frame_ids])
                        for i in chosen.tolist()
                    ]
                )
                .to(device)
                .float()
                / 255.0
            )
            b = len(samples)
            batch = {
                keys.FRAMES: samples,
                keys.FRAMES_AUG: samples,
                keys.K: Ks.to(device).expand(b, -1, -1, -1),
                keys.INV_K: inv_Ks.to(device).expand(b, -1, -1, -1),
                keys.INDEX: chosen.to(device),
            }
            loss = predictor.refinement_loss(batch)
            if not loss.requires_grad:
                log.warning(
                    "the refinement loss does not depend on the trainable parameters; skipping"
                )
                break
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"non-finite refinement loss at step {len(report.losses)}; lower refine_lr"
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            report.losses.append(loss.item())
    return report
