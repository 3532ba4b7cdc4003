"""Stage 4b, sampled: each lobe cone's sum estimated from S of its VPLs, drawn by their estimated value.

The exact lobe sums of :mod:`~lightslice_mi.lightslice.lobes` trace one shadow ray per VPL in a
gather point's cone K_i, and evaluate its BSDF: thousands of pairs per cone at a few hundred thousand
VPLs. Inside a narrow lobe the row A(i, j), j in K_i, is close to a product of cheap factors,

    a(i, j) = Y(I_j) F_i(angle(w_ij, r_i)) G(i, j) cos_j                                    (proxy)

(Y(I_j) the luminance of the VPL's intensity, F_i the gather point's lobe at the angle from its mirror
direction r_i, from the probe's radial profile in :class:`~lightslice_mi.lightslice.lobes.LobeCones`,
G the clamped geometry term, cos_j the emitter's cosine), which needs no BSDF call and no ray. So
every candidate of a gather point is still tested and its proxy computed, but only S of a cone's
pairs are evaluated: drawn with replacement with probability p(j) = a(i, j) / sum_{k in K_i} a(i, k)
(stratified: the t-th draw inverts the cumulative sum at (t + u_t) / S), and

    sum_{j in K_i} A(i, j)  ~  1/S sum_t A(i, j_t) / p(j_t)

which is unbiased wherever a(i, j) > 0 for every j with A(i, j) != 0 (every factor is floored above
zero, except Y(I_j), which is zero only where A is). A cone with at most S pairs is summed exactly.
What the proxy misses (visibility, the VPL's own BSDF, texture) only adds variance.

The pairs inside VPLs' emission cones (gather point i in the cone of a glossy VPL j, not in K_i) are
drawn the same way, ``vpl_lobe_samples`` per gather point over all its such pairs, by the transposed
proxy (:func:`vpl_proxy`), where the VPL's lobe F_j takes the place of F_i and the gather point's
cosine that of the emitter's.

No pair is stored: one lane per gather point walks its candidate list for the total and the cone's
size, keeping the running sum at every ``CHECKPOINT``-th candidate (:func:`cone_totals`); then one
lane per draw bisects those checkpoints for its target and walks at most ``CHECKPOINT`` candidates
from there, redoing the same sums in the same order (:func:`cone_draws`). So the memory is a few
bytes per candidate tested, not per pair, and the draws do not depend on how the work is split.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.backend.jit import UNEVEN_LOOP_BLOCK, llvm_block_size
from lightslice_mi.core.color import luminance
from lightslice_mi.core.kernel import TransportMatrix, add_rows
from lightslice_mi.core.rng import Stream
from lightslice_mi.core.vpl import VPLKind
from lightslice_mi.lightslice.arrays import stream_key, uniform32
from lightslice_mi.lightslice.lobes import LOBE_ANGLES, THIN_BIT, LobeCones, inside_vpl_cone, vpl_direction

#: Least lobe factor F_i, as a fraction of its peak: a floor against a profile that undershoots.
LOBE_FLOOR = 1e-3
#: Least emitter-cosine factor: a floor against a proxy of zero where A is not (e.g. glossy VPLs).
COS_FLOOR = 1e-3
#: Draws per cone by default (the ``lightslice`` plugin's ``lobe_samples``; docs/design.md, "Sampled
#: cone sums").
LOBE_SAMPLES = 256
#: Draws per gather point over the pairs inside VPLs' emission cones by default (the plugin's
#: ``vpl_lobe_samples``; docs/design.md, "Sampled VPL-cone sums").
VPL_LOBE_SAMPLES = 32
#: Bits of a draw's index in its random key (S < 2^16).
DRAW_BITS = 16
#: Candidates between two checkpoints of a cone's running sum (:func:`cone_totals`), a power of 2.
CHECKPOINT_BITS = 3
CHECKPOINT = 1 << CHECKPOINT_BITS
#: Most cone gather points, and most checkpoints (12 bytes each), per launch of :func:`sample_cones`.
STREAM_LANES = 1 << 16
CHECKPOINT_BUDGET = 1 << 24


def lobe_slopes(angles: tuple[float, ...], profile: list[mi.Float]) -> list[mi.Float]:
    """The profile's slope on each segment between the rings ``angles`` (:func:`lobe_factor`)."""
    return [(profile[k + 1] - profile[k]) * (1.0 / (angles[k + 1] - angles[k]))
            for k in range(len(angles) - 1)]


