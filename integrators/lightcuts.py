"""``<integrator type="lightcuts">``: lightcuts (Walter et al. 2005), the tree-based many-lights baseline.

For every gather point i (row of A) a *cut* through the light tree (:mod:`lightslice_mi.lightcuts.tree`)
partitions the n VPLs into clusters C; the row sum is estimated as

    I(i) = sum_j A(i, j)  ~  sum_{C in cut} (W_C / w_rep(C)) A(i, rep(C))        (Walter eq. 2)

and the cut is refined from the root, always splitting the cluster with the largest error bound

    e_C(i) = Y(M_C(i) * E_C(i)) cos_C(i) cosE_C(i) G_C(i)                        (Walter section 4.2)

until every bound is below ``error`` x the current estimate Y(I(i)) or the cut holds ``max_cut``
clusters (Y = luminance, products per colour channel). The factors:

* G_C = 1 / max(d_C^2, d_min^2), d_C the distance from the gather point to the node's box (the clamp
  of A); 1 for directional lights.
* cos_C: Walter's box-cone bound of the receiver cosine over the node's box (of positions seen from
  the gather point, or of directions); |cos| for transmissive receivers.
* cosE_C: emitter cosine bound from the node's normal cone against the directions box -> gather point.
* E_C: emission bound, the node's smooth part plus each glossy excess level whose lobe cone (members'
  lobe directions widened by the level's ring angle) can contain a direction box -> gather point.
* M_C: material bound beta_i f_i(w) (cosine excluded): for BSDFs without a glossy lobe, its value at
  the normal, exact for Lambertian surfaces. For glossy BSDFs, in addition, a probe at the candidate
  direction (box direction closest to the mirror direction, box centre, two corners, box point closest
  to the mirrored ray) whose half vector is closest to the normal, where microfacet lobes peak; its
  excess over the normal's level is multiplied by ``GLOSSY_SAFETY``. Mitsuba BSDFs are black boxes: this
  glossy bound, like the VPL-side lobe profile, is a heuristic and *not* strictly conservative (a lobe
  can peak between the probes). For Lambertian scenes the bound is conservative (tested against exact
  cluster sums).

Implementation. Each gather point is one SIMD lane of a single symbolic ``dr.while_loop`` (one kernel
per batch of gather points; no Python loop over pixels or over refinement steps). A lane keeps its
cut in Dr.Jit *local memory*: a binary max-heap of (bound, node, value) for the clusters that can still
be refined; leaves (exact, A(i, j) itself) and clusters with a zero bound leave the heap and their
values are summed (the heap's values are summed exactly at the end; the running sum only steers the
threshold). A step pops the top cluster, replaces it by its two children and pushes those that can be
refined. The child that shares the parent's representative reuses the parent's value scaled by
W_child / W_parent (Walter's trick), so a step traces exactly one shadow ray, for the other child, and
none when that child's bound is zero. The cut starts at a virtual node above the trees (refined first).

Per-sample cuts, not multidimensional lightcuts (Walter et al. 2006): MDLC builds a gather tree over the
samples of a pixel and refines (gather node, light node) pairs. Even if all s samples of a pixel could
share the largest of their s per-sample cuts, the ray count would drop by sum_s cut_s / max_s cut_s,
at most s and 1 at 1 spp, before MDLC's looser gather-cluster bounds (material, cosine and distance over
a box of gather points) take part of it back; at the 1-4 spp of this project's renders the gain is
small (docs/design.md). Walter et al. report large gains at 32-256 samples per pixel.
"""

from __future__ import annotations

import math
import time
from typing import Any

import drjit as dr
import mitsuba as mi
from lightslice_mi.integrators.base import BASE_NAMES, ManyLightsIntegrator
from lightslice_mi.integrators.properties import Prop, parameter_table

