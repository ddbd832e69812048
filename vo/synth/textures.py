"""Solid procedural textures for the synthetic street world.

Every colour in the world is a deterministic function of a surface point's
position (world coordinates for the static world, object coordinates for
objects), never of the view. That is what makes ground-truth warping exact:
a point seen from two cameras gets the same colour in both.

The noise comes from a few precomputed, tileable band-limited noise tiles
(white noise filtered by a Gaussian in the Fourier domain, so the tile wraps
seamlessly); they are sampled bilinearly at several non-commensurate scales
(fractional Brownian motion), which hides the tile period.
"""

from __future__ import annotations

import cv2
import numpy as np

TILE = 256
_TEXTURE_SEED = 20190125  # fixed: textures are part of the world's look, not of a scene


def _band_noise(rng: np.random.Generator, sigma_texels: float) -> np.ndarray:
    """One tileable noise tile, zero mean, unit standard deviation, float32 TILE x TILE."""
    white = rng.standard_normal((TILE, TILE))
    freq = np.fft.fftfreq(TILE)
    fy, fx = np.meshgrid(freq, freq, indexing="ij")
    gain = np.exp(-2.0 * (np.pi * sigma_texels) ** 2 * (fx**2 + fy**2))
    tile = np.real(np.fft.ifft2(np.fft.fft2(white) * gain))
    tile -= tile.mean()
    tile /= tile.std() + 1e-12
    return tile.astype(np.float32)


_rng = np.random.default_rng(_TEXTURE_SEED)
#: smooth noise with a feature size of a few texels; sampled at many scales
NOISE = _band_noise(_rng, 2.0)
#: a second independent tile so that colour channels / materials decorrelate
NOISE_B = _band_noise(_rng, 2.0)
del _rng

_REMAP_COLS = 1024


def sample(tile: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of ``tile`` at texel coordinates (u, v).

    u, v: float arrays of equal shape (N,) in texels (any range).
    Returns float32 (N,).
    """
    n = u.shape[0]
    if n == 0:
        return np.zeros(0, np.float32)
    rows = -(-n // _REMAP_COLS)
    maps = np.zeros((2, rows * _REMAP_COLS), np.float32)
    # wrap into the tile before remap so that large world coordinates keep
    # float32 precision (np.mod is several times slower than this)
    for k, w in enumerate((u, v)):
        w = np.asarray(w, np.float32)
        np.multiply(np.floor(w * np.float32(1.0 / TILE)), np.float32(-TILE), out=maps[k, :n])
        maps[k, :n] += w
    out = cv2.remap(
        tile,
        maps[0].reshape(rows, _REMAP_COLS),
        maps[1].reshape(rows, _REMAP_COLS),
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    return out.reshape(-1)[:n]


def fbm(
    u: np.ndarray,
    v: np.ndarray,
    base_wavelength: float,
    octaves: int = 3,
    tile: np.ndarray = NOISE,
    gain: float = 0.55,
    footprint: np.ndarray | None = None,
) -> np.ndarray:
    """Fractional Brownian motion on a surface, in metres.

    u, v: surface coordinates in metres, (N,). ``base_wavelength``: size in
    metres of the coarsest features; each further octave halves it (with an
    irrational factor and offset so that the tile period never lines up).
    ``footprint``: optional size of a pixel on the surface (m), (N,); octaves
    finer than the pixel fade out (see :func:`fade`), as a mipmap would, so
    that distant surfaces do not alias.
    Returns float32 (N,), roughly zero mean, standard deviation ~1.
    """
    out = np.zeros(u.shape[0], np.float32)
    amp = 1.0
    total = 0.0
    wavelength = base_wavelength
    for octave in range(octaves):
        # feature size of the tile is ~4 texels
        scale = 4.0 / wavelength
        off = 37.3 * (octave + 1)
        octave_value = sample(tile, u * scale + off, v * scale - 0.7 * off)
        if footprint is not None:
            octave_value *= fade(footprint, wavelength)
        out += amp * octave_value
        total += amp * amp
        amp *= gain
        wavelength /= 2.1
    return out / np.float32(np.sqrt(total))


def smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    """Hermite step from 0 (x <= edge0) to 1 (x >= edge1), float32."""
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return (t * t * (3.0 - 2.0 * t)).astype(np.float32)


def box_mask(x: np.ndarray, lo: float, hi: float, soft: float = 0.01) -> np.ndarray:
    """Soft indicator of lo < x < hi (soft edges of width ``soft`` metres)."""
    return smoothstep(lo - soft, lo + soft, x) * (1.0 - smoothstep(hi - soft, hi + soft, x))


def fade(footprint: np.ndarray, wavelength: float | np.ndarray) -> np.ndarray:
    """Weight of a texture feature of ``wavelength`` metres seen with a pixel ``footprint``.

    1 while a pixel covers under a quarter of the wavelength, 0 from half a
    wavelength (the Nyquist limit) on, linear in between: the mipmapping
    idea, per feature.
    """
    w = np.float32(2.0) - footprint * (np.float32(4.0) / np.asarray(wavelength, np.float32))
    return np.clip(w, 0.0, 1.0, out=w)
