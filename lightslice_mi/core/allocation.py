"""Stage 0b'': how many of the n VPLs are direct and how many indirect, from a pilot VPL set.

The VPL estimator of the image is the sum of two independent estimators: the direct VPLs (samples of
the emitters) and the indirect ones (vertices of particle paths). How much noise each part carries
depends on the scene: in a room lit through a door left ajar, almost all the light the camera sees
has bounced, and a direct VPL on the hidden lamp is nearly wasted; a sun lights a pixel alike from
each of its VPLs, where indirect VPLs near the pixel differ widely; many small lights in view make
the direct part the noisy one.

With N_d direct and N_i indirect VPLs, each part's variance falls as 1 / N_k: Var = s_d^2 / N_d +
s_i^2 / N_i, where s_k^2 is the variance of one VPL's contribution, scaled as if it were the part's
only VPL (summed over pixels, relative to each pixel's value). For a fixed N_d + N_i this is
smallest at N_k proportional to s_k (Neyman allocation, as in stratified sampling). Here:

1. **Pilot.** ``PILOT_VPLS`` VPLs, half direct and half indirect, from a seed of their own
   (:data:`~lightslice_mi.core.rng.Stream.VPL_ALLOCATION`), so the split is independent of the VPLs it
   sizes: each part stays an unbiased estimator whatever its count, and the image stays unbiased.
2. **Spread.** On each pilot gather point s (the rows of :mod:`lightslice_mi.core.importance`),
   the part's estimate of the row sum I(s) has the variance N_k^2 Var_j(Y(A(s, j)), j in part k)
   (shadow rays included, luminance Y). Relative to I(s)^2, as the images' error is measured (with
   the floor of :func:`lightslice_mi.io.metrics.relative_error_map`), and summed over the rows:
   s_k^2.
3. **Share.** direct share = s_d / (s_d + s_i), kept within [``MIN_SHARE``, 1 - ``MIN_SHARE``] so
   that a part the pilot rows happen to miss still gets VPLs (they may light other pixels).

Without indirect light (``max_depth <= 2``) every VPL is direct; when nothing lights the pilot rows
the split stays half and half.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import mitsuba as mi
import numpy as np

from lightslice_mi.core.gather import GatherPoints
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.core.region import CameraRegion
from lightslice_mi.core.rng import Stream, numpy_rng
from lightslice_mi.core.vpl import EVEN_SHARE, generate_vpls
from lightslice_mi.io.metrics import FLOOR_FRACTION

#: VPLs of the pilot set (half direct, half indirect); each costs one shadow ray per pilot row.
PILOT_VPLS = 8192
#: Smallest share of the budget either part gets.
MIN_SHARE = 0.1
#: Kernel stage name of the pilot.
STAGE = "vpl_allocation"


@dataclass(frozen=True)
class Split:
    """The direct share of the VPL budget and the pilot's per-VPL spreads s_d, s_i (module docstring)."""

    direct_share: float
    spread_direct: float
    spread_indirect: float
    pilot_vpls: int
    seconds: float
    #: the pilot's kernel work (stage -> (elements, seconds)), for the render stats
    kernel: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"vpl_direct_share": self.direct_share, "vpl_spread_direct": self.spread_direct,
                "vpl_spread_indirect": self.spread_indirect, "vpl_allocation_pilot": self.pilot_vpls}


def neyman_share(spread_direct: float, spread_indirect: float, min_share: float = MIN_SHARE) -> float:
    """N_d / (N_d + N_i) = s_d / (s_d + s_i), within [min_share, 1 - min_share] (step 3)."""
    total = spread_direct + spread_indirect
    if not np.isfinite(total) or total <= 0.0:
        return EVEN_SHARE
    return float(np.clip(spread_direct / total, min_share, 1.0 - min_share))


def spreads(rows: np.ndarray, n_direct: int) -> tuple[float, float]:
    """(s_d, s_i) of step 2 from the pilot's rows A(s, j) in luminance (P x N, direct VPLs first)."""
    total = rows.sum(axis=1, dtype=np.float64)
    lit = total > 0.0
    if not lit.any():
        return 0.0, 0.0
    floor = FLOOR_FRACTION * float(total.mean())
    weight = 1.0 / np.maximum(total[lit], floor) ** 2

    def spread(part: np.ndarray) -> float:
        if part.shape[1] < 2:
            return 0.0
        var = part.shape[1] ** 2 * part.var(axis=1, dtype=np.float64)
        return float(np.sqrt(np.sum(var * weight)))

    return spread(rows[lit, :n_direct]), spread(rows[lit, n_direct:])


def allocate_split(scene: mi.Scene, gp: GatherPoints, region: CameraRegion | None, max_depth: int,
                   seed: int, aim_share: float, clamp: float, pilot_rows: np.ndarray,
                   pilot_vpls: int = PILOT_VPLS) -> Split:
    """The direct share of the VPL budget for this frame, from a pilot VPL set (module docstring)."""
    t0 = time.perf_counter()
    if max_depth <= 2 or len(pilot_rows) == 0:
        return Split(1.0 if max_depth <= 2 else EVEN_SHARE, float("nan"), float("nan"), 0, 0.0)
    pilot_seed = int(numpy_rng(seed, Stream.VPL_ALLOCATION).integers(0, 2**31 - 1))
    pilot = generate_vpls(scene, pilot_vpls, max_depth, pilot_seed, region, aim_share)
    if pilot.count == 0:
        return Split(EVEN_SHARE, float("nan"), float("nan"), 0, time.perf_counter() - t0)
    A = TransportMatrix(scene, gp, pilot, clamp, max_depth)
    rows = np.asarray(A.rows_tensor(mi.UInt32(pilot_rows.astype(np.uint32)), STAGE, mono=True))
    s_d, s_i = spreads(rows.reshape(len(pilot_rows), pilot.count), pilot.n_direct)
    return Split(neyman_share(s_d, s_i), s_d, s_i, pilot.count, time.perf_counter() - t0,
                 dict(A.stats.by_stage))
