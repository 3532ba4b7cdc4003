"""Figures of the benchmark (matplotlib, Agg backend): the paper's Figs. 1, 3, 4, 5 and the scaling plot.

Every function takes plain numbers and numpy images (no Mitsuba objects) and writes one PNG, so the
figures can be redrawn from saved results. Images are linear RGB H x W x 3; they are tone-mapped with
:func:`lightslice_mi.io.exr.tonemap_srgb` at one exposure per figure (:func:`auto_exposure` of the
reference) so that methods are compared at the same brightness.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: CI has no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lightslice_mi.io.exr import tonemap_srgb  # noqa: E402
from lightslice_mi.io.metrics import HEATMAP_VMAX, error_heatmap, luminance  # noqa: E402

#: One colour and marker per method, shared by all plots.
STYLE = {
    "lightslice": ("tab:red", "o"),
    "mrcs": ("tab:blue", "s"),
    "lightcuts": ("tab:green", "^"),
    "path": ("tab:gray", "x"),
    "vpl": ("black", "*"),
}


def auto_exposure(ref: np.ndarray, percentile: float = 97.0, target: float = 0.85) -> float:
    """Exposure (stops) mapping the ``percentile``-th luminance percentile of ``ref`` to ``target``."""
    y = luminance(ref)
    y = y[np.isfinite(y) & (y > 0)]
    if y.size == 0:
        return 0.0
    top = float(np.percentile(y, percentile))
    return math.log2(target / top) if top > 0 else 0.0


def _save(fig: plt.Figure, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _image_grid(n: int, width: float = 3.4, aspect: float = 9 / 16) -> tuple[plt.Figure, list]:
    cols = 2 if n == 4 else min(n, 3)
    rows = int(math.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, width * aspect * rows + 0.55 * rows),
                             squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.axis("off")
    return fig, flat[:n]


def equal_time_sheet(path: Path, title: str, panels: Sequence[tuple[str, np.ndarray | None]],
                     reference: np.ndarray, slice_map: np.ndarray | None = None) -> Path:
    """Fig. 3: the equal-time renders side by side (plus the reference and the slice map).

    ``panels`` are (caption, linear image or None for a missing render); ``slice_map`` is uint8.
    """
    exposure = auto_exposure(reference)
    items = list(panels) + [("reference (vpl)", reference)]
    if slice_map is not None:
        items.append(("LightSlice slices", slice_map))
    fig, axes = _image_grid(len(items))
    for ax, (caption, img) in zip(axes, items, strict=True):
        ax.set_xticks([])
        ax.set_yticks([])
        if img is None:
            ax.text(0.5, 0.5, "not available", ha="center", va="center", transform=ax.transAxes)
        elif img.dtype == np.uint8:
            ax.imshow(img, interpolation="nearest")
        else:
            ax.imshow(tonemap_srgb(img, exposure), interpolation="nearest")
        ax.set_title(caption, fontsize=8)
    fig.suptitle(f"{title}: equal time (exposure {exposure:+.1f} stops)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def error_images(path: Path, title: str, panels: Sequence[tuple[str, np.ndarray | None]],
                 vmax: float = HEATMAP_VMAX) -> Path:
    """Fig. 5: per-pixel relative error maps (H x W floats) of the equal-time renders."""
    fig, axes = _image_grid(len(panels))
    im = None
    for ax, (caption, rel) in zip(axes, panels, strict=True):
        ax.set_xticks([])
        ax.set_yticks([])
        if rel is None:
            ax.text(0.5, 0.5, "not available", ha="center", va="center", transform=ax.transAxes)
        else:
            ax.imshow(error_heatmap(rel, vmax=vmax), interpolation="nearest")
            # error_heatmap's colour scale (inferno, 0 .. vmax) for the colour bar.
            norm = matplotlib.colors.Normalize(0.0, vmax * 100)
            im = matplotlib.cm.ScalarMappable(norm=norm, cmap="inferno")
        ax.set_title(caption, fontsize=8)
    if im is not None:
        fig.colorbar(im, ax=axes, shrink=0.8, label="relative error (%)")
    fig.suptitle(f"{title}: per-pixel relative error vs the vpl reference (equal time)", fontsize=10)
    return _save(fig, path)


def error_vs_time(path: Path, title: str, series: Sequence[dict[str, Any]]) -> Path:
    """Fig. 4: average relative error against render time, one line per method (and per fixed setting).

    Each series: ``{"method", "label", "points": [(seconds, error vs vpl, error vs path), ...],
    "highlight": [(seconds, error vs vpl, error vs path, text), ...]}``. Left panel: error against the
    brute-force VPL reference (the many-lights error, as in the paper); right panel: against the
    converged path-traced image (adds the VPL method's own bias).
    """
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    linestyles = ["-", "--", ":", "-."]
    seen: dict[str, int] = {}
    for s in series:
        colour, marker = STYLE.get(s["method"], ("tab:purple", "d"))
        k = seen.get(s["method"], 0)
        seen[s["method"]] = k + 1
        pts = sorted(p for p in s["points"] if p[0] is not None)
        for ax, col in zip(axes, (1, 2), strict=True):
            xy = [(p[0], p[col]) for p in pts if p[col] is not None and np.isfinite(p[col])]
            if xy:
                x, y = zip(*xy, strict=True)
                ax.plot(x, np.array(y) * 100, linestyle=linestyles[k % len(linestyles)], marker=marker,
                        color=colour, label=s["label"], markersize=4)
            for h in s.get("highlight", []):
                if h[col] is not None:
                    ax.plot([h[0]], [h[col] * 100], marker=marker, color=colour, markersize=11,
                            markerfacecolor="none", markeredgewidth=1.5)
                    ax.annotate(h[3], (h[0], h[col] * 100), fontsize=6, xytext=(4, 4),
                                textcoords="offset points")
    for ax, ref in zip(axes, ("vpl reference", "converged path"), strict=True):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("render time (s)")
        ax.set_ylabel(f"avg. relative error vs {ref} (%)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{title}: error vs time (circles: equal-quality / equal-time settings)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def transport_matrix(path: Path, picture: np.ndarray, row_boundaries: Sequence[float], crop: np.ndarray,
                     crop_slices: np.ndarray | None, caption: str) -> Path:
    """Fig. 1: a picture of A for an image crop (rows by slice, columns by global cluster).

    ``picture`` is :func:`lightslice_mi.io.pictures.matrix_picture`'s uint8 output; ``row_boundaries``
    are picture rows where a new slice starts (drawn as lines); ``crop`` the crop's linear render.
    """
    fig = plt.figure(figsize=(12, 4.8))
    grid = fig.add_gridspec(2, 4)
    ax_img = fig.add_subplot(grid[0, 0])
    ax_img.imshow(tonemap_srgb(crop, auto_exposure(crop)), interpolation="nearest")
    ax_img.set_title("crop", fontsize=8)
    ax_sl = fig.add_subplot(grid[1, 0])
    if crop_slices is not None:
        ax_sl.imshow(crop_slices, interpolation="nearest")
    ax_sl.set_title("slices of the crop", fontsize=8)
    for ax in (ax_img, ax_sl):
        ax.set_xticks([])
        ax.set_yticks([])
    ax = fig.add_subplot(grid[:, 1:])
    ax.imshow(picture, aspect="auto", interpolation="nearest")
    for b in row_boundaries:
        ax.axhline(b - 0.5, color="white", linewidth=0.6, alpha=0.8)
    ax.set_xlabel("columns (VPLs), sorted by global cluster")
    ax.set_ylabel("rows (gather points), sorted by slice")
    ax.set_title(caption, fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def scaling(path: Path, vpl_rows: Sequence[dict[str, Any]], pixel_rows: Sequence[dict[str, Any]],
            vpl_caption: str, pixel_caption: str) -> Path:
    """LightSlice time and error against the number of VPLs and the number of pixels (log-log)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, rows, key, xlabel, caption in (
            (axes[0], vpl_rows, "num_vpls", "VPLs", vpl_caption),
            (axes[1], pixel_rows, "pixels", "pixels", pixel_caption)):
        rows = [r for r in rows if r.get("seconds") is not None]
        ax.set_title(caption, fontsize=8)
        ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        if not rows:
            continue
        x = [r[key] for r in rows]
        ax.plot(x, [r["seconds"] for r in rows], "o-", color="tab:red", label="LightSlice time")
        if all(r.get("vpl_seconds") is not None for r in rows):
            ax.plot(x, [r["vpl_seconds"] for r in rows], "*--", color="black", label="vpl (brute force) time")
        ax.set_yscale("log")
        ax.set_ylabel("time (s)")
        ax.grid(True, which="both", alpha=0.3)
        ax2 = ax.twinx()
        err = [r["rel_error"] * 100 if r.get("rel_error") is not None else np.nan for r in rows]
        ax2.plot(x, err, "s:", color="tab:blue", label="LightSlice error")
        ax2.set_ylabel("avg. relative error vs vpl (%)", color="tab:blue")
        lines = ax.get_lines() + ax2.get_lines()
        ax.legend(lines, [ln.get_label() for ln in lines], fontsize=7, loc="upper left")
    fig.suptitle("LightSlice scaling", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)
