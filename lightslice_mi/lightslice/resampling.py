"""Stage 5b: glossy gather points choose their representative inside each cluster by their own lobe.

The paper's reconstruction (stage 5) shares each cluster's representative j ~ p(j | C_k) between all
gather points of a slice: the estimate of the cluster's part of row x is A(x, j) / p(j | C_k). Where
x's BSDF is glossy, A(x, :) inside C_k is dominated by the few VPLs in x's own lobe, which another
gather point's representative rarely hits (paper, section 5). A glossy gather point instead resamples
(resampled importance sampling: Talbot et al. 2005; the selection step of ReSTIR, Bitterli et al.
2020): for each cluster C_k it takes M candidates j_1..j_M ~ p(j | C_k) (drawn per slice by stage 5
for this purpose), weighs each by its unshadowed contribution

    w_c = Â(x, j_c) / p(j_c | C_k),    Â(x, j) = luminance(A(x, j) without V(x, j)),

picks one, y, with probability w_y / sum_c w_c, and traces one shadow ray for it:

    <sum_{j in C_k} A(x, j)> = A(x, y) / Â(x, y) * (1 / M) sum_c w_c.

The estimate is unbiased wherever p > 0 (Â > 0 wherever A > 0, since A = Â-colour x V), costs M
element evaluations without a ray and one ray, and with M = 1 it is exactly the shared estimator
A(x, j_1) / p(j_1 | C_k). K independent selections (disjoint candidates) are averaged: K rays per
cluster, the variance of the shared one divided by about K (``glossy_samples``).

**Defensive candidates.** The candidates share a slice: a candidate j with a small p(j | C_k)
(its column is faint in the slice's rows of R) but inside the sharp lobes of many of the slice's
glossy gather points gets a weight w = Â / p far above the others in all of them, a patch of the
image that one draw makes too bright (and, where it is not drawn, too dark). With
``Resampling.defensive`` = b > 0 the candidates are drawn apart from the shared representatives,
from the mixture p'(j | C_k) = (1 - b) p(j | C_k) + b I_j / sum_{p in C_k} I_p with the VPLs' power
I (:class:`~lightslice_mi.lightslice.representatives.DefensiveDraws`; defensive importance
sampling, Hesterberg 1995): a weight is then at most Â(x, j) sum_C I / (b I_j), what the cluster's
whole power would give x from where j is. The estimate stays unbiased (each candidate's weight is
the inverse of its own probability), and a column that no row of the slice sees can still be drawn.
A compact cluster's one candidate (below) stays the shared representative.

The selection is streamed (a reservoir of one): candidate c replaces the kept one with probability
w_c / (w_1 + ... + w_c), with a uniform keyed by (seed, gather point, cluster, selection, candidate)
from the stream ``GLOSSY_RESAMPLING``, so the choice does not depend on lane order or threads.

**Compact clusters take one candidate.** Resampling helps where x's BSDF varies across C_k as seen
from x. Most clusters are small seen from x: their VPLs span an angle rho_k much smaller than the
scale on which f_x varies there, which is the lobe's width theta_x inside the lobe and the angle
theta_k between C_k and the lobe's axis outside it (a lobe's tail falls as a power of that angle).
Where rho_k < ``glossy_compact`` x max(theta_x, theta_k), f_x is nearly constant over C_k, the M weights
differ only by what the shared estimator already follows, and the gather point takes M = 1: the
shared estimator with its own representative, one element instead of M. rho_k and the direction of
C_k come from ``Resampling.scouts`` extra representatives of each cluster, drawn like the others but
never used as candidates (:func:`cluster_spread`), and theta_x from a probe of the BSDF on rings
about the mirror direction (:func:`lobe_widths`). The choice of M depends only on the scouts and the
probe, which are independent of the candidates, and both M = 1 and M > 1 are unbiased given it: so
the estimate stays unbiased whatever the rule decides.

With one selection (K = 1) a compact cluster's one candidate is the shared representative, so its
estimate is the shared one, A(x, j) / p(j | C_k): those pairs are left to stage 5's reconstruction
(:func:`~lightslice_mi.lightslice.pipeline.reconstruction_pairs`), which gathers x's side of A once
for all its clusters, and this stage evaluates only the clusters that take M candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.color import luminance
from lightslice_mi.core.gather import GatherPoints
from lightslice_mi.core.kernel import EvalFn, Row, ShadowRay, TransportMatrix, coherent_order
from lightslice_mi.core.rng import Stream
from lightslice_mi.core.vpl import VPLKind
from lightslice_mi.lightslice.arrays import stream_key, uniform32
from lightslice_mi.lightslice.lobes import mirror, probe_lobe
from lightslice_mi.lightslice.representatives import DefensiveDraws

#: Scouts per cluster and slice whose spread decides where a glossy gather point resamples.
SCOUTS = 16
#: Default of ``glossy_compact``: a cluster is compact for x where its angular radius is below this
#: fraction of the scale on which x's BSDF varies there (module docstring). A lobe that falls as
#: theta^-4 (a GGX tail) then changes by at most ~2x across the cluster.
COMPACT = 0.1
#: Default of ``glossy_defensive``: the share b of every candidate's draw probability that follows
#: the VPLs' power instead of the representatives' distribution (module docstring).
DEFENSIVE = 0.5
#: Ring angles (radians from the mirror direction) at which :func:`lobe_widths` probes a lobe.
WIDTH_ANGLES = (0.03, 0.06, 0.1, 0.15, 0.22, 0.33, 0.5, 0.75)
#: Width of a lobe that never falls to half its peak within ``WIDTH_ANGLES``, or that has no peak
#: above twice its smooth level: such a BSDF varies on the scale of the hemisphere.
SMOOTH_WIDTH = 1.0


@dataclass(frozen=True)
class Resampling:
    """How glossy gather points use their clusters: ``K`` selections of ``M`` candidates each.

    K = M = 1 is the paper's shared representative; M = 1, K > 1 averages K shared representatives;
    M > 1 resamples. Stage 5 draws ``spp * K * M`` candidates per cluster (:attr:`draws`), from the
    defensive mixture with share ``defensive`` after the ``spp`` shared representatives (0: the
    first candidates are the shared representatives), and :attr:`scouts` more where clusters more
    compact than ``compact`` take one candidate (0: every cluster takes M).
    """

    K: int = 1
    M: int = 1
    compact: float = 0.0
    defensive: float = 0.0

    @property
    def draws(self) -> int:
        """Representatives per cluster and sample: the candidates of all K selections."""
        return self.K * self.M

    @property
    def active(self) -> bool:
        """Whether glossy gather points leave the shared reconstruction for :func:`resample`."""
        return self.draws > 1

    @property
    def scouts(self) -> int:
        """Scouts per cluster and slice (:func:`cluster_spread`): only where compact clusters exist."""
        return SCOUTS if self.compact > 0 and self.M > 1 else 0

    def first_candidate(self, spp: int) -> int:
        """Slot of the first candidate in a cluster's slots: after the ``spp`` shared representatives
        where the candidates come from the defensive mixture, else the shared ones are candidates."""
        return spp if self.defensive > 0 and self.active else 0

    def slots(self, spp: int) -> int:
        """Representatives stage 5 draws per cluster and slice: the shared ones (when the candidates
        are drawn apart), the candidates, then the scouts."""
        return self.first_candidate(spp) + spp * self.draws + self.scouts

    def defensive_draws(self, A: TransportMatrix) -> DefensiveDraws | None:
        """The candidates' slots drawn from the defensive mixture with the power of A's VPLs, or None."""
        lo = self.first_candidate(A.gp.spp)
        return DefensiveDraws(vpl_power(A), self.defensive, lo, lo + A.gp.spp * self.draws) if lo else None


@dataclass(frozen=True)
class ClusterSpread:
    """Per (slice, cluster) slot sl c_max + k, from its scouts: ``mode`` 1 where they are all
    positional VPLs (``center`` their mean position, ``radius`` their RMS distance to it), 2 where
    they are all directional (``center`` their mean direction, ``radius`` their RMS angle to it),
    0 otherwise (mixed, or no scout: the cluster always takes M); and per gather point its lobe
    width theta_x (:func:`lobe_widths`) and its mirror direction r_x in world space
    (:func:`lobe_widths`), zero outside the glossy gather points."""

    mode: mi.UInt32
    center: mi.Vector3f
    radius: mi.Float
    width: mi.Float
    axis: mi.Vector3f


def cluster_spreads(A: TransportMatrix, gids: np.ndarray, rep_col: mi.UInt32, rep_w: mi.Float,
                    c_max: int, spp: int, res: Resampling) -> ClusterSpread | None:
    """The :class:`ClusterSpread` of the glossy gather points ``gids``, or None where ``res`` has
    no scouts (every cluster takes M)."""
    if not res.scouts or len(gids) == 0:
        return None
    S, first = res.slots(spp), res.first_candidate(spp) + spp * res.draws
    mode, center, radius = cluster_spread(A, rep_col, rep_w, c_max, S, first)
    width, axis = lobe_widths(A.gp, gids, axes=True)
    return ClusterSpread(mode, center, radius, width, axis)


def shares_compact(res: Resampling, spread: ClusterSpread | None) -> bool:
    """Whether the compact clusters' pairs go to stage 5's shared reconstruction (module
    docstring): with one selection, where a rule decides which clusters are compact."""
    return spread is not None and res.K == 1


def cluster_spread(A: TransportMatrix, rep_col: mi.UInt32, rep_w: mi.Float, c_max: int, S: int,
                   first: int) -> tuple[mi.UInt32, mi.Vector3f, mi.Float]:
    """(mode, center, radius) of :class:`ClusterSpread` from the scouts, slots ``first`` .. S - 1
    of every cluster's S representatives."""
    col = np.asarray(rep_col).reshape(-1, S)[:, first:]
    ok = np.asarray(rep_w).reshape(-1, S)[:, first:] > 0
    vp = A.vpls
    kind = np.asarray(vp.kind)[col]
    p = np.stack([np.asarray(c)[col] for c in (vp.p.x, vp.p.y, vp.p.z)], -1)
    d = np.stack([np.asarray(c)[col] for c in (vp.n.x, vp.n.y, vp.n.z)], -1)
    is_dir = kind == VPLKind.DIRECTIONAL
    n_dir, n_pos = (ok & is_dir).sum(1), (ok & ~is_dir).sum(1)
    mode = np.where((n_pos > 0) & (n_dir == 0), 1, np.where((n_dir > 0) & (n_pos == 0), 2, 0))
    cnt = np.maximum(ok.sum(1), 1)[:, None]
    okf = ok[..., None]
    mu = (p * okf).sum(1) / cnt
    rad_p = np.sqrt((((p - mu[:, None]) ** 2).sum(-1) * ok).sum(1) / cnt[:, 0])
    md = (d * okf).sum(1)
    md /= np.maximum(np.linalg.norm(md, axis=-1, keepdims=True), 1e-12)
    ang = np.arccos(np.clip((d * md[:, None]).sum(-1), -1.0, 1.0))
    rad_d = np.sqrt(((ang**2) * ok).sum(1) / cnt[:, 0])
    center = np.where((mode == 2)[:, None], md, mu).astype(np.float32)
    radius = np.where(mode == 2, rad_d, rad_p).astype(np.float32)
    return (mi.UInt32(mode.astype(np.uint32)), mi.Vector3f(*(center[:, c] for c in range(3))),
            mi.Float(radius))