def lobe_factor(angles: tuple[float, ...], profile: list[mi.Float], slopes: list[mi.Float], smooth: mi.Float,
                cos_a: mi.Float) -> mi.Float:
    """F_i at angle delta = acos(cos_a) from the lobe's axis: ``smooth`` plus the profile's excess,
    linear between the probe's rings ``angles`` (the first is 0; ``slopes``: :func:`lobe_slopes`) and
    constant past the last, floored at ``LOBE_FLOOR`` x the peak. delta is taken as the chord
    2 sin(delta / 2), within 0.1 % of the angle out to the last ring: a proxy needs no more, and a
    square root costs a fraction of an arc cosine in the cone walks' inner loops."""
    delta = dr.sqrt(dr.maximum(2.0 - 2.0 * cos_a, 0.0))
    e = profile[0]
    for k, slope in enumerate(slopes):
        e = dr.fma(slope, dr.clip(delta - angles[k], 0.0, angles[k + 1] - angles[k]), e)
    return dr.maximum(smooth + e, LOBE_FLOOR * (smooth + profile[0]))


#: A gather point's proxy over candidates j: (whether the pair (i, j) is in the cone, a(i, j)).
Proxy = Callable[[mi.UInt32], tuple[mi.Bool, mi.Float]]
#: Gather points i -> their :data:`Proxy` (i's side gathered once, outside the walks' loops).
ProxyFor = Callable[[mi.UInt32], Proxy]


def gp_proxy(A: TransportMatrix, cones: LobeCones, lum: mi.Float) -> ProxyFor:
    """a(i, j) of the module docstring for the gather-point cones K_i; ``lum`` = Y(I_j) per VPL."""
    angles = (0.0, *LOBE_ANGLES)
    vp = A.vpls

    def proxy_for(i: mi.UInt32) -> Proxy:
        x, axis = dr.gather(mi.Point3f, A.gp.si.p, i), dr.gather(mi.Vector3f, cones.axis, i)
        cos_c = dr.gather(mi.Float, cones.cos, i)
        profile = [dr.gather(mi.Float, a, i) for a in cones.profile]
        slopes = lobe_slopes(angles, profile)
        smooth = dr.gather(mi.Float, cones.smooth, i)

        def proxy(j: mi.UInt32) -> tuple[mi.Bool, mi.Float]:
            p = dr.gather(mi.Point3f, vp.p, j)
            nv = dr.gather(mi.Vector3f, vp.n, j)
            kind = dr.gather(mi.UInt32, vp.kind, j)
            is_dir = kind == VPLKind.DIRECTIONAL
            w, dist2 = vpl_direction(x, p, nv, is_dir)
            cos_a = dr.dot(w, axis)
            f = lobe_factor(angles, profile, slopes, smooth, cos_a)
            geom = dr.select(is_dir, 1.0, dr.rcp(dr.maximum(dist2, A.d_min2)))
            cos_l = -dr.dot(nv, w)
            cos_e = dr.select(kind == VPLKind.SURFACE, cos_l,
                              dr.select(kind == VPLKind.INDIRECT, dr.abs(cos_l), 1.0))
            return cos_a >= cos_c, dr.gather(mi.Float, lum, j) * f * geom * dr.maximum(cos_e, COS_FLOOR)

        return proxy

    return proxy_for


