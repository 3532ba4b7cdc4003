"""Stage 5, Per-Slice Reconstruction: the representatives of every cluster and their slot layout.

Each cluster C_k of slice S_i gets s representatives j drawn with probability proportional to ||R_j||
over all its members, with weight (sum_{p in C_k} ||R_p||) / ||R_j||, the inverse of the draw
probability times the cluster's norm: the estimate of a gather point x in S_i is

    sum_k sum_t  w[slot(i, k, t)] A(x, col[slot(i, k, t)]) / s,   slot(i, k, t) = (i c_max + k) s + t,

unbiased for any partition. Random numbers are keyed by (seed, slice, cluster, sample); with
``stratified`` the s draws of a cluster share one uniform u, shifted to u + t/s (mod 1) for sample t.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.errors import LightsliceError
from lightslice_mi.lightslice.arrays import to_np, u32, uniform64


@dataclass(frozen=True)
class DefensiveDraws:
    """Slots ``lo`` .. ``hi`` - 1 of every cluster drawn from the defensive mixture

        p'(j | C_k) = (1 - b) p(j | C_k) + b I_j / sum_{p in C_k} I_p,   b = ``share``,

    of the representatives' distribution p and the VPLs' power I_j (``power``, column order: the
    luminance of their intensity), with weight 1 / p'. These are the resampling's candidates
    (:mod:`~lightslice_mi.lightslice.resampling`): a candidate's weight Â / p' is at most
    Â sum_C I / (b I_j), what the cluster's whole power would give from where j is, however small
    p(j | C_k) is."""

    power: mi.Float
    share: float
    lo: int
    hi: int

    def quantized(self, order: mi.UInt32) -> mi.UInt64:
        """pi_q = ceil(I 2^61 / sum_p I_p) in the refinement's q order ``order`` (position -> column):
        integers whose prefix sums are exact, as the norms' are."""
        total = float(dr.sum(mi.Float64(self.power))[0])
        scale = 2.0**61 / total if total > 0 else 0.0
        power = mi.Float64(dr.gather(mi.Float, self.power, order))
        pq = mi.UInt64(dr.ceil(power * dr.opaque(mi.Float64, scale)))
        dr.eval(pq)
        return pq


class _Clusters(NamedTuple):
    """The (slice, cluster) pairs of a batch that get representatives: the first position of each
    one's range and its length, its random key, and its first output slot."""

    start: np.ndarray
    length: np.ndarray
    key: np.ndarray
    out_base: np.ndarray


class _Cdf(NamedTuple):
    """An integer cdf over the batch's positions (inclusive prefix sums ``P``, restarting per slice)
    with, per cluster of :class:`_Clusters`, the prefix before its range and its total."""

    P: mi.UInt64
    beg: np.ndarray
    total: np.ndarray


