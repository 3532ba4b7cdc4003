"""Stage 4b, sampled: each lobe cone's sum estimated from S of its VPLs, drawn by their estimated value.

The exact lobe sums of :mod:`~lightslice_mi.lightslice.lobes` trace one shadow ray per VPL in a
gather point's cone K_i, and evaluate its BSDF: thousands of pairs per cone at a few hundred thousand
VPLs. Inside a narrow lobe the row A(i, j), j in K_i, is close to a product of cheap factors,

    a(i, j) = Y(I_j) F_i(angle(w_ij, r_i)) G(i, j) cos_j                                    (proxy)

(Y(I_j) the luminance of the VPL's intensity, F_i the gather point's lobe at the angle from its mirror
direction r_i, from the probe's radial profile in :class:`~lightslice_mi.lightslice.lobes.LobeCones`,
G the clamped geometry term, cos_j the emitter's cosine), which needs no BSDF call and no ray. So
the cone pairs are still enumerated and tested (:func:`~lightslice_mi.lightslice.lobes.cone_pairs`),
but only S of a cone's pairs are evaluated: drawn with replacement with probability
p(j) = a(i, j) / sum_{k in K_i} a(i, k) (stratified: the t-th draw inverts the cumulative sum at
(t + u_t) / S), and

    sum_{j in K_i} A(i, j)  ~  1/S sum_t A(i, j_t) / p(j_t)

which is unbiased wherever a(i, j) > 0 for every j with A(i, j) != 0 (every factor is floored above
zero, except Y(I_j), which is zero only where A is). A cone with at most S pairs is summed exactly.
What the proxy misses (visibility, the VPL's own BSDF, texture) only adds variance.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.color import luminance
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.core.rng import Stream
from lightslice_mi.core.vpl import VPLKind
from lightslice_mi.lightslice.arrays import stream_key, uniform32
from lightslice_mi.lightslice.lobes import (
    LOBE_ANGLES,
    LobeCones,
    cone_pairs,
)

#: Least lobe factor F_i, as a fraction of its peak: a floor against a profile that undershoots.
LOBE_FLOOR = 1e-3
#: Least emitter-cosine factor: a floor against a proxy of zero where A is not (e.g. glossy VPLs).
COS_FLOOR = 1e-3
#: Draws per cone by default (the ``lightslice`` plugin's ``lobe_samples``; docs/design.md, "Sampled
#: cone sums").
LOBE_SAMPLES = 256
#: Bits of a draw's index in its random key (S < 2^16).
DRAW_BITS = 16


def lobe_factor(angles: tuple[float, ...], profile: list[mi.Float], smooth: mi.Float,
                cos_a: mi.Float) -> mi.Float:
    """F_i at angle acos(cos_a) from the lobe's axis: ``smooth`` plus the profile's excess, linear
    between the probe's rings ``angles`` (the first is 0), floored at ``LOBE_FLOOR`` x the peak."""
    delta = dr.acos(dr.clip(cos_a, -1.0, 1.0))
    e = profile[-1]
    for k in reversed(range(len(angles) - 1)):
        t = dr.clip((delta - angles[k]) * (1.0 / (angles[k + 1] - angles[k])), 0.0, 1.0)
        e = dr.select(delta < angles[k + 1], dr.lerp(profile[k], profile[k + 1], t), e)
    return dr.maximum(smooth + e, LOBE_FLOOR * (smooth + profile[0]))


def pair_proxy(A: TransportMatrix, axis: mi.Vector3f, angles: tuple[float, ...], profile: list[mi.Float],
               smooth: mi.Float, lum: mi.Float, i: mi.UInt32, j: mi.UInt32) -> mi.Float:
    """a(i, j) of the module docstring (symbolic); ``axis``, ``profile`` and ``smooth`` are per gather
    point, ``lum`` = Y(I_j) per VPL."""
    vp = A.vpls
    x = dr.gather(mi.Point3f, A.gp.si.p, i)
    r = dr.gather(mi.Vector3f, axis, i)
    p = dr.gather(mi.Point3f, vp.p, j)
    nv = dr.gather(mi.Vector3f, vp.n, j)
    kind = dr.gather(mi.UInt32, vp.kind, j)
    is_dir = kind == VPLKind.DIRECTIONAL
    d = p - x
    dist2 = dr.squared_norm(d)
    w = dr.select(is_dir, nv, d * dr.rsqrt(dr.maximum(dist2, 1e-30)))
    f = lobe_factor(angles, [dr.gather(mi.Float, a, i) for a in profile], dr.gather(mi.Float, smooth, i),
                    dr.dot(w, r))
    geom = dr.select(is_dir, 1.0, dr.rcp(dr.maximum(dist2, A.d_min * A.d_min)))
    cos_l = -dr.dot(nv, w)
    cos_e = dr.select(kind == VPLKind.SURFACE, cos_l, dr.select(kind == VPLKind.INDIRECT, dr.abs(cos_l), 1.0))
    return dr.gather(mi.Float, lum, j) * f * geom * dr.maximum(cos_e, COS_FLOOR)


def vpl_luminance(A: TransportMatrix) -> mi.Float:
    """Y(I_j) for every VPL."""
    lum = luminance(A.vpls.intensity)
    dr.eval(lum)
    return lum