def vpl_power(A: TransportMatrix) -> mi.Float:
    """I_j, the luminance of every VPL's intensity: the defensive part of the candidates' draws."""
    power = luminance(A.vpls.intensity)
    dr.eval(power)
    return power


def lobe_widths(gp: GatherPoints, gids: np.ndarray, axes: bool = False):
    """theta_x per gather point (0 outside ``gids``): the first of ``WIDTH_ANGLES`` at which the BSDF
    on a ring about the mirror direction has fallen to half way between its peak there and its smooth
    level, ``SMOOTH_WIDTH`` where it never does or has no peak above twice that level. With ``axes``
    also r_x in world space (zero outside ``gids``)."""
    out, axis = dr.zeros(mi.Float, gp.m), dr.zeros(mi.Vector3f, gp.m)
    if len(gids):
        idx = mi.UInt32(gids.astype(np.uint32))
        rings, peak, smooth = probe_lobe(gp.si, gp.bsdf, True, mi.BSDFContext(), WIDTH_ANGLES, idx)
        half = smooth + 0.5 * (peak - smooth)
        width = mi.Float(SMOOTH_WIDTH)
        found = ~(peak > 2.0 * smooth)
        for a, ring_peak in zip(WIDTH_ANGLES, rings, strict=True):
            fall = ~found & (ring_peak <= half)
            width = dr.select(fall, a, width)
            found |= fall
        dr.scatter(out, width, idx)
        if axes:
            si = dr.gather(mi.SurfaceInteraction3f, gp.si, idx)
            dr.scatter(axis, si.to_world(mirror(si)), idx)
    dr.eval(out, axis)
    return (out, axis) if axes else out