def vpl_proxy(A: TransportMatrix, vc: LobeCones, cones: LobeCones | None, lum: mi.Float) -> ProxyFor:
    """The transposed proxy, for the pairs (i, j) with gather point i inside VPL j's emission cone
    (and not in K_i, whose sum is the gather-point cones'):

        a(i, j) = Y(I_j) F_j(angle(x_i - y_j, r_j)) G(i, j) cos_i

    with F_j the VPL's lobe from its probe's profile and cos_i the gather point's cosine towards the
    VPL, floored like the emitter's cosine of :func:`gp_proxy`. The cone tests are those of
    :func:`~lightslice_mi.lightslice.lobes.only_vpl_cone` (the same arithmetic), so the pairs are the
    ones the reconstruction leaves out."""
    angles = (0.0, *LOBE_ANGLES)
    vp = A.vpls

    def proxy_for(i: mi.UInt32) -> Proxy:
        x, n = dr.gather(mi.Point3f, A.gp.si.p, i), mi.Vector3f(dr.gather(mi.Normal3f, A.gp.si.n, i))
        if cones is not None:
            axis_i, cos_i = dr.gather(mi.Vector3f, cones.axis, i), dr.gather(mi.Float, cones.cos, i)

        def proxy(j: mi.UInt32) -> tuple[mi.Bool, mi.Float]:
            y = dr.gather(mi.Point3f, vp.p, j)
            axis = dr.gather(mi.Vector3f, vc.axis, j)
            hit = inside_vpl_cone(x - y, axis, dr.gather(mi.Float, vc.cos, j))
            w, dist2 = vpl_direction(x, y)
            if cones is not None:
                hit &= ~(dr.dot(w, axis_i) >= cos_i)
            profile = [dr.gather(mi.Float, a, j) for a in vc.profile]
            f = lobe_factor(angles, profile, lobe_slopes(angles, profile), dr.gather(mi.Float, vc.smooth, j),
                            -dr.dot(w, axis))
            geom = dr.rcp(dr.maximum(dist2, A.d_min2))
            return hit, dr.gather(mi.Float, lum, j) * f * geom * dr.maximum(dr.dot(n, w), COS_FLOOR)

        return proxy

    return proxy_for


def vpl_luminance(A: TransportMatrix) -> mi.Float:
    """Y(I_j) for every VPL."""
    lum = luminance(A.vpls.intensity)
    dr.eval(lum)
    return lum


def candidate(cand: mi.UInt32, k: mi.UInt32, thin: int) -> tuple[mi.UInt32, mi.Float]:
    """VPL and weight of list entry k: q for an entry flagged ``THIN_BIT`` by a ``thin`` = q
    thinning (:class:`~lightslice_mi.lightslice.lobes.Thinning`), else 1."""
    j = dr.gather(mi.UInt32, cand, k)
    if thin <= 1:
        return j, mi.Float(1.0)
    flagged = (j & THIN_BIT) != 0
    return j & (THIN_BIT - 1), dr.select(flagged, dr.opaque(mi.Float, thin), 1.0)


def cone_totals(proxy: Proxy, cand: mi.UInt32, first: mi.UInt32, last: mi.UInt32, ck_first: mi.UInt32,
                ck_sum: mi.Float64, ck_hits: mi.UInt32, thin: int = 1) -> tuple[mi.Float64, mi.UInt32]:
    """Per gather point, sum_{j in K_i} q_j a(i, j) and |K_i| over its candidates cand[first:last]
    (q_j the entry's weight, :func:`candidate`), in list order; the running sum and hit count before
    every ``CHECKPOINT``-th candidate go to ``ck_sum`` / ``ck_hits`` from ``ck_first`` on
    (:func:`cone_draws` starts its walks there)."""

    def body(k, total, count):
        local = k - first
        at = (local & (CHECKPOINT - 1)) == 0
        pos = ck_first + (local >> CHECKPOINT_BITS)
        dr.scatter(ck_sum, total, pos, at)
        dr.scatter(ck_hits, count, pos, at)
        j, q = candidate(cand, k, thin)
        hit, a = proxy(j)
        return k + 1, dr.select(hit, total + mi.Float64(q * a), total), dr.select(hit, count + 1, count)

    width = dr.width(first)
    state = (mi.UInt32(first), dr.zeros(mi.Float64, width), dr.zeros(mi.UInt32, width))
    _, total, count = dr.while_loop(state, lambda k, *_: k < last, body)
    return total, count


