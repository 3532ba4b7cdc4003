"""Light trees for lightcuts (Walter et al. 2005, section 4): cluster hierarchies over the columns of A.

The n VPLs (columns of A) are organised in separate trees, as in the paper: one for *oriented* lights
(:class:`~lightslice_mi.core.vpl.VPLKind` ``SURFACE``, ``INDIRECT`` and ``POINT``, clustered by position,
orientation and glossy-lobe direction) and one for ``DIRECTIONAL`` lights (clustered by direction);
optionally (``split_glossy``) a third one for glossy VPLs. A node C is a cluster of VPLs and stores what
the refinement needs to estimate and bound its contribution to a gather point i

    L_C(i) = sum_{j in C} A(i, j)  ~  (W_C / w_rep) A(i, rep_C)                      (Walter eq. 2)

* ``weight`` W_C = sum_j w_j, w_j = Y(I_j e_j): the VPL's intensity times its typical emission scale
  e_j (1 for emitter VPLs, f_s at the normal for particle-path VPLs), i.e. roughly its power;
* ``rep`` rep_C: the representative, one of the two children's representatives chosen with
  probability W_child / W_C. By induction P(rep_C = j) = w_j / W_C, so the estimate above is unbiased
  for every gather point (Walter's scheme; a scalar ratio rather than a per-channel one keeps it
  unbiased in colour too);
* ``bound_smooth`` sum_j I_j s_d,j and ``bound_glossy`` sum_j I_j g_jk (per colour channel): the emission
  bound of :func:`vpl_emission_scales`, a smooth part plus glossy excess levels valid within
  LOBE_RINGS[k + 1] degrees of the members' lobe directions;
* ``bmin``/``bmax``: bounding box of the positions (oriented trees) or of the unit directions
  (directional tree);
* ``axis``/``cos_cone``: bounding cone of the emitters' normals (full, cos = -1, for point lights and
  transmissive VPL surfaces); ``lobe_axis``/``cos_lobe``: bounding cone of the glossy members' lobe
  directions;
* ``intensity``: sum_j I_j (Spectrum), for diagnostics.

Trees are built top-down, level by level in numpy (:func:`split_tree`): each level splits every node
of more than one VPL at the middle of its widest extent in the split space (position, oriented
normal x ``normal_scale``, lobe direction x ``lobe_scale`` for glossy VPLs) by a stable O(n)
partition, so a level costs a few vectorised passes: about 2 s for 300k VPLs. Sums are prefix-sum
differences (a node is a contiguous range of the final permutation), cones are computed from the
members. Node arrays are flat, children of a node are consecutive (right = left + 1), leaves have
``left == -1``; :meth:`LightTree.to_dr` copies them into Dr.Jit arrays for gathers.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.color import luminance_np
from lightslice_mi.core.probes import probe_lanes, probe_launches, probe_rows
from lightslice_mi.core.rng import Stream, numpy_rng
from lightslice_mi.core.vpl import VPLKind, VPLs

#: Marker of "no child" in the Dr.Jit copy of the tree.
INVALID = 0xFFFFFFFF


# --------------------------------------------------------------------------------------------------
# Per-VPL emission scales
# --------------------------------------------------------------------------------------------------
#: Rings of probes about the mirror direction of a VPL's BSDF (degrees): the radial lobe profile.
LOBE_RINGS = (0.0, 4.0, 8.0, 16.0, 32.0)
#: Number of glossy excess levels stored per node (one per ring boundary).
LOBE_LEVELS = len(LOBE_RINGS) - 1


def _hemisphere_probes() -> list[tuple[float, float, float]]:
    """Unit directions (local frame, z = the lit side): the normal and three rings of 8."""
    dirs = [(0.0, 0.0, 1.0)]
    for k in range(8):
        phi = k * np.pi / 4
        for theta in (np.pi / 6, np.pi / 3, 0.45 * np.pi):
            dirs.append((float(np.sin(theta) * np.cos(phi)), float(np.sin(theta) * np.sin(phi)),
                         float(np.cos(theta))))
    return dirs


def _point_intensity(vpls: VPLs, is_point: mi.Bool, scene: mi.Scene | None) -> mi.Spectrum:
    """Largest radiant intensity of POINT VPLs' emitters: probes on 64 Fibonacci directions, the cube's
    26 directions and, given the scene, each emitter's axis (where a spot light peaks)."""
    n = vpls.count
    dirs = []
    golden = np.pi * (3.0 - np.sqrt(5.0))
    for k in range(64):
        z = 1.0 - 2.0 * (k + 0.5) / 64
        r = np.sqrt(1.0 - z * z)
        dirs.append((float(r * np.cos(golden * k)), float(r * np.sin(golden * k)), float(z)))
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if dx or dy or dz:
                    norm = float(np.sqrt(dx * dx + dy * dy + dz * dz))
                    dirs.append((dx / norm, dy / norm, dz / norm))
    probes = [mi.Vector3f(*d) for d in dirs]
    if scene is not None:
        # Emitter axis (+z of its to_world), looked up by the emitter's registry id.
        ids, axes = [], []
        for em in scene.emitters():
            if mi.has_flag(em.flags(), mi.EmitterFlags.DeltaPosition):
                ids.append(int(dr.reinterpret_array(mi.UInt32, mi.EmitterPtr(em))[0]))
                axis = em.world_transform() @ mi.ScalarVector3f(0, 0, 1)
                axes.append(np.array(axis, dtype=np.float64).ravel())
        if ids:
            table = np.zeros((max(ids) + 1, 3))
            for i, a in zip(ids, axes, strict=True):
                table[i] = a / max(np.linalg.norm(a), 1e-12)
            eid = dr.reinterpret_array(mi.UInt32, vpls.emitter)
            probes.append(dr.gather(mi.Vector3f, mi.Vector3f(table.T.astype(np.float32)), eid, is_point))
    s_pt = dr.zeros(mi.Spectrum, n)
    for d in probes:
        it = dr.zeros(mi.Interaction3f, n)
        it.p = vpls.p + d
        ds, spec = vpls.emitter.sample_direction(it, mi.Point2f(0.5), is_point)
        s_pt = dr.maximum(s_pt, spec * dr.square(ds.dist))
    return s_pt


