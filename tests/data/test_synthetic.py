"""The synthetic renderer is physically consistent, deterministic, and round-trips to disk."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from endosfm3d import batch as keys
from endosfm3d.data.base import DatasetLayoutError
from endosfm3d.data.synthetic import (
    DEPTH_PNG_SCALE,
    MAX_DEPTH,
    Scene,
    SequenceConfig,
    SyntheticDataModule,
    SyntheticDataset,
    TissueTexture,
    ensure_sequence,
    make_scene,
    read_sequence,
    render_frames,
    render_sequence,
    rotation_angles,
    sequence_seed,
    storage,
    write_sequence,
)
from endosfm3d.data.synthetic.renderer import BASE_INTRINSICS
from endosfm3d.geometry import (
    backproject,
    project,
    relative_pose,
    sample,
    scale_intrinsics,
    transform_points,
)

SIZE = {"height": 48, "width": 64}


@pytest.fixture(autouse=True)
def _one_thread():
    # tiny kernels only lose from threads, badly so on shared cores; conftest restores it
    torch.set_num_threads(1)


def _config(**overrides) -> SequenceConfig:
    return SequenceConfig(**{"num_frames": 3, **SIZE, "seed": 7, **overrides})


@pytest.fixture(scope="module")
def rendered():
    """Three-frame sequences per scene / intrinsics mode, lighting without specular."""
    cases = {
        "colon": _config(scene="colon", specular=False),
        "abdomen": _config(scene="abdomen", specular=False),
        "zoom": _config(scene="colon", intrinsics="zoom", seed=3, specular=False),
    }
    return {name: render_sequence(config) for name, config in cases.items()}


def _reproject(seq, a: int, b: int):
    """Frame a's GT depth moved into frame b: pixels (1, 2, H, W), z (1, 1, H, W), mask."""
    depth_a = seq.depths[a : a + 1]
    points = backproject(depth_a, torch.linalg.inv(seq.intrinsics[a : a + 1]))
    T_b_from_a = relative_pose(seq.poses[b : b + 1], seq.poses[a : a + 1])
    pixels, z = project(transform_points(T_b_from_a, points), seq.intrinsics[b : b + 1])
    h, w = depth_a.shape[-2:]
    inside = (
        (pixels[:, 0:1] > 1)
        & (pixels[:, 0:1] < w - 1)
        & (pixels[:, 1:2] > 1)
        & (pixels[:, 1:2] < h - 1)
    )
    return pixels, z, inside & (depth_a > 0) & (z > 0)


def test_same_seed_is_bit_identical_and_other_seed_differs():
    config = _config(scene="colon", num_frames=2, height=24, width=32)
    first, second = render_sequence(config), render_sequence(config)
    for name in ("images", "depths", "poses", "intrinsics", "albedos"):
        assert torch.equal(getattr(first, name), getattr(second, name)), name
    other = render_sequence(_config(scene="colon", num_frames=2, height=24, width=32, seed=8))
    assert not torch.equal(first.images, other.images)
    assert not torch.equal(first.poses, other.poses)


@pytest.mark.parametrize("case", ["colon", "abdomen", "zoom"])
def test_depth_moved_by_gt_pose_lands_on_the_other_frames_depth(rendered, case):
    seq = rendered[case]
    for a, b in ((0, 1), (2, 0)):
        pixels, z, mask = _reproject(seq, a, b)
        depth_b = sample(seq.depths[b : b + 1], pixels)
        valid = mask & (depth_b > 0)
        assert valid.float().mean() > 0.5
        relative = ((z - depth_b).abs() / depth_b)[valid]
        assert relative.median() < 0.005, (case, a, b, relative.median())


@pytest.mark.parametrize("case", ["colon", "abdomen"])
def test_depth_is_the_first_zero_of_the_surface_along_each_ray(rendered, case):
    seq = rendered[case]
    depth = seq.depths[:1]
    valid = (depth > 0).reshape(-1)
    points = backproject(depth, torch.linalg.inv(seq.intrinsics[:1]))
    world = transform_points(seq.poses[:1], points).reshape(3, -1)[:, valid]
    residual = seq.scene.field(*world).abs()
    assert residual.median() < 1e-3 and residual.max() < 1e-2
    # the field stays positive before the hit: no surface was skipped
    origin = seq.poses[0, :3, 3:]
    fractions = torch.linspace(0.0, 0.99, 100).reshape(-1, 1, 1)
    before = (origin + fractions * (world - origin)).transpose(0, 1).reshape(3, -1)
    clear = (seq.scene.field(*before).reshape(100, -1) > 0).all(0)
    assert clear.float().mean() > 0.999


