"""ResNet encoder and the U-Net skip decoder that goes with it (Monodepth2 layout).

Shared by the ResNet depth net, the pose-intrinsics net and the AF-SfMLearner flow nets.
Nothing here downloads weights: ImageNet initialisation comes from a local torchvision
state dict file (e.g. ``resnet18-f37072fd.pth``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision import models

_RESNETS: dict[int, Callable[..., models.ResNet]] = {
    18: models.resnet18,
    34: models.resnet34,
    50: models.resnet50,
    101: models.resnet101,
    152: models.resnet152,
}

# Monodepth2's input statistics, applied to every 3-channel group of the input.
_MEAN = 0.45
_STD = 0.225


def check_input_size(images: Tensor, num_scales: int, name: str) -> None:
    """Raise unless H and W are even multiples of 2**(num_scales - 1).

    That is what :class:`SkipDecoder` needs for output s to be exactly (H / 2**s, W / 2**s).
    """
    multiple = 2 ** max(num_scales - 1, 1)
    h, w = images.shape[-2:]
    if h % multiple or w % multiple:
        raise ValueError(
            f"{name}: input size {h}x{w} must be a multiple of {multiple} in both dimensions "
            f"for {num_scales} output scales"
        )


def load_resnet_state_dict(path: str | Path, in_channels: int = 3) -> dict[str, Tensor]:
    """Read a torchvision ImageNet ResNet state dict and adapt it to ``in_channels`` inputs.

    For a stack of n = in_channels / 3 images the first conv's kernel is repeated n times
    along the input channels and divided by n (Monodepth2), so a stack of n copies of one
    image gives the ImageNet response.

    Args:
        path: local ``.pth`` file holding ``torchvision.models.resnetXX().state_dict()``.
        in_channels: a multiple of 3.

    Returns:
        the state dict without the classifier (``fc.*``) keys.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ResNet weights file not found: {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or "conv1.weight" not in state:
        raise ValueError(
            f"{path} is not a torchvision ResNet state dict (no 'conv1.weight' key); "
            "save one with torch.save(torchvision.models.resnet18(...).state_dict(), path)"
        )
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    repeats = in_channels // 3
    if repeats > 1:
        state["conv1.weight"] = torch.cat([state["conv1.weight"]] * repeats, 1) / repeats
    return state


class ResnetEncoder(nn.Module):
    """torchvision ResNet trunk returning the five Monodepth2 feature maps.

    Features for an (H, W) input: stem at H/2, layer1 at H/4, layer2 at H/8, layer3 at
    H/16, layer4 at H/32, with channels :attr:`num_ch_enc` (64, 64, 128, 256, 512 for
    ResNet-18/34; x4 for the deeper bottleneck nets after the stem).

    :meth:`stage` runs one stage at a time so that other modules (attention blocks) can be
    inserted between stages; :meth:`forward` runs them all.

    Args:
        num_layers: 18, 34, 50, 101 or 152.
        in_channels: 3 for one image, 6 for a pair (any multiple of 3).
        weights: optional path to a local torchvision ImageNet state dict of the same depth.
    """

    def __init__(self, num_layers: int = 18, in_channels: int = 3, weights: str | None = None):
        super().__init__()
        if num_layers not in _RESNETS:
            raise ValueError(f"num_layers must be one of {sorted(_RESNETS)}, got {num_layers}")
        if in_channels % 3 != 0 or in_channels <= 0:
            raise ValueError(f"in_channels must be a positive multiple of 3, got {in_channels}")
        resnet = _RESNETS[num_layers](weights=None)
        if in_channels != 3:
            resnet.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
            nn.init.kaiming_normal_(resnet.conv1.weight, mode="fan_out", nonlinearity="relu")
        self.conv1 = resnet.conv1
        self.bn1 = resnet.bn1
        self.relu = resnet.relu
        self.maxpool = resnet.maxpool
        self.layer1 = resnet.layer1
        self.layer2 = resnet.layer2
        self.layer3 = resnet.layer3
        self.layer4 = resnet.layer4
        expansion = 4 if num_layers > 34 else 1
        self.num_ch_enc = (64, 64 * expansion, 128 * expansion, 256 * expansion, 512 * expansion)
        self.in_channels = in_channels
        if weights is not None:
            self.load_imagenet(weights)

    def load_imagenet(self, path: str | Path) -> None:
        """Initialise from a local torchvision state dict (see :func:`load_resnet_state_dict`)."""
        state = load_resnet_state_dict(path, self.in_channels)
        try:
            self.load_state_dict(state, strict=True)
        except RuntimeError as err:
            raise ValueError(f"{path} does not match this ResNet encoder: {err}") from err

    def stage(self, index: int, x: Tensor) -> Tensor:
        """Run stage ``index`` (0 = normalisation + stem, 1..4 = layer1..layer4).

        Args:
            index: stage number.
            x: stage 0: images (B, in_channels, H, W) in [0, 1]; otherwise the previous
                stage's output.
        """
        if index == 0:
            return self.relu(self.bn1(self.conv1((x - _MEAN) / _STD)))
        if index == 1:
            return self.layer1(self.maxpool(x))
        return getattr(self, f"layer{index}")(x)

    def forward(self, x: Tensor) -> list[Tensor]:
        """Images (B, in_channels, H, W) in [0, 1] -> five feature maps (see class doc)."""
        features = []
        for index in range(5):
            x = self.stage(index, x)
            features.append(x)
        return features


class ConvBlock(nn.Module):
    """3x3 reflection-padded convolution followed by ELU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, padding=1, padding_mode="reflect")
        self.act = nn.ELU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.conv(x))


class SkipDecoder(nn.Module):
    """Monodepth2's U-Net decoder generalised to any output head.

    From the five encoder features it upsamples five times with nearest neighbours, each
    time to the size of the next encoder skip (x2 when H and W are multiples of 32; odd
    sizes from the strided convs are matched exactly) and then concatenates that skip; the
    last step is x2. It emits ``out_channels`` maps at the scales in ``range(num_scales)``:
    output s has size (H / 2**s, W / 2**s) when H and W pass :func:`check_input_size`.

    Args:
        num_ch_enc: encoder channels, five entries.
        out_channels: channels of each output.
        num_scales: number of output scales (at most 5).
        activation: applied to each output (e.g. ``torch.sigmoid``); ``None`` for linear.
        output_init_std: if given, output convs get weights ~ N(0, std) and zero bias so the
            initial prediction is close to ``activation(0)`` (AF-SfMLearner's flow init).
    """

    num_ch_dec = (16, 32, 64, 128, 256)

    def __init__(
        self,
        num_ch_enc: Sequence[int],
        out_channels: int,
        num_scales: int = 4,
        activation: Callable[[Tensor], Tensor] | None = None,
        output_init_std: float | None = None,
    ):
        super().__init__()
        if not 1 <= num_scales <= 5:
            raise ValueError(f"num_scales must be in 1..5, got {num_scales}")
        self.num_scales = num_scales
        self.activation = activation
        self.upconvs = nn.ModuleList()
        self.fuseconvs = nn.ModuleList()
        for i in range(5):
            in_up = num_ch_enc[-1] if i == 4 else self.num_ch_dec[i + 1]
            self.upconvs.append(ConvBlock(in_up, self.num_ch_dec[i]))
            skip = num_ch_enc[i - 1] if i > 0 else 0
            self.fuseconvs.append(ConvBlock(self.num_ch_dec[i] + skip, self.num_ch_dec[i]))
        self.outconvs = nn.ModuleList(
            nn.Conv2d(self.num_ch_dec[s], out_channels, 3, padding=1, padding_mode="reflect")
            for s in range(num_scales)
        )
        if output_init_std is not None:
            for conv in self.outconvs:
                nn.init.normal_(conv.weight, 0.0, output_init_std)
                nn.init.zeros_(conv.bias)

    def forward(self, features: Sequence[Tensor]) -> list[Tensor]:
        """Five encoder features -> ``num_scales`` outputs, finest (scale 0) first."""
        outputs: list[Tensor | None] = [None] * self.num_scales
        x = features[-1]
        for i in range(4, -1, -1):
            x = self.upconvs[i](x)
            if i > 0:
                skip = features[i - 1]
                x = torch.cat([F.interpolate(x, size=skip.shape[-2:], mode="nearest"), skip], 1)
            else:
                x = F.interpolate(x, scale_factor=2, mode="nearest")
            x = self.fuseconvs[i](x)
            if i < self.num_scales:
                out = self.outconvs[i](x)
                outputs[i] = out if self.activation is None else self.activation(out)
        return outputs