def vpl_emission_scales(vpls: VPLs, scene: mi.Scene | None = None) -> dict[str, np.ndarray]:
    """Emission bounds of every VPL: a smooth part plus a radial profile about its glossy lobe.

    E_j(w), the VPL's emission towards direction w as :meth:`TransportMatrix.element` evaluates it, is
    bounded per colour channel by

        E_j(w) <= I_j (s_d,j + sum_k g_jk [angle(w, r_j) < a_{k+1}]) max(0, cos(n_j, w))

    with r_j the lobe direction (mirror direction of the incident one) and a_k = LOBE_RINGS (degrees):
    within [a_k, a_{k+1}) of the lobe the bound is L_jk = s_d + sum_{l >= k} g_jl, the largest probe at
    angles >= a_k; beyond the last ring it is s_d.

    * SURFACE: I_j max(0, n . w): s_d = 1, g = 0, one-sided cone about the emitter normal.
    * INDIRECT: I_j f_s(w_i, w) |n . w| with the surface's BSDF in importance mode. f_s is a black box,
      probed (divided by the cosine) in 25 directions over the lit hemisphere (and the mirrored ones
      below it for transmissive BSDFs) and on rings at a_k about r_j (8 probes each). Diffuse surfaces
      get g = 0, s_d = albedo / pi; sharp lobes (the project's GGX plastics and conductors) get a
      profile that falls to the diffuse level within a few rings. The probes can miss a peak between
      them, so the bound is not strictly conservative for glossy VPL surfaces.
    * POINT: the emitter's radiant intensity, probed in 90 directions and along the emitter's axis
      (given the scene: the peak of a spot light); full cone (spot lights are not bounded by their cone).
    * DIRECTIONAL: s_d = 1, g = 0.

    The typical scale e_j (the probe at the normal for INDIRECT VPLs, else s_d) makes the VPL's weight
    w_j = Y(I_j e_j) of the representative choice roughly proportional to its power.

    Returns numpy arrays: ``e``, ``sd`` (n, C); ``sg`` (n, LOBE_LEVELS, C); ``normal``, ``lobe``
    (n, 3) world directions; ``two_sided`` (n,) bool.
    """
    n = vpls.count
    is_point = vpls.kind == VPLKind.POINT
    parts = [_emission_scales(vpls, c0, w) for c0, w in list(probe_launches(n, len(_PROBES))) or [(0, 0)]]
    out = {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}
    if dr.any(is_point):
        s_pt = _point_intensity(vpls, is_point, scene)
        s_pt = dr.select(dr.isfinite(s_pt) & (dr.max(s_pt) > 0), s_pt, mi.Spectrum(1.0))
        pt = np.array(is_point, dtype=bool)
        s_pt = np.array(s_pt, dtype=np.float64).T.reshape(n, -1)
        out["e"][pt] = s_pt[pt]
        out["sd"][pt] = s_pt[pt]
    return out


#: Probe families of :func:`_emission_scales` (the direction each probe's constants c0..c3 give).
HEMISPHERE, MIRRORED, BACK, RING = 0, 1, 2, 3


