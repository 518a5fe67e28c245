"""SfMLitModule wiring: learning-rate groups, and batched pair calls equal per-pair calls."""

import pytest
import torch
from config_helpers import compose_train
from hydra.errors import InstantiationException
from hydra.utils import instantiate

from endosfm3d.batch import Batch


def _model(tmp_path, *overrides):
    cfg = compose_train(["+experiment=af_sfmlearner", "model/pose=mha_resnet", "model/intrinsics=predicted",
                         "data=synthetic", *overrides], tmp_path)
    torch.manual_seed(0)
    return instantiate(cfg.model, _convert_="partial"), cfg


def test_lr_multipliers_scale_the_matching_parameters_only(tmp_path):
    model, cfg = _model(tmp_path, "+model.lr_multipliers={pose.intrinsics_head: 10, pose: 2}")
    optimizers, schedulers = model.configure_optimizers()
    base = cfg.model.optimizer.lr
    head = {id(p) for p in model.pose.intrinsics_head.parameters()}
    pose = {id(p) for p in model.pose.parameters()} - head
    for group in optimizers[0].param_groups:
        ids = {id(p) for p in group["params"]}
        expected = 10 * base if ids <= head else 2 * base if ids <= pose else base
        assert group["lr"] == pytest.approx(expected)
        assert ids <= head or ids <= pose or not ids & (head | pose)
    assert sum(len(g["params"]) for g in optimizers[0].param_groups) == len(
        [p for n, p in model.named_parameters() if p.requires_grad and not n.startswith("flow.position")]
    )
    # the scheduler decays every group by the same factor
    for _ in range(cfg.model.scheduler.step_size):
        optimizers[0].step()
        schedulers[0].step()
    lrs = sorted(g["lr"] for g in optimizers[0].param_groups)
    assert lrs == pytest.approx(sorted(f * base * cfg.model.scheduler.gamma for f in (1, 2, 10)))


def test_lr_multipliers_reject_an_unknown_prefix(tmp_path):
    with pytest.raises(InstantiationException, match="pose.no_such_head"):
        _model(tmp_path, "+model.lr_multipliers={pose.no_such_head: 10}")


def test_batched_pose_and_flow_calls_equal_per_pair_calls(tmp_path):
    model, cfg = _model(tmp_path)
    model.eval()  # batch-norm statistics then do not depend on the batch composition
    for block in model.pose.attention.values():
        torch.nn.init.normal_(block.out.weight, 0.0, 0.1)
    h, w = cfg.data.height, cfg.data.width
    frames = torch.rand(2, 3, 3, h, w)
    batch = Batch.from_dict({"frames": frames, "frames_aug": frames, "K": torch.eye(3).expand(2, 3, 3, 3),
                             "inv_K": torch.eye(3).expand(2, 3, 3, 3), "index": torch.arange(2)})
    with torch.no_grad():
        poses, Ks = model.predict_motions(frames[:, 0], [frames[:, 1], frames[:, 2]], [-1, 1])
        flows = model.run_flow(batch)
        for i, offset in ((1, -1), (2, 1)):
            T, K = model.predict_motion(frames[:, 0], frames[:, i], offset)
            torch.testing.assert_close(poses[i - 1], T, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(Ks[i - 1], K, rtol=1e-4, atol=1e-3)
            single = model.flow(frames[:, 0], frames[:, i])
            for name in ("flows", "registrations", "transforms", "refined"):
                for batched, alone in zip(getattr(flows[offset], name), getattr(single, name)):
                    torch.testing.assert_close(batched, alone, rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(flows[offset].visibility, single.visibility)