def test_albedo_follows_the_surface_and_lighting_is_colourless(rendered):
    seq = rendered["colon"]
    pixels, _, mask = _reproject(seq, 0, 1)
    albedo_moved = sample(seq.albedos[1:2], pixels)
    difference = (albedo_moved - seq.albedos[:1]).abs().amax(1, keepdim=True)[mask]
    unaligned = (seq.albedos[1:2] - seq.albedos[:1]).abs().amax(1, keepdim=True)[mask]
    # what is left is the bilinear interpolation of texture detail finer than a pixel
    assert difference.median() < 0.02 and difference.median() < 0.3 * unaligned.median()
    # without the specular lobe the image is albedo times one grey shading factor
    image, albedo = seq.images[0], seq.albedos[0]
    bright = (albedo > 0.05).all(0)
    ratio = (image / albedo.clamp(min=1e-6))[:, bright]
    assert (ratio - ratio.mean(0)).abs().max() < 1e-4


def test_renderer_uses_continuous_pixel_centres_on_a_known_plane():
    class Plane(Scene):
        """z = 50 + 0.3 x, seen from the origin along +z."""

        lipschitz = 1.0
        reference_distance = 50.0

        def field(self, x, y, z):
            return (50.0 + 0.3 * x - z) / math.sqrt(1.09)

        def albedo(self, x, y, z):
            return torch.full((x.shape[0], 3), 0.5)

        def camera_path(self, num_frames, generator):
            return torch.eye(4).expand(num_frames, 4, 4)

    K = torch.tensor([[40.0, 0.0, 13.0], [0.0, 42.0, 9.5], [0.0, 0.0, 1.0]])
    frames = render_frames(Plane(), torch.eye(4)[None], K[None], 18, 24)
    columns = torch.arange(24) + 0.5
    expected = 50.0 / (1.0 - 0.3 * (columns - 13.0) / 40.0)
    torch.testing.assert_close(frames.depth[0, 0], expected.expand(18, 24), rtol=1e-4, atol=0)


@pytest.mark.parametrize("scene", ["colon", "abdomen"])
def test_frames_are_mid_range_and_depths_realistic(scene):
    seq = render_sequence(_config(scene=scene, num_frames=4, height=32, width=40, seed=11))
    valid = seq.depths > 0
    assert valid.float().mean() > 0.95
    assert seq.depths[valid].min() > 0.1 and seq.depths.max() < MAX_DEPTH
    assert 0.2 < seq.images.mean() < 0.8
    assert (seq.images > 0.99).float().mean() < 0.03
    assert (seq.images.amax(0) < 0.02).float().mean() < 0.05


@pytest.mark.parametrize("scene", ["colon", "abdomen"])
def test_camera_rotates_a_few_degrees_per_frame(scene):
    paths = []
    for seed in range(3):
        generator = torch.Generator().manual_seed(seed)
        paths.append(make_scene(scene, generator).camera_path(25, generator))
    angles = torch.cat([rotation_angles(path) for path in paths])
    assert angles.median() > 1.0 and angles.max() < 10.0
    steps = torch.cat([(path[1:, :3, 3] - path[:-1, :3, 3]).norm(dim=-1) for path in paths])
    assert 0.5 < steps.median() < 6.0


def test_intrinsics_modes(tmp_path):
    h, w = SIZE["height"], SIZE["width"]
    fixed = render_sequence(_config(num_frames=4, height=1, width=1)).intrinsics
    expected = torch.tensor([[BASE_INTRINSICS[0], 0, 0.5], [0, BASE_INTRINSICS[1], 0.5], [0, 0, 1]])
    torch.testing.assert_close(fixed, expected.expand(4, 3, 3))
    zoom = _config(intrinsics="zoom", num_frames=30)
    K = render_sequence(zoom).intrinsics
    focal = K[:, 0, 0]
    assert focal.max() / focal.min() > 1.02
    assert ((focal[1:] / focal[:-1]) - 1).abs().max() < 0.03
    torch.testing.assert_close(
        K[:, 1, 1] / focal,
        torch.full_like(focal, BASE_INTRINSICS[1] * h / (BASE_INTRINSICS[0] * w)),
    )
    offcentre = render_sequence(_config(intrinsics="offcentre", num_frames=2)).intrinsics
    assert (offcentre[:, 0, 2] - w / 2).abs().min() > 0.03 * w
    assert (offcentre[:, 1, 2] - h / 2).abs().min() > 0.03 * h
    zoom_small = render_sequence(
        _config(intrinsics="zoom", num_frames=30, height=6, width=8, scene="abdomen")
    )
    loaded = read_sequence(write_sequence(zoom_small, tmp_path / "zoom"))
    assert torch.equal(loaded.intrinsics, zoom_small.intrinsics)