def _probe_rows() -> list[tuple[int, float, float, float, float]]:
    """The emission probes (family, c0..c3): each hemisphere direction (c0, c1, c2) and, for
    transmissive BSDFs, its mirror image below the surface; the direction back through the surface;
    the rings about the lobe (c0, c1) = (cos, sin) of the azimuth, (c2, c3) of the angle."""
    rows = []
    for d in _hemisphere_probes():
        rows.append((HEMISPHERE, *d, 0.0))
        rows.append((MIRRORED, *d, 0.0))
    rows.append((BACK, 0.0, 0.0, 0.0, 0.0))
    for alpha in LOBE_RINGS:
        a = np.radians(alpha)
        for k in range(8 if alpha > 0 else 1):
            phi = k * np.pi / 4
            rows.append((RING, float(np.cos(phi)), float(np.sin(phi)), float(np.cos(a)), float(np.sin(a))))
    return rows


_PROBES = _probe_rows()


def _emission_scales(vpls: VPLs, c0: int, n: int) -> dict[str, np.ndarray]:
    """:func:`vpl_emission_scales` without the POINT VPLs' intensities, for the n VPLs from c0.

    Every probe of every VPL is one lane of a single BSDF call (:mod:`lightslice_mi.core.probes`);
    a lane's direction is its probe's family evaluated with the probe's constants, in the same
    arithmetic as a call per probe would use."""
    P = len(_PROBES)
    rows = np.array(_PROBES, dtype=np.float64)
    fam_t = mi.UInt32(rows[:, 0].astype(np.uint32))
    c_t = [mi.Float(rows[:, k].astype(np.float32)) for k in range(1, 5)]
    ctx = mi.BSDFContext(mi.TransportMode.Importance)
    item = dr.arange(mi.UInt32, n) + dr.opaque(mi.UInt32, c0)
    kind = dr.gather(mi.UInt32, vpls.kind, item)
    is_ind = kind == VPLKind.INDIRECT
    si = dr.gather(mi.SurfaceInteraction3f, vpls.si, item)
    bsdf = dr.gather(mi.BSDFPtr, vpls.bsdf, item)
    flags = bsdf.flags()
    trans = is_ind & (mi.has_flag(flags, mi.BSDFFlags.DiffuseTransmission)
                      | mi.has_flag(flags, mi.BSDFFlags.GlossyTransmission))
    dr.eval(trans)

    k, i = probe_lanes(P, n)
    fam = dr.gather(mi.UInt32, fam_t, k)
    ca, cb, cc, cd = (dr.gather(mi.Float, t, k) for t in c_t)
    si_l = dr.gather(mi.SurfaceInteraction3f, si, i)
    bsdf_l = dr.gather(mi.BSDFPtr, bsdf, i)
    ind_l = dr.gather(mi.Bool, is_ind, i)
    trans_l = dr.gather(mi.Bool, trans, i)
    wi = si_l.wi
    side = dr.select(wi.z < 0, -1.0, 1.0)
    mirror = dr.normalize(mi.Vector3f(-wi.x, -wi.y, wi.z))
    m1, m2 = mi.coordinate_system(mirror)
    hemi = mi.Vector3f(ca, cb, cc * side)
    ring = mirror * cc + (m1 * ca + m2 * cb) * cd
    w = dr.select(fam == HEMISPHERE, hemi,
                  dr.select(fam == MIRRORED, mi.Vector3f(hemi.x, hemi.y, -hemi.z),
                            dr.select(fam == BACK, -wi, ring)))
    f = bsdf_l.eval(ctx, si_l, w, ind_l)
    val = dr.select(dr.isfinite(f), f, 0.0) / dr.maximum(dr.abs(w.z), 1e-2)
    val = dr.select((fam == MIRRORED) | (fam == BACK), dr.select(trans_l, val, 0.0), val)
    cos_lobe = dr.select(fam == HEMISPHERE, dr.dot(w, mirror), dr.select(fam == RING, cc, -1.0))
    dr.eval(val, cos_lobe)

    probes = list(zip(probe_rows(mi.Spectrum, val, P, n), probe_rows(mi.Float, cos_lobe, P, n), strict=True))
    one = mi.Spectrum(1.0) + dr.zeros(mi.Spectrum, n)
    zero = dr.zeros(mi.Spectrum, n)
    wi = si.wi
    side = dr.select(wi.z < 0, -1.0, 1.0)
    mirror = dr.normalize(mi.Vector3f(-wi.x, -wi.y, wi.z))
    f_normal = probes[0][0]
    # Radial profile: L_k = largest probe at angles >= a_k from the lobe (non-increasing in k).
    levels = []
    for alpha in LOBE_RINGS:
        cos_a = float(np.cos(np.radians(alpha))) + 1e-6
        level = dr.zeros(mi.Spectrum, n)
        for v, c in probes:
            level = dr.maximum(level, dr.select(c <= cos_a, v, 0.0))
        levels.append(level)
    s_all = levels[0]
    s_d = levels[-1]
    s_g = [levels[q] - levels[q + 1] for q in range(LOBE_LEVELS)]
    # A VPL whose probes all vanish still gets a white-diffuse scale: never a zero bound by accident.
    dead = dr.max(s_all) <= 0
    s_d = dr.select(dead, mi.Spectrum(dr.inv_pi), s_d)
    # Typical scale: the value at the normal, but never zero where the VPL can emit (a zero weight
    # would never be drawn as a representative: its cluster estimates would be biased).
    e_ind = dr.maximum(f_normal, 0.01 * dr.select(dead, s_d, s_all))
    e = dr.select(is_ind, e_ind, one)
    sd = dr.select(is_ind, s_d, one)
    sg = [dr.select(is_ind, g, zero) for g in s_g]
    vn = dr.gather(mi.Vector3f, vpls.n, item)
    lobe = dr.select(is_ind, si.to_world(mirror), vn)
    normal = dr.select(is_ind, si.sh_frame.n * side, vn)
    dr.eval(e, sd, sg, lobe, normal)

    def host(x):
        return np.array(x, dtype=np.float64).T.reshape(n, -1)

    return {
        "e": host(e), "sd": host(sd), "sg": np.stack([host(g) for g in sg], axis=1),
        "normal": host(normal), "lobe": host(lobe),
        "two_sided": np.array(trans | (kind == VPLKind.POINT), dtype=bool),
    }