def candidates_for(spread: ClusterSpread, x: mi.Point3f, i: mi.UInt32, cid: mi.UInt32, M: int,
                   compact: float, active: mi.Bool,
                   lobe: tuple[mi.Float, mi.Vector3f] | None = None) -> mi.UInt32:
    """M for gather points ``i`` at ``x`` in clusters ``cid``: 1 where the cluster is more compact
    than ``compact`` seen from x (module docstring), else M. ``lobe``: the gather points'
    :func:`gp_lobe`, where the caller has gathered it already."""
    mode = dr.gather(mi.UInt32, spread.mode, cid, active)
    center = dr.gather(mi.Vector3f, spread.center, cid, active)
    radius = dr.gather(mi.Float, spread.radius, cid, active)
    width, axis = gp_lobe(spread, i, active) if lobe is None else lobe
    dv = center - mi.Vector3f(x)
    dist = dr.norm(dv)
    positional = mode == 1
    direction = dr.select(positional, dv * dr.rcp(dr.maximum(dist, 1e-30)), center)
    rho = dr.select(positional, dr.atan2(radius, dist), radius)
    theta = dr.safe_acos(dr.dot(direction, axis))
    small = active & (mode != 0) & (rho < dr.opaque(mi.Float, compact) * dr.maximum(width, theta))
    return dr.select(small, mi.UInt32(1), mi.UInt32(M))


