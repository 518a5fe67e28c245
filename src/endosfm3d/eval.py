"""Evaluation entry point: ``python -m endosfm3d.eval ckpt_path=CKPT [data=NAME data.root=...]``.

Runs the full protocol of a dataset's test split and writes ``metrics.json``:

* depth: disparity resized to the GT resolution, depth = 1 / disp, GT range mask, per-image
  alignment (median by default), errors per image then averaged (REFERENCE.md section 3);
* pose, for every test trajectory the data module offers: the 5-frame snippet ATE (mean and
  std over snippets), the full-trajectory Sim(3)-aligned APE RMSE (``ape_sim3_rmse``, what
  the reference code calls ATE) and the rotation error;
* intrinsics, when the model predicts them: per-trajectory median estimate vs the GT K.

Without ``data=...`` the checkpoint's own data config is used. External predictions of any
method can be scored the same way: ``ext_depth=FILE.npy|npz`` ((N, H, W) depths, or
disparities with ``ext_depth_kind=disp``) and ``ext_poses.NAME=FILE`` ((N - 1, 4, 4)
relative poses in the ``gt_relative`` convention of :class:`endosfm3d.data.base.Trajectory`).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader
from tqdm import tqdm

from endosfm3d.checkpoint import load_model
from endosfm3d.data.base import Trajectory, resize_image
from endosfm3d.geometry import invert_pose
from endosfm3d.lit_module import SfMLitModule
from endosfm3d.metrics import (
    DEPTH_COLUMNS,
    DepthMetrics,
    IntrinsicsMetrics,
    PoseMetrics,
    pred_disp_to_gt_depth,
)
from endosfm3d.train import CONFIG_DIR

log = logging.getLogger(__name__)

POSE_COLUMNS = ("ate_mean", "ate_std", "ape_sim3_rmse", "rotation_error")


def load_array(path: str | Path) -> np.ndarray:
    """An array from ``.npy`` or ``.npz`` (key ``data``, or its only member)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"predictions file {path} does not exist")
    if path.suffix == ".npz":
        with np.load(path) as f:
            key = "data" if "data" in f.files else (f.files[0] if len(f.files) == 1 else None)
            if key is None:
                raise KeyError(f"{path} has members {f.files}; expected 'data'")
            return f[key]
    return np.load(path, mmap_mode="r")


@torch.no_grad()
def evaluate_depth(
    dataset,
    metric: DepthMetrics,
    model: SfMLitModule | None = None,
    external=None,
    external_kind: str = "depth",
    batch_size: int = 4,
    device="cpu",
) -> dict[str, float]:
    """Score the depth of every test sample against its native-resolution GT.

    Args:
        dataset: test dataset; ``dataset.load_depth(i)`` gives the native GT.
        metric: configured :class:`DepthMetrics`.
        model: the network to evaluate, or None with ``external``.
        external: (N, H, W) predicted depths or disparities, one per test sample.
        external_kind: "depth" or "disp".
    """
    n = len(dataset)
    if external is not None and (external.ndim != 3 or len(external) != n):
        raise ValueError(
            f"external predictions have shape {tuple(external.shape)}; expected ({n}, H, W), "
            "one map per line of the test split"
        )
    loader = DataLoader(range(n), batch_size=batch_size)
    for indices in tqdm(loader, desc="depth", leave=False):
        indices = indices.tolist()
        gts = [dataset.load_depth(i) for i in indices]
        if any(g is None for g in gts):
            raise ValueError(
                f"test sample {indices} has no GT depth; cannot run the depth protocol"
            )
        if external is None:
            # only the target frame: a full sample would read the GT depth a second time
            images = torch.stack(
                [
                    resize_image(dataset.load_color(i, 0), dataset.height, dataset.width)
                    for i in indices
                ]
            ).to(device)
            disp = 1.0 / model.predict_depth(images)[1][0]
        else:
            maps = torch.tensor(
                np.array(external[indices[0] : indices[-1] + 1]), dtype=torch.float32
            )
            disp = maps if external_kind == "disp" else 1.0 / maps.clamp_min(1e-6)
            disp = disp[:, None].to(device)
        for b, gt in enumerate(gts):
            pred = pred_disp_to_gt_depth(disp[b : b + 1], tuple(gt.shape[-2:]))
            metric.update(pred.cpu(), gt[None].float())
    return {k: float(v) for k, v in metric.compute().items()}


@torch.no_grad()
def predict_trajectory(
    model: SfMLitModule, trajectory: Trajectory, batch_size: int = 8, device="cpu"
):
    """Relative poses ``rel[k]`` (pose of frame k + 1 in frame k) and per-pair K predictions.

    The net sees each pair in temporal order (frame k, frame k + 1), as in training.
    """
    rels, Ks = [], []
    loader = DataLoader(trajectory.dataset, batch_size=batch_size)
    for sample in tqdm(loader, desc=f"pose {trajectory.name}", leave=False):
        frames = sample["frames"].to(device)
        T_next_from_this, K = model.predict_motion(frames[:, 0], frames[:, 1], offset=1)
        rels.append(invert_pose(T_next_from_this).cpu())
        Ks.append(K.cpu())
    return torch.cat(rels), torch.cat(Ks)