def test_a_zooming_sample_carries_every_frame_s_own_K(tmp_path):
    """K_frames holds each frame's own K at the sample's size (row 0 = K[0]); a flip mirrors
    every row's principal point; a fixed camera repeats one K."""
    zoom = render_sequence(
        _config(intrinsics="zoom", num_frames=12, height=12, width=16, scene="abdomen")
    )
    root = write_sequence(zoom, tmp_path / "zoom")
    dataset = SyntheticDataset([root], height=6, width=8, frame_ids=(0, -2, 1), num_scales=2)
    sample = dataset[3]  # target frame 5: sources 3 and 6
    expected = torch.stack([scale_intrinsics(zoom.intrinsics[f], 0.5, 0.5) for f in (5, 3, 6)])
    torch.testing.assert_close(sample[keys.K_FRAMES], expected)
    torch.testing.assert_close(sample[keys.K_FRAMES][0], sample[keys.K][0])
    assert float(expected[1, 0, 0] / expected[2, 0, 0]) != pytest.approx(1.0, abs=1e-4)
    # and every frame's number in its video, for a zooming learnable camera's per-frame zoom
    assert sample[keys.FRAME_NUMBER].tolist() == [5, 3, 6]
    flipped = SyntheticDataset(
        [root], 6, 8, (0, -2, 1), 2, augment=True, flip_prob=1.0, jitter=(0, 0, 0, 0)
    )[3][keys.K_FRAMES]
    torch.testing.assert_close(flipped[:, 0, 2], 8 - expected[:, 0, 2])
    torch.testing.assert_close(flipped[:, :2, :2], expected[:, :2, :2])
    fixed = render_sequence(_config(num_frames=4, height=12, width=16))
    still = SyntheticDataset([write_sequence(fixed, tmp_path / "fixed")], 6, 8, (0, -1, 1), 2)
    torch.testing.assert_close(still[1][keys.K_FRAMES], still[1][keys.K][0].expand(3, 3, 3))


def test_disk_round_trip(tmp_path):
    seq = render_sequence(_config(scene="abdomen", num_frames=2, height=12, width=16))
    loaded = read_sequence(write_sequence(seq, tmp_path / "seq"))
    assert loaded.config == seq.config
    assert (loaded.images - seq.images).abs().max() <= 0.5 / 255 + 1e-6
    assert (loaded.depths - seq.depths).abs().max() <= 0.5 / DEPTH_PNG_SCALE + 1e-5
    assert torch.equal(loaded.poses, seq.poses) and loaded.poses.dtype == torch.float32
    assert torch.equal(loaded.intrinsics, seq.intrinsics)
    for name in (
        "images/000001.png",
        "depth/000000.png",
        "poses.txt",
        "intrinsics.txt",
        "meta.json",
    ):
        assert (tmp_path / "seq" / name).is_file()


def test_cache_renders_once(tmp_path, monkeypatch):
    config = _config(num_frames=2, height=8, width=10)
    root = ensure_sequence(config, tmp_path)
    assert root.parent == tmp_path and (root / "meta.json").is_file()
    assert ensure_sequence(_config(num_frames=2, height=8, width=12), tmp_path) != root

    def fail(_):
        raise AssertionError("rendered again although the sequence is cached")

    monkeypatch.setattr(storage, "render_sequence", fail)
    assert ensure_sequence(config, tmp_path) == root


def test_dataset_samples_only_targets_with_all_neighbours(tmp_path):
    root = ensure_sequence(_config(num_frames=6, height=8, width=10), tmp_path)
    assert len(SyntheticDataset([root], 8, 10, frame_ids=(0, -1, 1))) == 4
    dataset = SyntheticDataset([root, root], 8, 10, frame_ids=(0, -2, 1))
    assert len(dataset) == 6
    sequence = read_sequence(root)
    sample = dataset[0]
    assert torch.equal(sample[keys.POSE_GT], sequence.poses[[2, 0, 3]])
    assert torch.equal(sample[keys.FRAMES][0], sequence.images[2])


