"""What every dataset shares: resizing with K, flips, colour jitter, the DataModule arguments."""

import pytest
import torch

from endosfm3d import batch as keys
from endosfm3d.data.base import SPLITS, FrameSequenceDataset, SfMDataModule, _grey, _rotate_hue
from endosfm3d.geometry import make_intrinsics, pose_from_axis_angle


class _Constant(FrameSequenceDataset):
    """Three frames of one random image at 20x24 with a known K and poses."""

    def __init__(self, **kwargs):
        super().__init__(height=10, width=12, **kwargs)
        self.image = torch.rand(3, 20, 24)
        self.pose = pose_from_axis_angle(
            torch.tensor([[0.1, 0.2, 0.3]]), torch.tensor([[1.0, 2.0, 3.0]])
        )[0]

    def __len__(self):
        return 4

    def load_color(self, index, offset):
        return self.image

    def native_intrinsics(self, index):
        return make_intrinsics(*[torch.tensor(v) for v in (20.0, 22.0, 9.0, 11.0)])

    def load_pose(self, index, offset):
        return self.pose

    def load_depth(self, index):
        return torch.arange(480.0).view(1, 20, 24)


def test_resize_scales_K_and_pyramid():
    sample = _Constant()[0]
    assert sample["frames"].shape == (3, 3, 10, 12)
    assert torch.allclose(sample["K"][0], torch.tensor([[10.0, 0, 4.5], [0, 11.0, 5.5], [0, 0, 1]]))
    assert torch.allclose(sample["K"][2, :2], sample["K"][0, :2] / 4)
    assert torch.allclose(sample["inv_K"][1] @ sample["K"][1], torch.eye(3), atol=1e-6)
    assert sample["depth_gt"].shape == (1, 10, 12)


def test_flip_mirrors_images_K_depth_and_pose():
    plain = _Constant()
    flipped = _Constant(augment=True, flip_prob=1.0, jitter=(0, 0, 0, 0))
    flipped.image = plain.image
    a, b = plain[0], flipped[0]
    assert torch.equal(b["frames"], a["frames"].flip(-1))
    assert b["K"][0, 0, 2] == 12 - a["K"][0, 0, 2]
    assert torch.equal(b["depth_gt"], a["depth_gt"].flip(-1))
    mirror = torch.diag(torch.tensor([-1.0, 1, 1, 1]))
    assert torch.allclose(b["pose_gt"][0], mirror @ a["pose_gt"][0] @ mirror)
    # a mirrored pose is still a rotation
    R = b["pose_gt"][0, :3, :3]
    assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-6) and torch.det(R) > 0


def test_jitter_is_identical_for_all_frames_and_leaves_loss_frames_clean():
    torch.manual_seed(0)
    dataset = _Constant(augment=True, flip_prob=0.0)
    sample = dataset[0]
    aug = sample["frames_aug"]
    assert torch.equal(aug[0], aug[1]) and torch.equal(aug[1], aug[2])
    assert not torch.equal(aug, sample["frames"])
    assert torch.equal(sample["frames"][0], sample["frames"][1])
    assert aug.min() >= 0 and aug.max() <= 1


def test_hue_rotation_keeps_luma_and_full_turn_is_identity():
    x = torch.rand(2, 3, 5, 6) * 0.5 + 0.25
    assert torch.allclose(_grey(_rotate_hue(x, 0.1)), _grey(x), atol=1e-6)
    assert torch.allclose(_rotate_hue(x, 1.0), x, atol=1e-5)
    assert not torch.allclose(_rotate_hue(x, 0.1), x, atol=1e-3)


class _ConstantDataModule(SfMDataModule):
    def make_dataset(self, split):
        arguments = self.sample_arguments(split)
        assert (arguments.pop("height"), arguments.pop("width")) == (10, 12)
        return _Constant(**arguments)


def test_datamodule_gives_every_split_the_shared_arguments():
    dm = _ConstantDataModule(
        batch_size=3,
        eval_batch_size=2,
        height=10,
        width=12,
        frame_ids=(0, -2, 1),
        test_frame_ids=(0, 1),
        num_scales=2,
        flip_prob=1.0,
        jitter=(0.0, 0.0, 0.0, 0.0),
    )
    train, val, test = (dm.dataset(split) for split in SPLITS)
    assert train.frame_ids == val.frame_ids == (0, -2, 1) and test.frame_ids == (0, 1)
    assert train.augment and not val.augment and not test.augment
    assert train.flip_prob == 1.0 and train.num_scales == test.num_scales == 2
    val.image = train.image
    torch.testing.assert_close(train[0][keys.FRAMES], val[0][keys.FRAMES].flip(-1))
    assert next(iter(dm.train_dataloader()))[keys.FRAMES].shape == (3, 3, 3, 10, 12)
    assert next(iter(dm.test_dataloader()))[keys.FRAMES].shape == (2, 2, 3, 10, 12)
    with pytest.raises(
        ValueError, match=r"unknown split 'predict'; expected one of \['train', 'val', 'test'\]"
    ):
        dm.make_dataset("predict")


def test_datamodule_takes_the_loader_arguments_by_position():
    # SyntheticDataModule passes (batch_size, num_workers, eval_batch_size) positionally
    dm = SfMDataModule(8, 2, None)
    assert (dm.batch_size, dm.num_workers, dm.eval_batch_size) == (8, 2, 8)
    assert (dm.height, dm.width, dm.frame_ids, dm.test_frame_ids) == (256, 320, (0, -1, 1), (0,))
    with pytest.raises(TypeError, match="positional"):
        SfMDataModule(8, 2, None, 256)
