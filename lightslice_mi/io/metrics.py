"""Image error metrics against a reference, as reported in the paper's Table 2 and Figs. 4-5.

The paper reports the *average per-pixel relative error* (used for its equal-quality comparisons) and the
*L2 image error*; this module computes both, plus RMSE, mean CIEDE2000 on tone-mapped sRGB and the ratio of
mean radiances (a quick bias check for VPL normalisation). Every function accepts numpy arrays, Mitsuba
``TensorXf`` or ``Bitmap`` of shape H x W x 3 (a 4th alpha channel is dropped) and works in float64.
"""

from __future__ import annotations

import warnings

import numpy as np

from lightslice_mi.core.color import LUMINANCE_WEIGHTS
from lightslice_mi.errors import LightsliceError
from lightslice_mi.io.exr import as_rgb

__all__ = [
    "FLOOR_FRACTION",
    "HEATMAP_VMAX",
    "REC709",
    "all_metrics",
    "avg_relative_error",
    "ciede2000",
    "error_heatmap",
    "l2_error",
    "luminance",
    "mean_radiance_ratio",
    "relative_error_map",
    "relative_floor",
    "rmse",
]

#: Rec. 709 / sRGB luminance weights (linear RGB -> Y), the package's one set
#: (:mod:`lightslice_mi.core.color`).
REC709 = LUMINANCE_WEIGHTS
#: Default luminance floor of :func:`relative_error_map`, as a fraction of the reference's mean luminance.
FLOOR_FRACTION = 1e-2
#: Relative error that maps to the top of the heatmap colour scale (20 %).
HEATMAP_VMAX = 0.2


def _pair(img, ref) -> tuple[np.ndarray, np.ndarray]:
    a = as_rgb(img, name="image", dtype=np.float64)
    b = as_rgb(ref, name="reference", dtype=np.float64)
    if a.shape != b.shape:
        raise LightsliceError(f"image shape {a.shape} does not match reference shape {b.shape}")
    return a, b


def luminance(img) -> np.ndarray:
    """Per-pixel luminance Y (Rec. 709 weights, :mod:`lightslice_mi.core.color`), float64 H x W."""
    return as_rgb(img, dtype=np.float64) @ REC709


def relative_floor(ref, fraction: float = FLOOR_FRACTION) -> float:
    """The default denominator floor: ``fraction`` x mean luminance of ``ref`` (1.0 if ``ref`` is black)."""
    mean_y = float(np.mean(luminance(ref)))
    return fraction * mean_y if mean_y > 0.0 else 1.0


def relative_error_map(img, ref, floor: float | None = None) -> np.ndarray:
    """Per-pixel relative error |Y_img - Y_ref| / max(Y_ref, floor), float64 H x W.

    The floor keeps black reference pixels (shadows, background) from dividing by zero, where a relative
    error is meaningless. By default it is ``FLOOR_FRACTION`` (1 %) of the reference's mean luminance, so
    it scales with the image and the metric is exposure-invariant: scaling both images by any constant
    leaves the map unchanged. Pass ``floor`` (absolute luminance) to override.
    """
    a, b = _pair(img, ref)
    if floor is None:
        floor = relative_floor(b)
    elif not floor > 0.0:
        raise LightsliceError(f"relative_error_map: floor must be > 0, got {floor}")
    ya, yb = a @ REC709, b @ REC709
    return np.abs(ya - yb) / np.maximum(yb, floor)


def avg_relative_error(img, ref, floor: float | None = None) -> float:
    """The paper's "avg. relative error" (per pixel): the mean of :func:`relative_error_map`."""
    return float(np.mean(relative_error_map(img, ref, floor)))


def l2_error(img, ref) -> float:
    """The paper's "L2 image error": sqrt(sum over pixels and channels of (img - ref)^2).

    Unnormalised, so it grows with resolution and exposure: compare it only between renders of the same
    scene at the same resolution (use :func:`rmse` otherwise).
    """
    a, b = _pair(img, ref)
    return float(np.sqrt(np.sum((a - b) ** 2)))


def rmse(img, ref) -> float:
    """Root-mean-square error over pixels and channels: :func:`l2_error` / sqrt(3 H W)."""
    a, b = _pair(img, ref)
    return float(np.sqrt(np.mean((a - b) ** 2)))


def _srgb_float(rgb: np.ndarray, exposure: float) -> np.ndarray:
    """Tone map as :func:`~lightslice_mi.io.exr.tonemap_srgb` but without 8-bit quantisation."""
    x = np.clip(np.nan_to_num(rgb * (2.0**exposure), nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def ciede2000(img, ref, exposure: float = 0.0) -> float:
    """Mean CIEDE2000 colour difference of the tone-mapped images (0 = identical, ~1 = just noticeable).

    Both images are scaled by 2^exposure, clipped and sRGB-encoded (as for display), then converted
    sRGB -> XYZ -> CIE L*a*b* (D65) with colour-science and compared with Delta E 2000.
    """
    with warnings.catch_warnings():
        # colour-science warns at import that optional SciPy features are missing; none are used here
        warnings.filterwarnings("ignore", message=".*SciPy.*")
        import colour

    a, b = _pair(img, ref)
    labs = [colour.XYZ_to_Lab(colour.sRGB_to_XYZ(_srgb_float(x, exposure))) for x in (a, b)]
    return float(np.mean(colour.delta_E(labs[0], labs[1], method="CIE 2000")))


def mean_radiance_ratio(img, ref) -> float:
    """mean(img) / mean(ref) over pixels and channels: 1 for an unbiased estimate, NaN if ref is black."""
    a, b = _pair(img, ref)
    mean_ref = float(np.mean(b))
    return float(np.mean(a)) / mean_ref if mean_ref != 0.0 else float("nan")


def all_metrics(img, ref) -> dict[str, float]:
    """All scalar metrics of ``img`` against ``ref`` in a dict (keys are the function names)."""
    a, b = _pair(img, ref)
    return {
        "avg_relative_error": avg_relative_error(a, b),
        "l2_error": l2_error(a, b),
        "rmse": rmse(a, b),
        "ciede2000": ciede2000(a, b),
        "mean_radiance_ratio": mean_radiance_ratio(a, b),
    }


def error_heatmap(rel_map, vmax: float = HEATMAP_VMAX, cmap: str = "inferno") -> np.ndarray:
    """Colour-code a relative-error map (as in the paper's Fig. 5) into a uint8 H x W x 3 image.

    0 maps to the bottom of ``cmap`` (black for 'inferno') and errors >= ``vmax`` (default 0.2, i.e. 20 %)
    to its top (pale yellow); NaN pixels are shown as saturated.
    """
    import matplotlib

    m = np.asarray(rel_map, dtype=np.float64)
    if m.ndim != 2:
        raise LightsliceError(f"error_heatmap: expected an H x W error map, got shape {m.shape}")
    if not vmax > 0.0:
        raise LightsliceError(f"error_heatmap: vmax must be > 0, got {vmax}")
    try:
        colormap = matplotlib.colormaps[cmap]
    except KeyError as exc:
        raise LightsliceError(f"error_heatmap: unknown matplotlib colormap {cmap!r}") from exc
    x = np.clip(np.nan_to_num(m / vmax, nan=1.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    return np.ascontiguousarray(colormap(x, bytes=True)[..., :3])