from lightslice_mi.backend.jit import set_llvm_block_size
from lightslice_mi.core.color import luminance
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.lightcuts.tree import (
    INVALID,
    LOBE_RINGS,
    DrLightTree,
    box_cos_bound,
    light_tree_from_vpls,
)

#: Multiplier of the probed material bound of glossy BSDFs (see the module docstring).
GLOSSY_SAFETY = 2.0
#: Largest heap per gather point, in clusters: the heap lives in per-lane local memory (stack).
HEAP_CAPACITY = 8192
#: Gather points per kernel launch (progress granularity; memory does not depend on it).
BATCH = 1 << 16


class Receivers:
    """Per-gather-point data of the bounds, for the gather points i (one lane each).

    The frame is the shading normal on the viewer's side (reflection lobes live there); ``m0`` is the
    material bound at the normal, beta_i f_i(n) per channel (exact for Lambertian BSDFs).
    """

    def __init__(self, A: TransportMatrix, i: mi.UInt32) -> None:
        gp = A.gp
        si = dr.gather(mi.SurfaceInteraction3f, gp.si, i)
        bsdf = dr.gather(mi.BSDFPtr, gp.bsdf, i)
        beta = dr.gather(mi.Spectrum, gp.throughput, i)
        ctx = mi.BSDFContext()
        side = dr.select(si.wi.z < 0, -1.0, 1.0)
        self.ng = si.sh_frame.n * side
        self.t1, self.t2 = mi.coordinate_system(self.ng)
        flags = bsdf.flags()
        self.glossy = mi.has_flag(flags, mi.BSDFFlags.Glossy)
        self.trans = (mi.has_flag(flags, mi.BSDFFlags.DiffuseTransmission)
                      | mi.has_flag(flags, mi.BSDFFlags.GlossyTransmission))
        f_n = bsdf.eval(ctx, si, mi.Vector3f(0, 0, side))
        f_t = bsdf.eval(ctx, si, mi.Vector3f(0, 0, -side), self.trans)
        self.m0 = beta * dr.maximum(f_n, f_t)
        wi_w = si.to_world(si.wi)
        self.refl = 2.0 * dr.dot(self.ng, wi_w) * self.ng - wi_w
        self.wi_world = wi_w
        self.r1, self.r2 = mi.coordinate_system(self.refl)
        self.x = mi.Point3f(si.p)
        self.si, self.bsdf, self.beta = si, bsdf, beta
        self.dmin2 = dr.opaque(mi.Float, A.d_min * A.d_min)
        dr.eval(si, bsdf, beta, self.ng, self.t1, self.t2, self.glossy, self.trans, self.m0, self.refl,
                self.r1, self.r2, self.wi_world)


