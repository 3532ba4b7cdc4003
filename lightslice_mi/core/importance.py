"""Stage 0b': VPLs selected by their importance to the camera (Georgiev & Slusallek 2010).

Instant radiosity spends a VPL on every light-path vertex, wherever the camera looks. Georgiev and
Slusallek ("Simple and robust iterative importance sampling of virtual point lights", 2010) keep the
VPLs that matter to the image and re-weight them so that the estimator stays unbiased. Here:

1. **Candidates.** ``candidates`` x n VPLs from :func:`lightslice_mi.core.vpl.generate_vpls` (an unbiased
   VPL set of M columns: the transport matrix A' of M columns has E[row sums of A'] = the image).
2. **Importance.** Phi_j = sum over P pilot gather points s of Y(A'(s, j)), the luminance of VPL j's
   contribution to them, shadow rays included (``PILOT_ROWS`` rows, uniform among valid gather points).
3. **Acceptance.** VPL j is kept with probability p_j = clamp(Phi_j / t, p_min, 1) and its intensity
   divided by p_j; t is set so that sum_j p_j = n + ``MARGIN_SIGMAS`` sqrt(n). The floor
   p_min = ``FLOOR`` x n / M keeps VPLs that light no pilot row (they may light other pixels): none
   weighs more than 1 / ``FLOOR`` times a VPL of a plain n-VPL set.
4. **Exact count.** If K > n VPLs were kept, a uniform subset of n is kept and re-weighted by K / n.

Conditioned on the candidates, every step is unbiased for each row sum: E[sum_kept I_j / p_j ...] =
sum_j I_j ... whatever the p_j (they depend only on the candidates and the pilot rows, never on the
coin flips), so the mean over seeds stays the VPL estimator's. The coins come from one RNG stream, so
the same seed gives the same VPLs.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import mitsuba as mi
import numpy as np

from lightslice_mi.core.gather import GatherPoints
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.core.rng import Stream, numpy_rng
from lightslice_mi.core.usefulness import Usefulness, usefulness_of
from lightslice_mi.core.vpl import VPLs, take

#: Pilot gather points for the importance Phi_j (each costs one shadow ray per candidate).
PILOT_ROWS = 256
#: Floor of the acceptance probability, as a share of the uniform rate n / M.
FLOOR = 0.25
#: Expected kept count = n + MARGIN_SIGMAS sqrt(n), so that K >= n (and the count is exact) almost surely.
MARGIN_SIGMAS = 4.0
#: Kernel stage name of the pilot rows.
STAGE = "vpl_importance"


@dataclass(frozen=True)
class Selection:
    """What the selection did: candidates M, kept count, pilot rows, the share of candidates with Phi > 0."""

    candidates: int
    kept: int
    pilot_rows: int
    lit_share: float
    seconds: float
    #: the kept VPLs' usefulness on the pilot rows (no further rays: Phi_j > 0 is A(s, j) > 0 for some s)
    usefulness: Usefulness | None = None

    def summary(self) -> dict:
        return {"vpl_candidates": self.candidates, "vpl_pilot_rows": self.pilot_rows,
                "vpl_candidates_lit_share": self.lit_share}


def acceptance(phi: np.ndarray, n: int, floor: float = FLOOR) -> np.ndarray:
    """p_j = clamp(phi_j / t, p_min, 1) with sum_j p_j = min(M, n + MARGIN_SIGMAS sqrt(n)) (step 3)."""
    m = len(phi)
    target = min(float(m), n + MARGIN_SIGMAS * math.sqrt(n))
    p_min = min(1.0, floor * n / m)
    if m == 0 or target >= m:
        return np.ones(m)
    if not (phi > 0).any():
        return np.full(m, target / m)  # nothing lights the pilot rows: a uniform subset

    def total(t: float) -> float:
        return float(np.clip(phi / t, p_min, 1.0).sum())

    # total(t) falls from m (t -> 0) to m p_min <= floor n < target (t -> inf): bisect in log t.
    lo, hi = float(phi[phi > 0].min()) * 1e-3, float(phi.max()) / p_min * 1e3
    for _ in range(100):
        mid = math.sqrt(lo * hi)
        if total(mid) > target:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1.0 + 1e-9:
            break
    return np.clip(phi / hi, p_min, 1.0)


def select_vpls(candidates: TransportMatrix, n: int, seed: int, pick: np.ndarray,
                floor: float = FLOOR) -> tuple[VPLs, Selection]:
    """n VPLs chosen among the columns of ``candidates`` by their importance on the pilot gather points
    ``pick`` (:func:`pilot_rows`; module docstring)."""
    t0 = time.perf_counter()
    vpls = candidates.vpls
    m = vpls.count
    if m <= n:
        return vpls, Selection(m, m, 0, float("nan"), 0.0)
    phi = candidates.column_sums(mi.UInt32(pick.astype(np.uint32)), STAGE) if len(pick) else np.zeros(m)
    kept, scale = choose(acceptance(phi, n, floor), n, numpy_rng(seed, Stream.VPL_IMPORTANCE))
    out = take(vpls, kept, scale)
    useful = usefulness_of(phi[kept] > 0, out.intensity, len(pick))
    return out, Selection(candidates=m, kept=len(kept), pilot_rows=len(pick),
                          lit_share=float(np.mean(phi > 0)), seconds=time.perf_counter() - t0,
                          usefulness=useful if len(pick) else None)


def choose(p: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Steps 3-4: keep candidate j with probability p_j, then at most n of them uniformly.

    Returns the kept indices (sorted) and each one's intensity factor 1 / p_j (x K / n after the
    subset), so that E[sum_kept factor_j x_j] = sum_j x_j for any x.
    """
    kept = np.flatnonzero(rng.random(len(p)) < p)
    scale = 1.0 / p[kept]
    if len(kept) > n:
        sub = np.sort(rng.choice(len(kept), size=n, replace=False))
        scale = scale[sub] * (len(kept) / n)
        kept = kept[sub]
    return kept, scale


def pilot_rows(gp: GatherPoints, rows: int, seed: int) -> np.ndarray:
    """``rows`` gather points drawn uniformly among the valid ones (sorted indices)."""
    valid = np.flatnonzero(np.asarray(gp.valid, dtype=bool))
    if len(valid) == 0:
        return valid
    return np.sort(numpy_rng(seed, Stream.VPL_PILOT_ROWS).choice(valid, size=min(rows, len(valid)),
                                                               replace=False))
