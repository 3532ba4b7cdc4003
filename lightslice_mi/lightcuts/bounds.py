"""Lightcuts' error bounds (Walter et al. 2005, section 4.2): an upper bound of a cluster's contribution.

For a gather point i and a light-tree node C (:mod:`lightslice_mi.lightcuts.tree`), the bound is

    e_C(i) = Y(M_C(i) * E_C(i)) cos_C(i) cosE_C(i) G_C(i)

(Y = luminance, products per colour channel). The factors:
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
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi

from lightslice_mi.core.color import luminance
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.lightcuts.tree import LOBE_RINGS, DrLightTree, box_cos_bound

#: Multiplier of the probed material bound of glossy BSDFs (see the module docstring).
GLOSSY_SAFETY = 2.0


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