# --------------------------------------------------------------------------------------------------
# Bounds (Dr.Jit, symbolic)
# --------------------------------------------------------------------------------------------------
def box_cos_bound(u: mi.Vector3f, t1: mi.Vector3f, t2: mi.Vector3f, c: mi.Vector3f, h: mi.Vector3f,
                  two_sided: mi.Bool | bool = False) -> mi.Float:
    """Upper bound of cos(u, v) over the vectors v of the box with centre c and half extents h.

    Walter's box-cone bound: in the frame (t1, t2, u) the box spans [x-, x+] x [y-, y+] x [z-, z+]
    (exact ranges of the projections), and z / |v| <= z+ / sqrt(min x^2 + min y^2 + z+^2), with
    min x^2 = 0 when [x-, x+] contains 0. ``two_sided``: bound |cos| instead (transmissive receivers).
    """
    zc, zr = dr.dot(u, c), dr.dot(dr.abs(u), h)
    xc, xr = dr.dot(t1, c), dr.dot(dr.abs(t1), h)
    yc, yr = dr.dot(t2, c), dr.dot(dr.abs(t2), h)
    mx = dr.maximum(dr.abs(xc) - xr, 0.0)
    my = dr.maximum(dr.abs(yc) - yr, 0.0)
    r2 = mx * mx + my * my
    zmax = zc + zr
    b = dr.select(zmax > 0, zmax * dr.rsqrt(dr.maximum(r2 + zmax * zmax, 1e-30)), 0.0)
    if not (isinstance(two_sided, bool) and not two_sided):
        zmin = zr - zc  # max of -z
        b2 = dr.select(zmin > 0, zmin * dr.rsqrt(dr.maximum(r2 + zmin * zmin, 1e-30)), 0.0)
        b = dr.select(two_sided, dr.maximum(b, b2), b)
    return dr.minimum(b, 1.0)


# --------------------------------------------------------------------------------------------------
# Tree
# --------------------------------------------------------------------------------------------------
@dataclass
class DrLightTree:
    """Dr.Jit copy of a :class:`LightTree` (flat arrays indexed by node; cones as cos and sin)."""

    left: mi.UInt32
    rep: mi.UInt32
    bmin: mi.Point3f
    bmax: mi.Point3f
    axis: mi.Vector3f
    cos_cone: mi.Float
    sin_cone: mi.Float
    lobe_axis: mi.Vector3f
    cos_lobe: mi.Float
    sin_lobe: mi.Float
    weight: mi.Float
    rep_weight: mi.Float
    bound_smooth: mi.Spectrum
    bound_glossy: list  # LOBE_LEVELS Spectrum arrays
    directional: mi.Bool
    virtual: mi.Bool
    root: int