def cone_draws(proxy: Proxy, cand: mi.UInt32, first: mi.UInt32, last: mi.UInt32, i: mi.UInt32,
               t: mi.UInt32, exact: mi.Bool, scale: mi.Float64, ck_first: mi.UInt32, ck_count: mi.UInt32,
               ck_sum: mi.Float64, ck_hits: mi.UInt32, salt: int,
               thin: int = 1) -> tuple[mi.UInt32, mi.Float]:
    """Draw t of gather point i (one lane each; the per-gather-point arguments gathered per lane):
    ``(j, weight)``. Where its cone has at most S pairs (``exact``) the t-th pair with its entry's
    weight q_j, else the pair where the running sum of q a(i, .) first exceeds the target (t + u_t)
    ``scale`` (``scale`` = total / S: a stratified draw with p(j) = q_j a(i, j) / total), with weight
    q_j / (S p(j)) = ``scale`` / a(i, j).
    The checkpoint before the target is found by bisection and the walk from it redoes
    :func:`cone_totals`' sums in the same order, so it meets the target where the inverse of the
    cumulative sum does."""
    key = (mi.UInt64(i) << DRAW_BITS) | mi.UInt64(t)
    target = (mi.Float64(t) + mi.Float64(uniform32(key, salt))) * scale

    def below(b: mi.UInt32) -> mi.Bool:
        pos = ck_first + b
        return dr.select(exact, dr.gather(mi.UInt32, ck_hits, pos) <= t,
                         dr.gather(mi.Float64, ck_sum, pos) <= target)

    def bisect(lo, hi):
        mid = (lo + hi + 1) >> 1
        ok = below(mid)
        return dr.select(ok, mid, lo), dr.select(ok, hi, mid - 1)

    b, _ = dr.while_loop((dr.zeros(mi.UInt32, dr.width(t)), ck_count - 1), lambda lo, hi: lo < hi, bisect)
    pos = ck_first + b

    def walk(k, c, h, found, j_y, a_y, q_y):
        j, q = candidate(cand, k, thin)
        hit, a = proxy(j)
        c_new = c + mi.Float64(q * a)
        here = hit & dr.select(exact, h == t, c_new > target)
        return (k + 1, dr.select(hit, c_new, c), dr.select(hit, h + 1, h), here,
                dr.select(hit, j, j_y), dr.select(hit, a, a_y), dr.select(hit, q, q_y))

    width = dr.width(t)
    state = (first + (b << CHECKPOINT_BITS), dr.gather(mi.Float64, ck_sum, pos),
             dr.gather(mi.UInt32, ck_hits, pos), dr.zeros(mi.Bool, width), dr.zeros(mi.UInt32, width),
             dr.zeros(mi.Float, width), dr.zeros(mi.Float, width))
    # a target the rounded running sum never reaches ends on the last pair, as the inverse does
    _, _, _, _, j, a, q = dr.while_loop(state, lambda k, c, h, found, *_: ~found & (k < last), walk)
    weight = dr.select(exact, q, mi.Float(scale / mi.Float64(dr.maximum(a, 1e-30))))
    return j, dr.select(a > 0.0, weight, 0.0)


def sample_cones(A: TransportMatrix, proxy_for: ProxyFor, group: np.ndarray, g_start: np.ndarray,
                 g_cand: np.ndarray, gids: np.ndarray, out: mi.Spectrum, samples: int, seed: int,
                 stage: str = "lobes", stream: Stream = Stream.LOBE_SAMPLE, thin: int = 1) -> int:
    """Add each cone's estimated sum (module docstring) to ``out[i]`` for the cone gather points
    ``gids``, whose group ``group[i]`` has the candidates ``g_cand[g_start[k]:g_start[k + 1]]``
    (:func:`~lightslice_mi.lightslice.lobes.group_candidates`); returns the shadow rays traced.
    ``proxy_for`` gives the cones and a(i, j) (:func:`gp_proxy`, :func:`vpl_proxy`), ``stream`` the
    draws' random stream, ``thin`` the lists' thinning (:func:`candidate`).

    No pair is stored: a lane per gather point walks its list once for the totals and checkpoints
    (:func:`cone_totals`; lanes by group, so neighbouring lanes read the same VPLs), then a lane per
    draw walks at most ``CHECKPOINT`` candidates from its checkpoint (:func:`cone_draws`)."""
    if len(gids) == 0 or len(g_cand) == 0:
        return 0
    key = stream_key(seed, stream)
    S = int(samples)
    grp = group[gids].astype(np.int64)
    order = np.argsort(grp, kind="stable")
    gids, grp = gids[order], grp[order]
    cand = mi.UInt32(g_cand)
    rays = 0
    t0 = time.perf_counter()
    length = (g_start[grp + 1] - g_start[grp]).astype(np.int64)
    n_ck = np.maximum((length + CHECKPOINT - 1) >> CHECKPOINT_BITS, 1)
    with llvm_block_size(UNEVEN_LOOP_BLOCK):  # the lanes' walks differ in length
        for b0, b1 in checkpoint_launches(n_ck):
            rays += _sample_launch(A, proxy_for, cand, gids[b0:b1], g_start[grp[b0:b1]],
                                   g_start[grp[b0:b1] + 1], n_ck[b0:b1], out, S, key, thin)
    dr.sync_thread()
    A.stats.add(stage, rays, time.perf_counter() - t0)
    return rays


