"""Procedural textures from seeds, written as PNG files (no extra dependencies).

Every texture is a pure function of its spec (a dict from the scenario TOML), so the same spec
always gives the same pixels. One image is one *repeat* of the pattern; the meshes tile it every
``scale`` metres (see :mod:`ppl_ood.sim.meshes`). Patterns are kept coarse (a few cells per
repeat) because TinyRenderer samples the nearest texel without mipmapping: at 64x36 fine stripes
average to grey and fine checkers alias.

Texture spec keys (validated in :mod:`ppl_ood.sim.scenarios`):
    kind: one of :class:`TextureKind`.
    colors: list of RGB triples (0-255); the pattern's colours in order.
    scale: metres per repeat on walls/floors (used by the meshes, not here).
    seed: integer seed for jitter and noise.
    cells: cells per repeat (checks per side, stripes, brick rows, tiles per side, noise grid),
        1 to :data:`MAX_CELLS`.
    jitter: per-cell brightness variation in [0, 1] (0 = none).
    orientation: ``"vertical"`` or ``"horizontal"`` (stripes only).
"""

from __future__ import annotations

import struct
import zlib
from enum import Enum
from pathlib import Path

import numpy as np

TEXTURE_PX = 64
"""Side of a texture image in pixels (one repeat)."""

MAX_CELLS = TEXTURE_PX
"""The most ``cells`` per repeat: a cell narrower than one texel cannot be drawn (and the
checkers' ``cells * cells`` shades would otherwise be allocated for any number asked)."""


class TextureKind(str, Enum):
    """Procedural pattern kinds."""

    PLAIN = "plain"
    """One colour (``colors[0]``)."""
    CHECKERS = "checkers"
    """``cells`` x ``cells`` checkerboard alternating ``colors[0]`` and ``colors[1]``."""
    STRIPES = "stripes"
    """``cells`` stripes cycling through ``colors``; ``orientation`` vertical or horizontal."""
    TILES = "tiles"
    """``cells`` x ``cells`` square tiles of ``colors[0]`` (and ``colors[2:]``), grout
    ``colors[1]``."""
    BRICKS = "bricks"
    """``cells`` rows of half-offset bricks of ``colors[0]`` (and ``colors[2:]``), mortar
    ``colors[1]``."""
    NOISE = "noise"
    """Smooth, tileable value noise blending ``colors[0]`` into ``colors[1]`` (grid ``cells``)."""


