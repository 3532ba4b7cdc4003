"""Stage 4b: near-specular lobes of gather points, summed apart from the slices' estimate.

LightSlice shares each cluster's representatives between all gather points of a slice, which works
when a slice's rows are alike (paper, section 5: it is a limitation on glossy materials). Near a
near-specular gather point i (e.g. a polished floor, roughness 0.01) the row A(i, :) is a smooth part
plus a narrow peak: the VPLs inside its reflection lobe, a different few hundred for every pixel. No
slice-wide representative can follow that peak, so the row sum is split along a cone K_i about the
mirror direction r_i:

    I(i) = sum_{j in K_i} A(i, j)  +  sum_{j not in K_i} A(i, j)

The first sum is evaluated exactly (one shadow ray per VPL in the cone) or from draws among the
cone's pairs (:mod:`~lightslice_mi.lightslice.cone_sampling`, the default); the second is LightSlice's
estimate of the masked matrix A(i, j) [j not in K_i], whose rows are smooth again: the reduced matrix R
is masked the same way (so the peaks of the sampled rows no longer steer clustering and the local
norms), and a representative inside K_i contributes nothing. Both parts are unbiased, so the sum is.

1. :func:`lobe_cones` probes every non-Lambertian gather point's BSDF (Mitsuba BSDFs are black
   boxes) at the mirror direction, at the normal and on rings of angles ``LOBE_ANGLES`` around r_i.
   A cone is kept where the peak exceeds the smooth level by ``PEAK_GAIN`` and the excess falls to
   ``LOBE_TAIL`` x the smooth level within the largest ring angle; its half-angle is the first ring
   where it has.
   Wider lobes (roughness ~0.1 and up) cover too many VPLs to sum and are left to the clusters.
2. :func:`cone_candidates` bounds, per slice, the cones of its gather points (apex sphere, axis cone,
   widest half-angle) and keeps the VPLs that may fall in one of them: O(r n) cheap tests.
   :func:`cone_groups` and :func:`group_candidates` repeat the bound for runs of ``CONE_GROUP``
   nearby cone gather points of a slice against the slice's candidates: a slice's cones point in
   many directions, a run's are alike, so its list is much shorter.
3. :func:`cone_pairs` tests each cone gather point against its group's candidates and compresses the
   hits into (gather point, VPL) pairs; :func:`cone_sums` evaluates them, :func:`mask_rows` zeroes
   them in R.
4. The transposed peak: a VPL on a polished surface emits into a narrow lobe, and the gather points
   inside it (a wall or riser facing the floor's reflection) see a spike the slice's other rows do not.
   :func:`vpl_lobe_cones` runs the same probe on INDIRECT VPLs (importance mode),
   :func:`vpl_cone_candidates` keeps per slice the VPLs whose cone can reach the slice's bounding
   sphere, and the pairs (i, j) with i in VPL j's cone are summed (exactly, or from draws per gather
   point: :func:`~lightslice_mi.lightslice.cone_sampling.vpl_proxy`) and masked like K_i (a pair in
   both cones is counted once, with the gather point's cone).
5. :func:`glossy_without_cone`: the glossy gather points left without a cone, which choose their
   representatives by their own lobe (:mod:`lightslice_mi.lightslice.resampling`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.backend.jit import UNEVEN_LOOP_BLOCK, llvm_block_size
from lightslice_mi.core.color import luminance
from lightslice_mi.core.gather import GatherPoints
from lightslice_mi.core.kernel import TransportMatrix, add_rows
from lightslice_mi.core.probes import probe_lanes, probe_launches, probe_rows
from lightslice_mi.core.rng import Stream, numpy_rng, pair_uniform
from lightslice_mi.core.vpl import VPLKind
from lightslice_mi.lightslice.arrays import count_into, stream_key, uniform32

#: Ring angles (radians from the mirror direction) at which a lobe's width is probed.
LOBE_ANGLES = (0.02, 0.04, 0.06, 0.09, 0.13)
#: A lobe is "near-specular" if its peak exceeds the smooth level by this factor.
PEAK_GAIN = 4.0
#: The cone ends at the first ring where the lobe's excess is at most this many times the smooth level
#: (docs/design.md, "Cone tail").
LOBE_TAIL = 8.0
#: Angle of the probes that measure the smooth level (with the normal).
SMOOTH_ANGLE = 0.6
#: cos of "no cone" (above any dot product).
NO_CONE = 2.0
#: The inner part of a lobe cone, summed exactly when its outer ring is thinned (``ring`` < 1 in
#: :func:`cone_sums`): the VPLs within this fraction of the cone's half-angle.
RING_INNER = 0.5
#: Lanes per chunk of gather point x candidate tests.
CHUNK = 1 << 22
#: Most tests in one group of :func:`cone_pairs` (lane offsets stay below 2^32).
GROUP_TESTS = 1 << 31
#: Gather points per group of the cone sums' second candidate filter (docs/design.md, "Cone groups").
CONE_GROUP = 16
#: Groups per super-group, whose lists filter the slice's for its groups (docs/design.md, "Cone groups").
SUPER_GROUP = 4
#: Group x slice-candidate tests per batch of :func:`grouped_cone_sums` (its lists: <= 4 bytes each).
GROUP_LIST_TESTS = 1 << 27
#: Default of the ``lightslice`` plugin's ``lobe_thin``: the sampled cone sums keep 1 in q of a
#: group's candidates outside the inner ``RING_INNER`` of its cones' angle (:func:`group_candidates`).
LOBE_THIN = 4
#: Flag of a thinned candidate (weight q) in a group's list; VPL indices stay below it.
THIN_BIT = 1 << 31


@dataclass
class LobeCones:
    """Per gather point: the cone K_i of its near-specular lobe (``cos`` = NO_CONE where there is none).

    Attributes:
        axis: world-space mirror direction r_i.
        cos: cos of the cone's half-angle.
        count: number of gather points with a cone.
    """

    axis: mi.Vector3f
    cos: mi.Float
    count: int
    #: the lobe's radial profile: its excess over ``smooth`` at the mirror direction and at each of
    #: ``LOBE_ANGLES`` (the largest of the ring's four probes), for sampling the cone
    #: (:mod:`~lightslice_mi.lightslice.cone_sampling`)
    profile: tuple[mi.Float, ...] = ()
    smooth: mi.Float | None = None


def lobe_cones(gp: GatherPoints) -> LobeCones:
    """Probe each gather point's BSDF for a near-specular lobe around its mirror direction."""
    axis, cos_c, profile, smooth = _probe(gp.si, gp.bsdf, gp.valid & ~gp.lambert, mi.BSDFContext())
    return LobeCones(axis=axis, cos=cos_c, count=int(dr.count(cos_c < 1.5)[0]), profile=profile,
                     smooth=smooth)


