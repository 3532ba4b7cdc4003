"""Stage 5b: glossy gather points choose their representative inside each cluster by their own lobe.

The paper's reconstruction (stage 5) shares each cluster's representative j ~ p(j | C_k) between all
gather points of a slice: the estimate of the cluster's part of row x is A(x, j) / p(j | C_k). Where
x's BSDF is glossy, A(x, :) inside C_k is dominated by the few VPLs in x's own lobe, which another
gather point's representative rarely hits (paper, section 5). A glossy gather point instead resamples
(resampled importance sampling: Talbot et al. 2005; the selection step of ReSTIR, Bitterli et al.
2020): for each cluster C_k it takes M candidates j_1..j_M ~ p(j | C_k) (the slice's own
representatives, drawn by stage 5 for this purpose), weighs each by its unshadowed contribution

    w_c = Â(x, j_c) / p(j_c | C_k),    Â(x, j) = luminance(A(x, j) without V(x, j)),

picks one, y, with probability w_y / sum_c w_c, and traces one shadow ray for it:

    <sum_{j in C_k} A(x, j)> = A(x, y) / Â(x, y) * (1 / M) sum_c w_c.

The estimate is unbiased wherever p > 0 (Â > 0 wherever A > 0, since A = Â-colour x V), costs M
element evaluations without a ray and one ray, and with M = 1 it is exactly the shared estimator
A(x, j_1) / p(j_1 | C_k). K independent selections (disjoint candidates) are averaged: K rays per
cluster, the variance of the shared one divided by about K (``glossy_samples``).

The selection is streamed (a reservoir of one): candidate c replaces the kept one with probability
w_c / (w_1 + ... + w_c), with a uniform keyed by (seed, gather point, cluster, selection, candidate)
from the stream ``GLOSSY_RESAMPLING``, so the choice does not depend on lane order or threads.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.color import luminance
from lightslice_mi.core.kernel import EvalFn, Row, ShadowRay, TransportMatrix, coherent_order
from lightslice_mi.core.rng import Stream
from lightslice_mi.lightslice.arrays import stream_key, uniform32


@dataclass(frozen=True)
class Resampling:
    """How glossy gather points use their clusters: ``K`` selections of ``M`` candidates each.

    K = M = 1 is the paper's shared representative; M = 1, K > 1 averages K shared representatives;
    M > 1 resamples. Stage 5 draws ``spp * K * M`` representatives per cluster (:attr:`draws`).
    """

    K: int = 1
    M: int = 1

    @property
    def draws(self) -> int:
        """Representatives per cluster and sample: the candidates of all K selections."""
        return self.K * self.M

    @property
    def active(self) -> bool:
        """Whether glossy gather points leave the shared reconstruction for :func:`resample`."""
        return self.draws > 1


def candidate_slot(base: mi.UInt32, spp: int, M: int, q: mi.UInt32, c) -> mi.UInt32:
    """Slot of candidate c of selection q for a gather point of sample t: ``base`` = the cluster's
    first slot + t. The spp * K * M draws of a cluster are laid out sample-fastest, so sample t's
    candidates are t + spp (q M + c): its own, independent of the other samples'."""
    return base + dr.opaque(mi.UInt32, spp) * (q * dr.opaque(mi.UInt32, M) + c)