def _cluster_totals(Pin: mi.UInt64, exists: np.ndarray, st: np.ndarray, ln: np.ndarray,
                    base_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(prefix before, sum over the range) of every (slice, cluster) of the inclusive prefix sums
    ``Pin``."""
    end_pos = base_pos + np.maximum(ln, 1) - 1
    P_end = to_np(dr.gather(mi.UInt64, Pin, u32(end_pos.reshape(-1)))).astype(np.uint64)
    P_end = P_end.reshape(exists.shape)
    P_beg = to_np(dr.gather(mi.UInt64, Pin, u32(np.maximum(base_pos - 1, 0).reshape(-1))))
    P_beg = np.where(st > 0, P_beg.astype(np.uint64).reshape(exists.shape), np.uint64(0))
    Wc = np.where(exists & (ln > 0), P_end - P_beg, np.uint64(0)).astype(np.uint64)
    return P_beg, Wc


def _draw(batch, cl: _Clusters, cdf: _Cdf, ts: np.ndarray, num_reps: int, stratified: bool,
          out_col: mi.UInt32, out_w: mi.Float, power: _Cdf | None = None, share: float = 0.0) -> None:
    """Draw slots ``ts`` of the clusters ``cl`` by inverting ``cdf`` (or, with ``power``, the mixture
    of :class:`DefensiveDraws`: the power cdf with probability ``share``) and write column and
    inverse probability to ``out_col`` / ``out_w``."""
    gl, n = batch.gl, batch.n
    T = len(ts)
    L = len(cl.start) * T
    if L == 0:
        return
    lane = dr.arange(mi.UInt32, L)
    cidx = lane // T
    t = dr.gather(mi.UInt32, u32(ts), lane - cidx * T)
    key = dr.gather(mi.UInt64, mi.UInt64(cl.key), cidx)
    if stratified:
        uu = uniform64(key, batch.seed) + mi.Float64(t) * dr.opaque(mi.Float64, 1.0 / num_reps)
        uu = dr.select(uu >= 1.0, uu - 1.0, uu)
    else:
        uu = uniform64(key | mi.UInt64(t), batch.seed)
    beg = dr.gather(mi.UInt64, mi.UInt64(cdf.beg), cidx)
    wcl = dr.gather(mi.UInt64, mi.UInt64(cdf.total), cidx)
    start_l = dr.gather(mi.UInt32, u32(cl.start), cidx)
    len_l = dr.gather(mi.UInt32, u32(cl.length), cidx)
    Pin = cdf.P
    if power is None:
        c_beg, c_wcl = beg, wcl
    else:
        Pin_p = power.P
        beg_p = dr.gather(mi.UInt64, mi.UInt64(power.beg), cidx)
        wcl_p = dr.gather(mi.UInt64, mi.UInt64(power.total), cidx)
        # a cluster without power keeps p: its b is 0
        b = dr.select(wcl_p > 0, dr.opaque(mi.Float64, share), 0.0)
        use_p = uu < b
        uu = dr.select(use_p, uu / b, (uu - b) / (1.0 - b))
        c_beg, c_wcl = dr.select(use_p, beg_p, beg), dr.select(use_p, wcl_p, wcl)
    off = dr.minimum(mi.UInt64(dr.floor(uu * mi.Float64(c_wcl))), c_wcl - 1)
    target = c_beg + off

    def at(k):
        ok = k < len_l
        if power is None:
            return dr.gather(mi.UInt64, Pin, start_l + k, ok)
        return dr.select(use_p, dr.gather(mi.UInt64, Pin_p, start_l + k, ok & use_p),
                         dr.gather(mi.UInt64, Pin, start_l + k, ok & ~use_p))

    kf = dr.binary_search(0, n, lambda k: (k < len_l) & (at(k) <= target))
    kf = dr.minimum(kf, len_l - 1)
    j = start_l + kf
    prev = dr.select(kf > 0, dr.gather(mi.UInt64, Pin, j - 1, kf > 0), beg)
    width = dr.gather(mi.UInt64, Pin, j) - prev
    # weight = sum_C q / q_j: exactly the inverse of the probability with which j was drawn,
    # so the estimator is unbiased (q_j ~ ||R_j||, sum_C q ~ sum_{p in C} ||R_p||)
    if power is None:
        wgt = dr.select(width > 0, mi.Float64(wcl) / mi.Float64(width), 0.0)
    else:
        prev_p = dr.select(kf > 0, dr.gather(mi.UInt64, Pin_p, j - 1, kf > 0), beg_p)
        width_p = dr.gather(mi.UInt64, Pin_p, j) - prev_p
        pj = ((1.0 - b) * mi.Float64(width) / mi.Float64(wcl)
              + b * mi.Float64(width_p) / dr.maximum(mi.Float64(wcl_p), 1.0))
        wgt = dr.select(pj > 0, dr.rcp(pj), 0.0)
    col = dr.gather(mi.UInt32, gl.order, dr.gather(mi.UInt32, batch.state_q, j))
    out_slot = dr.gather(mi.UInt32, u32(cl.out_base), cidx) + t
    dr.scatter(out_col, col, out_slot)
    dr.scatter(out_w, mi.Float(wgt), out_slot)
    dr.eval(out_col, out_w)


def draw_representatives(batch, num_reps: int, c_max: int, out_col: mi.UInt32, out_w: mi.Float,
                         stratified: bool = False, defensive: DefensiveDraws | None = None,
                         power_q: mi.UInt64 | None = None) -> np.ndarray:
    """Draw ``num_reps`` representatives per cluster over all its members, with probability
    proportional to the global norm ||R_j|| (the paper), or, with ``local_share`` = a > 0, to the
    mixture (1 - a) ||R_j|| / sum_p ||R_p|| + a ||L_j^i|| / sum_p ||L_p^i|| of the global and the
    slice's local norm (the local norm follows the slice's own rows, e.g. a glossy highlight seen
    only there; the global part keeps every column with ||R_j|| > 0 drawable).

    With ``stratified`` the s draws of a cluster are systematic: sample t takes the uniform
    u + t/s (mod 1) of one u per cluster. Each draw alone still has the probability above, so every
    gather point's estimate stays unbiased, and the s draws that a pixel's s samples average cover the
    cluster's distribution evenly (a column holding a share p of it is drawn floor(s p) or
    ceil(s p) times instead of Binomial(s, p)).

    With ``defensive``, its slots are drawn from the defensive mixture instead (:class:`DefensiveDraws`;
    ``power_q``: :meth:`DefensiveDraws.quantized`).

    Writes slot (slice*c_max + k)*s + t of ``out_col``/``out_w``; returns the clusters with a
    representative per slice.

    The norms are drawn from as integers, q_j = ceil(||R_j|| 2^61 / sum_p ||R_p||) (0 stays 0), whose
    prefix sums are exact: a float scan is not associative across its parallel blocks, so an
    all-zero cluster could get a weight of a few ulps (and a representative) and the cdf could
    step backwards. The weight sum_C q / q_j is exactly the inverse of the draw probability.
    """
    t2 = time.perf_counter()
    gl, B, n = batch.gl, batch.B, batch.n
    batch.finalize_state()
    # sum_j q_j <= 2^61 + n per slice: no uint64 overflow, and 2^61 / sum ||R|| units keep even a
    # column holding 1e-12 of the total norm within 1e-6 of its exact share
    a_loc = batch.local_share
    scale = (1.0 - a_loc) * (2.0**61) / gl.gnorm_sum if gl.gnorm_sum > 0 else 0.0
    qn = mi.UInt64(dr.ceil(mi.Float64(dr.gather(mi.Float, gl.gnorm_q, batch.state_q))
                          * dr.opaque(mi.Float64, scale)))
    if a_loc > 0:
        # sum_j q_j <= 2^61 + 2n: the two parts hold (1 - a) and a of 2^61
        lsum = to_np(dr.block_sum(mi.Float64(batch.w_iq), n, mode="evaluated")).astype(np.float64)
        lscale = np.where(lsum > 0, a_loc * (2.0**61) / np.where(lsum > 0, lsum, 1.0), 0.0)
        i_l = dr.arange(mi.UInt32, B * n) // n
        wl = mi.Float64(dr.gather(mi.Float, batch.w_iq, i_l * n + batch.state_q))
        qn += mi.UInt64(dr.ceil(wl * dr.gather(mi.Float64, mi.Float64(lscale), i_l)))
        batch.w_iq = None
    Pin = dr.block_prefix_sum(qn, n, exclusive=False)
    dr.eval(Pin)
    ncl_max = int(batch.ncl.max())
    exists = np.arange(ncl_max)[None, :] < batch.ncl[:, None]
    st = np.where(exists, batch.fstart[:, :ncl_max], 0)
    ln = np.where(exists, batch.len[:, :ncl_max], 0)
    base_pos = np.arange(B)[:, None] * n + st
    P_beg, Wc = _cluster_totals(Pin, exists, st, ln, base_pos)
    has_rep = Wc > 0
    num_cl = has_rep.sum(1)
    if (num_cl > c_max).any():
        raise LightsliceError(
            f"refine_clusters: internal error, {num_cl.max()} clusters > c_max = {c_max}")
    slot_of = np.cumsum(has_rep, axis=1) - 1
    bi, ki = np.nonzero(has_rep)
    key = (batch.ids_b[bi].astype(np.uint64) << np.uint64(40)) | (ki.astype(np.uint64) << np.uint64(16))
    out_base = (batch.slices_b[bi] * c_max + slot_of[bi, ki]) * num_reps
    cl = _Clusters(base_pos[bi, ki], ln[bi, ki], key, out_base)
    cdf = _Cdf(Pin, P_beg[bi, ki], Wc[bi, ki])
    lo, hi = (defensive.lo, defensive.hi) if defensive is not None else (num_reps, num_reps)
    _draw(batch, cl, cdf, np.r_[0:lo, hi:num_reps], num_reps, stratified, out_col, out_w)
    if hi > lo and len(bi):
        Pin_p = dr.block_prefix_sum(dr.gather(mi.UInt64, power_q, batch.state_q), n, exclusive=False)
        dr.eval(Pin_p)
        Pb_p, Wc_p = _cluster_totals(Pin_p, exists, st, ln, base_pos)
        _draw(batch, cl, cdf, np.arange(lo, hi), num_reps, stratified, out_col, out_w,
              _Cdf(Pin_p, Pb_p[bi, ki], Wc_p[bi, ki]), defensive.share)
    batch.stats["t_reps"] += time.perf_counter() - t2
    return num_cl


def shrink_slots(col: mi.UInt32, wgt: mi.Float, r: int, c_alloc: int, c_max: int, s: int):
    """Re-stride the slot arrays from ``c_alloc`` to the ``c_max`` actually used."""
    if c_max == c_alloc:
        return col, wgt
    lane = dr.arange(mi.UInt32, r * c_max * s)
    i = lane // (c_max * s)
    rest = lane - i * (c_max * s)
    src = i * (c_alloc * s) + rest
    col, wgt = dr.gather(mi.UInt32, col, src), dr.gather(mi.Float, wgt, src)
    dr.eval(col, wgt)
    return col, wgt
