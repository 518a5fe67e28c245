"""Export SCARED ground truth that the evaluation needs, streaming to disk.

Commands::

    python -m endosfm3d.data.export_gt scared_depth --root ROOT --split test --out gt_depths.npz
    python -m endosfm3d.data.export_gt scared_poses --root ROOT --sequence 1 --out gt_poses.npz

``scared_depth`` reads the point-map TIFF of every line of the split (``test`` means the
shipped ``test_files.txt``; a path or any shipped file name works too), keeps rows
``0..rows-1`` (1024) and channel Z (channel 0 of what OpenCV returns), and writes
``np.load(out)["data"]``, (N, rows, W) float32 -- 551 x 1024 x 1280, about 2.9 GB for the
test split. The array is written map by map into an uncompressed ``.npz`` member, so memory
stays at one map, and :func:`load_gt_depths` memory-maps it back.

``scared_poses`` writes, for each line of ``test_files_sequence{1,2}.txt`` with frame f,
``T = P[f] @ pinv(P[f - 1])`` where ``P[k]`` is the ``camera-pose`` of
``frame_data{k:06d}.json``, i.e. the json of image frame k + 1. Entry i therefore relates
image frames f_i and f_i + 1 (the pair the pose evaluation feeds the network), and the
first entry is not the identity: the shipped ``gt_poses_sq1.npz`` starts with a
translation of about (0.15, -0.05, 0.24) mm. With ``camera-pose`` read as world-to-camera
(see :mod:`endosfm3d.data.scared`) T is ``T_target_from_source`` for target f + 1 and
source f, in mm.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from endosfm3d.data.base import DatasetLayoutError
from endosfm3d.data.scared import (
    ScaredLayout,
    load_gt_depths,
    load_gt_poses,
    read_camera_pose,
    read_scared_depth,
)
from endosfm3d.data.splits import read_scared_split, resolve_split_file

__all__ = ["export_scared_depths", "export_scared_poses", "load_gt_depths", "load_gt_poses", "main"]

_SPLIT_ALIASES = {"train": "train_files.txt", "val": "val_files.txt", "test": "test_files.txt"}


def export_scared_depths(
    root: str | os.PathLike,
    split_file: str | os.PathLike,
    out: str | os.PathLike,
    layout: str = "afsfm",
    rows: int = 1024,
    progress: bool = True,
) -> Path:
    """Write the Z maps of a split's point-map TIFFs to ``out`` (key ``data``).

    Args:
        root: SCARED root folder.
        split_file: split file (``datasetN/keyframeM frame side`` lines).
        out: output ``.npz``; written uncompressed so it can be memory-mapped.
        layout: SCARED layout name (see :class:`~endosfm3d.data.scared.ScaredLayout`).
        rows: rows kept from the top of each map.
        progress: show a tqdm bar.

    Returns:
        ``out`` as a Path. Every map must have the same width; errors name the TIFF.
    """
    _check_root(root)
    lines = read_scared_split(split_file)
    layout_paths = ScaredLayout(layout)
    paths = [layout_paths.path("depth", Path(root), x.folder, x.frame, x.side) for x in lines]
    _check_exist(zip(lines, paths), "point map")
    first = read_scared_depth(paths[0], rows)
    shape = (len(paths), *first.shape)
    out = Path(out)
    with (
        _replaced_on_success(out) as partial,
        zipfile.ZipFile(partial, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive,
        archive.open("data.npy", "w", force_zip64=True) as member,
    ):
        header = {
            "descr": np.lib.format.dtype_to_descr(np.dtype(np.float32)),
            "fortran_order": False,
            "shape": shape,
        }
        np.lib.format.write_array_header_1_0(member, header)
        bar = tqdm(zip(paths, lines), total=len(paths), disable=not progress, desc="gt depths")
        for i, (path, line) in enumerate(bar):
            depth = first if i == 0 else read_scared_depth(path, rows)
            if depth.shape != first.shape:
                raise ValueError(
                    f"{line.line.where}: point map {path} gives a {depth.shape} depth map, the "
                    f"first of the split gives {first.shape}"
                )
            member.write(depth.tobytes())
    return out


@contextlib.contextmanager
def _replaced_on_success(out: Path) -> Iterator[Path]:
    """A temporary file beside ``out`` that replaces ``out`` only if the block succeeds.

    A failure half-way (a corrupt map late in the split) then leaves an earlier ``out``
    intact instead of truncated; the temporary file is removed.
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    # in out's folder so that the rename is atomic; created like out would be (umask modes)
    partial = out.with_name(f".{out.name}.{os.getpid()}.partial")
    try:
        yield partial
        os.replace(partial, out)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise


