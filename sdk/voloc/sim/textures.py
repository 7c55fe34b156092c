"""Procedural textures fixed in world coordinates, sampled with mip-mapping so they do not shimmer.

A texture is a periodic tile of noise (values around 0, unit-ish std) with a pyramid of box-filtered
levels. ``sample`` picks the level whose texel matches the pixel footprint on the surface (in metres) and
blends two levels, which is what keeps distant facades and asphalt stable from frame to frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Texture:
    levels: list[np.ndarray]  # levels[0] is (S, S) float32, S a power of two; each next level halves S
    texel: float  # metres per texel at level 0

    def __post_init__(self):
        # All levels side by side in one atlas, each with a one-texel wrapped border on the right and
        # bottom, so a single bilinear remap serves every pixel whatever its level.
        sizes = [lv.shape[0] for lv in self.levels]
        self._atlas = np.zeros((sizes[0] + 1, sum(n + 1 for n in sizes)), np.float32)
        x0 = 0
        offsets = []
        for lv, n in zip(self.levels, sizes):
            self._atlas[: n + 1, x0 : x0 + n + 1] = np.pad(lv, ((0, 1), (0, 1)), mode="wrap")
            offsets.append(x0)
            x0 += n + 1
        self._offset = np.array(offsets, np.float32)
        self._size = np.array(sizes, np.float32)
        self._inv_texel = np.array([1.0 / (self.texel * 2**i) for i in range(len(self.levels))], np.float32)

    def sample(self, u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Value at surface coordinates (u, v) in metres, filtered for a footprint in metres per pixel:
        bilinear within the two mip levels that bracket the footprint, blended between them."""
        lod = np.log2(np.maximum(footprint, 1e-6) * np.float32(1.0 / self.texel))
        lod = np.clip(lod, 0.0, len(self.levels) - 1.001).astype(np.float32)
        lo = lod.astype(np.int64)
        frac = lod - lo
        a = self._bilinear(lo, u, v)
        blend = frac > 1e-3
        if not blend.any():  # everything at full resolution (coarse textures seen from near)
            return a
        idx = np.flatnonzero(blend)
        a[idx] += (self._bilinear(lo[idx] + 1, u[idx], v[idx]) - a[idx]) * frac[idx]
        return a

    def _bilinear(self, level: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bilinear, wrapping lookups at a per-pixel mip level."""
        inv, size = self._inv_texel.take(level), self._size.take(level)
        # Wrap into the tile first (remap keeps coordinates in 16-bit fixed point internally).
        x = (u * inv).astype(np.float32)
        y = (v * inv).astype(np.float32)
        x -= np.floor(x / size) * size
        y -= np.floor(y / size) * size
        x += self._offset.take(level)
        return remap_points(self._atlas, x, y)


_REMAP_COLS = 1024


def _pyramid(tile: np.ndarray) -> list[np.ndarray]:
    levels = [tile.astype(np.float32)]
    while levels[-1].shape[0] > 2:
        t = levels[-1]
        levels.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
    return levels


def periodic_noise(rng: np.random.Generator, size: int, octaves: tuple[tuple[int, float], ...]) -> np.ndarray:
    """Sum of periodic value-noise octaves: each (cells, amplitude) is a random grid of ``cells`` x ``cells``
    values, upsampled smoothly to ``size``. Normalised to zero mean and unit std."""
    out = np.zeros((size, size), np.float32)
    for cells, amp in octaves:
        grid = rng.standard_normal((cells, cells)).astype(np.float32)
        reps = size // cells
        # Periodic bicubic upsampling: pad by wrapping, resize, crop.
        pad = np.pad(grid, 2, mode="wrap")
        up = cv2.resize(pad, ((cells + 4) * reps, (cells + 4) * reps), interpolation=cv2.INTER_CUBIC)
        out += amp * up[2 * reps : 2 * reps + size, 2 * reps : 2 * reps + size]
    out -= out.mean()
    out /= out.std() + 1e-9
    return out


def make_textures(rng: np.random.Generator) -> dict[str, Texture]:
    """The texture set of a world: fine grain, medium mottling, leaves, large patches."""
    s = 256
    return {
        # asphalt / plaster grain: 2 cm texels, 5 m tile
        "fine": Texture(_pyramid(periodic_noise(rng, s, ((256, 1.0), (128, 0.7), (32, 0.5), (8, 0.3)))), 0.015),
        # mottling, stains, repairs: 15 cm texels, 38 m tile
        "medium": Texture(_pyramid(periodic_noise(rng, s, ((64, 0.5), (16, 1.0), (4, 0.6)))), 0.15),
        # foliage: leaf clumps of ~10 cm with holes
        "leaf": Texture(_pyramid(np.tanh(3.0 * periodic_noise(rng, s, ((256, 0.6), (128, 1.0), (32, 0.6), (8, 0.3))))), 0.02),
        # large-scale variation of grass and dirt: 1 m texels
        "large": Texture(_pyramid(periodic_noise(rng, s, ((32, 1.0), (8, 0.8)))), 1.0),
    }


def soft_box(x: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float, width: np.ndarray) -> np.ndarray:
    """1 inside [lo, hi], 0 outside, with linear edges ``width`` wide: an anti-aliased box for patterns."""
    w = np.maximum(width, 1e-4)
    return np.clip((x - lo) / w + 0.5, 0, 1) * np.clip((hi - x) / w + 0.5, 0, 1)


def hash01(*keys: np.ndarray) -> np.ndarray:
    """A deterministic pseudo-random value in [0, 1) per integer key tuple (vectorised)."""
    h = np.full(np.shape(keys[0]), 0x9E3779B9, dtype=np.uint64)
    for k, prime in zip(keys, (73856093, 19349663, 83492791, 2654435761)):
        h ^= (np.asarray(k).astype(np.int64).astype(np.uint64) * np.uint64(prime)) & np.uint64(0xFFFFFFFF)
        h = (h * np.uint64(0x85EBCA6B)) & np.uint64(0xFFFFFFFF)
        h ^= h >> np.uint64(13)
    return (h & np.uint64(0xFFFFFF)).astype(np.float32) / np.float32(0x1000000)


def remap_points(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``image`` sampled bilinearly at pixel coordinates (x, y) (float32, 1-D), edges clamped: (N,) for a
    one-channel image, (N, C) float32 otherwise.

    cv2.remap limits both image sides to 32767, so the lookups are laid out as rows of 1024."""
    n = len(x)
    if n == 0:
        return np.zeros((0,) + image.shape[2:], np.float32)
    rows = -(-n // _REMAP_COLS)
    pad = rows * _REMAP_COLS - n
    X = np.concatenate([x, np.zeros(pad, np.float32)]).reshape(rows, _REMAP_COLS)
    Y = np.concatenate([y, np.zeros(pad, np.float32)]).reshape(rows, _REMAP_COLS)
    out = cv2.remap(image, X, Y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out = out.reshape(rows * _REMAP_COLS, -1)[:n] if out.ndim == 3 else out.reshape(-1)[:n]
    return out.astype(np.float32, copy=False)