@dataclass
class LightTree:
    """Flat binary light tree(s) over n VPLs (module docstring). Arrays are indexed by node.

    ``root`` is the single root: the root of the only tree, or a virtual node above the trees (oriented
    smooth, oriented glossy, directional; virtual nodes have copies of two roots as children), so
    that a cut starts as one node and the first refinements yield the trees' roots.
    """

    left: np.ndarray  # int64, -1 for leaves; right child = left + 1
    rep: np.ndarray  # int64 VPL index
    bmin: np.ndarray  # (N, 3) positions, or directions for directional nodes
    bmax: np.ndarray
    axis: np.ndarray  # (N, 3) normal-cone axis
    cos_cone: np.ndarray  # cos of its half-angle (-1: full sphere)
    lobe_axis: np.ndarray  # (N, 3) cone bounding the glossy members' lobe directions r_j
    cos_lobe: np.ndarray  # cos of its half-angle (-1: full sphere, also when no member is glossy)
    weight: np.ndarray  # W_C = sum_j Y(I_j e_j)
    bound_smooth: np.ndarray  # (N, C) sum_j I_j s_d,j
    bound_glossy: np.ndarray  # (N, LOBE_LEVELS, C) sum_j I_j g_jk
    intensity: np.ndarray  # (N, C) sum_j I_j
    directional: np.ndarray  # bool
    size: np.ndarray  # VPLs per node
    depth: np.ndarray
    virtual: np.ndarray  # bool: a node above several trees (refined first, never bounded)
    root: int

    @property
    def num_nodes(self) -> int:
        return len(self.left)

    @property
    def rep_weight(self) -> np.ndarray:
        """w_rep for every node (the weight of its representative's leaf)."""
        leaves = self.left < 0
        leaf_w = np.zeros(int(self.rep.max()) + 1)
        leaf_w[self.rep[leaves]] = self.weight[leaves]
        return leaf_w[self.rep]

    def to_dr(self) -> DrLightTree:
        """Copy into Dr.Jit arrays (float32) for gathers inside kernels."""
        def f32(a):
            return np.ascontiguousarray(np.asarray(a, dtype=np.float32).T)

        def sin_of(c):
            return np.sqrt(np.maximum(0.0, 1.0 - np.asarray(c, dtype=np.float64) ** 2))

        left = np.where(self.left < 0, INVALID, self.left).astype(np.uint32)
        t = DrLightTree(
            left=mi.UInt32(left),
            rep=mi.UInt32(self.rep.astype(np.uint32)),
            bmin=mi.Point3f(f32(self.bmin)),
            bmax=mi.Point3f(f32(self.bmax)),
            axis=mi.Vector3f(f32(self.axis)),
            cos_cone=mi.Float(f32(self.cos_cone)),
            sin_cone=mi.Float(f32(sin_of(self.cos_cone))),
            lobe_axis=mi.Vector3f(f32(self.lobe_axis)),
            cos_lobe=mi.Float(f32(self.cos_lobe)),
            sin_lobe=mi.Float(f32(sin_of(self.cos_lobe))),
            weight=mi.Float(f32(self.weight)),
            rep_weight=mi.Float(f32(self.rep_weight)),
            bound_smooth=mi.Spectrum(f32(self.bound_smooth)),
            bound_glossy=[mi.Spectrum(f32(g)) for g in np.moveaxis(self.bound_glossy, 1, 0)],
            directional=mi.Bool(np.ascontiguousarray(self.directional)),
            virtual=mi.Bool(np.ascontiguousarray(self.virtual)),
            root=int(self.root),
        )
        dr.eval(t.left, t.rep, t.bmin, t.bmax, t.axis, t.cos_cone, t.sin_cone, t.lobe_axis, t.cos_lobe,
                t.sin_lobe, t.weight, t.rep_weight, t.bound_smooth, *t.bound_glossy, t.directional, t.virtual)
        return t


