"""Diagnostic: how many VPLs light what the camera sees.

A VPL that contributes to no gather point is wasted work for every integrator (and, when most are
wasted, the few useful ones carry the image: a noisy one). The share of VPLs j with A(i, j) > 0 for at
least one of ``USEFULNESS_ROWS`` gather points i, drawn uniformly among the valid ones, is reported in
the render stats as ``vpl_useful_share`` (a lower bound of the share over all rows), with the same share
of the VPLs' power (``vpl_useful_power_share``). When the VPLs were selected by importance
(:mod:`lightslice_mi.core.importance`) the share is read from its pilot rows instead, at no further cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import mitsuba as mi
import numpy as np

from lightslice_mi.core.color import channel_luminance
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.core.rng import Stream, numpy_rng

#: Gather points sampled for the diagnostic (each costs one shadow ray per VPL).
USEFULNESS_ROWS = 128
#: Below this share the render warns that most VPLs are wasted.
LOW_USEFULNESS = 0.1
#: Kernel stage name of the diagnostic (its elements are not part of the integrator's shadow rays).
STAGE = "vpl_usefulness"


@dataclass(frozen=True)
class Usefulness:
    """Share of VPLs (and of their power) that reach at least one of ``rows`` sampled gather points."""

    rows: int
    share: float
    power_share: float

    def summary(self) -> dict:
        return {"vpl_useful_share": self.share, "vpl_useful_power_share": self.power_share,
                "vpl_useful_rows": self.rows}


def usefulness_of(lit: np.ndarray, intensity, rows: int) -> Usefulness:
    """The shares of VPLs ``lit`` (bool per VPL: reaches a sampled row) and of their power."""
    power = channel_luminance(intensity)
    total = float(power.sum())
    return Usefulness(rows=rows, share=float(lit.mean()) if len(lit) else 0.0,
                      power_share=float(power[lit].sum() / total) if total > 0 else 0.0)


def vpl_usefulness(A: TransportMatrix, rows: int = USEFULNESS_ROWS) -> Usefulness:
    """Sample ``rows`` valid gather points and count the VPLs that reach any of them."""
    valid = np.flatnonzero(np.asarray(A.gp.valid, dtype=bool))
    if len(valid) == 0 or A.n == 0:
        return Usefulness(rows=0, share=0.0, power_share=0.0)
    pick = numpy_rng(0, Stream.USEFULNESS).choice(valid, size=min(rows, len(valid)), replace=False)
    lit = A.column_sums(mi.UInt32(np.sort(pick).astype(np.uint32)), STAGE) > 0
    return usefulness_of(lit, A.vpls.intensity, len(pick))