def vpl_lobe_cones(A: TransportMatrix) -> LobeCones:
    """The same probe for INDIRECT VPLs (importance mode): the cone of a glossy VPL's emission lobe."""
    vp = A.vpls
    active = (vp.kind == VPLKind.INDIRECT) & ~vp.lambert
    axis, cos_c, profile, smooth = _probe(vp.si, vp.bsdf, active, mi.BSDFContext(mi.TransportMode.Importance))
    return LobeCones(axis=axis, cos=cos_c, count=int(dr.count(cos_c < 1.5)[0]), profile=profile,
                     smooth=smooth)


def mirror(si: mi.SurfaceInteraction3f) -> mi.Vector3f:
    """The mirror direction r_i of w_i about the shading normal, in the local frame."""
    return mi.Vector3f(-si.wi.x, -si.wi.y, si.wi.z)


#: Directions of :func:`probe_lobe`'s lanes: the mirror direction, the normal, and on a ring.
MIRROR_DIR, NORMAL_DIR, RING_DIR = 0, 1, 2


def probe_lobe(si: mi.SurfaceInteraction3f, bsdf: mi.BSDFPtr, active: mi.Bool | bool,
               ctx: mi.BSDFContext, angles: tuple[float, ...],
               idx: mi.UInt32 | None = None) -> tuple[list[mi.Float], mi.Float, mi.Float]:
    """The probe both cones and lobe widths start from: ``(rings, peak, smooth)``, evaluated, for the
    points ``idx`` of ``si`` / ``bsdf`` / ``active`` (all where None). With f(d) the luminance of
    the BSDF towards local direction d, ``rings[k]`` is the largest f on four directions at angle
    ``angles[k]`` from the mirror direction r_i (the first pair along the horizontal tangent t1, so
    that they stay above the surface), ``peak`` is f(r_i) and ``smooth`` the smooth (diffuse)
    level: the least of f at the normal and at ``SMOOTH_ANGLE`` from r_i along t1.

    Every (point, direction) pair is a lane of one BSDF call (:mod:`lightslice_mi.core.probes`)."""
    rows = [(MIRROR_DIR, 0, 1.0, 0.0), (NORMAL_DIR, 0, 1.0, 0.0)]
    for a in (SMOOTH_ANGLE, *angles):
        ca, sa = np.cos(a), np.sin(a)
        rows += [(RING_DIR, t, ca, sg * sa) for t in (0, 1) for sg in (1.0, -1.0)]
    rows = rows[:4] + rows[6:]  # of the smooth ring, the pair along t1
    P = len(rows)
    table = np.array(rows, dtype=np.float64)
    fam_t, tan_t = mi.UInt32(table[:, 0].astype(np.uint32)), mi.UInt32(table[:, 1].astype(np.uint32))
    ca_t, sa_t = mi.Float(table[:, 2].astype(np.float32)), mi.Float(table[:, 3].astype(np.float32))
    n = dr.width(bsdf) if idx is None else dr.width(idx)
    out = [dr.zeros(mi.Float, n) for _ in range(len(angles) + 2)]
    for c0, w in probe_launches(n, P):
        k, j = probe_lanes(P, w)
        item = j + dr.opaque(mi.UInt32, c0)
        src = item if idx is None else dr.gather(mi.UInt32, idx, item)
        si_l = dr.gather(mi.SurfaceInteraction3f, si, src)
        bsdf_l = dr.gather(mi.BSDFPtr, bsdf, src)
        act = dr.gather(mi.Bool, active, src) if isinstance(active, mi.Bool) else mi.Bool(active)
        fam = dr.gather(mi.UInt32, fam_t, k)
        r = mirror(si_l)
        up = mi.Vector3f(0.0, 0.0, 1.0)
        c = dr.cross(r, up)
        t1 = dr.select(dr.squared_norm(c) > 1e-8, dr.normalize(c), mi.Vector3f(1.0, 0.0, 0.0))
        t2 = dr.normalize(dr.cross(r, t1))
        t = dr.select(dr.gather(mi.UInt32, tan_t, k) == 1, t2, t1)
        ring = r * dr.gather(mi.Float, ca_t, k) + t * dr.gather(mi.Float, sa_t, k)
        d = dr.select(fam == MIRROR_DIR, r, dr.select(fam == NORMAL_DIR, up, ring))
        f = luminance(bsdf_l.eval(ctx, si_l, d, act))
        dr.eval(f)

        at = probe_rows(mi.Float, f, P, w)
        peak, f_up, s1, s2 = at[:4]
        vals = [dr.minimum(f_up, dr.minimum(s1, s2)), peak]
        for q in range(len(angles)):
            p1, p2, p3, p4 = at[4 + 4 * q:8 + 4 * q]
            vals.append(dr.maximum(dr.maximum(p1, p2), dr.maximum(p3, p4)))
        dst = dr.arange(mi.UInt32, w) + dr.opaque(mi.UInt32, c0)
        for o, v in zip(out, vals, strict=True):
            dr.scatter(o, v, dst)
        dr.eval(out)
    return out[2:], out[1], out[0]


def _probe(si: mi.SurfaceInteraction3f, bsdf: mi.BSDFPtr, active: mi.Bool,
           ctx: mi.BSDFContext) -> tuple[mi.Vector3f, mi.Float, tuple[mi.Float, ...], mi.Float]:
    rings, peak, smooth = probe_lobe(si, bsdf, active, ctx, LOBE_ANGLES)
    excess = peak - smooth
    profile = [dr.maximum(excess, 0.0)]
    narrow = active & (excess > PEAK_GAIN * smooth) & (excess > 0.0)
    cos_c = mi.Float(NO_CONE)
    found = mi.Bool(False)
    for a, ring_peak in zip(LOBE_ANGLES, rings, strict=True):
        g = ring_peak - smooth
        profile.append(dr.maximum(g, 0.0))
        inside = narrow & ~found & (g <= dr.maximum(LOBE_TAIL * smooth, 1e-3 * excess))
        cos_c = dr.select(inside, float(np.cos(a)), cos_c)
        found |= inside
    axis = si.to_world(mirror(si))
    dr.eval(axis, cos_c, profile, smooth)
    return axis, cos_c, tuple(profile), smooth