def test_datamodule_batch_layout_and_split_seeds(tmp_path):
    module = SyntheticDataModule(
        scenes=["colon", "abdomen"],
        num_train_sequences=2,
        num_val_sequences=1,
        num_test_sequences=1,
        frames_per_sequence=5,
        height=16,
        width=24,
        intrinsics="offcentre",
        batch_size=2,
        cache_dir=str(tmp_path),
        num_scales=3,
    )
    seeds = {
        split: {c.seed for c in module.sequence_configs(split)}
        for split in ("train", "val", "test")
    }
    assert not (
        seeds["train"] & seeds["val"]
        or seeds["train"] & seeds["test"]
        or seeds["val"] & seeds["test"]
    )
    module.prepare_data()
    batch = next(iter(module.train_dataloader()))
    assert batch[keys.FRAMES].shape == (2, 3, 3, 16, 24)
    assert batch[keys.FRAMES_AUG].shape == (2, 3, 3, 16, 24)
    assert batch[keys.K].shape == batch[keys.INV_K].shape == (2, 3, 3, 3)
    assert batch[keys.DEPTH_GT].shape == (2, 1, 16, 24)
    assert batch[keys.POSE_GT].shape == (2, 3, 4, 4)
    val = module.dataset("val")
    sample = val[0]
    native = val.native_intrinsics(0)
    for s in range(3):
        torch.testing.assert_close(sample[keys.K][s], scale_intrinsics(native, 0.5**s, 0.5**s))
    train_images = module.dataset("train")[0][keys.FRAMES]
    assert not torch.equal(train_images, sample[keys.FRAMES])


def test_sequence_seeds_are_distinct():
    seeds = [
        sequence_seed(s, split, i)
        for s in range(3)
        for split in ("train", "val", "test")
        for i in range(50)
    ]
    assert len(set(seeds)) == len(seeds)
    with pytest.raises(ValueError, match="split"):
        sequence_seed(0, "holdout", 0)


def test_bad_config_names_the_problem():
    with pytest.raises(ValueError, match="scene"):
        SequenceConfig(scene="stomach")
    with pytest.raises(ValueError, match="intrinsics"):
        SyntheticDataModule(intrinsics="fisheye")


def test_tube_texture_is_periodic_around_the_lumen():
    generator = torch.Generator().manual_seed(0)
    period = 2 * math.pi * 15.0
    texture = TissueTexture(generator, "colon", period_u=period)
    u, v = torch.linspace(-60.0, 60.0, 500), torch.linspace(0.0, 300.0, 500)
    torch.testing.assert_close(texture(u + period, v), texture(u, v), atol=1e-4, rtol=0)
    assert texture(u, v).std(0).min() > 0.02


def test_bad_pose_file_names_file_and_line(tmp_path):
    root = write_sequence(render_sequence(_config(num_frames=2, height=4, width=4)), tmp_path / "s")
    lines = (root / "poses.txt").read_text().splitlines()
    (root / "poses.txt").write_text(lines[0] + "\n1 2 3\n")
    with pytest.raises(DatasetLayoutError, match=r"poses.txt:2: expected 16 numbers"):
        SyntheticDataset([root], 4, 4)


def _fresh_module(tmp_path, **overrides) -> SyntheticDataModule:
    arguments = dict(
        num_train_sequences=2,
        num_val_sequences=1,
        num_test_sequences=1,
        frames_per_sequence=4,
        height=8,
        width=10,
        batch_size=2,
        augment=False,
        cache_dir=str(tmp_path),
        fresh_train_sequences=True,
    )
    return SyntheticDataModule(**{**arguments, **overrides})


class _EpochTrainer:
    """What the DataModule reads of a Trainer: the epoch and the loader reload interval."""

    def __init__(self, epoch: int, reload_every: int = 1):
        self.current_epoch = epoch
        self.reload_dataloaders_every_n_epochs = reload_every


def _served(module: SyntheticDataModule, split: str) -> Tensor:
    """Every target frame the ``split`` loader serves, in order (unshuffled)."""
    dataset = module.dataset(split)
    return torch.stack([dataset[i][keys.FRAMES][0] for i in range(len(dataset))])


