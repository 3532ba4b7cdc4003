"""Pictures of the algorithm's state: slice maps (paper Fig. 3, last column) and matrices (Fig. 1)."""

from __future__ import annotations

import numpy as np

from lightslice_mi.core.gather import GatherPoints
from lightslice_mi.lightslice.slicing import slice_map_colors


def slice_map_picture(slice_id, gp: GatherPoints) -> np.ndarray:
    """uint8 H x W x 3: each pixel coloured by the slices of its gather points (averaged over samples)."""
    w, h = gp.grid
    col = np.array(slice_map_colors(slice_id)).T  # (m, 3)
    img = col.reshape(h, w, gp.spp, 3).mean(axis=2)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def matrix_picture(M: np.ndarray, column_order_key: np.ndarray | None = None, max_width: int = 1600,
                   max_height: int = 900) -> np.ndarray:
    """uint8 picture of a (rows, columns, C) matrix block such as R or a crop of A (paper Fig. 1).

    Columns are sorted by ``column_order_key`` (e.g. cluster ids) then by norm, so that clusters show
    as bands; the matrix is box-downsampled to at most ``max_width`` x ``max_height`` and shown on a
    log scale (luminance-preserving colour), normalised to the 99.5th percentile.
    """
    M = np.asarray(M, dtype=np.float32)
    if M.ndim == 2:
        M = M[..., None]
    rows, cols = M.shape[:2]
    norms = np.sqrt((M.astype(np.float64) ** 2).sum(axis=(0, 2)))
    order = np.lexsort((-norms, column_order_key)) if column_order_key is not None else np.argsort(-norms)
    M = M[:, order]
    if M.shape[2] == 1:
        M = np.repeat(M, 3, axis=2)
    fx = max(1, int(np.ceil(cols / max_width)))
    fy = max(1, int(np.ceil(rows / max_height)))
    pc, pr = (-cols) % fx, (-rows) % fy
    M = np.pad(M, ((0, pr), (0, pc), (0, 0)))
    M = M.reshape(M.shape[0] // fy, fy, M.shape[1] // fx, fx, 3).mean(axis=(1, 3))
    y = M @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
    positive = y[y > 0]
    top = float(np.percentile(positive, 99.5)) if positive.size else 1.0
    ly = np.log1p(np.maximum(y, 0) / (top * 1e-3)) / np.log1p(1e3)
    scale = np.where(y > 0, ly / np.maximum(y, 1e-30), 0.0)
    img = np.clip(M * scale[..., None], 0, 1)
    return (img * 255 + 0.5).astype(np.uint8)