MIN_COLORS = {
    TextureKind.PLAIN: 1,
    TextureKind.CHECKERS: 2,
    TextureKind.STRIPES: 2,
    TextureKind.TILES: 2,
    TextureKind.BRICKS: 2,
    TextureKind.NOISE: 2,
}


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an 8-bit RGB PNG with zlib and struct only.

    Args:
        path: Output file.
        rgb: uint8 array (H, W, 3).

    Returns:
        The path written.
    """
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, c = rgb.shape
    if c != 3:
        raise ValueError(f"rgb: expected shape (H, W, 3), got {rgb.shape}")
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    png = b"\x89PNG\r\n\x1a\n"
    png += chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6))
    png += chunk(b"IEND", b"")
    path = Path(path)
    path.write_bytes(png)
    return path


def _cell_colours(
    colors: np.ndarray, n: int, rng: np.random.Generator, jitter: float
) -> np.ndarray:
    """Colours for ``n`` cells: cycle through ``colors`` and scale brightness by the jitter."""
    base = colors[np.arange(n) % len(colors)]
    if jitter > 0:
        base = base * (1.0 + jitter * rng.uniform(-0.5, 0.5, size=(n, 1)))
    return base


def make_texture(spec: dict, px: int = TEXTURE_PX) -> np.ndarray:
    """Render one repeat of a texture spec.

    Args:
        spec: A validated texture spec (see the module docstring).
        px: Image side in pixels.

    Returns:
        uint8 array (px, px, 3).
    """
    kind = TextureKind(spec["kind"])
    colors = np.asarray(spec["colors"], dtype=np.float64)  # (C, 3)
    rng = np.random.default_rng(int(spec.get("seed", 0)))
    cells = int(spec.get("cells", 2))
    if not 1 <= cells <= MAX_CELLS:  # validated specs always pass; checked before allocating
        raise ValueError(f"cells: must be in [1, {MAX_CELLS}], got {cells}")
    jitter = float(spec.get("jitter", 0.0))
    u = (np.arange(px) + 0.5) / px  # (px,) texel centres in [0, 1)
    uu, vv = np.meshgrid(u, u)  # (px, px): column coordinate, row coordinate
    if kind is TextureKind.PLAIN:
        img = np.broadcast_to(colors[0], (px, px, 3))
    elif kind is TextureKind.CHECKERS:
        ij = (np.floor(uu * cells) + np.floor(vv * cells)).astype(int) % 2
        cell = (np.floor(vv * cells) * cells + np.floor(uu * cells)).astype(int)
        shade = _cell_colours(np.ones((1, 3)), cells * cells, rng, jitter)[:, :1]  # (n, 1)
        img = colors[ij] * shade[cell]
    elif kind is TextureKind.STRIPES:
        coord = uu if spec.get("orientation", "vertical") == "vertical" else vv
        idx = np.floor(coord * cells).astype(int)
        img = _cell_colours(colors, cells, rng, jitter)[idx]
    elif kind in (TextureKind.TILES, TextureKind.BRICKS):
        grout = colors[1]
        fill = colors[[0, *range(2, len(colors))]]
        rows = cells
        r = np.floor(vv * rows).astype(int)
        if kind is TextureKind.BRICKS:
            cols = max(1, rows // 2)  # bricks twice as wide as high
            shift = 0.5 * (r % 2) / cols
            cu = (uu + shift) % 1.0
            line_u, line_v = 0.06, 0.10
        else:
            cols = rows
            cu = uu
            line_u = line_v = 0.08
        c = np.floor(cu * cols).astype(int)
        fu = cu * cols - c
        fv = vv * rows - r
        cell = r * cols + c
        colour = _cell_colours(fill, rows * cols, rng, jitter)[cell]
        mortar = (fu < line_u) | (fv < line_v)
        img = np.where(mortar[..., None], grout, colour)
    elif kind is TextureKind.NOISE:
        grid = rng.uniform(0.0, 1.0, size=(cells, cells))
        g = uu * cells
        h = vv * cells
        i0, j0 = np.floor(h).astype(int), np.floor(g).astype(int)
        th, tg = h - i0, g - j0
        th, tg = th * th * (3 - 2 * th), tg * tg * (3 - 2 * tg)  # smoothstep
        i1, j1 = (i0 + 1) % cells, (j0 + 1) % cells
        i0, j0 = i0 % cells, j0 % cells
        val = (
            grid[i0, j0] * (1 - th) * (1 - tg)
            + grid[i0, j1] * (1 - th) * tg
            + grid[i1, j0] * th * (1 - tg)
            + grid[i1, j1] * th * tg
        )
        img = colors[0] * (1 - val[..., None]) + colors[1] * val[..., None]
    else:  # pragma: no cover - the enum is exhaustive
        raise AssertionError(kind)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def stripe_strip(colors: list, bands: int, px: int = 64) -> np.ndarray:
    """A vertical strip of horizontal bands (for the cones' v coordinate).

    Args:
        colors: RGB triples cycled from the bottom (v = 0) up.
        bands: Number of bands.
        px: Image height.

    Returns:
        uint8 array (px, 4, 3); row 0 is v = 1 (top of the cone), as PNG rows go top-down.
    """
    c = np.asarray(colors, dtype=np.uint8)
    v = 1.0 - (np.arange(px) + 0.5) / px  # row -> v
    idx = np.minimum(np.floor(v * bands).astype(int), bands - 1) % len(c)
    return np.repeat(c[idx][:, None, :], 4, axis=1)