def select(A: TransportMatrix, row: Row, slot0: mi.UInt32, spp: int, M: int, q: mi.UInt32,
           rep_col: mi.UInt32, rep_w: mi.Float, key: mi.UInt64, salt: int,
           active: mi.Bool) -> tuple[mi.UInt32, mi.Spectrum, ShadowRay]:
    """One resampled choice of the gather points of ``row`` among M candidates (module docstring).

    Returns (y, value, ray): the cluster's estimate is ``value`` where ``ray`` is unoccluded; the
    gather point's side of A is gathered once, and the chosen element is not evaluated again.
    """
    width = dr.width(slot0)

    def body(c, wsum, y, f_y, v_y, p_y, w_y, dir_y, act_y):
        slot = candidate_slot(slot0, spp, M, q, c)
        j = dr.gather(mi.UInt32, rep_col, slot, active)
        inv_p = dr.gather(mi.Float, rep_w, slot, active)
        value, ray = A.element_at(row, j, active & (inv_p > 0), visibility=False)
        f = luminance(value)
        w = f * inv_p
        wsum = wsum + w
        u = uniform32(key | mi.UInt64(c), salt)
        take = ray.active & (w > 0) & (u * wsum < w)
        return (c + 1, wsum, dr.select(take, j, y), dr.select(take, f, f_y), dr.select(take, value, v_y),
                dr.select(take, ray.p, p_y), dr.select(take, ray.w, w_y), dr.select(take, ray.is_dir, dir_y),
                take | act_y)

    state = (mi.UInt32(0), dr.zeros(mi.Float, width), dr.zeros(mi.UInt32, width), dr.zeros(mi.Float, width),
             dr.zeros(mi.Spectrum, width), dr.zeros(mi.Point3f, width), dr.zeros(mi.Vector3f, width),
             dr.zeros(mi.Bool, width), dr.zeros(mi.Bool, width))
    if M == 1:
        state = body(*state)
    else:
        state = dr.while_loop(state, lambda c, *_: c < M, body)
    _, wsum, y, f_y, v_y, p_y, w_y, dir_y, act_y = state
    act_y &= active & (wsum > 0) & (f_y > 0)
    value = v_y * dr.select(act_y, wsum / (M * dr.maximum(f_y, 1e-30)), 0.0)
    return y, value, ShadowRay(p_y, w_y, dir_y, act_y)


def resample_eval(A: TransportMatrix, slice_id: mi.UInt32, rep_col: mi.UInt32, rep_w: mi.Float,
                  c_max: int, spp: int, res: Resampling, seed: int, invalid_slice: int,
                  exclude=None) -> EvalFn:
    """The (gather point, lane) -> (estimate, mask) map of :func:`resample`: lane = k K + q for
    cluster k and selection q; the estimate includes the 1 / K of the average."""
    K, M, S = res.K, res.M, spp * res.draws
    salt = stream_key(seed, Stream.GLOSSY_RESAMPLING)

    def evaluate(i: mi.UInt32, lane: mi.UInt32):
        kk = lane // dr.opaque(mi.UInt32, K)
        q = lane - kk * dr.opaque(mi.UInt32, K)
        sl = dr.gather(mi.UInt32, slice_id, i)
        ok = sl != invalid_slice
        t = i % dr.opaque(mi.UInt32, spp)
        slot0 = (sl * dr.opaque(mi.UInt32, c_max) + kk) * dr.opaque(mi.UInt32, S) + t
        # key: gather point (< 2^32) | cluster lane (< 2^24) | candidate (< 2^8)
        key = (mi.UInt64(i) << 32) | (mi.UInt64(lane) << 8)
        row = A.row(i, ok)
        y, value, ray = select(A, row, slot0, spp, M, q, rep_col, rep_w, key, salt, row.active)
        if exclude is not None:
            # a pair summed elsewhere (a VPL's lobe cone): the estimate is of A without it, still
            # unbiased (the candidates' weights only need to cover it)
            ray = ray._replace(active=ray.active & ~exclude(i, y, ray.active))
        v = A.visibility(row, ray)
        return dr.select(dr.any(v > 0.0), value * (1.0 / K) * v, 0.0), ray.active

    return evaluate


def resample(A: TransportMatrix, gids: np.ndarray, slice_id: mi.UInt32, rep_col: mi.UInt32,
             rep_w: mi.Float, c_max: int, spp: int, res: Resampling, seed: int, out: mi.Spectrum,
             invalid_slice: int, stage: str = "glossy_resampling", exclude=None) -> int:
    """Add every cluster's resampled estimate (K selections of M candidates) to the gather points
    ``gids``; returns the shadow rays traced. Rows are ordered by (slice, sample), as in stage 5:
    neighbouring lanes share their candidates."""
    if len(gids) == 0 or c_max == 0:
        return 0
    sl_np = np.asarray(slice_id)
    order = coherent_order(spp, sl_np[gids], None)
    order = dr.gather(mi.UInt32, mi.UInt32(gids.astype(np.uint32)), order)
    evaluate = resample_eval(A, slice_id, rep_col, rep_w, c_max, spp, res, seed, invalid_slice, exclude)
    before = A.stats.by_stage.get(stage, (0, 0.0))[0]
    A.accumulate(c_max * res.K, None, stage=stage, out=out, order=order, evaluate=evaluate)
    return A.stats.by_stage[stage][0] - before