def gp_lobe(spread: ClusterSpread, i: mi.UInt32, active: mi.Bool | bool = True
            ) -> tuple[mi.Float, mi.Vector3f]:
    """Gather points i's lobe width theta_x and mirror direction r_x, as :func:`candidates_for` uses them."""
    return dr.gather(mi.Float, spread.width, i, active), dr.gather(mi.Vector3f, spread.axis, i, active)


def candidate_slot(base: mi.UInt32, spp: int, M: int, q: mi.UInt32, c) -> mi.UInt32:
    """Slot of candidate c of selection q for a gather point of sample t: ``base`` = the cluster's
    first slot + t. The spp * K * M draws of a cluster are laid out sample-fastest, so sample t's
    candidates are t + spp (q M + c): its own, independent of the other samples'."""
    return base + dr.opaque(mi.UInt32, spp) * (q * dr.opaque(mi.UInt32, M) + c)


def select(A: TransportMatrix, row: Row, slot0: mi.UInt32, spp: int, M: int, q: mi.UInt32,
           rep_col: mi.UInt32, rep_w: mi.Float, key: mi.UInt64, salt: int,
           active: mi.Bool, m_lane: mi.UInt32 | None = None,
           near=None) -> tuple[mi.UInt32, mi.Spectrum, ShadowRay]:
    """One resampled choice of the gather points of ``row`` among M candidates (module docstring),
    or among the first ``m_lane`` <= M of them per lane. A candidate in the gather point's near field
    (``near``: :class:`~lightslice_mi.lightslice.near_field.NearField`) gets no weight: the estimate
    is then of the cluster's sum without those pairs.

    Returns (y, value, ray): the cluster's estimate is ``value`` where ``ray`` is unoccluded; the
    gather point's side of A is gathered once, and the chosen element is not evaluated again.
    """
    width = dr.width(slot0)

    def body(c, wsum, y, f_y, v_y, p_y, w_y, dir_y, act_y):
        slot = candidate_slot(slot0, spp, M, q, c)
        j = dr.gather(mi.UInt32, rep_col, slot, active)
        inv_p = dr.gather(mi.Float, rep_w, slot, active)
        ok = active & (inv_p > 0)
        value, ray = A.element_at(row, j, ok, visibility=False)
        f = luminance(value)
        if near is not None:  # on the element's own gathers of the VPL
            f = dr.select(near.holds_at(row.it.p, ray.p, ray.is_dir), 0.0, f)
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
    count = M if m_lane is None else m_lane
    if M == 1:
        state = body(*state)
    else:
        state = dr.while_loop(state, lambda c, *_: c < count, body)
    _, wsum, y, f_y, v_y, p_y, w_y, dir_y, act_y = state
    act_y &= active & (wsum > 0) & (f_y > 0)
    value = v_y * dr.select(act_y, wsum / (mi.Float(count) * dr.maximum(f_y, 1e-30)), 0.0)
    return y, value, ShadowRay(p_y, w_y, dir_y, act_y)


