"""Depth Anything V2 depth net: shapes, official-checkpoint compatibility, save/load round trips."""

import warnings
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from endosfm3d.models.depth.da2_checkpoint import (
    is_official_state_dict,
    official_to_transformers,
    transformers_to_official,
)
from endosfm3d.models.depth.depth_anything import (
    DepthAnythingDepthNet,
    RandomWeightsWarning,
    network_input_size,
)

FIXTURES = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "da2"
CONF = Path(__file__).resolve().parents[2] / "conf" / "model" / "depth"
# A correct port matches the official outputs to ~2e-7; a LayerNorm eps of 1e-5 instead of 1e-6
# moves them by ~3e-6.
OFFICIAL_ATOL = 2e-6


def _random_net(encoder: str = "tiny", **kwargs) -> DepthAnythingDepthNet:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomWeightsWarning)
        return DepthAnythingDepthNet(encoder, **kwargs).eval()


def _official_state() -> dict[str, torch.Tensor]:
    if not FIXTURES.is_dir():
        pytest.skip(f"DA2 fixtures not found at {FIXTURES} (the repo's sibling ../shared)")
    return torch.load(FIXTURES / "depth_anything_v2_vits_random.pth", weights_only=True)


@pytest.fixture(scope="module")
def reference() -> dict:
    if not FIXTURES.is_dir():
        pytest.skip(f"DA2 fixtures not found at {FIXTURES} (the repo's sibling ../shared)")
    return torch.load(FIXTURES / "reference_vits.pt", weights_only=True)


@pytest.fixture(scope="module")
def official_net() -> DepthAnythingDepthNet:
    _official_state()
    return DepthAnythingDepthNet(
        "vits", weights=FIXTURES / "depth_anything_v2_vits_random.pth"
    ).eval()


def test_network_input_size_rounds_to_nearest_multiple_of_14():
    assert network_input_size(256, 320) == (252, 322)
    assert network_input_size(266, 350) == (266, 350)
    assert network_input_size(7, 20) == (14, 14)
    assert network_input_size(21, 35) == (28, 42)


@pytest.mark.parametrize(("encoder", "millions"), [("vits", 24.8), ("vitb", 97.5), ("vitl", 335.3)])
def test_parameter_counts_match_the_official_checkpoints(encoder, millions):
    with torch.device("meta"):
        net = _random_net(encoder)
    assert round(sum(p.numel() for p in net.parameters()) / 1e6, 1) == millions


def test_vits_sfm_forward_shapes_at_256x320():
    net = _random_net("vits")
    with torch.no_grad():
        disparities = net(torch.rand(1, 3, 256, 320))
    assert net.num_scales == 4
    assert [tuple(d.shape) for d in disparities] == [
        (1, 1, 256, 320),
        (1, 1, 128, 160),
        (1, 1, 64, 80),
        (1, 1, 32, 40),
    ]
    for disparity in disparities:
        assert disparity.min() > 0 and disparity.max() < 1
        # The decoder init must not make a random net's disparity constant.
        assert disparity.std() > 1e-5


def test_sfm_head_is_the_relative_head_with_a_sigmoid():
    torch.manual_seed(0)
    net = _random_net()
    images = torch.rand(2, 3, 42, 56)
    with torch.no_grad():
        finest = net(images)[0].squeeze(1)
        relative = net.forward_relative(images)
    assert (relative > 0).float().mean() > 0.01
    torch.testing.assert_close(
        torch.relu(torch.logit(finest.double())), relative.double(), atol=1e-5, rtol=0
    )


def test_imagenet_norm_normalises_the_input():
    torch.manual_seed(0)
    plain = _random_net()
    normalising = _random_net(imagenet_norm=True)
    normalising.load_state_dict(plain.state_dict())
    images = torch.rand(1, 3, 28, 42)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        expected = plain.forward_relative((images - mean) / std)
        torch.testing.assert_close(normalising.forward_relative(images), expected)


def test_random_init_warns_exactly_once():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        net = DepthAnythingDepthNet("tiny")
        with torch.no_grad():
            net(torch.rand(1, 3, 28, 28))
            net(torch.rand(1, 3, 28, 28))
    random_warnings = [w for w in caught if issubclass(w.category, RandomWeightsWarning)]
    assert len(random_warnings) == 1
    assert "meaningless" in str(random_warnings[0].message)


