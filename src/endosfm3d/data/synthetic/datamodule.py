"""Dataset and DataModule over rendered synthetic sequences."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor
from torch.utils.data import DataLoader

from endosfm3d import batch as keys
from endosfm3d.data.base import FrameSequenceDataset, SfMDataModule, Trajectory, read_image
from endosfm3d.data.synthetic.renderer import SequenceConfig
from endosfm3d.data.synthetic.storage import (
    INTRINSICS_FILE,
    POSES_FILE,
    ensure_sequence,
    frame_name,
    read_depth,
    read_intrinsics,
    read_meta,
    read_poses,
)
from endosfm3d.geometry import relative_pose

SPLITS = ("train", "val", "test")
CAMERA_MODES = ("shared", "per_sequence")
# seeds of one split are base * 3 + split id, shifted past every sequence index
_SEQUENCES_PER_SPLIT = 2**20


def scene_label(config: SequenceConfig) -> str:
    """The scene suffixed by its camera motion unless it is the default one: ``colon``,
    ``colon-rotating``."""
    return config.scene if config.motion == "default" else f"{config.scene}-{config.motion}"


def trajectory_name(index: int, config: SequenceConfig) -> str:
    """``test{index}_{scene}_{intrinsics}`` with the :func:`scene_label`: e.g.
    ``test0_colon_fixed``, ``test5_colon-rotating_zoom``."""
    return f"test{index}_{scene_label(config)}_{config.intrinsics}"


def sequence_seed(seed: int, split: str, index: int) -> int:
    """Seed of sequence ``index`` of ``split``; distinct for every (seed, split, index)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    if not 0 <= index < _SEQUENCES_PER_SPLIT or seed < 0:
        raise ValueError(
            f"need seed >= 0 and 0 <= index < {_SEQUENCES_PER_SPLIT}, got {seed}, {index}"
        )
    return (seed * len(SPLITS) + SPLITS.index(split)) * _SEQUENCES_PER_SPLIT + index


class SyntheticDataset(FrameSequenceDataset):
    """Samples of rendered sequences in the synthetic on-disk layout.

    Only targets whose neighbours at every offset of ``frame_ids`` exist are sampled.

    Args:
        sequence_dirs: folders written by :func:`~endosfm3d.data.synthetic.write_sequence`.
        height, width, frame_ids, num_scales, augment, **kwargs: see
            :class:`~endosfm3d.data.base.FrameSequenceDataset`.
        cameras: the camera id of each sequence (the ``camera`` key of its samples, see
            :mod:`endosfm3d.batch`), or None for no key.
    """

    def __init__(
        self,
        sequence_dirs: Sequence[Path | str],
        height: int,
        width: int,
        frame_ids: Sequence[int] = (0, -1, 1),
        num_scales: int = 4,
        augment: bool = False,
        cameras: Sequence[int] | None = None,
        **kwargs,
    ):
        super().__init__(height, width, frame_ids, num_scales, augment, **kwargs)
        self.roots = [Path(d) for d in sequence_dirs]
        if cameras is not None and len(cameras) != len(self.roots):
            raise ValueError(f"{len(cameras)} camera ids for {len(self.roots)} sequences")
        self.cameras = None if cameras is None else [int(c) for c in cameras]
        self.poses: list[Tensor] = []
        self.intrinsics: list[Tensor] = []
        self.samples: list[tuple[int, int]] = []
        for number, root in enumerate(self.roots):
            num_frames = read_meta(root)["num_frames"]
            self.poses.append(read_poses(root / POSES_FILE))
            self.intrinsics.append(read_intrinsics(root / INTRINSICS_FILE))
            for name, table in (("poses", self.poses[-1]), ("intrinsics", self.intrinsics[-1])):
                if len(table) != num_frames:
                    raise ValueError(f"{root}: {len(table)} {name} for {num_frames} frames")
            self.samples += [
                (number, frame)
                for frame in range(num_frames)
                if all(0 <= frame + offset < num_frames for offset in self.frame_ids)
            ]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        sample = super().__getitem__(index)
        if self.cameras is not None:
            sample[keys.CAMERA] = torch.tensor(self.cameras[self.samples[index][0]])
        sample[keys.FRAME_NUMBER] = torch.tensor([self._frame(index, o)[1] for o in self.frame_ids])
        return sample

    def _frame(self, index: int, offset: int) -> tuple[int, int]:
        sequence, frame = self.samples[index]
        return sequence, frame + offset

    def load_color(self, index: int, offset: int) -> Tensor:
        sequence, frame = self._frame(index, offset)
        return read_image(self.roots[sequence] / "images" / frame_name(frame))

    def native_intrinsics(self, index: int) -> Tensor:
        sequence, frame = self.samples[index]
        return self.intrinsics[sequence][frame]

    def frame_intrinsics(self, index: int, offset: int) -> Tensor:
        sequence, frame = self._frame(index, offset)
        return self.intrinsics[sequence][frame]

    def load_depth(self, index: int) -> Tensor:
        sequence, frame = self.samples[index]
        return read_depth(self.roots[sequence] / "depth" / frame_name(frame))

    def load_pose(self, index: int, offset: int) -> Tensor:
        sequence, frame = self._frame(index, offset)
        return self.poses[sequence][frame]


