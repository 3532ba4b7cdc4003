"""MRCS's row sampling: one gather point per cell of a jittered image grid (Hasan et al. 2007, Sec. 4)."""

from __future__ import annotations

import math

import numpy as np

from lightslice_mi.core.rng import Stream


def stratified_rows(gp_grid: tuple[int, int], spp: int, rows: int, seed: int) -> np.ndarray:
    """``rows`` gather-point indices, one uniformly random sample per cell of a jittered image grid."""
    w, h = gp_grid
    gx = max(1, min(w, int(round(math.sqrt(rows * w / max(h, 1))))))
    gy = max(1, min(h, int(math.ceil(rows / gx))))
    rng = np.random.default_rng(seed + Stream.MRCS_ROWS)
    cells = np.arange(gx * gy)
    if cells.size > rows:  # drop a random subset of cells so that exactly `rows` remain
        cells = np.sort(rng.choice(cells, size=rows, replace=False))
    cx, cy = cells % gx, cells // gx
    x0, x1 = (cx * w) // gx, ((cx + 1) * w) // gx
    y0, y1 = (cy * h) // gy, ((cy + 1) * h) // gy
    px = x0 + (rng.random(cells.size) * np.maximum(x1 - x0, 1)).astype(np.int64)
    py = y0 + (rng.random(cells.size) * np.maximum(y1 - y0, 1)).astype(np.int64)
    t = rng.integers(0, spp, cells.size)
    return ((py * w + px) * spp + t).astype(np.uint32)