def export_scared_poses(
    root: str | os.PathLike,
    split_file: str | os.PathLike,
    out: str | os.PathLike,
    layout: str = "afsfm",
) -> np.ndarray:
    """Write the relative GT poses of a sequence split to ``out`` (key ``data``, (N, 4, 4) float32).

    Returns:
        The exported array.
    """
    _check_root(root)
    scared_layout = ScaredLayout(layout)
    lines = read_scared_split(split_file)
    pairs = [
        [
            scared_layout.path("pose", Path(root), x.folder, f, x.side)
            for f in (x.frame, x.frame + 1)
        ]
        for x in lines
    ]
    _check_exist(((x, p) for x, pair in zip(lines, pairs) for p in pair), "frame data")
    poses = []
    for current, following in pairs:
        poses.append(read_camera_pose(following) @ np.linalg.pinv(read_camera_pose(current)))
    data = np.stack(poses).astype(np.float32)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, data=data)
    return data


def _check_root(root: str | os.PathLike) -> None:
    """Fail naming the root, rather than its first missing file, when it is not a folder."""
    if not Path(root).is_dir():
        raise DatasetLayoutError(f"SCARED root {root} is not a folder")


def _check_exist(lines_and_paths, what: str) -> None:
    """Fail before writing anything if a split line's file is missing."""
    for line, path in lines_and_paths:
        if not path.is_file():
            raise DatasetLayoutError(f"{line.line.where}: missing {what} {path}")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m endosfm3d.data.export_gt", description=__doc__.split("\n")[0]
    )
    commands = parser.add_subparsers(dest="command", required=True)
    depth = commands.add_parser(
        "scared_depth", help="Z maps of a split's point maps -> gt_depths.npz"
    )
    depth.add_argument("--root", required=True, help="SCARED root folder")
    depth.add_argument(
        "--split", default="test", help="train|val|test, a shipped split name or a split file"
    )
    depth.add_argument("--out", required=True, help="output .npz")
    depth.add_argument("--layout", default="afsfm", help="afsfm or endodac")
    depth.add_argument("--rows", type=int, default=1024, help="rows kept from the top of each map")
    poses = commands.add_parser(
        "scared_poses", help="relative poses of a test sequence -> gt_poses.npz"
    )
    poses.add_argument("--root", required=True, help="SCARED root folder")
    poses.add_argument("--sequence", type=int, choices=(1, 2), help="test_files_sequence{1,2}.txt")
    poses.add_argument("--split", help="a split file instead of --sequence")
    poses.add_argument("--out", required=True, help="output .npz")
    poses.add_argument("--layout", default="afsfm", help="afsfm or endodac")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    try:
        _run(args)
    except (OSError, ValueError, KeyError) as error:
        raise SystemExit(f"error: {error}") from error


def _run(args: argparse.Namespace) -> None:
    if args.command == "scared_depth":
        split_file = resolve_split_file("scared", _SPLIT_ALIASES.get(args.split, args.split))
        out = export_scared_depths(args.root, split_file, args.out, args.layout, args.rows)
        print(f"wrote {load_gt_depths(out).shape} depth maps of {split_file} to {out}")
    else:
        if (args.sequence is None) == (args.split is None):
            raise SystemExit("scared_poses: give exactly one of --sequence and --split")
        split = args.split or f"test_files_sequence{args.sequence}.txt"
        split_file = resolve_split_file("scared", split)
        data = export_scared_poses(args.root, split_file, args.out, args.layout)
        print(f"wrote {data.shape} relative poses of {split_file} to {args.out}")


if __name__ == "__main__":
    main()
