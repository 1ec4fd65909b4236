"""Procedural training terrain: PACER's tile kinds and 5 difficulty levels, as one `terrain.Heightfield`.

Tiles (TILE metres square, 0.1 m cells, level at their edges so that neighbours meet) of one kind each: flat, smooth slope, rough slope, stairs up,
stairs down, uneven ground and discrete blocks. Difficulty d = level / 4 sets the size, with PACER's
formulas (reference/PACER.md): slope 0.7 d (clipped to 0.35 here: a blind tracker follows the reference
and steeper ground than the kinematic clips can walk makes no sense to train on), step 0.05 + 0.175 d,
block 0.025 + 0.15 d.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from ..terrain import Heightfield

CELL = 0.1
TILE = 8.0
KINDS = ("flat", "smooth_slope", "rough_slope", "stairs_up", "stairs_down", "uneven", "blocks")
MAX_SLOPE = 0.35


def _ring(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance from the tile centre in the max norm: 0 at the centre, TILE / 2 on the edge."""
    return np.maximum(np.abs(x - TILE / 2), np.abs(y - TILE / 2))


def _tile(kind: str, d: float, rng: np.random.Generator, n: int) -> np.ndarray:
    u = np.arange(n) * CELL  # metres across the tile
    x, y = np.meshgrid(u, u)
    if kind == "flat":
        return np.zeros((n, n))
    if kind in ("smooth_slope", "rough_slope"):
        slope = min(0.7 * d, MAX_SLOPE) * rng.choice([-1.0, 1.0])
        ramp = slope * (TILE / 2 - _ring(x, y))  # a square hill (or pit): four planar slopes
        if kind == "rough_slope":
            ramp += rng.uniform(-0.03, 0.03, ramp.shape) * (0.5 + d)
        return ramp
    if kind in ("stairs_up", "stairs_down"):
        step, depth = 0.05 + 0.175 * d, rng.uniform(0.3, 0.4)
        steps = np.floor((TILE / 2 - _ring(x, y)) / depth)  # a stepped square pyramid (up) or pit (down)
        return steps * step * (1.0 if kind == "stairs_up" else -1.0)
    if kind == "uneven":
        noise = gaussian_filter(rng.normal(size=(n, n)), 4.0)
        fade = np.clip((TILE / 2 - _ring(x, y)) / 0.5, 0.0, 1.0)  # level at the tile's edge
        return noise / (np.abs(noise).max() + 1e-9) * (0.05 + 0.15 * d) * fade
    if kind == "blocks":
        h = np.zeros((n, n))
        size = int(round(0.5 / CELL))
        for _ in range(int(n * n * CELL * CELL / 4)):
            r, c = rng.integers(0, n - size, 2)
            h[r:r + size, c:c + size] = rng.uniform(0.0, 0.025 + 0.15 * d)
        return h
    raise ValueError(f"terrain kind: unknown kind {kind!r} (choose from {', '.join(KINDS)})")


def training_terrain(rng: np.random.Generator, tiles: int = 6, max_level: int = 4,
                     kinds=KINDS) -> Heightfield:
    """tiles x tiles random tiles, levels 0..max_level, centred on the origin, each tile's mean at z ~ 0."""
    n = int(round(TILE / CELL))
    grid = np.zeros((tiles * n + 1, tiles * n + 1))
    for i in range(tiles):
        for j in range(tiles):
            kind = kinds[int(rng.integers(len(kinds)))]
            level = int(rng.integers(0, max_level + 1))
            grid[i * n:(i + 1) * n, j * n:(j + 1) * n] = _tile(kind, level / 4.0, rng, n)
    grid[-1, :], grid[:, -1] = grid[-2, :], grid[:, -2]
    half = tiles * TILE / 2
    return Heightfield((-half, -half), CELL, grid)
