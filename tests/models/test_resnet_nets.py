"""ResNet encoder (local ImageNet weights, 6-channel adaptation), skip decoder, depth net."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torchvision
from hydra.utils import instantiate
from omegaconf import OmegaConf

from endosfm3d.models.depth.resnet_depth import ResnetDepthNet
from endosfm3d.models.encoders import ResnetEncoder, load_resnet_state_dict

CONF = Path(__file__).resolve().parents[2] / "conf" / "model"


@pytest.fixture
def resnet18_weights(tmp_path: Path) -> tuple[Path, torchvision.models.ResNet]:
    torch.manual_seed(0)
    resnet = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(resnet.state_dict(), path)
    return path, resnet.eval()


@pytest.mark.parametrize("in_channels", [3, 6])
def test_encoder_feature_shapes(in_channels):
    encoder = ResnetEncoder(18, in_channels=in_channels)
    features = encoder(torch.rand(2, in_channels, 64, 80))
    expected = [(64, 32, 40), (64, 16, 20), (128, 8, 10), (256, 4, 5), (512, 2, 3)]
    assert [tuple(f.shape[1:]) for f in features] == expected
    assert encoder.num_ch_enc == (64, 64, 128, 256, 512)


def test_encoder_matches_torchvision_with_monodepth2_normalisation(resnet18_weights):
    path, resnet = resnet18_weights
    encoder = ResnetEncoder(18, weights=str(path)).eval()
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        y = (x - 0.45) / 0.225
        y = resnet.relu(resnet.bn1(resnet.conv1(y)))
        expected = resnet.layer4(resnet.layer3(resnet.layer2(resnet.layer1(resnet.maxpool(y)))))
        torch.testing.assert_close(encoder(x)[-1], expected)


def test_six_channel_weights_duplicated_and_halved(resnet18_weights):
    path, resnet = resnet18_weights
    pair = ResnetEncoder(18, in_channels=6, weights=str(path)).eval()
    single = ResnetEncoder(18, in_channels=3, weights=str(path)).eval()
    w = resnet.conv1.weight
    torch.testing.assert_close(pair.conv1.weight, torch.cat([w, w], 1) / 2)
    torch.testing.assert_close(pair.layer3[1].conv2.weight, resnet.layer3[1].conv2.weight)
    torch.testing.assert_close(pair.bn1.running_var, resnet.bn1.running_var)
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        for f_pair, f_single in zip(pair(torch.cat([x, x], 1)), single(x), strict=True):
            torch.testing.assert_close(f_pair, f_single, rtol=1e-4, atol=1e-5)


def test_bad_weight_files_name_the_file(tmp_path, resnet18_weights):
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        ResnetEncoder(18, weights=str(tmp_path / "missing.pth"))
    not_resnet = tmp_path / "not_resnet.pth"
    torch.save({"weight": torch.zeros(1)}, not_resnet)
    with pytest.raises(ValueError, match="not_resnet.pth"):
        ResnetEncoder(18, weights=str(not_resnet))
    path, _ = resnet18_weights
    with pytest.raises(ValueError, match="resnet18.pth"):
        ResnetEncoder(34, weights=str(path))


def test_state_dict_loader_drops_classifier(resnet18_weights):
    path, _ = resnet18_weights
    state = load_resnet_state_dict(path, in_channels=9)
    assert not any(k.startswith("fc.") for k in state)
    assert state["conv1.weight"].shape == (64, 9, 7, 7)


def test_depth_net_contract():
    torch.manual_seed(0)
    net = ResnetDepthNet(num_scales=4)
    assert net.num_scales == 4
    images = torch.rand(2, 3, 64, 80)
    disps = net(images)
    assert [tuple(d.shape) for d in disps] == [(2, 1, 64 // 2**s, 80 // 2**s) for s in range(4)]
    for d in disps:
        assert d.min() > 0 and d.max() < 1
    disps[0].mean().backward()
    assert net.encoder.conv1.weight.grad.abs().sum() > 0


def test_depth_net_rejects_sizes_the_decoder_cannot_invert():
    with pytest.raises(ValueError, match="multiple of 8"):
        ResnetDepthNet()(torch.rand(1, 3, 64, 84))


def test_depth_config_instantiates():
    net = instantiate(OmegaConf.load(CONF / "depth" / "resnet18.yaml"))
    assert isinstance(net, ResnetDepthNet) and net.num_scales == 4