def evaluate(cfg: DictConfig) -> dict:
    """Run the protocol configured by ``cfg`` and return the metrics (also written to disk)."""
    model, train_cfg = (None, None)
    if cfg.get("ckpt_path"):
        model, train_cfg = load_model(cfg.ckpt_path)
    elif cfg.get("ext_depth") is None and not cfg.get("ext_poses"):
        raise ValueError(
            "give ckpt_path=... or external predictions (ext_depth=..., ext_poses.NAME=...)"
        )
    device = "cuda" if torch.cuda.is_available() and cfg.get("device", "auto") != "cpu" else "cpu"
    if model is not None:
        model.to(device)

    data_cfg = cfg.get("data") or (train_cfg or {}).get("data")
    if data_cfg is None:
        raise ValueError("no data config: pass data=NAME (and data.root=...)")
    datamodule = instantiate(
        OmegaConf.create(OmegaConf.to_container(data_cfg, resolve=True))
        if isinstance(data_cfg, DictConfig)
        else OmegaConf.create(data_cfg)
    )
    datamodule.setup("test")
    results: dict = {
        "ckpt_path": cfg.get("ckpt_path"),
        "data": OmegaConf.to_container(OmegaConf.create(data_cfg)),
    }

    ev = cfg.eval
    dataset = datamodule.dataset("test")
    external = load_array(cfg.ext_depth) if cfg.get("ext_depth") else None
    if model is not None or external is not None:
        metric = DepthMetrics(
            alignment=ev.alignment,
            min_depth=ev.min_depth,
            max_depth=ev.max_depth,
            crop=ev.get("crop"),
        )
        results["depth"] = evaluate_depth(
            dataset,
            metric,
            model,
            external,
            cfg.get("ext_depth_kind", "depth"),
            ev.batch_size,
            device,
        )

    results["pose"], results["intrinsics"] = {}, {}
    ext_poses = cfg.get("ext_poses") or {}
    for trajectory in datamodule.trajectories():
        pose_metric = PoseMetrics(snippet_length=ev.snippet_length)
        if trajectory.name in ext_poses:
            rel = torch.as_tensor(
                np.asarray(load_array(ext_poses[trajectory.name])), dtype=torch.float64
            )
            if rel.shape != trajectory.gt_relative.shape:
                raise ValueError(
                    f"{ext_poses[trajectory.name]}: shape {tuple(rel.shape)}, expected "
                    f"{tuple(trajectory.gt_relative.shape)} for trajectory {trajectory.name}"
                )
            K_pred = None
        elif model is not None:
            rel, K_pred = predict_trajectory(model, trajectory, ev.batch_size, device)
        else:
            continue
        pose_metric.update(rel, trajectory.gt_relative)
        results["pose"][trajectory.name] = {k: float(v) for k, v in pose_metric.compute().items()}
        if K_pred is not None and model.intrinsics == "predicted" and trajectory.K is not None:
            k_metric = IntrinsicsMetrics(rescale_focal=ev.rescale_focal)
            k_metric.update(
                K_pred, trajectory.K.expand_as(K_pred), torch.zeros(len(K_pred), dtype=torch.long)
            )
            row = k_metric.compute_per_sequence()[0]
            results["intrinsics"][trajectory.name] = {
                k: float(v) for k, v in row.items() if k != "num_frames"
            } | {"gt": [float(trajectory.K[r, c]) for r, c in ((0, 0), (1, 1), (0, 2), (1, 2))]}

    output_dir = Path(cfg.paths.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    with open(output_dir / "metrics.json", "w") as f:
        json.dump(results, f, indent=2)
    print(format_table(results))
    print(f"metrics written to {output_dir / 'metrics.json'}")
    return results


def format_table(results: dict) -> str:
    """Markdown tables in the papers' column order."""
    lines = []
    if "depth" in results:
        d = results["depth"]
        lines += ["| " + " | ".join(DEPTH_COLUMNS) + " |", "|" + "---|" * len(DEPTH_COLUMNS)]
        lines.append("| " + " | ".join(f"{d[c]:.4f}" for c in DEPTH_COLUMNS) + " |")
        if d.get("skipped"):
            lines.append(f"({int(d['skipped'])} images without valid GT skipped)")
    if results.get("pose"):
        lines += [
            "",
            "| trajectory | " + " | ".join(POSE_COLUMNS) + " |",
            "|---|" + "---|" * len(POSE_COLUMNS),
        ]
        for name, p in results["pose"].items():
            lines.append(f"| {name} | " + " | ".join(f"{p[c]:.4f}" for c in POSE_COLUMNS) + " |")
    if results.get("intrinsics"):
        lines += ["", "| trajectory | fx % | fy % | cx % | cy % |", "|---|---|---|---|---|"]
        for name, k in results["intrinsics"].items():
            lines.append(
                f"| {name} | " + " | ".join(f"{k[c]:.2f}" for c in ("fx", "fy", "cx", "cy")) + " |"
            )
    return "\n".join(lines)


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="eval")
def main(cfg: DictConfig) -> None:
    evaluate(cfg)


if __name__ == "__main__":
    main()