def test_fresh_training_sequences_are_new_each_epoch_and_fixed_by_seed_and_epoch(tmp_path):
    module = _fresh_module(tmp_path)
    epochs = [{c.seed for c in module.sequence_configs("train", e)} for e in range(4)]
    assert all(len(seeds) == 2 for seeds in epochs)
    assert len(set().union(*epochs)) == 8
    # epoch 0 is the fixed split; the same (seed, epoch) gives the same sequences
    fixed = _fresh_module(tmp_path / "other", fresh_train_sequences=False)
    assert module.sequence_configs("train", 0) == fixed.sequence_configs("train")
    assert fixed.sequence_configs("train", 3) == fixed.sequence_configs("train")
    again = _fresh_module(tmp_path / "again")
    assert module.sequence_configs("train", 3) == again.sequence_configs("train", 3)
    reseeded = _fresh_module(tmp_path, seed=1)
    assert module.sequence_configs("train", 3) != reseeded.sequence_configs("train", 3)
    # scenes cycle within every epoch, so each epoch shows both
    assert [c.scene for c in module.sequence_configs("train", 3)] == ["colon", "abdomen"]
    for split in ("val", "test"):
        assert module.sequence_configs(split, 5) == fixed.sequence_configs(split)


def test_fresh_training_seeds_never_meet_validation_or_test_seeds(tmp_path):
    module = _fresh_module(tmp_path, num_val_sequences=3, num_test_sequences=3)
    train = {c.seed for e in range(50) for c in module.sequence_configs("train", e)}
    held_out = {c.seed for s in ("val", "test") for c in module.sequence_configs(s)}
    assert len(train) == 100 and len(held_out) == 6 and not train & held_out
    with pytest.raises(ValueError, match="index"):
        module.sequence_configs("train", 2**19)


def test_the_training_loader_serves_the_epochs_sequences_and_validation_never_changes(tmp_path):
    module = _fresh_module(tmp_path)
    module.prepare_data()
    served, validation = {}, []
    for epoch in (0, 1, 2, 1):
        module.trainer = _EpochTrainer(epoch)
        loader = module.train_dataloader()
        assert loader.dataset is module.dataset("train")
        served[epoch] = _served(module, "train")
        module.val_dataloader()
        validation.append(_served(module, "val"))
        expected = [ensure_sequence(c, tmp_path) for c in module.sequence_configs("train", epoch)]
        assert module.dataset("train").roots == expected
    assert not torch.equal(served[0], served[1]) and not torch.equal(served[1], served[2])
    # back to epoch 1 (a resumed run): the same frames again, read from the cache
    assert torch.equal(served[1], _served(_resumed_at(tmp_path, 1), "train"))
    assert all(torch.equal(validation[0], v) for v in validation[1:])


def _resumed_at(tmp_path, epoch: int) -> SyntheticDataModule:
    module = _fresh_module(tmp_path)
    module.trainer = _EpochTrainer(epoch)
    module.train_dataloader()
    return module


def test_fresh_training_sequences_need_a_loader_per_epoch_and_shared_cameras(tmp_path):
    module = _fresh_module(tmp_path)
    module.trainer = _EpochTrainer(0, reload_every=0)
    with pytest.raises(ValueError, match="reload_dataloaders_every_n_epochs=1"):
        module.train_dataloader()
    with pytest.raises(ValueError, match="cameras=shared"):
        _fresh_module(tmp_path, cameras="per_sequence")


def test_datamodule_passes_the_shared_arguments_to_the_base(tmp_path):
    module = SyntheticDataModule(
        cache_dir=str(tmp_path), flip_prob=0.25, jitter=(0.1, 0.1, 0.1, 0.0), eval_batch_size=3
    )
    assert (module.height, module.width, module.batch_size, module.num_workers) == (128, 160, 8, 0)
    assert module.frame_ids == module.test_frame_ids == (0, -1, 1)
    assert module.eval_batch_size == 3 and module.augment is True
    arguments = module.sample_arguments("train")
    assert arguments["flip_prob"] == 0.25 and arguments["jitter"] == (0.1, 0.1, 0.1, 0.0)
    assert module.sample_arguments("val")["augment"] is False


@pytest.mark.parametrize("cameras", ["per_sequence", "shared"])
def test_the_video_lengths_by_camera_are_the_counted_videos(tmp_path, cameras):
    """``camera_video_lengths`` (what the checks at fit start read, without the frames) is the
    frame count of every video ``camera_videos`` gives, camera by camera."""
    module = _fresh_module(tmp_path, fresh_train_sequences=False, cameras=cameras)
    module.prepare_data()
    videos = module.camera_videos()
    counted = {camera: [len(clip) for clip in clips] for camera, clips in videos.items()}
    assert module.camera_video_lengths() == counted
    assert counted == ({0: [4], 1: [4]} if cameras == "per_sequence" else {0: [4, 4]})