def invert(cdf: mi.Float64, target: mi.Float64, first: mi.UInt32, last: mi.UInt32) -> mi.UInt32:
    """The least k in first .. last with cdf[k] > target (``last`` where none is): a binary search."""

    def body(lo, hi):
        mid = (lo + hi) >> 1
        right = dr.gather(mi.Float64, cdf, mid) <= target
        return dr.select(right, mid + 1, lo), dr.select(right, hi, mid)

    lo, _ = dr.while_loop((mi.UInt32(first), mi.UInt32(last)), lambda lo, hi: lo < hi, body)
    return lo


def sample_pairs(A: TransportMatrix, chunks: Iterable[tuple[mi.UInt32, ...]], out: mi.Spectrum, samples: int,
                 seed: int, stage: str = "lobes") -> int:
    """Add 1/S sum_t A(i, j_t) / p(j_t) (module docstring) to ``out[i]`` from chunks ``(g, i, j, a)``
    of a gather point's pairs with their proxies, a gather point's pairs consecutive and in one
    chunk; returns the shadow rays traced."""
    salt = stream_key(seed, Stream.LOBE_SAMPLE)
    S = int(samples)
    rays = 0
    t0 = time.perf_counter()
    for _, i, j, a in chunks:
        L = dr.width(i)
        k = dr.arange(mi.UInt32, L)
        first = (k == 0) | (i != dr.gather(mi.UInt32, i, dr.maximum(k, 1) - 1))
        start = dr.compress(first)  # each gather point's first pair in the chunk
        nseg = dr.width(start)
        seg = dr.cumsum(mi.UInt32(first)) - 1  # the gather point's segment of the chunk
        s1 = dr.arange(mi.UInt32, nseg) + 1
        length = dr.select(s1 < nseg, dr.gather(mi.UInt32, start, dr.minimum(s1, nseg - 1)), L) - start
        cdf = dr.cumsum(mi.Float64(a))
        dr.eval(seg, length, cdf)
        # cones of at most S pairs: every pair, exactly
        idx = dr.compress(dr.gather(mi.UInt32, length, seg) <= S)
        if dr.width(idx):
            ii = dr.gather(mi.UInt32, i, idx)
            dr.scatter_reduce(dr.ReduceOp.Add, out, A.element(ii, dr.gather(mi.UInt32, j, idx)), ii)
            dr.eval(out)
            rays += dr.width(idx)
        big = dr.compress(length > S)
        nb = dr.width(big)
        if nb == 0:
            continue
        lane = dr.arange(mi.UInt32, nb * S)
        sb = dr.gather(mi.UInt32, big, lane // S)
        t = lane % S
        st = dr.gather(mi.UInt32, start, sb)
        end = st + dr.gather(mi.UInt32, length, sb) - 1
        base = dr.select(st > 0, dr.gather(mi.Float64, cdf, dr.maximum(st, 1) - 1), 0.0)
        total = dr.gather(mi.Float64, cdf, end) - base
        ii = dr.gather(mi.UInt32, i, st)
        key = (mi.UInt64(ii) << DRAW_BITS) | mi.UInt64(t)
        u = (mi.Float64(t) + mi.Float64(uniform32(key, salt))) * (1.0 / S)
        target = base + u * total
        lo = invert(cdf, target, st, end)
        below = dr.select(lo > st, dr.gather(mi.Float64, cdf, dr.maximum(lo, 1) - 1), base)
        mass = dr.gather(mi.Float64, cdf, lo) - below  # p(j) total: what the inversion gives j
        weight = mi.Float(total / (mass * S))
        value = A.element(ii, dr.gather(mi.UInt32, j, lo), mass > 0) * weight
        dr.scatter_reduce(dr.ReduceOp.Add, out, dr.select(dr.isfinite(value), value, 0.0), ii)
        dr.eval(out)
        rays += nb * S
    dr.sync_thread()
    A.stats.add(stage, rays, time.perf_counter() - t0)
    return rays


def sample_cones(A: TransportMatrix, cones: LobeCones, group: np.ndarray, g_start: np.ndarray,
                 g_cand: np.ndarray, gids: np.ndarray, out: mi.Spectrum, samples: int, seed: int,
                 stage: str = "lobes") -> int:
    """Add each cone's estimated sum (module docstring) to ``out[i]`` for the cone gather points
    ``gids``, whose group ``group[i]`` has the candidates ``g_cand[g_start[k]:g_start[k + 1]]``
    (:func:`~lightslice_mi.lightslice.lobes.group_candidates`); returns the shadow rays traced."""
    if len(gids) == 0 or len(g_cand) == 0:
        return 0
    lum = vpl_luminance(A)
    angles = (0.0, *LOBE_ANGLES)

    def weigh(i: mi.UInt32, j: mi.UInt32) -> mi.Float:
        return pair_proxy(A, cones.axis, angles, list(cones.profile), cones.smooth, lum, i, j)

    chunks = cone_pairs(A, cones, gids, group[gids].astype(np.int64), g_start, g_cand, weigh=weigh)
    return sample_pairs(A, chunks, out, samples, seed, stage)