def checkpoint_launches(n_ck: np.ndarray) -> list[tuple[int, int]]:
    """Ranges of cone gather points of at most ``STREAM_LANES`` lanes and ``CHECKPOINT_BUDGET``
    checkpoints each (at least one gather point)."""
    off = np.concatenate([[0], np.cumsum(n_ck)])
    out, b0 = [], 0
    while b0 < len(n_ck):
        b1 = int(np.searchsorted(off, off[b0] + CHECKPOINT_BUDGET, side="right")) - 1
        b1 = min(len(n_ck), b0 + STREAM_LANES, max(b1, b0 + 1))
        out.append((b0, b1))
        b0 = b1
    return out


def _sample_launch(A: TransportMatrix, proxy_for: ProxyFor, cand: mi.UInt32, gids: np.ndarray,
                   first_np: np.ndarray, last_np: np.ndarray, n_ck: np.ndarray, out: mi.Spectrum, S: int,
                   salt: int, thin: int) -> int:
    """:func:`sample_cones` for one launch of gather points; returns the shadow rays traced."""
    i = mi.UInt32(gids.astype(np.uint32))
    first, last = mi.UInt32(first_np.astype(np.uint32)), mi.UInt32(last_np.astype(np.uint32))
    ck0 = np.concatenate([[0], np.cumsum(n_ck)[:-1]])
    ck_first = mi.UInt32(ck0.astype(np.uint32))
    ck_sum, ck_hits = dr.zeros(mi.Float64, int(n_ck.sum())), dr.zeros(mi.UInt32, int(n_ck.sum()))
    total, count = cone_totals(proxy_for(i), cand, first, last, ck_first, ck_sum, ck_hits, thin)
    dr.eval(total, count, ck_sum, ck_hits)
    count_np = np.asarray(count).astype(np.int64)
    draws = np.where(count_np <= S, count_np, S)
    if draws.sum() == 0:
        return 0
    lane = np.repeat(np.arange(len(gids)), draws)
    t_np = np.arange(len(lane)) - np.repeat(np.cumsum(draws) - draws, draws)
    g = mi.UInt32(lane.astype(np.uint32))
    t = mi.UInt32(t_np.astype(np.uint32))
    ii = dr.gather(mi.UInt32, i, g)
    exact = dr.gather(mi.UInt32, count, g) <= S
    scale = dr.gather(mi.Float64, total, g) * (1.0 / S)
    ck_count = mi.UInt32(n_ck.astype(np.uint32))
    f_g, l_g, c0_g, cn_g = (dr.gather(mi.UInt32, v, g) for v in (first, last, ck_first, ck_count))
    j, weight = cone_draws(proxy_for(ii), cand, f_g, l_g, ii, t, exact, scale, c0_g, cn_g, ck_sum, ck_hits,
                           salt, thin)
    dr.eval(j, weight)
    value = A.element(ii, j, weight > 0.0) * weight
    add_rows(out, dr.select(dr.isfinite(value), value, 0.0), ii)
    return len(lane)