def vpl_direction(x: mi.Point3f, p: mi.Point3f, nv: mi.Vector3f | None = None,
                  is_dir: mi.Bool | None = None) -> tuple[mi.Vector3f, mi.Float]:
    """The unit direction from x towards the VPL at p as in A's element (``nv`` where ``is_dir``: a
    directional VPL), and the squared distance. Every cone test and proxy takes it from here, so that
    they agree on which pairs a cone holds."""
    d = p - x
    dist2 = dr.squared_norm(d)
    w = d * dr.rsqrt(dr.maximum(dist2, 1e-30))
    return (w if is_dir is None else dr.select(is_dir, nv, w)), dist2


def inside_vpl_cone(u: mi.Vector3f, axis: mi.Vector3f, cos_c: mi.Float) -> mi.Bool:
    """Whether the offset u = x - y_j of a gather point from VPL j lies in its cone (axis, cos_c)."""
    return dr.dot(u, axis) >= cos_c * dr.norm(u)


def cone_cosine(A: TransportMatrix, cones: LobeCones, i: mi.UInt32, j: mi.UInt32,
                active: mi.Bool | bool = True) -> mi.Float:
    """cos of the angle between VPL j's direction from gather point i (as in A's element) and the
    axis of K_i."""
    vp = A.vpls
    x = dr.gather(mi.Point3f, A.gp.si.p, i, active)
    axis = dr.gather(mi.Vector3f, cones.axis, i, active)
    p = dr.gather(mi.Point3f, vp.p, j, active)
    nv = dr.gather(mi.Vector3f, vp.n, j, active)
    is_dir = dr.gather(mi.UInt32, vp.kind, j, active) == VPLKind.DIRECTIONAL
    return dr.dot(vpl_direction(x, p, nv, is_dir)[0], axis)


def in_cone(A: TransportMatrix, cones: LobeCones, i: mi.UInt32, j: mi.UInt32,
            active: mi.Bool | bool = True) -> mi.Bool:
    """Whether VPL j lies in K_i: its direction (as in A's element) within gather point i's cone."""
    cos_c = dr.gather(mi.Float, cones.cos, i, active)
    return mi.Bool(active) & (cone_cosine(A, cones, i, j, active) >= cos_c)


def in_vpl_cone(A: TransportMatrix, vc: LobeCones, i: mi.UInt32, j: mi.UInt32,
                active: mi.Bool | bool = True) -> mi.Bool:
    """Whether gather point i lies in the emission-lobe cone of VPL j."""
    x = dr.gather(mi.Point3f, A.gp.si.p, i, active)
    y = dr.gather(mi.Point3f, A.vpls.p, j, active)
    axis = dr.gather(mi.Vector3f, vc.axis, j, active)
    cos_c = dr.gather(mi.Float, vc.cos, j, active)
    return mi.Bool(active) & inside_vpl_cone(x - y, axis, cos_c)


def only_vpl_cone(A: TransportMatrix, vc: LobeCones, cones: LobeCones | None):
    """(i, j) -> whether gather point i lies in VPL j's cone and VPL j not in K_i: the pairs the VPL
    cones sum (a pair in both cones is the gather point's)."""

    def pred(i: mi.UInt32, j: mi.UInt32) -> mi.Bool:
        hit = in_vpl_cone(A, vc, i, j)
        return hit & ~in_cone(A, cones, i, j, hit) if cones is not None else hit

    return pred


def _spheres(x: np.ndarray, sid: np.ndarray, num_slices: int) -> tuple[np.ndarray, np.ndarray]:
    """Per slice, the centre (mean) and radius of the points ``x`` (k, 3) with slice ids ``sid``."""
    cnt = np.maximum(np.bincount(sid, minlength=num_slices), 1).astype(np.float64)
    centre = np.stack([np.bincount(sid, x[:, k], num_slices) for k in range(3)], 1) / cnt[:, None]
    rho = np.zeros(num_slices)
    np.maximum.at(rho, sid, np.linalg.norm(x - centre[sid], axis=1))
    return centre, rho


def _cone_bounds(A: TransportMatrix, cones: LobeCones, has: np.ndarray, gid: np.ndarray, count: int):
    """Per group of cone gather points (``gid`` of the gather points ``has``): the sphere (centre,
    rho) of their apexes, the cone (axis a, half-angle beta) of their axes, their widest half-angle."""
    x = np.asarray(A.gp.si.p, np.float64).T[has]
    ax = np.asarray(cones.axis, np.float64).T[has]
    th = np.arccos(np.clip(np.asarray(cones.cos, np.float64)[has], -1.0, 1.0))
    centre, rho = _spheres(x, gid, count)
    a = np.stack([np.bincount(gid, ax[:, k], count) for k in range(3)], 1)
    a /= np.maximum(np.linalg.norm(a, axis=1), 1e-12)[:, None]
    beta = np.zeros(count)
    np.maximum.at(beta, gid, np.arccos(np.clip(np.sum(ax * a[gid], 1), -1.0, 1.0)))
    theta = np.zeros(count)
    np.maximum.at(theta, gid, th)
    return centre, rho, a, beta, theta


def cone_groups(cones: LobeCones, slice_id: np.ndarray, num_slices: int,
                size: int = CONE_GROUP) -> tuple[np.ndarray, np.ndarray]:
    """Groups of at most ``size`` cone gather points of one slice, consecutive in index order (nearby
    pixels, so their cones are alike): ``(group_id, group_slice)``, group_id = group count for the
    gather points without a cone or slice."""
    return point_groups((np.asarray(cones.cos) < 1.5) & (slice_id < num_slices), slice_id, size)


def point_groups(has: np.ndarray, slice_id: np.ndarray,
                 size: int = CONE_GROUP) -> tuple[np.ndarray, np.ndarray]:
    """Groups of at most ``size`` of the gather points ``has`` of one slice, consecutive in index order:
    ``(group_id, group_slice)``, group_id = group count for the other gather points."""
    gids = np.nonzero(has)[0]
    sid = slice_id[gids].astype(np.int64)
    order = np.argsort(sid, kind="stable")
    sorted_sid = sid[order]
    g_sorted = runs(sorted_sid, size)
    count = int(g_sorted[-1]) + 1 if len(gids) else 0
    group_id = np.full(len(slice_id), count, np.int64)
    group_id[gids[order]] = g_sorted
    group_slice = np.zeros(count, np.int64)
    group_slice[g_sorted] = sorted_sid
    return group_id, group_slice