def lane_candidates(A: TransportMatrix, slice_id: mi.UInt32, c_max: int, res: Resampling,
                    invalid_slice: int, spread: ClusterSpread | None):
    """The map (gather point i, lane) -> (cluster k, selection q, slice, mask, M of the lane or None)
    of :func:`resample_eval`: lane = k K + q; M is :func:`candidates_for`'s where ``spread``."""
    K = res.K

    def lanes(i: mi.UInt32, lane: mi.UInt32):
        kk = lane // dr.opaque(mi.UInt32, K)
        q = lane - kk * dr.opaque(mi.UInt32, K)
        sl = dr.gather(mi.UInt32, slice_id, i)
        ok = sl != invalid_slice
        m_lane = None
        if spread is not None:
            x = dr.gather(mi.Point3f, A.gp.si.p, i, ok)
            cid = sl * dr.opaque(mi.UInt32, c_max) + kk
            m_lane = candidates_for(spread, x, i, cid, res.M, res.compact, ok)
        return kk, q, sl, ok, m_lane

    return lanes


def resample_eval(A: TransportMatrix, slice_id: mi.UInt32, rep_col: mi.UInt32, rep_w: mi.Float,
                  c_max: int, spp: int, res: Resampling, seed: int, invalid_slice: int,
                  exclude=None, spread: ClusterSpread | None = None, near=None,
                  kept: bool = False) -> EvalFn:
    """The (gather point, lane) -> (estimate, mask) map of :func:`resample`: lane = k K + q for
    cluster k and selection q; the estimate includes the 1 / K of the average. With ``spread``,
    compact clusters take one candidate (:func:`candidates_for`), or none where their pairs are
    the shared reconstruction's (:func:`shares_compact`); ``kept`` says the lanes are already
    those that remain (every one of M candidates, the rule not evaluated again); with ``near``
    (:class:`~lightslice_mi.lightslice.near_field.NearField`) the candidates in a gather point's near
    field get no weight."""
    K, M, S, first = res.K, res.M, res.slots(spp), res.first_candidate(spp)
    salt = stream_key(seed, Stream.GLOSSY_RESAMPLING)
    shared_elsewhere = shares_compact(res, spread) and not kept
    lanes = lane_candidates(A, slice_id, c_max, res, invalid_slice, None if kept else spread)

    def evaluate(i: mi.UInt32, lane: mi.UInt32):
        kk, q, sl, ok, m_lane = lanes(i, lane)
        t = i % dr.opaque(mi.UInt32, spp)
        slot0 = (sl * dr.opaque(mi.UInt32, c_max) + kk) * dr.opaque(mi.UInt32, S) + t
        # key: gather point (< 2^32) | cluster lane (< 2^24) | candidate (< 2^8)
        key = (mi.UInt64(i) << 32) | (mi.UInt64(lane) << 8)
        if shared_elsewhere:
            ok &= m_lane > 1
        row = A.row(i, ok)
        if first:
            # a compact cluster's one candidate is the shared representative (drawn by p, which
            # follows what the slice's rows see), the others' come from the defensive mixture
            shared = mi.Bool(False) if m_lane is None else m_lane == 1
            slot0 += dr.select(shared, 0, dr.opaque(mi.UInt32, first))
        y, value, ray = select(A, row, slot0, spp, M, q, rep_col, rep_w, key, salt, row.active, m_lane, near)
        if exclude is not None:
            # a pair summed elsewhere (a VPL's lobe cone): the estimate is of A without it, still
            # unbiased (the candidates' weights only need to cover it)
            ray = ray._replace(active=ray.active & ~exclude(i, y, ray.active))
        v = A.visibility(row, ray)
        return dr.select(dr.any(v > 0.0), value * (1.0 / K) * v, 0.0), ray.active

    return evaluate