def test_transformers_folder_and_state_dict_round_trips(tmp_path):
    torch.manual_seed(0)
    net = _random_net()
    images = torch.rand(2, 3, 48, 60)
    with torch.no_grad():
        expected = net(images)
    net.save_pretrained(tmp_path / "hf")
    torch.save(net.state_dict(), tmp_path / "own.pt")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RandomWeightsWarning)
        from_folder = DepthAnythingDepthNet("tiny", weights=tmp_path / "hf").eval()
        from_state = DepthAnythingDepthNet("tiny", weights=str(tmp_path / "own.pt")).eval()
    with torch.no_grad():
        for loaded in (from_folder, from_state):
            for got, want in zip(loaded(images), expected, strict=True):
                torch.testing.assert_close(got, want, atol=0, rtol=0)


def _save_in_float16(net: DepthAnythingDepthNet, folder: Path) -> None:
    state = {key: value.half() for key, value in net.model.state_dict().items()}
    net.model.save_pretrained(folder, state_dict=state)


def test_float16_transformers_folder_loads_in_float32(tmp_path):
    torch.manual_seed(0)
    net = _random_net()
    _save_in_float16(net, tmp_path / "fp16")
    rounded = _random_net()
    rounded.load_state_dict({k: v.half().float() for k, v in net.state_dict().items()})
    loaded = DepthAnythingDepthNet("tiny", weights=tmp_path / "fp16").eval()
    assert {p.dtype for p in loaded.parameters()} == {torch.float32}
    images = torch.rand(2, 3, 42, 56)
    with torch.no_grad():
        got, want, exact = (m.forward_relative(images) for m in (loaded, net, rounded))
    # the float32 model of the stored values, and the original up to the weights' rounding
    torch.testing.assert_close(got, exact, atol=0, rtol=0)
    torch.testing.assert_close(got, want, atol=1e-3 * want.abs().max().item(), rtol=0)
    as_stored = DepthAnythingDepthNet("tiny", weights=tmp_path / "fp16", dtype="float16")
    assert {p.dtype for p in as_stored.parameters()} == {torch.float16}


def test_float16_transformers_folder_reproduces_the_official_outputs(
    official_net, reference, tmp_path
):
    # the fixture's weights are float16 values, so storing them in float16 loses nothing
    _save_in_float16(official_net, tmp_path / "fp16")
    loaded = DepthAnythingDepthNet("vits", weights=tmp_path / "fp16").eval()
    assert {p.dtype for p in loaded.parameters()} == {torch.float32}
    with torch.no_grad():
        output = loaded.forward_relative(reference["input_224x280"][:1])
    assert (output - reference["output_224x280"][:1]).abs().max() < OFFICIAL_ATOL


def test_dtype_must_be_a_floating_point_dtype():
    with pytest.raises(ValueError, match=r"floating-point torch dtype .* got 'int8'"):
        _random_net(dtype="int8")
    with pytest.raises(ValueError, match=r"floating-point torch dtype .* got 'float23'"):
        _random_net(dtype="float23")


def test_own_state_dict_with_missing_key_is_refused(tmp_path):
    state = _random_net().state_dict()
    del state["model.head.conv3.bias"]
    torch.save(state, tmp_path / "broken.pt")
    with pytest.raises(KeyError, match=r"broken\.pt.*model\.head\.conv3\.bias"):
        DepthAnythingDepthNet("tiny", weights=tmp_path / "broken.pt")


def test_missing_weights_file_is_reported():
    with pytest.raises(FileNotFoundError, match="nowhere.pth"):
        DepthAnythingDepthNet("tiny", weights="/nonexistent/nowhere.pth")


def test_official_key_conversion_is_a_bijection():
    state = _official_state()
    assert len(state) == 239 and is_official_state_dict(state)
    converted = official_to_transformers(state, num_layers=12)
    assert len(converted) == 239 + 12 * 4
    q, k, v = (converted[f"backbone.encoder.layer.3.attention.{p}_proj.weight"] for p in "qkv")
    qkv = state["pretrained.blocks.3.attn.qkv.weight"]
    assert torch.equal(q, qkv[:384]) and torch.equal(k, qkv[384:768]) and torch.equal(v, qkv[768:])
    assert torch.equal(
        converted["neck.fusion_stage.layers.0.projection.weight"],
        state["depth_head.scratch.refinenet4.out_conv.weight"],
    )
    back = transformers_to_official(converted, num_layers=12)
    assert back.keys() == state.keys()
    assert all(torch.equal(back[key], state[key]) for key in state)