def node_bound(T: DrLightTree, rcv: Receivers, node: mi.UInt32, active: mi.Bool | bool = True,
               probe: mi.Bool | bool = True) -> mi.Float:
    """Upper bound e_C(i) of a cluster's contribution to its gather point (module docstring)."""
    active = mi.Bool(active)
    probe = mi.Bool(probe)
    x = rcv.x
    bmin = dr.gather(mi.Point3f, T.bmin, node, active)
    bmax = dr.gather(mi.Point3f, T.bmax, node, active)
    is_dir = dr.gather(mi.Bool, T.directional, node, active)
    c = (bmin + bmax) * 0.5
    h = (bmax - bmin) * 0.5
    rel = dr.select(is_dir, mi.Vector3f(c), c - x)  # box of directions seen from x
    cos_g = box_cos_bound(rcv.ng, rcv.t1, rcv.t2, rel, h, rcv.trans)
    dd = dr.maximum(dr.maximum(bmin - x, x - bmax), 0.0)
    geom = dr.select(is_dir, 1.0, dr.rcp(dr.maximum(dr.maximum(dr.squared_norm(dd), rcv.dmin2), 1e-30)))
    # Emitter side: normal cone (axis, half-angle theta) against the directions box -> x.
    axis = dr.gather(mi.Vector3f, T.axis, node, active)
    cos_c = dr.gather(mi.Float, T.cos_cone, node, active)
    sin_c = dr.gather(mi.Float, T.sin_cone, node, active)
    a1, a2 = mi.coordinate_system(axis)
    ce = box_cos_bound(axis, a1, a2, -rel, h, False)
    cos_e = dr.select((cos_c <= -0.999999) | (ce >= cos_c) | is_dir, 1.0,
                      dr.maximum(ce * cos_c + dr.safe_sqrt(1.0 - ce * ce) * sin_c, 0.0))
    # Glossy VPL lobes: gamma = smallest angle between the lobe cone's axis and the directions box -> x;
    # every member's lobe direction is at least delta = gamma - theta away, so level k (the excess
    # within LOBE_RINGS[k + 1] degrees of the lobe) counts only if delta < LOBE_RINGS[k + 1].
    lax = dr.gather(mi.Vector3f, T.lobe_axis, node, active)
    cos_l = dr.gather(mi.Float, T.cos_lobe, node, active)
    sin_l = dr.gather(mi.Float, T.sin_lobe, node, active)
    l1, l2 = mi.coordinate_system(lax)
    cos_gamma = box_cos_bound(lax, l1, l2, -rel, h, False)
    full = cos_l <= -0.999999
    emit = dr.gather(mi.Spectrum, T.bound_smooth, node, active)
    for k, level in enumerate(T.bound_glossy):
        a = math.radians(LOBE_RINGS[k + 1])
        # cos(theta + a), or -1 once theta + a >= pi
        cos_ta = dr.select(cos_l <= -math.cos(a), -1.0, cos_l * math.cos(a) - sin_l * math.sin(a))
        inside = full | (cos_gamma > cos_ta)
        emit += dr.select(inside, dr.gather(mi.Spectrum, level, node, active), 0.0)
    # Material bound for glossy BSDFs: microfacet lobes peak where the half vector h = (w_i + w) / |..|
    # is closest to the normal. Candidates: the box direction closest to the mirror direction, the
    # box point closest to the mirrored ray, the box centre and two corners; the BSDF is probed at the
    # candidate with the largest n . h (one call), and its excess over the diffuse level at the normal
    # is multiplied by GLOSSY_SAFETY. ``probe=False`` is for leaves: they
    # are exact anyway and their bound only decides whether to trace, so no probes are needed.
    g_act = active & rcv.glossy & probe
    refl = rcv.refl
    w_c = dr.normalize(rel)
    cr = box_cos_bound(refl, rcv.r1, rcv.r2, rel, h, False)
    perp = w_c - dr.dot(w_c, refl) * refl
    plen = dr.norm(perp)
    w_s = dr.select((cr >= 0.99999) | (plen < 1e-6), refl,
                    refl * cr + perp * (dr.safe_sqrt(1.0 - cr * cr) / dr.maximum(plen, 1e-6)))
    origin = dr.select(is_dir, mi.Point3f(0.0), x)
    t_r = dr.maximum(dr.dot(rel, refl), 0.0)
    # The box corners farthest along and against the normal (rising above / dipping below the
    # mirror direction moves the half vector towards / away from the normal at grazing angles).
    up = mi.Point3f(dr.select(rcv.ng > 0, bmax, bmin))
    down = mi.Point3f(dr.select(rcv.ng > 0, bmin, bmax))
    cands = [w_c, dr.normalize(dr.clip(origin + refl * t_r, bmin, bmax) - origin),
             dr.normalize(up - origin), dr.normalize(down - origin)]
    wi_w = rcv.wi_world

    def score(w: mi.Vector3f) -> mi.Float:
        return dr.dot(rcv.ng, dr.normalize(wi_w + w))

    w_h, s_h = w_s, score(w_s)
    for w in cands:
        sw = score(w)
        w_h = dr.select(sw > s_h, w, w_h)
        s_h = dr.maximum(sw, s_h)
    si = rcv.si
    lh = si.to_local(w_h)
    f_gl = rcv.beta * rcv.bsdf.eval(mi.BSDFContext(), si, lh, g_act) / dr.maximum(dr.abs(lh.z), 1e-2)
    m_gl = dr.maximum(rcv.m0, f_gl + (GLOSSY_SAFETY - 1.0) * dr.maximum(f_gl - rcv.m0, 0.0))
    # Without probes a glossy receiver's bound only says whether the geometry allows a contribution.
    mat = dr.select(g_act, m_gl, dr.select(rcv.glossy, 1.0, rcv.m0))
    b = luminance(mat * emit) * cos_g * cos_e * geom
    # NaN only from 0 x inf (an empty cluster): no contribution. Virtual nodes (above several
    # trees) have no meaningful box: always refine them.
    b = dr.select(dr.gather(mi.Bool, T.virtual, node, active), dr.inf, b)
    return dr.select(active & ~dr.isnan(b), b, 0.0)


