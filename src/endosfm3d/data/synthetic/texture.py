"""Procedural tissue albedo defined on a surface parameterisation in millimetres.

The albedo is a pure function of the surface coordinates (u, v), so a surface point has the
same colour in every frame. It is built from value noise on random lattices: a low-frequency
colour mix, multi-scale brightness noise, and vessel-like lines along the iso-contours of
domain-warped noise.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

TABLE_SIZE = 256

# the noise layers the texture reads, and the lattice cell of each in mm
(
    _COLOUR_MIX,
    _FAT,
    _SHADE_COARSE,
    _SHADE_FINE,
    _GRAIN,
    _VESSEL_WARP_U,
    _VESSEL_WARP_V,
    _VESSEL,
    _CAPILLARY_WARP_U,
    _CAPILLARY_WARP_V,
    _CAPILLARY,
) = range(11)
_CELLS = (16.0, 22.0, 6.0, 2.5, 1.0, 12.0, 12.0, 9.0, 4.0, 4.0, 3.5)
_NUM_LAYERS = len(_CELLS)

# Mean RGB albedos per palette: (tissue, darker tissue, vessel, fat or None).
_PALETTES = {
    "colon": ((0.90, 0.50, 0.42), (0.80, 0.36, 0.30), (0.55, 0.10, 0.12), None),
    "abdomen": ((0.84, 0.36, 0.30), (0.68, 0.22, 0.20), (0.50, 0.07, 0.09), (0.90, 0.74, 0.46)),
}


def _ridge(noise: Tensor, width: float) -> Tensor:
    """Thin line mask in [0, 1] along the 0.5 iso-contour of ``noise``."""
    return (1.0 - (noise - 0.5).abs() * (1.0 / width)).clamp(min=0.0).square()


def _wrap(coordinate: Tensor, cells: int) -> Tensor:
    """``coordinate mod cells`` (cheaper than torch.remainder)."""
    return coordinate - torch.floor(coordinate * (1.0 / cells)) * cells


class TissueTexture:
    """Albedo of tissue as a function of surface coordinates.

    Each noise layer is a random lattice of values, one per cell, interpolated bicubically
    (C1, so no lattice creases); lattices repeat every ``TABLE_SIZE`` cells, and exactly
    every ``period_u`` mm in u when a period is given.

    Args:
        generator: source of the lattice values and the colour jitter.
        palette: "colon" (mucosa) or "abdomen" (tissue with fat patches).
        period_u: period of the u coordinate in mm (the circumference of a tube), or None.
    """

    def __init__(self, generator: torch.Generator, palette: str, period_u: float | None = None):
        if palette not in _PALETTES:
            raise ValueError(f"unknown palette {palette!r}; expected one of {sorted(_PALETTES)}")
        values = torch.rand(_NUM_LAYERS, TABLE_SIZE, TABLE_SIZE, generator=generator)
        self.cells_u = [
            TABLE_SIZE if period_u is None else min(TABLE_SIZE, max(4, round(period_u / cell)))
            for cell in _CELLS
        ]
        self.cell_u = [
            cell if period_u is None else period_u / n for cell, n in zip(_CELLS, self.cells_u)
        ]
        # one wrapped cell before and two after, the support of the bicubic kernel
        rows = torch.arange(-1, TABLE_SIZE + 2) % TABLE_SIZE
        self.tables = [
            values[layer][rows][:, torch.arange(-1, n + 2) % n][None, None]
            for layer, n in enumerate(self.cells_u)
        ]
        tissue, dark, vessel, fat = _PALETTES[palette]
        jitter = 1.0 + 0.08 * (2.0 * torch.rand(3, generator=generator) - 1.0)
        self.tissue = torch.tensor(tissue) * jitter
        self.dark = torch.tensor(dark) * jitter
        self.vessel = torch.tensor(vessel)
        self.fat = None if fat is None else torch.tensor(fat)

    def noise(self, layer: int, u: Tensor, v: Tensor) -> Tensor:
        """Value noise in [0, 1] of one layer at coordinates (u, v) in mm, each (N,)."""
        cells_u = self.cells_u[layer]
        a = _wrap(u * (1.0 / self.cell_u[layer]), cells_u)
        b = _wrap(v * (1.0 / _CELLS[layer]), TABLE_SIZE)
        # align_corners=True: table column k sits at 2 k / (columns - 1) - 1
        grid = torch.stack(
            [(a + 1.0) * (2.0 / (cells_u + 2)) - 1.0, (b + 1.0) * (2.0 / (TABLE_SIZE + 2)) - 1.0],
            -1,
        )
        out = F.grid_sample(
            self.tables[layer], grid[None, None], mode="bicubic", align_corners=True
        )
        return out.reshape(-1)

    def __call__(self, u: Tensor, v: Tensor) -> Tensor:
        """RGB albedo (N, 3) in (0, 1) at surface coordinates u, v (N,) in mm."""
        mix = self.noise(_COLOUR_MIX, u, v).clamp(0.0, 1.0)
        colour = torch.lerp(self.tissue, self.dark, mix[:, None])
        if self.fat is not None:
            fat = ((self.noise(_FAT, u, v) - 0.62) * (1.0 / 0.1)).clamp(0.0, 1.0)
            colour = torch.lerp(colour, self.fat, fat[:, None])
        shade = (
            1.0
            + 0.30 * (self.noise(_SHADE_COARSE, u, v) - 0.5)
            + 0.20 * (self.noise(_SHADE_FINE, u, v) - 0.5)
            + 0.12 * (self.noise(_GRAIN, u, v) - 0.5)
        )
        vessel_u = u + 8.0 * (self.noise(_VESSEL_WARP_U, u, v) - 0.5)
        vessel_v = v + 8.0 * (self.noise(_VESSEL_WARP_V, u, v) - 0.5)
        vessels = _ridge(self.noise(_VESSEL, vessel_u, vessel_v), 0.045)
        capillary_u = u + 3.0 * (self.noise(_CAPILLARY_WARP_U, u, v) - 0.5)
        capillary_v = v + 3.0 * (self.noise(_CAPILLARY_WARP_V, u, v) - 0.5)
        capillaries = 0.6 * _ridge(self.noise(_CAPILLARY, capillary_u, capillary_v), 0.06)
        vessel_mask = torch.maximum(vessels, capillaries)[:, None]
        albedo = torch.lerp(colour * shade[:, None], self.vessel, vessel_mask)
        return albedo.clamp(0.02, 0.98)