def resample(A: TransportMatrix, gids: np.ndarray, slice_id: mi.UInt32, rep_col: mi.UInt32,
             rep_w: mi.Float, c_max: int, spp: int, res: Resampling, seed: int, out: mi.Spectrum,
             invalid_slice: int, stage: str = "glossy_resampling", exclude=None, near=None,
             spread: ClusterSpread | None = None) -> int:
    """Add every cluster's resampled estimate (K selections of M candidates) to the gather points
    ``gids``; returns the shadow rays traced. Rows are ordered by (slice, sample), as in stage 5:
    neighbouring lanes share their candidates. ``spread`` is :func:`cluster_spreads`' (computed
    here if None); where :func:`shares_compact`, the
    compact clusters' pairs are left out, being stage 5's, and the lanes that remain are compacted
    before the M-candidate kernel runs on them
    (:meth:`~lightslice_mi.core.kernel.TransportMatrix.accumulate_kept`)."""
    if len(gids) == 0 or c_max == 0:
        return 0
    sl_np = np.asarray(slice_id)
    order = coherent_order(spp, sl_np[gids], None)
    order = dr.gather(mi.UInt32, mi.UInt32(gids.astype(np.uint32)), order)
    if spread is None:
        spread = cluster_spreads(A, gids, rep_col, rep_w, c_max, spp, res)
    compacted = shares_compact(res, spread)
    evaluate = resample_eval(A, slice_id, rep_col, rep_w, c_max, spp, res, seed, invalid_slice, exclude,
                             spread, near, kept=compacted)
    before = A.stats.by_stage.get(stage, (0, 0.0))[0]
    if compacted:
        # most lanes are compact clusters, left to stage 5: a SIMD packet of the M-candidate loop
        # runs as long as any of its lanes, so those lanes are dropped before it, not masked in it
        lanes = lane_candidates(A, slice_id, c_max, res, invalid_slice, spread)

        def keep(i: mi.UInt32, lane: mi.UInt32) -> mi.Bool:
            _, _, _, ok, m_lane = lanes(i, lane)
            return ok & (m_lane > 1)

        A.accumulate_kept(c_max * res.K, order, evaluate, keep, stage, out)
    else:
        A.accumulate(c_max * res.K, None, stage=stage, out=out, order=order, evaluate=evaluate)
    return A.stats.by_stage[stage][0] - before
