"""Procedural, non-repetitive, non-symmetric surface textures.

Every texture is generated from its own seeded :class:`numpy.random.Generator`: multi-octave value noise
(luminance and colour), followed by random filled triangles and strokes drawn with PIL. There are no round
blobs and no tiling, so that SIFT/COLMAP and CNN features find distinctive, unambiguous keypoints.
"""

from __future__ import annotations

import colorsys

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]

# Base HSV ranges per surface kind: (hue range, saturation range, value range).
_PALETTES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "wall": ((0.0, 1.0), (0.10, 0.40), (0.55, 0.85)),
    "floor": ((0.04, 0.14), (0.25, 0.60), (0.30, 0.60)),
    "ceiling": ((0.0, 1.0), (0.02, 0.15), (0.75, 0.92)),
    "furniture": ((0.0, 1.0), (0.30, 0.80), (0.25, 0.75)),
}


def _value_noise(rng: np.random.Generator, h: int, w: int, cell_px: float) -> F32:
    """One octave of smooth value noise.

    Args:
        rng: generator for the lattice values.
        h, w: output size in texels.
        cell_px: lattice spacing in texels (>= 1).

    Returns:
        (h, w) float32 in [-1, 1].
    """
    gh = int(np.ceil(h / cell_px)) + 2
    gw = int(np.ceil(w / cell_px)) + 2
    lattice = rng.uniform(-1.0, 1.0, size=(gh, gw)).astype(np.float32)
    ys = (np.arange(h, dtype=np.float32) + rng.uniform(0.0, 1.0)) / cell_px
    xs = (np.arange(w, dtype=np.float32) + rng.uniform(0.0, 1.0)) / cell_px
    y0 = np.floor(ys).astype(np.int64)
    x0 = np.floor(xs).astype(np.int64)
    fy = ys - y0
    fx = xs - x0
    sy = (fy * fy * (3.0 - 2.0 * fy))[:, None]  # smoothstep
    sx = (fx * fx * (3.0 - 2.0 * fx))[None, :]
    a = lattice[np.ix_(y0, x0)]
    b = lattice[np.ix_(y0, x0 + 1)]
    c = lattice[np.ix_(y0 + 1, x0)]
    d = lattice[np.ix_(y0 + 1, x0 + 1)]
    top = a + (b - a) * sx
    bot = c + (d - c) * sx
    return (top + (bot - top) * sy).astype(np.float32)


def fractal_noise(
    rng: np.random.Generator,
    h: int,
    w: int,
    texel_m: float,
    octaves: int = 6,
    base_wavelength_m: float = 1.2,
    persistence: float = 0.6,
) -> F32:
    """Multi-octave value noise with wavelengths in metres (so the texel density does not change its look).

    Args:
        rng: seeded generator.
        h, w: output size in texels.
        texel_m: texel size in metres.
        octaves: number of octaves (each halves the wavelength).
        base_wavelength_m: wavelength of the coarsest octave.
        persistence: amplitude ratio between successive octaves.

    Returns:
        (h, w) float32 roughly in [-1, 1].
    """
    out = np.zeros((h, w), dtype=np.float32)
    amp, total = 1.0, 0.0
    wl = base_wavelength_m
    for _ in range(octaves):
        cell = max(wl / texel_m, 1.0)
        out += amp * _value_noise(rng, h, w, cell)
        total += amp
        amp *= persistence
        wl *= 0.5
    return out / total


def _rand_colour(rng: np.random.Generator, kind: str) -> tuple[float, float, float]:
    (h0, h1), (s0, s1), (v0, v1) = _PALETTES[kind]
    r, g, b = colorsys.hsv_to_rgb(rng.uniform(h0, h1) % 1.0, rng.uniform(s0, s1), rng.uniform(v0, v1))
    return (r, g, b)


def make_texture(
    rng: np.random.Generator, h: int, w: int, texel_m: float, kind: str, strokes_per_m2: float = 28.0
) -> U8:
    """Generate one surface texture.

    Args:
        rng: seeded generator (the texture is a pure function of its state and the arguments).
        h, w: size in texels (>= 1).
        texel_m: texel size in metres.
        kind: ``"wall"``, ``"floor"``, ``"ceiling"`` or ``"furniture"`` (selects the colour palette).
        strokes_per_m2: density of random triangles and strokes.

    Returns:
        (h, w, 3) uint8 RGB texture.

    Raises:
        ValueError: unknown ``kind`` or empty size.
    """
    if kind not in _PALETTES:
        raise ValueError(f"texture kind must be one of {sorted(_PALETTES)}, got {kind!r}")
    if h < 1 or w < 1:
        raise ValueError(f"texture size must be >= 1x1, got {h}x{w}")
    c0 = np.array(_rand_colour(rng, kind), dtype=np.float32)
    c1 = np.array(_rand_colour(rng, kind), dtype=np.float32)
    mix = 0.5 + 0.5 * fractal_noise(rng, h, w, texel_m, octaves=3, base_wavelength_m=2.0)
    img = c0[None, None, :] * (1.0 - mix[..., None]) + c1[None, None, :] * mix[..., None]
    lum = fractal_noise(rng, h, w, texel_m, octaves=6, base_wavelength_m=1.0)
    img = img * (1.0 + 0.55 * lum[..., None])
    img8 = np.clip(img * 255.0, 0, 255).astype(np.uint8)

    # Random triangles and strokes, drawn with PIL onto an RGBA overlay.
    pil = Image.fromarray(img8, "RGB").convert("RGBA")
    overlay = Image.new("RGBA", (w, h), (0, 0, 0, 0))
    draw = ImageDraw.Draw(overlay)
    area = h * w * texel_m * texel_m
    n = int(rng.poisson(strokes_per_m2 * area)) + 1
    size_px = 1.0 / texel_m
    for _ in range(n):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        r, g, b = (
            int(c * 255)
            for c in colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.15, 0.85), rng.uniform(0.05, 0.95))
        )
        alpha = int(rng.uniform(120, 255))
        if rng.uniform() < 0.55:
            s = rng.uniform(0.03, 0.22) * size_px
            pts = [(cx + s * rng.uniform(-1, 1), cy + s * rng.uniform(-1, 1)) for _ in range(3)]
            draw.polygon(pts, fill=(r, g, b, alpha))
        else:
            k = int(rng.integers(2, 5))
            s = rng.uniform(0.05, 0.3) * size_px
            pts = [(cx, cy)]
            for _ in range(k - 1):
                pts.append((pts[-1][0] + s * rng.uniform(-1, 1), pts[-1][1] + s * rng.uniform(-1, 1)))
            width = max(1, int(round(rng.uniform(0.004, 0.025) * size_px)))
            draw.line(pts, fill=(r, g, b, alpha), width=width)
    pil = Image.alpha_composite(pil, overlay).convert("RGB")
    return np.asarray(pil, dtype=np.uint8).copy()
