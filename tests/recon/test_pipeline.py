"""reconstruct() on a synthetic mp4 with ground truth injected in place of the networks."""

import json

import cv2
import numpy as np
import pytest
import torch
from conftest import FrameLookup, OraclePredictor, write_video

from endosfm3d.recon import FrameSource, ReconstructOptions, io, reconstruct


@pytest.fixture(scope="module")
def oracle_run(colon_video, tmp_path_factory):
    sequence, path = colon_video
    source = FrameSource(path)
    out = tmp_path_factory.mktemp("oracle") / "recon"
    options = ReconstructOptions(
        voxel_size=0.25, trajectory_refine=True, progress=False, device="cpu"
    )
    summary = reconstruct(source, OraclePredictor(sequence, FrameLookup(source)), out, options)
    return sequence, out, summary


def _cloud(out):
    vertices = io.read_ply(out / "cloud.ply")
    points = torch.from_numpy(np.stack([vertices[a] for a in "xyz"], 1)).double()
    colours = np.stack([vertices[c] for c in ("red", "green", "blue")], 1)
    return points, colours


def test_fused_cloud_lies_on_the_true_surface(oracle_run):
    sequence, out, summary = oracle_run
    points, colours = _cloud(out)
    assert len(points) > 10_000 and summary["cloud"]["points"] == len(points)
    # the cloud is in the first camera's frame; the scene field is in world mm, and
    # |field| bounds the distance to the surface from above (|grad field| >= 1 for the colon)
    c2w_first = sequence.poses[0].double()
    world = points @ c2w_first[:3, :3].T + c2w_first[:3, 3]
    distance = sequence.scene.field(*world.float().T.contiguous()).abs()
    median_depth = sequence.depths[sequence.depths > 0].median()
    assert distance.mean() < 0.02 * median_depth
    assert distance.quantile(0.99) < 0.05 * median_depth
    assert colours.max() > 100, "the cloud carries the video's colours"


def test_fused_cloud_reprojects_onto_gt_depth(oracle_run):
    """Independent of the field: points seen by frame 10 land on its GT depth."""
    sequence, out, _ = oracle_run
    points, _ = _cloud(out)
    c2w = torch.linalg.inv(sequence.poses[0].double()) @ sequence.poses[10].double()
    cam = (points - c2w[:3, 3]) @ c2w[:3, :3]
    K = sequence.intrinsics[10].double()
    uv = cam @ K.T
    u, v, z = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2], cam[:, 2]
    inside = (z > 0) & (u >= 0) & (u < 80) & (v >= 0) & (v < 64)
    gt = sequence.depths[10, 0, v[inside].long(), u[inside].long()].double()
    error = ((z[inside] - gt).abs() / gt)[gt > 0]
    # occluded points (behind a fold) are far off; the visible majority is on the surface
    assert inside.sum() > 1000 and error.median() < 0.01


def test_trajectory_files_round_trip_and_match_gt(oracle_run):
    sequence, out, _ = oracle_run
    timestamps, tum = io.read_tum(out / "trajectory_tum.txt")
    matrices = io.read_matrices(out / "trajectory_c2w.txt")
    gt = torch.linalg.inv(sequence.poses[0].double()) @ sequence.poses.double()
    assert torch.allclose(tum, matrices, atol=1e-12)
    assert torch.allclose(tum, gt, atol=1e-4)
    assert torch.allclose(timestamps, torch.arange(20, dtype=torch.float64) / 10.0)
    lines = [
        line.split()
        for line in (out / "trajectory_tum.txt").read_text().splitlines()
        if not line.startswith("#")
    ]
    assert len(lines) == 20 and all(len(line) == 8 for line in lines)
    rows = (out / "trajectory_c2w.txt").read_text().splitlines()
    assert len(rows) == 20 and all(len(r.split()) == 16 for r in rows)


def test_output_files_parse(oracle_run):
    sequence, out, summary = oracle_run
    header = (out / "cloud.ply").read_bytes().split(b"end_header\n")[0].decode()
    assert header.startswith("ply\nformat binary_little_endian 1.0\n")
    assert f"element vertex {summary['cloud']['points']}" in header
    intrinsics = json.loads((out / "intrinsics.json").read_text())
    assert {
        "source",
        "K",
        "K_model",
        "per_pair",
        "sequence_estimate",
        "input_size",
        "model_size",
    } <= set(intrinsics)
    assert intrinsics["source"] == "predicted" and len(intrinsics["per_pair"]) == 19
    assert {"fx", "fy", "cx", "cy", "spread"} <= set(intrinsics["sequence_estimate"])
    assert intrinsics["K"]["fx"] == pytest.approx(float(sequence.intrinsics[0, 0, 0]))
    report = json.loads((out / "reconstruction.json").read_text())
    assert report["frames"]["count"] == 20
    assert report["trajectory_consistency"]["flagged_pairs"] == []
    depth = io.read_depth_png(out / "depth" / "000007.png")
    gt = sequence.depths[7]
    valid = depth > 0
    assert valid.float().mean() > 0.9
    assert torch.allclose(depth[valid], gt[valid], atol=io.DEPTH_UNIT_MM)
    assert sorted(p.name for p in (out / "depth").iterdir())[-1] == "000019.png"
    assert len(list((out / "depth_color").iterdir())) == 20
    assert (out / "preview.png").stat().st_size > 10_000 and (out / "mask.png").is_file()


def test_stride_and_time_range_select_frames(colon_video, tmp_path):
    sequence, path = colon_video
    source = FrameSource(path)
    options = ReconstructOptions(
        start="0.4s", end=16, stride=3, progress=False, outlier_std=None, mask="none", device="cpu"
    )
    summary = reconstruct(
        source, OraclePredictor(sequence, FrameLookup(source)), tmp_path / "r", options
    )
    names = sorted(p.name for p in (tmp_path / "r" / "depth").iterdir())
    assert names == [f"{i:06d}.png" for i in (4, 7, 10, 13)]
    timestamps, poses = io.read_tum(tmp_path / "r" / "trajectory_tum.txt")
    assert torch.allclose(timestamps, torch.tensor([0.4, 0.7, 1.0, 1.3], dtype=torch.float64))
    gt = torch.linalg.inv(sequence.poses[4].double()) @ sequence.poses[[4, 7, 10, 13]].double()
    assert torch.allclose(poses, gt, atol=1e-4)
    assert summary["frames"] == {"count": 4, "first": 4, "last": 13, "stride": 3, "fps": 10.0}


def test_black_borders_of_a_scope_image_are_masked_out(colon_video, tmp_path):
    sequence, _ = colon_video
    v, u = torch.meshgrid(torch.arange(64) + 0.5, torch.arange(80) + 0.5, indexing="ij")
    disc = ((u - 40) ** 2 + (v - 32) ** 2).sqrt() < 30
    video = write_video(tmp_path / "scope.mp4", sequence.images * disc)
    source = FrameSource(video)
    options = ReconstructOptions(end=6, progress=False, device="cpu")
    summary = reconstruct(
        source, OraclePredictor(sequence, FrameLookup(source)), tmp_path / "r", options
    )
    mask = torch.from_numpy(cv2.imread(str(tmp_path / "r" / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0)
    assert not (mask & ~disc).any() and mask.sum() > 0.85 * disc.sum()
    depth = io.read_depth_png(tmp_path / "r" / "depth" / "000003.png")[0]
    assert (depth[~disc] == 0).all() and (depth[mask] > 0).float().mean() > 0.9
    assert summary["cloud"]["valid_pixels"] <= 6 * int(mask.sum())