class LightcutsIntegrator(ManyLightsIntegrator):
    PROPERTIES = (
        Prop("error", float, 0.01, "Relative error threshold: refine until every cluster's bound is below\n"
             "``error`` x the gather point's estimate (the paper uses 0.02, its tables 0.01).", 0.0,
             low_open=True),
        Prop("max_cut", int, 1000, "Largest cut (clusters per gather point); 0 means unlimited (n VPLs,\n"
             "but at most 8192 clusters awaiting refinement).", 0, 50_000_000),
    )
    __doc__ = """Lightcuts (Walter et al. 2005) over the VPLs of the scene, per gather point (module doc).

""" + parameter_table(PROPERTIES, BASE_NAMES)

    plugin_name = "lightcuts"

    # ---------------------------------------------------------------------------------------------
    def solve(self, A: TransportMatrix, seed: int, stats: dict[str, Any]) -> mi.Spectrum:
        t0 = time.perf_counter()
        tree = light_tree_from_vpls(A.vpls, A.diagonal, seed, scene=A.scene)
        T = tree.to_dr()
        dr.sync_thread()
        t_tree = time.perf_counter() - t0

        t0 = time.perf_counter()
        n = A.n
        max_cut = self.max_cut if self.max_cut > 0 else n  # a cut never exceeds n clusters
        cap = max(1, min(max_cut, n, HEAP_CAPACITY))
        out = dr.zeros(mi.Spectrum, A.m)
        sizes = dr.zeros(mi.UInt32, A.m)
        idx = dr.compress(A.gp.valid)
        m_valid = dr.width(idx)
        total_rays = 0
        total_cut = 0
        largest = 0
        old_block = set_llvm_block_size(512)
        try:
            for b0 in range(0, m_valid, BATCH):
                cur = min(BATCH, m_valid - b0)
                i = dr.gather(mi.UInt32, idx, dr.arange(mi.UInt32, cur) + dr.opaque(mi.UInt32, b0))
                value, cut, rays = self._refine(A, T, i, max_cut, cap)
                # One kernel for the three outputs of the loop (scattering them unevaluated would
                # replay the whole refinement once per output).
                dr.eval(value, cut, rays)
                dr.scatter(out, value, i)
                dr.scatter(sizes, cut, i)
                dr.eval(out, sizes)
                total_rays += int(dr.sum(mi.UInt64(rays))[0]) if dr.width(rays) else 0
                total_cut += int(dr.sum(mi.UInt64(cut))[0]) if dr.width(cut) else 0
                largest = max(largest, int(dr.max(cut)[0]) if dr.width(cut) else 0)
                if A.progress is not None:
                    A.progress("cuts", (b0 + cur) / max(m_valid, 1))
        finally:
            if old_block is not None:
                set_llvm_block_size(old_block)
        dr.sync_thread()
        t_cuts = time.perf_counter() - t0
        A.stats.add("cuts", total_rays, t_cuts)
        stats["times"] = {"tree": t_tree, "cuts": t_cuts}
        stats["avg_cut_size"] = total_cut / max(m_valid, 1)
        stats["largest_cut"] = largest
        stats["max_cut"] = max_cut
        stats["error"] = self.error
        stats["tree_nodes"] = tree.num_nodes
        self.last_cut_sizes = sizes
        return out

    # ---------------------------------------------------------------------------------------------
    def _refine(self, A: TransportMatrix, T: DrLightTree, i: mi.UInt32, max_cut: int,
                cap: int) -> tuple[mi.Spectrum, mi.UInt32, mi.UInt32]:
        """Lightcut of every gather point i (one lane each): (estimate, cut size, shadow rays)."""
        lanes = dr.width(i)
        rcv = Receivers(A, i)
        err = dr.opaque(mi.Float, self.error)
        max_cut_o = dr.opaque(mi.UInt32, min(max_cut, 0xFFFFFFFF))

        def bound(node: mi.UInt32, active: mi.Bool, probe: mi.Bool | bool = True) -> mi.Float:
            return node_bound(T, rcv, node, active, probe)

        def ratio(node: mi.UInt32, active: mi.Bool) -> mi.Float:
            """W_C / w_rep(C): 1 exactly for leaves."""
            w = dr.gather(mi.Float, T.weight, node, active)
            wr = dr.gather(mi.Float, T.rep_weight, node, active)
            leaf = dr.gather(mi.UInt32, T.left, node, active) == INVALID
            return dr.select(leaf, 1.0, dr.select(wr > 0, w / wr, 0.0))

        # Root: one cluster (a virtual one above the oriented and directional trees if both exist).
        root = dr.zeros(mi.UInt32, lanes) + dr.opaque(mi.UInt32, T.root)
        rep_root = dr.gather(mi.UInt32, T.rep, root)
        v_root = A.element(i, rep_root, True) * ratio(root, True)
        root_leaf = dr.gather(mi.UInt32, T.left, root) == INVALID
        b_root = dr.select(root_leaf, 0.0, bound(root, mi.Bool(True)))
        push_root = b_root > 0
        hb = dr.alloc_local(mi.Float, cap)
        hn = dr.alloc_local(mi.UInt32, cap)
        hv = dr.alloc_local(mi.Spectrum, cap)
        hb[0] = b_root
        hn[0] = root
        hv[0] = v_root
        nheap = dr.select(push_root, mi.UInt32(1), mi.UInt32(0))
        ncut = mi.UInt32(1) + dr.zeros(mi.UInt32, lanes)
        final = dr.select(push_root, 0.0, v_root)
        hsum = dr.select(push_root, v_root, 0.0)
        rays = mi.UInt32(1) + dr.zeros(mi.UInt32, lanes)

        def cond(nheap, ncut, final, hsum, rays, hb, hn, hv):
            top = hb.read(0, nheap > 0)
            return (nheap > 0) & (top > err * luminance(final + hsum)) & (ncut < max_cut_o) & (nheap < cap)

        def body(nheap, ncut, final, hsum, rays, hb, hn, hv):
            node = hn.read(0)
            vpar = hv.read(0)
            left = dr.gather(mi.UInt32, T.left, node)
            right = left + 1
            rep_p = dr.gather(mi.UInt32, T.rep, node)
            same_left = dr.gather(mi.UInt32, T.rep, left) == rep_p
            cs = dr.select(same_left, left, right)
            co = dr.select(same_left, right, left)
            w_n = dr.gather(mi.Float, T.weight, node)
            w_s = dr.gather(mi.Float, T.weight, cs)
            v_s = vpar * dr.select(w_n > 0, w_s / w_n, 0.0)
            leaf_s = dr.gather(mi.UInt32, T.left, cs) == INVALID
            leaf_o = dr.gather(mi.UInt32, T.left, co) == INVALID
            # A leaf sharing the parent's representative is exact: no bound needed. The other child's
            # bound decides whether its ray is traced (and, unless it is a leaf, its refinement).
            b_s = bound(cs, ~leaf_s)
            b_o = bound(co, mi.Bool(True), ~leaf_o)
            trace = b_o > 0
            rep_o = dr.gather(mi.UInt32, T.rep, co)
            v_o = A.element(i, rep_o, trace) * ratio(co, trace)
            rays += dr.select(trace, 1, 0)
            push_s = ~leaf_s & (b_s > 0)
            push_o = ~leaf_o & (b_o > 0)
            zero = dr.zeros(mi.Spectrum, lanes)
            hsum = hsum - vpar + dr.select(push_s, v_s, zero) + dr.select(push_o, v_o, zero)
            final = final + dr.select(push_s, zero, v_s) + dr.select(push_o, zero, v_o)
            ncut += 1

            # Replace the top by the same-rep child, or pop it (move the last entry to the top).
            last = nheap - 1
            xb = dr.select(push_s, b_s, hb.read(last))
            xn = dr.select(push_s, cs, hn.read(last))
            xv = dr.select(push_s, v_s, hv.read(last))
            nheap = dr.select(push_s, nheap, last)

            def down_cond(pos, going, hb, hn, hv):
                return going

            def down_body(pos, going, hb, hn, hv):
                c = 2 * pos + 1
                has_c = c < nheap
                has_c2 = (c + 1) < nheap
                bc = hb.read(c, has_c)
                bc2 = hb.read(c + 1, has_c2)
                pick2 = has_c2 & (bc2 > bc)
                cm = dr.select(pick2, c + 1, c)
                bm = dr.select(pick2, bc2, bc)
                move = has_c & (bm > xb)
                hb.write(bm, pos, move)
                hn.write(hn.read(cm, move), pos, move)
                hv.write(hv.read(cm, move), pos, move)
                return dr.select(move, cm, pos), move, hb, hn, hv

            pos, _, hb, hn, hv = dr.while_loop((dr.zeros(mi.UInt32, lanes), nheap > 0, hb, hn, hv),
                                               down_cond, down_body)
            has_any = nheap > 0
            hb.write(xb, pos, has_any)
            hn.write(xn, pos, has_any)
            hv.write(xv, pos, has_any)

            # Push the other child (sift up).
            def up_cond(pos, going, hb, hn, hv):
                return going & (pos > 0)

            def up_body(pos, going, hb, hn, hv):
                parent = (pos - 1) // 2
                bp = hb.read(parent)
                move = bp < b_o
                hb.write(bp, pos, move)
                hn.write(hn.read(parent, move), pos, move)
                hv.write(hv.read(parent, move), pos, move)
                return dr.select(move, parent, pos), move, hb, hn, hv

            pos, _, hb, hn, hv = dr.while_loop((mi.UInt32(nheap), push_o, hb, hn, hv), up_cond, up_body)
            hb.write(b_o, pos, push_o)
            hn.write(co, pos, push_o)
            hv.write(v_o, pos, push_o)
            nheap = dr.select(push_o, nheap + 1, nheap)
            return nheap, ncut, final, hsum, rays, hb, hn, hv

        state = (nheap, ncut, final, hsum, rays, hb, hn, hv)
        nheap, ncut, final, hsum, rays, hb, hn, hv = dr.while_loop(state, cond, body)

        # Exact sum of the clusters left in the heap (the running hsum only steered the threshold).
        def sum_cond(k, acc, hv):
            return k < nheap

        def sum_body(k, acc, hv):
            return k + 1, acc + hv.read(k), hv

        _, acc, _ = dr.while_loop((dr.zeros(mi.UInt32, lanes), dr.zeros(mi.Spectrum, lanes), hv),
                                  sum_cond, sum_body)
        return final + acc, ncut, rays


mi.register_integrator("lightcuts", lambda props: LightcutsIntegrator(props))
