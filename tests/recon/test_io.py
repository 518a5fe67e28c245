"""Round trips of the reconstruction file formats and errors on bad files."""

import json

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from endosfm3d.geometry import compose
from endosfm3d.recon import io


def _random_poses(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    R = axis_angle_to_rotation_matrix(3.0 * torch.randn(n, 3, generator=g, dtype=torch.float64))
    return compose(R, 100.0 * torch.randn(n, 3, generator=g, dtype=torch.float64))


def test_tum_round_trip_to_float64_precision(tmp_path):
    poses = _random_poses(50)
    poses[0] = torch.eye(4, dtype=torch.float64)
    # a rotation by pi has w = 0: the quaternion branch with the largest component is used
    poses[1, :3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    timestamps = torch.arange(50, dtype=torch.float64) / 30.0
    io.write_tum(tmp_path / "t.txt", timestamps.tolist(), poses)
    read_timestamps, read_poses = io.read_tum(tmp_path / "t.txt")
    assert torch.equal(read_timestamps, timestamps)
    assert torch.allclose(read_poses, poses, atol=1e-12, rtol=0)
    line = (tmp_path / "t.txt").read_text().splitlines()[1].split()
    assert [float(v) for v in line] == [0.0, 0, 0, 0, 0, 0, 0, 1.0]


def test_matrices_round_trip_exactly(tmp_path):
    poses = _random_poses(7)
    io.write_matrices(tmp_path / "m.txt", poses)
    assert torch.equal(io.read_matrices(tmp_path / "m.txt"), poses)
    assert torch.equal(io.read_matrices(tmp_path / "m.txt")[3].flatten(), poses[3].flatten())


def test_trajectory_reader_names_the_bad_line(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("# header\n0 1 2 3 0 0 0 1\n1 2 3 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"t.txt:3: expected 8 numbers, got 7"):
        io.read_tum(path)
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        io.read_matrices(tmp_path / "missing.txt")


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip(tmp_path, binary):
    points = torch.tensor([[0.0, 1.5, -2.25], [1e3, -1e-3, 7.0], [3.0, 4.0, 5.0]])
    colours = torch.tensor([[0.0, 0.5, 1.0], [1.0, 1.0, 1.0], [0.2, 0.4, 0.6]])
    io.write_ply(tmp_path / "c.ply", points, colours, binary=binary)
    vertices = io.read_ply(tmp_path / "c.ply")
    assert list(vertices) == ["x", "y", "z", "red", "green", "blue"]
    xyz = np.stack([vertices[a] for a in "xyz"], 1)
    assert np.array_equal(xyz, points.numpy())
    rgb = np.stack([vertices[c] for c in ("red", "green", "blue")], 1)
    assert np.array_equal(rgb, [[0, 128, 255], [255, 255, 255], [51, 102, 153]])
    header = (tmp_path / "c.ply").read_bytes().split(b"end_header\n")[0].decode()
    fmt = "binary_little_endian" if binary else "ascii"
    assert header.splitlines()[:2] == ["ply", f"format {fmt} 1.0"]
    assert "element vertex 3" in header and "property uchar red" in header


def test_ply_without_colour_and_empty(tmp_path):
    io.write_ply(tmp_path / "e.ply", torch.zeros(0, 3))
    assert {k: len(v) for k, v in io.read_ply(tmp_path / "e.ply").items()} == {
        "x": 0,
        "y": 0,
        "z": 0,
    }


def test_ply_reader_rejects_bad_files(tmp_path):
    (tmp_path / "a.ply").write_bytes(b"not a ply\n")
    with pytest.raises(ValueError, match="a.ply is not a PLY file"):
        io.read_ply(tmp_path / "a.ply")
    io.write_ply(tmp_path / "b.ply", torch.rand(10, 3))
    data = (tmp_path / "b.ply").read_bytes()
    (tmp_path / "b.ply").write_bytes(data[:-5])
    with pytest.raises(ValueError, match="truncated"):
        io.read_ply(tmp_path / "b.ply")


def test_depth_png_round_trip_in_documented_unit(tmp_path):
    depth = torch.tensor([[[0.0, 0.004, 0.006, 12.345678], [149.99, 655.35, 900.0, float("nan")]]])
    io.write_depth_png(tmp_path / "d.png", depth)
    read = io.read_depth_png(tmp_path / "d.png")
    expected = torch.tensor([[[0.0, 0.0, 0.01, 12.35], [149.99, 655.35, 655.35, 0.0]]])
    assert read.shape == (1, 2, 4) and read.dtype == torch.float32
    assert torch.allclose(read, expected, atol=1e-4)
    fine = torch.linspace(0.1, 150.0, 1000).reshape(1, 10, 100)
    io.write_depth_png(tmp_path / "f.png", fine)
    assert (io.read_depth_png(tmp_path / "f.png") - fine).abs().max() <= io.DEPTH_UNIT_MM / 2 + 1e-5


def test_json_writer_replaces_non_finite(tmp_path):
    io.write_json(tmp_path / "j.json", {"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": 2}})
    assert json.loads((tmp_path / "j.json").read_text()) == {
        "a": None,
        "b": [1.0, None],
        "c": {"d": 2},
    }