def runs(key: np.ndarray, size: int) -> np.ndarray:
    """Run ids of a sorted ``key``: a new run at every change of key and every ``size`` entries of
    one key."""
    if len(key) == 0:
        return np.zeros(0, np.int64)
    rank = np.arange(len(key)) - np.searchsorted(key, key, side="left")
    new = np.ones(len(key), bool)
    new[1:] = (key[1:] != key[:-1]) | (rank[1:] % size == 0)
    return np.cumsum(new) - 1


def super_groups(group_slice: np.ndarray, size: int = SUPER_GROUP) -> np.ndarray:
    """Per group of :func:`cone_groups` (ordered by slice), its super-group: runs of at most ``size``
    consecutive groups of one slice."""
    return runs(group_slice, size)


@dataclass(frozen=True)
class Thinning:
    """The sampled cone sums' thinning of a batch of groups (:func:`group_candidates`): keep 1 in
    ``q`` candidates outside the inner cones, by a coin keyed (the group's ``lead``, VPL) with
    ``salt``. ``lead``: per group of the batch, its first gather point, so that a group draws the
    same coins however the frame's slices are split into tasks."""

    q: int
    salt: int
    lead: np.ndarray


def group_candidates(A: TransportMatrix, bounds: tuple, group_slice: np.ndarray, start: np.ndarray,
                     cand: np.ndarray, thin: Thinning | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per group of :func:`cone_groups` (``bounds``: its :func:`_cone_bounds`, ``group_slice``: its
    slice), the slice's candidates (``start``, ``cand``: :func:`cone_candidates`) that can lie in one
    of the group's cones, by the same bound on the group's cones: a second, tighter filter, so that
    each gather point is tested against fewer VPLs. Returns a CSR like :func:`cone_candidates`'s.

    With ``thin``, a candidate outside the same bound on the inner cones (half-angle ``RING_INNER``
    x the widest) is kept only with probability 1 / q, flagged by ``THIN_BIT``: it then stands for q
    (unbiased: every pair of a cone is in the list with a known probability). Seen from a gather
    point, a narrow lobe's value falls steeply outside its core, while the VPLs there are the most
    numerous: most of the list, little of the cone's sum."""
    count = len(group_slice)
    if count == 0 or len(cand) == 0:
        return np.zeros(count + 1, np.int64), np.zeros(0, np.uint32)
    centre, rho, a, beta, theta = bounds
    c_d = mi.Point3f(*(centre[:, k].astype(np.float32) for k in range(3)))
    a_d = mi.Vector3f(*(a[:, k].astype(np.float32) for k in range(3)))
    # float32 rounding: a margin on every bound keeps the filter a superset of the exact test
    rho_d = mi.Float((rho * (1 + 1e-5) + 1e-6).astype(np.float32))

    def limits(lim: np.ndarray) -> tuple[mi.Float, mi.Float, mi.Bool]:
        return (mi.Float(np.cos(lim).astype(np.float32)), mi.Float(np.sin(lim).astype(np.float32)),
                mi.Bool(lim >= np.pi))

    outer = limits(beta + theta + 1e-3)
    inner = limits(beta + RING_INNER * theta + 1e-3) if thin is not None else None
    lead_d = mi.UInt32(thin.lead.astype(np.uint32)) if thin is not None else None
    vp = A.vpls

    def bound(g: mi.UInt32, lims: tuple) -> tuple[mi.Float, mi.Float, mi.Bool]:
        return tuple(dr.gather(type(v), v, g) for v in lims)

    def within(lims: tuple, d, ax, dist2, s_sp, close) -> mi.Bool:
        # angle(d, a) <= lim + asin(rho / |d|), compared as cosines: cos(lim + spread) by the sum rule
        cl, sl, wide = lims
        c_sp = dr.sqrt(1.0 - s_sp)  # cos of the spread; s_sp is its sin squared
        inside = dr.dot(d, ax) >= (cl * c_sp - sl * dr.sqrt(s_sp)) * dr.sqrt(dist2)
        return inside | wide | (cl <= -c_sp) | close  # lim + spread >= pi

    def keep_for(g: mi.UInt32) -> Keep:
        c, ax = dr.gather(mi.Point3f, c_d, g), dr.gather(mi.Vector3f, a_d, g)
        rho2 = dr.square(dr.gather(mi.Float, rho_d, g))
        out_g = bound(g, outer)
        if thin is not None:
            in_g, lead = bound(g, inner), mi.UInt64(dr.gather(mi.UInt32, lead_d, g)) << 32

        def keep(j: mi.UInt32) -> mi.Bool | tuple[mi.Bool, mi.Bool]:
            is_dir = dr.gather(mi.UInt32, vp.kind, j) == VPLKind.DIRECTIONAL
            d = dr.select(is_dir, dr.gather(mi.Vector3f, vp.n, j), dr.gather(mi.Point3f, vp.p, j) - c)
            dist2 = dr.squared_norm(d)
            s_sp = dr.select(is_dir, 0.0, dr.minimum(rho2 / dr.maximum(dist2, 1e-30), 1.0))
            v = (d, ax, dist2, s_sp, ~is_dir & (dist2 <= rho2))
            hit = within(out_g, *v)
            if thin is None:
                return hit
            core = within(in_g, *v)
            coin = uniform32(lead | mi.UInt64(j), thin.salt) * dr.opaque(mi.Float, thin.q) < 1.0
            return hit & (coin | core), ~core

        return keep

    return filter_lists(group_slice, start, cand, keep_for, flagged=thin is not None)


#: A group's test of its slice's candidates j: kept, or (kept, flagged) (:func:`filter_lists`).
Keep = Callable[[mi.UInt32], mi.Bool | tuple[mi.Bool, mi.Bool]]
#: Groups g -> their :data:`Keep` (g's side gathered once, outside the loop over candidates).
KeepFor = Callable[[mi.UInt32], Keep]
#: Candidates per word of :func:`filter_lists`' bit masks: 2^WORD_SHIFT.
WORD_SHIFT = 5
WORD_BITS = 1 << WORD_SHIFT


def filter_lists(group_slice: np.ndarray, start: np.ndarray, cand: np.ndarray, keep_for: KeepFor,
                 flagged: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per group g, the candidates j of its slice ``group_slice[g]`` (the CSR ``start``, ``cand``)
    that ``keep_for(g)(j)`` keeps, as a CSR over the groups in the candidates' order; where the test
    returns (kept, flagged) (``flagged``), a kept and flagged candidate is stored as j | ``THIN_BIT``.

    A lane per group walks its slice's list (g's side of the test gathered once; a slice's groups
    are consecutive lanes, so a SIMD step reads one candidate) and writes the results as bit masks,
    ``WORD_BITS`` candidates per word; a lane per word then writes its kept candidates at the
    word's place in the prefix sum of the words' bit counts, so the lists keep the candidates' order.
    """
    count = len(group_slice)
    g_start = np.zeros(count + 1, np.int64)
    first_np = start[group_slice].astype(np.int64)
    length = start[group_slice + 1] - first_np
    n_words = (length + WORD_BITS - 1) // WORD_BITS
    w_end = np.cumsum(n_words)
    total_words = int(w_end[-1]) if count else 0
    if total_words == 0:
        return g_start, np.zeros(0, np.uint32)
    cand_d = mi.UInt32(cand)
    g = dr.arange(mi.UInt32, count)
    first = mi.UInt32(first_np.astype(np.uint32))
    last = mi.UInt32((first_np + length).astype(np.uint32))
    w_first = mi.UInt32((w_end - n_words).astype(np.uint32))
    words, flags, base = (dr.zeros(mi.UInt32, total_words) for _ in range(3))
    keep = keep_for(g)

    def body(k, word, fword):
        local = k - first
        bit = local & (WORD_BITS - 1)
        res = keep(dr.gather(mi.UInt32, cand_d, k))
        hit, flag = res if flagged else (res, False)
        word |= dr.select(hit, mi.UInt32(1) << bit, 0)
        if flagged:
            fword |= dr.select(hit & flag, mi.UInt32(1) << bit, 0)
        full = (bit == WORD_BITS - 1) | (k + 1 == last)
        pos = w_first + (local >> WORD_SHIFT)
        dr.scatter(words, word, pos, full)
        dr.scatter(base, k - bit, pos, full)
        if flagged:
            dr.scatter(flags, fword, pos, full)
        return k + 1, dr.select(full, 0, word), dr.select(full, 0, fword)

    with llvm_block_size(UNEVEN_LOOP_BLOCK):  # the lanes' lists differ in length
        state = (mi.UInt32(first), dr.zeros(mi.UInt32, count), dr.zeros(mi.UInt32, count))
        dr.while_loop(state, lambda k, *_: k < last, body)
        dr.eval(words, base, flags if flagged else None)
        bits = dr.popcnt(words)
        csum = np.concatenate([[0], np.cumsum(bits.numpy(), dtype=np.int64)])
        hits = int(csum[-1])
        g_start[1:] = csum[w_end]
        if hits == 0:
            return g_start, np.zeros(0, np.uint32)
        out = dr.zeros(mi.UInt32, hits)
        at = mi.UInt32(csum[:-1].astype(np.uint32))

        def write(word, o):
            b = dr.tzcnt(word)
            j = dr.gather(mi.UInt32, cand_d, base + b)
            if flagged:
                j = dr.select(((flags >> b) & 1) != 0, j | THIN_BIT, j)
            dr.scatter(out, j, o)
            return word & (word - 1), o + 1

        dr.while_loop((mi.UInt32(words), at), lambda word, o: word != 0, write)
        dr.eval(out)
    return g_start, np.array(out.numpy())


def vpl_group_candidates(A: TransportMatrix, vc: LobeCones, spheres: tuple, group_slice: np.ndarray,
                         start: np.ndarray, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per group of gather points (``spheres``: the (centre, rho) of its points; ``group_slice``: its
    slice), the slice's VPL-cone candidates (:func:`vpl_cone_candidates`) whose cone can reach the
    group's sphere: angle(c - y_j, r_j) <= theta_j + asin(rho / |c - y_j|) (or |c - y_j| <= rho).
    Returns a CSR like :func:`cone_candidates`'s."""
    count = len(group_slice)
    if count == 0 or len(cand) == 0:
        return np.zeros(count + 1, np.int64), np.zeros(0, np.uint32)
    centre, rho = spheres
    c_d = mi.Point3f(*(centre[:, k].astype(np.float32) for k in range(3)))
    rho_d = mi.Float((rho * (1 + 1e-5) + 1e-6).astype(np.float32))
    vp = A.vpls

    def keep_for(g: mi.UInt32) -> Keep:
        rho_g, c = dr.gather(mi.Float, rho_d, g), dr.gather(mi.Point3f, c_d, g)

        def may_reach(j: mi.UInt32) -> mi.Bool:
            d = c - dr.gather(mi.Point3f, vp.p, j)
            dist = dr.norm(d)
            cosang = dr.dot(d, dr.gather(mi.Vector3f, vc.axis, j)) / dr.maximum(dist, 1e-30)
            theta = dr.acos(dr.clip(dr.gather(mi.Float, vc.cos, j), -1.0, 1.0))
            spread = dr.asin(dr.clip(rho_g / dr.maximum(dist, 1e-30), 0.0, 1.0))
            return (dr.acos(dr.clip(cosang, -1.0, 1.0)) <= theta + spread + 1e-3) | (dist <= rho_g)

        return may_reach

    return filter_lists(group_slice, start, cand, keep_for)


def vpl_cone_candidates(A: TransportMatrix, vc: LobeCones, slice_id: np.ndarray,
                        num_slices: int) -> tuple[np.ndarray, np.ndarray]:
    """Per slice, the VPLs whose emission-lobe cone can reach one of its gather points (CSR)."""
    cosc = np.asarray(vc.cos, np.float64)
    cone = np.nonzero(cosc < 1.5)[0]
    start = np.zeros(num_slices + 1, np.int64)
    ok_gp = slice_id < num_slices
    if len(cone) == 0 or not ok_gp.any():
        return start, np.zeros(0, np.uint32)
    centre, rho = _spheres(np.asarray(A.gp.si.p, np.float64).T[ok_gp], slice_id[ok_gp], num_slices)
    y = np.asarray(A.vpls.p, np.float64).T[cone]
    ax = np.asarray(vc.axis, np.float64).T[cone]
    th = np.arccos(np.clip(cosc[cone], -1.0, 1.0))
    lists = []
    for s0 in range(0, num_slices, 16):
        d = centre[s0:s0 + 16, None, :] - y[None, :, :]
        dist = np.linalg.norm(d, axis=2)
        cosang = np.sum(d * ax[None], axis=2) / np.maximum(dist, 1e-30)
        spread = np.arcsin(np.clip(rho[s0:s0 + 16, None] / np.maximum(dist, 1e-30), 0.0, 1.0))
        ok = (np.arccos(np.clip(cosang, -1.0, 1.0)) <= th[None] + spread + 1e-4) \
            | (dist <= rho[s0:s0 + 16, None] * (1 + 1e-6) + 1e-6)
        lists += [cone[np.nonzero(row)[0]].astype(np.uint32) for row in ok]
    start[1:] = np.cumsum([len(v) for v in lists])
    return start, np.concatenate(lists).astype(np.uint32)


def cone_candidates(A: TransportMatrix, cones: LobeCones, slice_id: np.ndarray,
                    num_slices: int) -> tuple[np.ndarray, np.ndarray]:
    """Per slice, the VPLs that can lie in the cone of one of its gather points (a superset).

    A slice's cones are bounded by the sphere (centre c, radius rho) of their apexes, the cone
    (axis a, half-angle beta) of their axes and their widest half-angle theta: a VPL at y can be in
    one of them only if angle(y - c, a) <= beta + theta + asin(rho / |y - c|) (or |y - c| <= rho);
    a directional VPL only if angle(its direction, a) <= beta + theta.

    Returns ``(start, cand)``: slice s's candidates are ``cand[start[s]:start[s+1]]`` (CSR).
    """
    cosc = np.asarray(cones.cos, np.float64)
    has = (cosc < 1.5) & (slice_id < num_slices)
    start = np.zeros(num_slices + 1, np.int64)
    if not has.any() or A.n == 0:
        return start, np.zeros(0, np.uint32)
    sid = slice_id[has].astype(np.int64)
    occupied = np.nonzero(np.bincount(sid, minlength=num_slices))[0]
    centre, rho, a, beta, theta = _cone_bounds(A, cones, has, sid, num_slices)

    vp = A.vpls
    y = np.asarray(vp.p, np.float64).T
    nv = np.asarray(vp.n, np.float64).T
    is_dir = np.asarray(vp.kind) == VPLKind.DIRECTIONAL
    lists = [np.zeros(0, np.uint32)] * num_slices
    for s in occupied:
        d = np.where(is_dir[:, None], nv, y - centre[s])
        dist = np.linalg.norm(d, axis=1)
        cosang = (d @ a[s]) / np.maximum(dist, 1e-30)
        spread = np.where(is_dir, 0.0,
                          np.arcsin(np.clip(rho[s] / np.maximum(dist, 1e-30), 0.0, 1.0)))
        lim = beta[s] + theta[s] + spread
        ok = (np.arccos(np.clip(cosang, -1.0, 1.0)) <= lim + 1e-4) | (lim >= np.pi) \
            | (~is_dir & (dist <= rho[s] * (1 + 1e-6) + 1e-6))
        lists[s] = np.nonzero(ok)[0].astype(np.uint32)
    start[1:] = np.cumsum([len(v) for v in lists])
    return start, np.concatenate(lists).astype(np.uint32)


def cone_pairs(A: TransportMatrix, cones: LobeCones | None, gids: np.ndarray, gslice: np.ndarray,
               start: np.ndarray, cand: np.ndarray, pred=None,
               strata: tuple | None = None) -> Iterator[tuple[mi.UInt32, ...]]:
    """The (gather point, VPL) pairs with VPL j in K_i, for the gather points ``gids`` (slice ``gslice``).

    Yields chunks ``(g, i, j)``: g indexes ``gids``. Every gather point is tested against all
    candidates of its slice in lanes of at most ``CHUNK``; hits are compressed. With ``strata``
    (``(stride, first)`` per gather point, :func:`cone_strata`) gather point g is tested only against
    its candidates first[g], first[g] + stride[g], ... ``pred(i, j)`` replaces the cone test.
    """
    if len(gids) == 0 or len(cand) == 0:
        return
    ncand = (start[gslice + 1] - start[gslice]).astype(np.int64)
    if strata is not None:
        stride, first = strata
        ncand = np.where(ncand > first, (ncand - first + stride - 1) // stride, 0)
        stride_d, first_d = mi.UInt32(stride.astype(np.uint32)), mi.UInt32(first.astype(np.uint32))
    off = np.concatenate([[0], np.cumsum(ncand)])
    # gather points in groups of fewer than GROUP_TESTS tests, so that lane indices fit 32 bits
    bounds = [0]
    while bounds[-1] < len(gids):
        nxt = int(np.searchsorted(off, off[bounds[-1]] + GROUP_TESTS, side="right")) - 1
        bounds.append(min(len(gids), max(nxt, bounds[-1] + 1)))
    cand_d = mi.UInt32(cand)
    for g0, g1 in zip(bounds[:-1], bounds[1:], strict=True):
        local = off[g0:g1 + 1] - off[g0]
        total = int(local[-1])
        off_d = mi.UInt32(local.astype(np.uint32))
        gid_d = mi.UInt32(gids[g0:g1].astype(np.uint32))
        cstart_d = mi.UInt32(start[gslice[g0:g1]].astype(np.uint32))
        for l0, width in lane_chunks(total):
            lane = dr.arange(mi.UInt32, width) + dr.opaque(mi.UInt32, l0)
            g = decode_lanes(local, l0, width)
            c = lane - dr.gather(mi.UInt32, off_d, g)
            if strata is not None:
                gg = g + dr.opaque(mi.UInt32, g0)
                c = dr.gather(mi.UInt32, first_d, gg) + c * dr.gather(mi.UInt32, stride_d, gg)
            j = dr.gather(mi.UInt32, cand_d, dr.gather(mi.UInt32, cstart_d, g) + c)
            i = dr.gather(mi.UInt32, gid_d, g)
            hit = in_cone(A, cones, i, j) if pred is None else pred(i, j)
            dr.schedule(hit, g, i, j)
            idx = dr.compress(hit)
            if dr.width(idx) == 0:
                continue
            g, i, j = (dr.gather(mi.UInt32, v, idx) for v in (g, i, j))
            g = g + dr.opaque(mi.UInt32, g0)
            dr.eval(g, i, j)
            yield g, i, j


def lane_chunks(total: int) -> Iterator[tuple[int, int]]:
    """(first lane, width) of the test chunks of at most ``CHUNK`` lanes over ``total`` lanes."""
    for l0 in range(0, total, CHUNK):
        yield l0, min(CHUNK, total - l0)


def decode_lanes(off: np.ndarray, l0: int, width: int) -> mi.UInt32:
    """The gather point g (off[g] <= lane < off[g + 1]) of lanes l0 .. l0 + width - 1: a prefix sum of
    the offsets that fall inside the chunk, cheaper than a binary search per lane."""
    first = int(np.searchsorted(off, l0, side="right")) - 1
    end = int(np.searchsorted(off, l0 + width, side="left"))
    marks = dr.zeros(mi.UInt32, width)
    if end > first + 1:
        count_into(marks, mi.UInt32((off[first + 1:end] - l0).astype(np.uint32)))
    return dr.cumsum(marks) + dr.opaque(mi.UInt32, first)


def cone_strata(ncand: np.ndarray, gids: np.ndarray, budget: int, seed: int,
                salt: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Stratified subsets of the gather points ``gids``' candidate lists (``ncand`` long) for
    :func:`cone_pairs`: a list longer than ``budget`` is cut to every q-th candidate, q = ncand //
    budget, from a first one drawn uniformly in 0 .. q - 1 per gather point (stream ``LOBE_SUBSET``,
    ``salt`` per kind of list), and its pairs weigh q. Each candidate is then kept with probability
    exactly 1 / q, so the sums stay unbiased; the lists follow the VPLs' Morton order, so the kept
    VPLs are spread over the cone. ``budget`` > 0 (0, the exact sums, needs no strata)."""
    stride = np.maximum(ncand // budget, 1)
    u = numpy_rng(seed, Stream.LOBE_SUBSET, salt).random(int(gids.max()) + 1 if len(gids) else 0)[gids]
    first = np.minimum((u * stride).astype(np.int64), stride - 1)
    return stride.astype(np.int64), first


def grouped_cone_sums(A: TransportMatrix, cones: LobeCones, group_id: np.ndarray, group_slice: np.ndarray,
                      start: np.ndarray, cand: np.ndarray, out: mi.Spectrum, stage: str = "lobes",
                      budget: int = 0, seed: int = 0, ring: float = 1.0, samples: int = 0,
                      thin: int = 1) -> int:
    """:func:`cone_sums` over the groups of :func:`cone_groups`, with each group's candidates from
    :func:`group_candidates`, in batches of groups (:func:`group_batches`), so the lists held at
    once stay bounded whatever the image size; returns the pair count. ``samples`` > 0 estimates
    each cone's sum from that many draws instead (:mod:`~lightslice_mi.lightslice.cone_sampling`),
    from lists thinned ``thin``-fold outside the inner cones (:class:`Thinning`; 1: all)."""
    count = len(group_slice)
    if count == 0 or len(cand) == 0:
        return 0
    has = group_id < count
    bounds = _cone_bounds(A, cones, has, group_id[has], count)
    sup = super_groups(group_slice)
    n_sup = int(sup[-1]) + 1
    sup_slice = group_slice[np.searchsorted(sup, np.arange(n_sup))]
    sup_bounds = _cone_bounds(A, cones, has, sup[group_id[has]], n_sup)
    if samples > 0:
        from lightslice_mi.lightslice import cone_sampling  # it builds on this module
        proxy_for = cone_sampling.gp_proxy(A, cones, cone_sampling.vpl_luminance(A))
    lead = np.full(count, len(group_id), np.int64)
    np.minimum.at(lead, group_id[has], np.nonzero(has)[0])
    pairs = 0
    for b0, b1, gids, local in group_batches(group_id, group_slice, start):
        s0, s1 = int(sup[b0]), int(sup[b1 - 1]) + 1
        s_start, s_cand = group_candidates(A, tuple(v[s0:s1] for v in sup_bounds), sup_slice[s0:s1], start,
                                           cand)
        thinning = (Thinning(thin, stream_key(seed, Stream.LOBE_THIN), lead[b0:b1])
                    if samples > 0 and thin > 1 else None)
        g_start, g_cand = group_candidates(A, tuple(v[b0:b1] for v in bounds), sup[b0:b1] - s0, s_start,
                                           s_cand, thinning)
        del s_start, s_cand
        if samples > 0:
            pairs += cone_sampling.sample_cones(A, proxy_for, local, g_start, g_cand, gids, out, samples,
                                                seed, stage, thin=thin if thinning is not None else 1)
        else:
            pairs += cone_sums(A, cones, local, g_start, g_cand, out, stage, gids=gids, budget=budget,
                               seed=seed, ring=ring)
        del g_start, g_cand
    return pairs


def grouped_vpl_cone_sums(A: TransportMatrix, vc: LobeCones, group_id: np.ndarray, group_slice: np.ndarray,
                          start: np.ndarray, cand: np.ndarray, out: mi.Spectrum, pred,
                          stage: str = "vpl_lobes", budget: int = 0, seed: int = 0, samples: int = 0,
                          cones: LobeCones | None = None) -> int:
    """The pairs inside VPL cones (``pred``, as in :func:`cone_sums`) summed over the groups of
    :func:`point_groups`, each group tested against the VPLs whose cone can reach it
    (:func:`vpl_group_candidates`); returns the pair count. ``samples`` > 0 estimates each gather
    point's sum over them from that many draws instead, by the transposed proxy
    (:func:`~lightslice_mi.lightslice.cone_sampling.vpl_proxy`; ``cones``: the gather points' own,
    whose pairs ``pred`` leaves out)."""
    count = len(group_slice)
    if count == 0 or len(cand) == 0:
        return 0
    has = group_id < count
    spheres = _spheres(np.asarray(A.gp.si.p, np.float64).T[has], group_id[has], count)
    if samples > 0:
        from lightslice_mi.lightslice import cone_sampling  # it builds on this module
        proxy_for = cone_sampling.vpl_proxy(A, vc, cones, cone_sampling.vpl_luminance(A))
    pairs = 0
    for b0, b1, gids, local in group_batches(group_id, group_slice, start):
        g_start, g_cand = vpl_group_candidates(A, vc, tuple(v[b0:b1] for v in spheres), group_slice[b0:b1],
                                               start, cand)
        if samples > 0:
            pairs += cone_sampling.sample_cones(A, proxy_for, local, g_start, g_cand, gids, out, samples,
                                                seed, stage, Stream.VPL_LOBE_SAMPLE)
        else:
            pairs += cone_sums(A, vc, local, g_start, g_cand, out, stage, pred=pred, gids=gids, budget=budget,
                               seed=seed, salt=1)
        del g_start, g_cand
    return pairs


def group_batches(group_id: np.ndarray, group_slice: np.ndarray, start: np.ndarray
                  ) -> Iterator[tuple[int, int, np.ndarray, np.ndarray]]:
    """Batches ``(b0, b1, gids, local)`` of consecutive groups of at most ``GROUP_LIST_TESTS`` group x
    slice-candidate tests: the groups b0 .. b1 - 1, their gather points (index order) and every
    gather point's group within the batch (b1 - b0 outside it)."""
    count = len(group_slice)
    has = group_id < count
    # the gather points by group (index order within a group), so a batch is a range of them
    members = np.nonzero(has)[0]
    members = members[np.argsort(group_id[members], kind="stable")]
    first = np.searchsorted(group_id[members], np.arange(count + 1))
    tests = np.concatenate([[0], np.cumsum(start[group_slice + 1] - start[group_slice])])
    b0 = 0
    while b0 < count:
        b1 = int(np.searchsorted(tests, tests[b0] + GROUP_LIST_TESTS, side="right")) - 1
        b1 = min(count, max(b1, b0 + 1))
        gids = np.sort(members[first[b0]:first[b1]])
        local = np.full(len(group_id), b1 - b0, np.int64)
        local[gids] = group_id[gids] - b0
        yield b0, b1, gids, local
        b0 = b1


def inner_cones(cones: LobeCones, fraction: float = RING_INNER) -> LobeCones:
    """The cones K_i narrowed to ``fraction`` of their half-angles (the peak of each lobe)."""
    c = cones.cos
    inner = dr.select(c < 1.5, dr.cos(dr.acos(dr.clip(c, -1.0, 1.0)) * fraction), c)
    return LobeCones(axis=cones.axis, cos=inner, count=cones.count)


def cone_sums(A: TransportMatrix, cones: LobeCones, slice_id: np.ndarray, start: np.ndarray,
              cand: np.ndarray, out: mi.Spectrum, stage: str = "lobes", pred=None, gids=None,
              budget: int = 0, seed: int = 0, salt: int = 0, ring: float = 1.0) -> int:
    """Add sum_{j in K_i} A(i, j) to ``out[i]`` for every gather point with a cone, exactly or, where
    a gather point has more than ``budget`` candidates, from a stratified subset of them
    (:func:`cone_strata`); returns the pair count (the shadow rays).

    ``ring`` < 1 thins the outer ring of each cone: a VPL of K_i outside its inner cone
    (:func:`inner_cones`, where the lobe's peak is) is kept with probability ``ring`` by a coin per
    pair (stream ``LOBE_RING``), drawn in the test kernel so that dropped pairs cost no element, and a
    kept one weighs 1 / ``ring``. Each pair's expected weight stays 1, so the sums stay unbiased
    (``pred`` replaces the cone test, and no ring is thinned, where given).
    """
    cosc = np.asarray(cones.cos)
    if gids is None:
        gids = np.nonzero((cosc < 1.5) & (slice_id < len(start) - 1))[0]
    gslice = slice_id[gids].astype(np.int64)
    strata = None
    if budget > 0 and len(gids):
        strata = cone_strata(start[gslice + 1] - start[gslice], gids, budget, seed, salt)
        if strata[0].max() <= 1:
            strata = None
    weight = mi.Float(strata[0].astype(np.float32)) if strata is not None else None
    inner = None
    if ring < 1.0 and pred is None:
        inner = inner_cones(cones)

        def pred(i: mi.UInt32, j: mi.UInt32) -> mi.Bool:
            c = cone_cosine(A, cones, i, j)  # one direction for both cones
            coin = pair_uniform(i, j, seed, Stream.LOBE_RING) < dr.opaque(mi.Float, ring)
            keep = (c >= dr.gather(mi.Float, inner.cos, i)) | coin
            return (c >= dr.gather(mi.Float, cones.cos, i)) & keep
    pairs = 0
    t0 = time.perf_counter()
    for g, i, j in cone_pairs(A, cones, gids, gslice, start, cand, pred, strata):
        value = A.element(i, j)
        if weight is not None:
            value *= dr.gather(mi.Float, weight, g)
        if inner is not None:
            value *= dr.select(in_cone(A, inner, i, j), 1.0, dr.opaque(mi.Float, 1.0 / ring))
        add_rows(out, value, i)
        pairs += dr.width(i)
    dr.sync_thread()
    A.stats.add(stage, pairs, time.perf_counter() - t0)
    return pairs


def mask_rows(A: TransportMatrix, cones: LobeCones, R: mi.TensorXf, reps: np.ndarray,
              start: np.ndarray, cand: np.ndarray, pred=None) -> tuple[mi.TensorXf, int]:
    """R with R(s, j) = 0 where VPL j lies in the cone of slice s's sampled gather point reps[s],
    and the number of entries zeroed."""
    rows = np.nonzero(np.asarray(cones.cos)[reps] < 1.5)[0] if pred is None else np.arange(len(reps))
    n, ch = A.n, R.shape[2]
    flat = R.array
    zeroed = 0
    for g, _, j in cone_pairs(A, cones, reps[rows], rows.astype(np.int64), start, cand, pred):
        row = dr.gather(mi.UInt32, mi.UInt32(rows.astype(np.uint32)), g)
        for c in range(ch):
            dr.scatter(flat, 0.0, (row * n + j) * ch + c)
        dr.eval(flat)
        zeroed += dr.width(g)
    return mi.TensorXf(flat, shape=R.shape), zeroed


def glossy_without_cone(gp: GatherPoints, cones: LobeCones | None) -> np.ndarray:
    """Indices of the gather points whose BSDF is not Lambertian and that have no lobe cone."""
    glossy = np.asarray(gp.valid & ~gp.lambert)
    if cones is not None:
        glossy &= np.asarray(cones.cos) >= 1.5
    return np.nonzero(glossy)[0]
