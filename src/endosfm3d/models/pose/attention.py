"""Multi-head self-attention over the pixels of a feature map (the "MHA" of MHA-ResNet)."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


class SpatialMultiHeadAttention(nn.Module):
    """Pre-norm multi-head self-attention block with a residual add: ``x + O(attn(LN(x)))``.

    Every pixel is a token. LayerNorm runs over channels; queries, keys and values come from
    1x1 convolutions; :func:`torch.nn.functional.scaled_dot_product_attention` does the
    attention with fused kernels (measured on CPU: the N x N weights are not kept for
    backward, so the memory stays linear in N). The output projection ``out`` is
    zero-initialised, so a freshly built block is the identity and an ImageNet-initialised
    encoder keeps its features at the start.

    Cost: N = h * w tokens give O(N^2) work. For 256x320 inputs layer1 has 64 x 80 = 5120
    tokens. ``kv_stride`` > 1 average-pools the normalised map before the key/value
    projections (N x N / kv_stride**2 attention); the default 1 is the paper's full
    attention. Measured on 2 CPU threads: the fused attention of layer1 at 256x320 (8 heads
    of 8 channels) takes 0.31 s forward + backward per frame pair, linear in the batch; the
    blocks of layers 2-4 add under a tenth of that.

    Args:
        channels: C of the input; divisible by ``num_heads``.
        num_heads: attention heads (8 in the paper).
        kv_stride: spatial downsampling factor of keys and values.
    """

    def __init__(self, channels: int, num_heads: int = 8, kv_stride: int = 1):
        super().__init__()
        if channels % num_heads:
            raise ValueError(f"channels ({channels}) must be divisible by num_heads ({num_heads})")
        if kv_stride < 1:
            raise ValueError(f"kv_stride must be >= 1, got {kv_stride}")
        self.num_heads = num_heads
        self.kv_stride = kv_stride
        self.norm = nn.LayerNorm(channels)
        self.query = nn.Conv2d(channels, channels, 1)
        self.key = nn.Conv2d(channels, channels, 1)
        self.value = nn.Conv2d(channels, channels, 1)
        self.out = nn.Conv2d(channels, channels, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def _heads(self, x: Tensor) -> Tensor:
        """(B, C, h, w) -> (B, heads, h * w, C / heads)."""
        b, c, h, w = x.shape
        return x.reshape(b, self.num_heads, c // self.num_heads, h * w).transpose(-1, -2)

    def forward(self, x: Tensor) -> Tensor:
        """Feature map (B, C, h, w) -> (B, C, h, w)."""
        b, c, h, w = x.shape
        normed = self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        context = normed
        if self.kv_stride > 1:
            context = F.avg_pool2d(normed, self.kv_stride, ceil_mode=True)
        attended = F.scaled_dot_product_attention(
            self._heads(self.query(normed)),
            self._heads(self.key(context)),
            self._heads(self.value(context)),
        )
        attended = attended.transpose(-1, -2).reshape(b, c, h, w)
        return x + self.out(attended)