class SyntheticDataModule(SfMDataModule):
    """Train / val / test splits of procedurally rendered endoscopy, cached on disk.

    Every split draws its sequences from its own seeds (see :func:`sequence_seed`), so no
    sequence is shared between splits; sequence i of a split shows ``scenes[i % len]`` with
    the intrinsics mode ``intrinsics[i % len]``.

    With ``fresh_train_sequences`` the training split of epoch e is ``num_train_sequences``
    sequences never seen before, the indices ``e * num_train_sequences + i`` of the training
    seeds (epoch 0 is the fixed split), so a run trains on as many distinct videos as it has
    epochs instead of repeating a few until it fits their noise. An epoch's sequences depend
    on (``seed``, epoch) only, which keeps a resumed run exact; validation and test stay
    fixed. They are rendered when their epoch starts, in the training process, and kept in
    the cache like the others. The trainer must build the training loader anew every epoch
    (``trainer.reload_dataloaders_every_n_epochs=1``).

    Args:
        scenes: scene names ("colon", "abdomen") to cycle through.
        num_train_sequences, num_val_sequences, num_test_sequences: sequences per split (per
            epoch for the training split with ``fresh_train_sequences``).
        frames_per_sequence: frames of every sequence.
        intrinsics: "fixed", "offcentre" or "zoom" (see :class:`SequenceConfig`), or a list
            of modes to cycle through: ``[fixed, fixed, zoom, zoom]`` with two scenes gives
            every (scene, mode) pair.
        motions: camera motion "default", "rotating" or "forward" (see
            :class:`SequenceConfig`), or a list to cycle through like ``intrinsics``.
        specular: render the specular lobe.
        vignetting: render radial vignetting.
        supersampling: rays per pixel side (odd; see :class:`SequenceConfig`).
        seed: base seed of all splits.
        cache_dir: where rendered sequences are kept (default ~/.cache/endosfm3d/synthetic).
        cameras: "shared": every sequence is filmed by one camera (samples carry no camera
            id); "per_sequence": training sequence i is camera i (a learnable camera then
            calibrates each training video on its own, ``model.camera.num_cameras`` =
            ``num_train_sequences``) and validation / test sequences are unseen cameras (-1).
        fresh_train_sequences: new training sequences every epoch (see above); needs
            ``cameras="shared"``, since a per-sequence camera would film another video every
            epoch.
        height, width: render size (also the network input size).
        batch_size, num_workers, frame_ids: as :class:`SfMDataModule`'s, with defaults for
            a CPU.
        test_frame_ids: frame offsets of test samples; None for ``frame_ids`` (the test
            split is scored like the validation split).
        **kwargs: the other arguments every dataset shares (scales, augmentation, eval
            batch size), see :class:`SfMDataModule`.
    """

    def __init__(
        self,
        scenes: Sequence[str] | str = ("colon", "abdomen"),
        num_train_sequences: int = 4,
        num_val_sequences: int = 2,
        num_test_sequences: int = 2,
        frames_per_sequence: int = 40,
        intrinsics: Sequence[str] | str = "fixed",
        motions: Sequence[str] | str = "default",
        specular: bool = True,
        vignetting: bool = True,
        supersampling: int = 1,
        seed: int = 0,
        cache_dir: str | None = None,
        cameras: str = "shared",
        fresh_train_sequences: bool = False,
        *,
        height: int = 128,
        width: int = 160,
        batch_size: int = 8,
        num_workers: int = 0,
        frame_ids: Sequence[int] = (0, -1, 1),
        test_frame_ids: Sequence[int] | None = None,
        **kwargs,
    ):
        super().__init__(
            batch_size,
            num_workers,
            height=height,
            width=width,
            frame_ids=frame_ids,
            test_frame_ids=frame_ids if test_frame_ids is None else test_frame_ids,
            **kwargs,
        )
        self.scenes = (scenes,) if isinstance(scenes, str) else tuple(scenes)
        if not self.scenes:
            raise ValueError("scenes must name at least one scene")
        self.num_sequences = {
            "train": num_train_sequences,
            "val": num_val_sequences,
            "test": num_test_sequences,
        }
        self.frames_per_sequence = frames_per_sequence
        self.intrinsics = (intrinsics,) if isinstance(intrinsics, str) else tuple(intrinsics)
        if not self.intrinsics:
            raise ValueError("intrinsics must name at least one mode")
        self.motions = (motions,) if isinstance(motions, str) else tuple(motions)
        if not self.motions:
            raise ValueError("motions must name at least one camera motion")
        self.specular, self.vignetting = specular, vignetting
        self.supersampling = supersampling
        self.seed = seed
        self.cache_dir = cache_dir
        if cameras not in CAMERA_MODES:
            raise ValueError(f"data.cameras must be one of {CAMERA_MODES}, got {cameras!r}")
        if fresh_train_sequences and cameras != "shared":
            raise ValueError(
                "data.fresh_train_sequences needs data.cameras=shared: with per_sequence "
                "cameras, camera i would film another video every epoch"
            )
        self.cameras = cameras
        self.fresh_train_sequences = fresh_train_sequences
        self._train_epoch = 0
        # fail on bad arguments at construction rather than at the first dataloader
        self.sequence_configs("train")

    def sequence_configs(self, split: str, epoch: int = 0) -> list[SequenceConfig]:
        """Configs of the sequences of ``split`` (validates every argument).

        ``epoch`` picks the training sequences of that epoch with ``fresh_train_sequences``;
        it is ignored otherwise and for validation and test.
        """
        count = self.num_sequences[split]
        first = epoch * count if split == "train" and self.fresh_train_sequences else 0
        return [
            SequenceConfig(
                scene=self.scenes[index % len(self.scenes)],
                num_frames=self.frames_per_sequence,
                height=self.height,
                width=self.width,
                intrinsics=self.intrinsics[index % len(self.intrinsics)],
                motion=self.motions[index % len(self.motions)],
                specular=self.specular,
                vignetting=self.vignetting,
                supersampling=self.supersampling,
                seed=sequence_seed(self.seed, split, first + index),
            )
            for index in range(count)
        ]

    def _configs(self, split: str) -> list[SequenceConfig]:
        """The sequences ``split`` serves now: the current epoch's for training."""
        return self.sequence_configs(split, self._train_epoch if split == "train" else 0)

    def _camera_configs(self, split: str) -> list[tuple[int, SequenceConfig]]:
        """(camera id, sequence) of every sequence ``split`` serves now (camera 0 for all with
        shared cameras): what the per-camera views below iterate over."""
        ids = self.camera_ids(split) or [0] * self.num_sequences[split]
        return list(zip(ids, self._configs(split)))

    def prepare_data(self) -> None:
        for split in SPLITS:
            for config in self._configs(split):
                ensure_sequence(config, self.cache_dir)

    def make_dataset(self, split: str) -> SyntheticDataset:
        sample_arguments = self.sample_arguments(split)  # refuses an unknown split first
        roots = [ensure_sequence(c, self.cache_dir) for c in self._configs(split)]
        return SyntheticDataset(roots, cameras=self.camera_ids(split), **sample_arguments)

    def train_dataloader(self) -> DataLoader:
        """The training loader; with ``fresh_train_sequences``, over the sequences of the
        trainer's current epoch (epoch 0 without a trainer)."""
        if self.fresh_train_sequences:
            epoch = 0
            if self.trainer is not None:
                if self.trainer.reload_dataloaders_every_n_epochs != 1:
                    raise ValueError(
                        "data.fresh_train_sequences=true needs "
                        "trainer.reload_dataloaders_every_n_epochs=1, or every epoch would "
                        "train on the sequences of the epoch the loader was built in"
                    )
                epoch = self.trainer.current_epoch
            if epoch != self._train_epoch:
                self._train_epoch = epoch
                self.datasets.pop("train", None)
        return super().train_dataloader()

    def camera_videos(self, split: str = "train") -> dict[int, list[Tensor]]:
        """The frames (N, 3, H, W) of every video of ``split`` by the camera that filmed it
        (camera 0 for all with shared cameras), for self-calibration rounds; the training
        videos are the current epoch's."""
        videos: dict[int, list[Tensor]] = {}
        for camera, config in self._camera_configs(split):
            root = ensure_sequence(config, self.cache_dir)
            frames = torch.stack(
                [read_image(root / "images" / frame_name(i)) for i in range(config.num_frames)]
            )
            videos.setdefault(camera, []).append(frames)
        return videos

    def camera_video_lengths(self, split: str = "train") -> dict[int, list[int]]:
        """The frame count of every video of ``split`` by its camera, as in
        :meth:`camera_videos`, without reading the frames (the checks at fit start need only
        the counts)."""
        lengths: dict[int, list[int]] = {}
        for camera, config in self._camera_configs(split):
            lengths.setdefault(camera, []).append(config.num_frames)
        return lengths

    def camera_intrinsics(self, split: str = "train") -> dict[int, Tensor]:
        """The true K (3, 3) of the first frame of each camera's first video of ``split``
        (the current epoch's training videos)."""
        truths: dict[int, Tensor] = {}
        for camera, config in self._camera_configs(split):
            root = ensure_sequence(config, self.cache_dir)
            truths.setdefault(camera, read_intrinsics(root / INTRINSICS_FILE)[0])
        return truths

    def camera_frame_focals(self, split: str = "train") -> dict[int, Tensor]:
        """The true focal fx (N,) of every frame of each camera's video of ``split`` (the
        first, with shared cameras), for scoring the zoom profiles of calibration rounds."""
        focals: dict[int, Tensor] = {}
        for camera, config in self._camera_configs(split):
            root = ensure_sequence(config, self.cache_dir)
            focals.setdefault(camera, read_intrinsics(root / INTRINSICS_FILE)[:, 0, 0])
        return focals

    def camera_ids(self, split: str) -> list[int] | None:
        """The camera id of every sequence of ``split`` (None with shared cameras)."""
        if self.cameras == "shared":
            return None
        count = self.num_sequences[split]
        return list(range(count)) if split == "train" else [-1] * count

    def trajectories(self) -> list[Trajectory]:
        """Every test sequence as a pose-protocol trajectory of consecutive frame pairs.

        ``K`` is the sequence's K when it is constant (fixed / offcentre modes) and None for
        zooming sequences, whose intrinsics are scored per frame instead. Names are
        :func:`trajectory_name`'s.
        """
        trajectories = []
        for index, config in enumerate(self.sequence_configs("test")):
            root = ensure_sequence(config, self.cache_dir)
            dataset = SyntheticDataset([root], self.height, self.width, (0, 1), self.num_scales)
            poses = dataset.poses[0].double()
            gt_relative = relative_pose(poses[:-1], poses[1:])
            Ks = dataset.intrinsics[0]
            K = Ks[0] if torch.allclose(Ks, Ks[:1].expand_as(Ks)) else None
            trajectories.append(Trajectory(trajectory_name(index, config), dataset, gt_relative, K))
        return trajectories