def test_official_checkpoint_reproduces_the_official_outputs(official_net, reference):
    errors = {}
    with torch.no_grad():
        for suffix in ("", "_224x280", "_518x518"):
            output = official_net.forward_relative(reference[f"input{suffix}"])
            assert output.shape == reference[f"output{suffix}"].shape
            errors[suffix] = (output - reference[f"output{suffix}"]).abs().max().item()
    assert max(errors.values()) < OFFICIAL_ATOL, errors


def test_official_checkpoint_reproduces_the_encoder_tokens(official_net, reference):
    assert reference["intermediate_layer_idx"] == [2, 5, 8, 11]
    with torch.no_grad():
        tokens = official_net.encoder_tokens(reference["input"])
    for ours, patches, cls in zip(
        tokens, reference["encoder_patch_tokens"], reference["encoder_cls_tokens"], strict=True
    ):
        torch.testing.assert_close(ours[:, 1:], patches, atol=2e-5, rtol=0)
        torch.testing.assert_close(ours[:, 0], cls, atol=2e-5, rtol=0)


def test_transformers_pos_embed_interpolation_differs_from_the_official(official_net, reference):
    transformers_net = DepthAnythingDepthNet(
        "vits", weights=FIXTURES / "depth_anything_v2_vits_random.pth", official_pos_embed=False
    ).eval()
    images = reference["input"][:1]
    with torch.no_grad():
        official = official_net.forward_relative(images)
        interpolated = transformers_net.forward_relative(images)
    assert (official - reference["output"][:1]).abs().max() < OFFICIAL_ATOL
    assert (interpolated - official).abs().max() > 1e-4


def test_official_checkpoint_with_removed_key_is_refused(tmp_path):
    state = _official_state()
    del state["pretrained.blocks.7.mlp.fc1.bias"]
    torch.save(state, tmp_path / "removed.pth")
    with pytest.raises(
        KeyError, match=r"removed\.pth.*missing keys: \['pretrained\.blocks\.7\.mlp\.fc1\.bias'\]"
    ):
        DepthAnythingDepthNet("vits", weights=tmp_path / "removed.pth")


def test_official_checkpoint_with_renamed_key_is_refused(tmp_path):
    state = _official_state()
    state["pretrained.blocks.0.attn.qkv_fused.weight"] = state.pop(
        "pretrained.blocks.0.attn.qkv.weight"
    )
    torch.save(state, tmp_path / "renamed.pth")
    with pytest.raises(KeyError) as error:
        DepthAnythingDepthNet("vits", weights=tmp_path / "renamed.pth")
    message = str(error.value)
    assert "missing keys: ['pretrained.blocks.0.attn.qkv.weight']" in message
    assert "unexpected keys: ['pretrained.blocks.0.attn.qkv_fused.weight']" in message


@pytest.mark.filterwarnings("ignore:.*meta parameter:UserWarning")
def test_official_vits_checkpoint_does_not_load_into_another_size(tmp_path):
    state = _official_state()
    torch.save(state, tmp_path / "vits.pth")
    with pytest.raises(ValueError, match="shapes do not match"), torch.device("meta"):
        DepthAnythingDepthNet("vitb", weights=tmp_path / "vits.pth")


@pytest.mark.parametrize("encoder", ["vits", "vitb", "vitl", "tiny"])
def test_depth_configs_instantiate(encoder):
    config = OmegaConf.load(CONF / f"da2_{encoder}.yaml")
    assert config.encoder == encoder and config.weights is None
    if encoder == "tiny":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RandomWeightsWarning)
            net = instantiate(config)
        assert isinstance(net, DepthAnythingDepthNet) and net.encoder == "tiny"


def test_transformers_folder_of_another_size_is_refused(tmp_path):
    _random_net().save_pretrained(tmp_path / "tiny")
    with pytest.raises(ValueError, match="tiny: tensor shapes do not match"):
        DepthAnythingDepthNet("vits", weights=tmp_path / "tiny")
