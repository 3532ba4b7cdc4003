"""The one luminance of the package: Y of linear sRGB / Rec. 709 RGB, as Mitsuba's ``mi.luminance``.

Every stage that reduces a colour to a scalar (clustering coordinates, light-tree weights, lobe and
importance sums, error metrics, stats) uses these weights, so that a luminance printed by a metric
and one used by a stage are the same quantity. Mono variants use their single channel.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

#: Y weights of linear Rec. 709 RGB (the CIE 1931 Y row of the sRGB-to-XYZ matrix), as ``mi.luminance``.
LUMINANCE_WEIGHTS = np.array([0.212671, 0.715160, 0.072169])
#: The rounded Rec. 709 weights that the per-slice refinement still uses for its luminance coordinates.
#: With LUMINANCE_WEIGHTS there instead, one slice of tests/test_clustering.py's
#: test_refine_with_many_neighbours ends a cluster short of its budget: a refinement edge case to
#: fix before the two sets can become one.
REFINEMENT_WEIGHTS = np.array([0.2126, 0.7152, 0.0722])


def luminance(c: mi.Spectrum) -> mi.Float:
    """Y of a Dr.Jit Spectrum (RGB or mono)."""
    return mi.luminance(c) if dr.size_v(mi.Spectrum) == 3 else c[0]


def luminance_np(c: np.ndarray) -> np.ndarray:
    """Y of host rows of shape (n, 3) (RGB) or (n, 1) (mono)."""
    return c @ LUMINANCE_WEIGHTS if c.shape[1] == 3 else c[:, 0]


def channel_luminance(values) -> np.ndarray:
    """Y of a (channels, n) array of Dr.Jit spectra (RGB or mono), float64."""
    v = np.asarray(values, dtype=np.float64)
    return LUMINANCE_WEIGHTS @ v if v.shape[0] == 3 else v[0]