def _segments(starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Element positions of disjoint, sorted segments [starts, ends), their segment ids and offsets."""
    sizes = ends - starts
    offsets = np.zeros(len(sizes), dtype=np.int64)
    np.cumsum(sizes[:-1], out=offsets[1:])
    seg = np.repeat(np.arange(len(sizes)), sizes)
    pos = np.arange(int(sizes.sum()), dtype=np.int64) - offsets[seg] + starts[seg]
    return pos, seg, offsets


def split_tree(keys: np.ndarray, middle: bool = True, box_dims: int = 3) -> dict[str, np.ndarray | list]:
    """Top-down hierarchy over points ``keys`` (n, D), splitting every node on its widest dimension.

    ``middle``: split at the middle of that extent (a stable O(n) partition per level), else at the
    median (one sort per level). Identical points are split in halves. Returns a dict with ``perm``,
    ``start``, ``end``, ``left`` (node k holds perm[start[k]:end[k]]; children left[k] and
    left[k] + 1, -1 for leaves), ``levels`` (node ids per depth, sorted by start; node 0 is the
    root, ids are breadth-first) and ``bmin``/``bmax``: the box of the first ``box_dims`` key
    dimensions of every node.
    """
    n = len(keys)
    num_nodes = 2 * n - 1
    start = np.zeros(num_nodes, dtype=np.int64)
    end = np.zeros(num_nodes, dtype=np.int64)
    left = np.full(num_nodes, -1, dtype=np.int64)
    bmin = np.zeros((num_nodes, box_dims))
    bmax = np.zeros((num_nodes, box_dims))
    perm = np.arange(n, dtype=np.int64)
    end[0] = n
    frontier = np.array([0], dtype=np.int64)
    levels = [frontier]
    next_id = 1
    while True:
        sizes = end[frontier] - start[frontier]
        single = frontier[sizes == 1]
        bmin[single] = bmax[single] = keys[perm[start[single]], :box_dims]
        split = frontier[sizes >= 2]
        if len(split) == 0:
            break
        s, e = start[split], end[split]
        pos, seg, offsets = _segments(s, e)
        kv = keys[perm[pos]]
        lo = np.minimum.reduceat(kv, offsets, axis=0)
        hi = np.maximum.reduceat(kv, offsets, axis=0)
        bmin[split], bmax[split] = lo[:, :box_dims], hi[:, :box_dims]
        rows = np.arange(len(split))
        axis = np.argmax(hi - lo, axis=1)
        val = kv[np.arange(len(pos)), axis[seg]]
        span = (hi - lo)[rows, axis]
        in_seg = pos - s[seg]
        if middle:
            half = (lo[rows, axis] + 0.5 * span)[seg]
            go_left = np.where((span > 0)[seg], val < half, in_seg < (e - s)[seg] // 2)
            n_left = np.add.reduceat(go_left.astype(np.int64), offsets)
            # Stable partition: rank of each element among the left (right) ones of its segment.
            before = np.cumsum(go_left) - go_left
            rank_left = before - before[offsets][seg]
            new_pos = s[seg] + np.where(go_left, rank_left, n_left[seg] + in_seg - rank_left)
            moved = perm[pos]
            perm[new_pos] = moved
            mid = s + n_left
        else:
            rel = (val - lo[rows, axis][seg]) / np.where(span > 0, span, 1.0)[seg]
            order = np.argsort(seg + np.clip(rel, 0.0, 1.0) * 0.999, kind="stable")
            perm[pos] = perm[pos[order]]
            mid = s + (e - s) // 2
        ids = next_id + 2 * np.arange(len(split), dtype=np.int64)
        next_id += 2 * len(split)
        start[ids], end[ids] = s, mid
        start[ids + 1], end[ids + 1] = mid, e
        left[split] = ids
        frontier = np.arange(ids[0], next_id, dtype=np.int64)
        levels.append(frontier)
    return {"perm": perm, "start": start, "end": end, "left": left, "levels": levels,
            "bmin": bmin, "bmax": bmax}


def _cones(levels: list, start: np.ndarray, end: np.ndarray, left: np.ndarray, dirs: np.ndarray,
           weight: np.ndarray, member: np.ndarray, full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding cones (axis, cos half-angle) of unit vectors ``dirs`` (in tree order) per node.

    Only ``member`` elements count. The axis is the normalised ``weight``-ed mean, the half-angle the
    largest angle between it and a member, both from the members themselves (tighter than merging the
    children's cones). Nodes with a ``full`` member, without members or whose mean vanishes get a
    full cone (cos = -1).
    """
    num_nodes = len(start)
    csum = np.zeros((len(dirs) + 1, 3))
    np.cumsum(dirs * (weight * member)[:, None], axis=0, out=csum[1:])
    cnt = np.zeros(len(dirs) + 1)
    np.cumsum(member.astype(np.float64), out=cnt[1:])
    nfull = np.zeros(len(dirs) + 1)
    np.cumsum(full.astype(np.float64), out=nfull[1:])
    axis = np.zeros((num_nodes, 3))
    cos_c = np.full(num_nodes, -1.0)
    leaves = np.nonzero(left < 0)[0]
    lp = start[leaves]
    axis[leaves] = dirs[lp]
    cos_c[leaves] = np.where(member[lp] & ~full[lp], 1.0 - 1e-6, -1.0)
    for level in levels:
        level = level[left[level] >= 0]
        if len(level) == 0:
            continue
        s, e = start[level], end[level]
        p, seg, offsets = _segments(s, e)
        ax = csum[e] - csum[s]
        length = np.linalg.norm(ax, axis=1)
        ok = (length > 1e-9 * np.maximum(np.abs(ax).sum(axis=1), 1e-30)) & (cnt[e] - cnt[s] > 0) & \
            (nfull[e] - nfull[s] == 0)
        ax = ax / np.where(length > 0, length, 1.0)[:, None]
        dots = np.where(member[p], np.einsum("ij,ij->i", dirs[p], ax[seg]), 1.0)
        axis[level] = ax
        cos_c[level] = np.where(ok, np.clip(np.minimum.reduceat(dots, offsets) - 1e-6, -1.0, 1.0), -1.0)
    return axis, cos_c


def _build_one(vpl_idx: np.ndarray, v: dict[str, np.ndarray], directional: bool, normal_scale: float,
               rng: np.random.Generator, lobe_scale: float = 0.0,
               middle: bool = True) -> dict[str, np.ndarray]:
    """One tree over the VPLs ``vpl_idx`` (oriented or directional); ``v`` holds their host arrays.

    Split space: positions, oriented normals x ``normal_scale`` and, for VPLs with a glossy part,
    lobe directions x ``lobe_scale`` (so that glossy lobes pointing alike share clusters); the
    directional tree splits on directions. Boxes are over positions (directions).
    """
    nrm = v["normal"]
    inten = v["intensity"]
    g_lum = luminance_np(inten * v["sg"].sum(axis=1))
    glossy = g_lum > 1e-3 * luminance_np(inten * v["sd"])
    if directional:
        keys = nrm
    else:
        keys = np.concatenate([v["p"], nrm * normal_scale], axis=1)
        if lobe_scale > 0:
            keys = np.concatenate([keys, v["lobe"] * (lobe_scale * glossy)[:, None]], axis=1)
    tree = split_tree(keys, middle, 3)
    perm, start, end, left, levels = (tree[k] for k in ("perm", "start", "end", "left", "levels"))
    num_nodes = len(left)

    def prefix(a):
        """Sums over nodes = differences of prefix sums in tree order (a node is a contiguous range)."""
        a = np.asarray(a, dtype=np.float64)
        out = np.zeros((len(a) + 1,) + a.shape[1:], dtype=np.float64)
        np.cumsum(a[perm], axis=0, out=out[1:])
        return out[end] - out[start]

    weight = prefix(v["w"])
    bound_smooth = prefix(inten * v["sd"])
    bound_glossy = prefix(inten[:, None, :] * v["sg"])
    intensity = prefix(inten)
    depth = np.zeros(num_nodes, dtype=np.int64)
    for d, level in enumerate(levels):
        depth[level] = d
    n_local = len(vpl_idx)
    if directional:
        axis = np.zeros((num_nodes, 3))
        cos_cone = np.full(num_nodes, -1.0)
        lobe_axis = np.zeros((num_nodes, 3))
        cos_lobe = np.full(num_nodes, -1.0)
    else:
        # Normal cones (two-sided emitters make them full); lobe cones over the glossy members
        # (excess above 0.1 % of the smooth part).
        everyone = np.ones(n_local, dtype=bool)
        axis, cos_cone = _cones(levels, start, end, left, nrm[perm], np.ones(n_local), everyone,
                                v["two_sided"][perm])
        lobe_axis, cos_lobe = _cones(levels, start, end, left, v["lobe"][perm], g_lum[perm], glossy[perm],
                                     ~everyone)
    # Representatives bottom-up: rep_C = rep_left w.p. W_left / (W_left + W_right) (Walter section 4.1).
    rep = np.full(num_nodes, -1, dtype=np.int64)
    leaves = left < 0
    rep[leaves] = perm[start[leaves]]
    for level in reversed(levels):
        inner = level[left[level] >= 0]
        if len(inner) == 0:
            continue
        lft = left[inner]
        wl, wr = weight[lft], weight[lft + 1]
        tot = wl + wr
        p_left = np.where(tot > 0, wl / np.where(tot > 0, tot, 1.0), 1.0)
        rep[inner] = np.where(rng.random(len(inner)) < p_left, rep[lft], rep[lft + 1])
    return {
        "left": left, "rep": vpl_idx[rep], "bmin": tree["bmin"], "bmax": tree["bmax"], "axis": axis,
        "cos_cone": cos_cone, "lobe_axis": lobe_axis, "cos_lobe": cos_lobe, "weight": weight,
        "bound_smooth": bound_smooth, "bound_glossy": bound_glossy, "intensity": intensity,
        "directional": np.full(num_nodes, directional), "size": end - start, "depth": depth,
    }


def build_light_tree(vpl: dict[str, np.ndarray], normal_scale: float, seed: int = 0,
                     lobe_scale: float = 0.0, middle: bool = True, split_glossy: bool = True) -> LightTree:
    """Light tree(s) from host arrays (see :func:`light_tree_from_vpls` for the usual entry point).

    Args:
        vpl: per-VPL arrays ``kind`` (n,), ``p`` (n, 3), ``intensity`` (n, C) and the outputs of
            :func:`vpl_emission_scales` (``normal``, ``e``, ``sd``, ``sg``, ``lobe``, ``two_sided``).
        normal_scale: weight of the normal in the split space, in scene units.
        seed: seed of the representative choice.
        lobe_scale: weight of the glossy lobe direction in the split space, in scene units.
        middle: split nodes at the middle of their widest extent (else at the median).
        split_glossy: oriented VPLs with a glossy lobe get a tree of their own, so that their peaks
            do not inflate the bounds of the smooth VPLs' clusters.
    """
    kind = np.asarray(vpl["kind"])
    n = len(kind)
    if n == 0:
        raise ValueError("build_light_tree: no VPLs")
    rng = numpy_rng(seed, Stream.LIGHT_TREE)
    host = {k: np.asarray(vpl[k]) for k in ("p", "normal", "intensity", "e", "sd", "sg", "lobe", "two_sided")}
    host["intensity"] = np.maximum(host["intensity"].astype(np.float64), 0.0)
    host["w"] = np.maximum(luminance_np(host["intensity"] * host["e"]), 0.0)
    is_dir = kind == VPLKind.DIRECTIONAL
    glossy = luminance_np(host["intensity"] * host["sg"].sum(axis=1)) > \
        1e-3 * luminance_np(host["intensity"] * host["sd"])
    groups = [(~is_dir & ~glossy, False), (~is_dir & glossy, False), (is_dir, True)] if split_glossy else \
        [(~is_dir, False), (is_dir, True)]
    parts = []
    for mask, directional in groups:
        idx = np.nonzero(mask)[0]
        if len(idx) > 0:
            sub = {k: a[idx] for k, a in host.items()}
            parts.append(_build_one(idx, sub, directional, normal_scale, rng, lobe_scale, middle))
    offset = 0
    for part in parts:
        part["left"] = np.where(part["left"] >= 0, part["left"] + offset, -1)
        part["root"] = offset
        part["virtual"] = np.zeros(len(part["left"]), dtype=bool)
        offset += len(part["left"])
    cat = {k: np.concatenate([pt[k] for pt in parts]) for k in parts[0] if k != "root"}
    roots = [pt["root"] for pt in parts]
    while len(roots) > 1:
        # Virtual node above two roots (refined first, never bounded). Children must be consecutive
        # (right = left + 1): they are copies of the two roots, appended at virt + 1 and virt + 2.
        r0, r1 = roots[0], roots[1]
        virt = len(cat["left"])
        extra = {k: np.concatenate([cat[k][[r0]], cat[k][[r0]], cat[k][[r1]]]) for k in cat}
        w0, w1 = cat["weight"][r0], cat["weight"][r1]
        pick0 = rng.random() < (w0 / (w0 + w1) if w0 + w1 > 0 else 1.0)
        extra["left"][0] = virt + 1
        extra["rep"][0] = cat["rep"][r0] if pick0 else cat["rep"][r1]
        for k in ("weight", "bound_smooth", "bound_glossy", "intensity", "size"):
            extra[k][0] = cat[k][r0] + cat[k][r1]
        extra["bmin"][0] = np.minimum(cat["bmin"][r0], cat["bmin"][r1])
        extra["bmax"][0] = np.maximum(cat["bmax"][r0], cat["bmax"][r1])
        extra["cos_cone"][0] = extra["cos_lobe"][0] = -1.0
        extra["depth"][0] = -1
        extra["virtual"][0] = True
        cat = {k: np.concatenate([cat[k], extra[k]]) for k in cat}
        roots = [virt] + roots[2:]
    f32 = np.float32
    return LightTree(
        left=cat["left"], rep=cat["rep"], bmin=cat["bmin"].astype(f32), bmax=cat["bmax"].astype(f32),
        axis=cat["axis"].astype(f32), cos_cone=cat["cos_cone"].astype(f32),
        lobe_axis=cat["lobe_axis"].astype(f32), cos_lobe=cat["cos_lobe"].astype(f32), weight=cat["weight"],
        bound_smooth=cat["bound_smooth"], bound_glossy=cat["bound_glossy"],
        intensity=cat["intensity"].astype(f32), directional=cat["directional"].astype(bool),
        size=cat["size"], depth=cat["depth"], virtual=cat["virtual"], root=int(roots[0]))


def light_tree_from_vpls(vpls: VPLs, diagonal: float, seed: int = 0, normal_scale: float = 0.125,
                         lobe_scale: float = 0.25, middle: bool = True, split_glossy: bool = False,
                         scene: mi.Scene | None = None) -> LightTree:
    """The light tree(s) of a VPL set; ``normal_scale`` and ``lobe_scale`` are relative to the diagonal.

    ``scene`` (optional) lets point-light bounds use each emitter's axis (spot lights).
    """
    host = vpl_emission_scales(vpls, scene)
    v = vpls.to_numpy()
    host.update(kind=v["kind"], p=v["p"], intensity=v["intensity"])
    return build_light_tree(host, normal_scale * diagonal, seed, lobe_scale * diagonal, middle, split_glossy)
