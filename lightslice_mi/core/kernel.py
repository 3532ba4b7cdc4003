"""Stage 0c: the matrix-element kernel A(i, j), shared by every integrator.

    A(i, j) = beta_i  f_i(w_o, w_ij) |n_i . w_ij|  G(i, j)  E_j(-w_ij)  V(i, j)

with beta_i the camera-path weight of gather point i, f_i its BSDF (Mitsuba's ``eval`` includes the
cosine), G the clamped geometry term 1 / max(d^2, d_min^2) (1 for directional VPLs), E_j the VPL's
emission towards the gather point (:class:`~lightslice_mi.core.vpl.VPLKind`) and V a shadow ray.
V is 0 or 1, except across smooth glass (:func:`passes_light`): a shadow ray goes straight through a
surface whose BSDF has only delta transmission (``dielectric``, ``thindielectric``, ``null``) and V takes
the product of their transmittances, up to ``MAX_GLASS_CROSSINGS`` of them: the BSDF's own (Fresnel
and ``specular_transmittance``) for a thin sheet; for each face of a solid pane of ``dielectric``
(1 - F) / sqrt(1 - F^2), so that its two faces give a slab's (1 - F) / (1 + F), internal
reflections included. That neglects only the small lateral shift through a flat pane (a window):
light reaches a room through its glazing, where a plain shadow ray would stop at the pane. Curved
glass transmits along the straight line, not along the refracted one.

d_min = ``clamp`` x the diagonal of the box the gather points fill (:mod:`lightslice_mi.core.region`), so the
clamp means the same length inside a room whether or not a large site or sky dome surrounds it: clamping
bounds the 1/d^2 spike next to VPLs at the price of some lost energy in corners.

The kernel is evaluated symbolically for arbitrary (row, column) index arrays, and
:meth:`TransportMatrix.accumulate` drives it in chunks of at most ``chunk`` elements, each chunk one
fused kernel (index arithmetic, gathers, BSDF calls, shadow ray and per-row reduction), so memory stays
bounded whatever m x n.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.color import luminance
from lightslice_mi.core.gather import GatherPoints
from lightslice_mi.core.region import camera_region
from lightslice_mi.core.vpl import VPLKind, VPLs
from lightslice_mi.errors import LightsliceError

#: Default number of matrix elements per fused kernel launch.
DEFAULT_CHUNK = 1 << 23
#: Fewest rows in a tile of :meth:`TransportMatrix.accumulate`: runs of rows long enough to fill
#: SIMD packets with rays towards one column.
MIN_TILE_ROWS = 256
#: Lanes per launch of :meth:`TransportMatrix.accumulate_rows`, and fewest lanes of a launch (a lane is
#: a row and a run of its slots): enough blocks for every thread.
ROWS_PER_LAUNCH = 1 << 18
MIN_LANES = 1 << 17
#: Most glass surfaces a shadow ray crosses (a double-glazed window is four interfaces).
MAX_GLASS_CROSSINGS = 8
#: Glass shapes whose own bounding boxes gate the glass queries of a shadow ray (beyond: their union),
#: and the boxes' padding as a fraction of the scene diagonal.
MAX_GLASS_BOXES = 16
GLASS_BOX_PAD = 1e-4

PairFn = Callable[[mi.UInt32, mi.UInt32], tuple[mi.UInt32, mi.Float, mi.Bool]]
#: Rows i (with their :class:`Row`) -> their slot map k -> (j, w, active): what the map needs of
#: the rows is gathered once per row, outside the loop over slots (:meth:`TransportMatrix.accumulate_rows`).
RowPairs = Callable[[mi.UInt32, "Row"], Callable[[mi.UInt32], tuple[mi.UInt32, mi.Float, mi.Bool]]]
#: Rows i (with their :class:`Row`) -> a test (j, shadow ray) -> whether the pair is left out, applied
#: after the VPL's gathers and before any BSDF call or ray (:meth:`TransportMatrix.element_at`).
LeaveFor = Callable[[mi.UInt32, "Row"], Callable[[mi.UInt32, "ShadowRay"], mi.Bool]]
#: (row, slot) -> (weighted value, mask): a stage's own evaluation of its slots (see ``accumulate``).
EvalFn = Callable[[mi.UInt32, mi.UInt32], tuple[mi.Spectrum, mi.Bool]]


@dataclass
class ElementStats:
    """Counters of the work done by the kernel, per stage (elements = (row, column) pairs requested,
    i.e. shadow rays; pairs a stage masks out are not counted)."""

    elements: int = 0
    launches: int = 0
    seconds: float = 0.0
    by_stage: dict = field(default_factory=dict)

    def add(self, stage: str, elements: int, seconds: float) -> None:
        self.elements += elements
        self.launches += 1
        self.seconds += seconds
        e, s = self.by_stage.get(stage, (0, 0.0))
        self.by_stage[stage] = (e + elements, s + seconds)


def add_rows(out: mi.Spectrum, value: mi.Spectrum, i: mi.UInt32) -> None:
    """out[i] += value, for lanes listed row by row (each row's lanes consecutive), in a fixed order.

    A scatter of float additions is not deterministic: a row whose lanes fall into two of the
    kernel's thread blocks is added to by two threads in either order, and the image changes in its
    last bits from run to run. Here one lane per run of equal i sums its values in lane order, and
    the runs' sums go to distinct rows.
    """
    n = dr.width(i)
    if n == 0:
        return
    dr.eval(value, i)
    lane = dr.arange(mi.UInt32, n)
    first = (lane == 0) | (dr.gather(mi.UInt32, i, dr.maximum(lane, 1) - 1) != i)
    start = dr.compress(first)
    runs = dr.width(start)
    nxt = dr.arange(mi.UInt32, runs) + 1
    inside = nxt < dr.opaque(mi.UInt32, runs)  # opaque: one kernel whatever the count
    end = dr.select(inside, dr.gather(mi.UInt32, start, nxt, inside), dr.opaque(mi.UInt32, n))

    def body(k, acc):
        return k + 1, acc + dr.gather(mi.Spectrum, value, k)

    _, acc = dr.while_loop((mi.UInt32(start), dr.zeros(mi.Spectrum, runs)), lambda k, _: k < end, body)
    # Direct mode: the rows are distinct, and the default mode for small targets writes the target's
    # size into the kernel (one kernel per frame size)
    dr.scatter_reduce(dr.ReduceOp.Add, out, acc, dr.gather(mi.UInt32, i, start), mode=dr.ReduceMode.Direct)
    dr.eval(out)


def _side_normal(si: mi.SurfaceInteraction3f) -> mi.Vector3f:
    """Shading normal flipped to the side w_i lies on (what a two-sided Lambertian lobe faces)."""
    side = dr.select(mi.Frame3f.cos_theta(si.wi) >= 0, 1.0, -1.0)
    return mi.Vector3f(si.sh_frame.n) * side


def coherent_order(spp: int, group: np.ndarray | None = None, keep: np.ndarray | None = None) -> mi.UInt32:
    """Rows sorted by (``group``, sample t = i mod ``spp``), image order within, for
    :meth:`TransportMatrix.accumulate`: rows that share a group and a sample share their
    representatives (e.g. a slice S_i's gather points of sample t), so neighbouring lanes trace
    towards the same VPL. Rows where ``keep`` is False are left out (they contribute nothing)."""
    m = len(group) if group is not None else len(keep)
    idx = np.arange(m, dtype=np.int64)
    key = idx % spp if group is None else group.astype(np.int64) * spp + idx % spp
    if keep is not None:
        idx, key = idx[keep], key[keep]
    return mi.UInt32(idx[np.argsort(key, kind="stable")].astype(np.uint32))


#: (scene, its opaque shapes' scene, its glass's scene) of the last scene split (:func:`_split_scene`)
_SPLIT: list[tuple] = []


def _split_scene(scene: mi.Scene, glass: list[bool]) -> tuple[mi.Scene | None, mi.Scene | None]:
    """Two scenes of ``scene``'s shapes, the opaque ones and the glass, for shadow-ray queries only
    (built once per scene: a render makes several matrices of one scene); (None, None) where Mitsuba
    cannot put a shape into another scene (instances of shape groups)."""
    if _SPLIT and _SPLIT[0][0] is scene:
        return _SPLIT[0][1], _SPLIT[0][2]

    def sub(keep: bool) -> mi.Scene:
        shapes = [s for s, g in zip(scene.shapes(), glass, strict=True) if g == keep]
        return mi.load_dict({"type": "scene", **{f"shape_{k}": s for k, s in enumerate(shapes)}})

    try:
        _SPLIT[:] = [(scene, sub(False), sub(True))]
    except RuntimeError:
        _SPLIT[:] = [(scene, None, None)]
    return _SPLIT[0][1], _SPLIT[0][2]


def _shadow_ray(it: mi.Interaction3f, p: mi.Point3f, w: mi.Vector3f, is_dir: mi.Bool) -> mi.Ray3f:
    """The shadow ray from ``it`` to ``p``, or along ``w`` where ``is_dir``."""
    return dr.select(is_dir, it.spawn_ray(w), it.spawn_ray_to(p))


def _glass_boxes(shapes: list[mi.Shape], diagonal: float) -> list[tuple[list[float], list[float]]]:
    """Bounding boxes of the glass shapes, padded by ``GLASS_BOX_PAD`` x the scene diagonal (a flat
    pane's box has no thickness); their union when there are more than ``MAX_GLASS_BOXES``."""
    pad = GLASS_BOX_PAD * diagonal
    boxes = [(np.asarray(b.min) - pad, np.asarray(b.max) + pad) for b in (s.bbox() for s in shapes)]
    if len(boxes) > MAX_GLASS_BOXES:
        boxes = [(np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0))]
    return [(lo.tolist(), hi.tolist()) for lo, hi in boxes]


def _crosses_boxes(ray: mi.Ray3f, boxes: list[tuple[list[float], list[float]]]) -> mi.Bool:
    """The segment [0, maxt] of ``ray`` may cross one of ``boxes`` (slab test; true where the test is
    undefined, so it never rejects a ray that crosses)."""
    inv = dr.rcp(ray.d)
    hit = mi.Bool(False)
    for lo, hi in boxes:
        t0, t1 = (mi.Point3f(lo) - ray.o) * inv, (mi.Point3f(hi) - ray.o) * inv
        near, far = dr.minimum(t0, t1), dr.maximum(t0, t1)
        t_near, t_far = dr.max(near), dr.min(far)
        hit |= ~(t_far < dr.maximum(t_near, 0.0)) & ~(t_near > ray.maxt)
    return hit


def passes_light(bsdf: mi.BSDF | None) -> bool:
    """A shadow ray goes through this BSDF's surface: it has delta transmission (or is ``null``) and no
    diffuse or glossy component (smooth glass, not rough glass or a textured leaf)."""
    if bsdf is None:
        return False
    flags = int(bsdf.flags())
    delta_t = int(mi.BSDFFlags.DeltaTransmission | mi.BSDFFlags.Null)
    return bool(flags & delta_t) and not flags & int(mi.BSDFFlags.Smooth)


class Row(NamedTuple):
    """Gather points i as :meth:`TransportMatrix.element_at` needs them (:meth:`TransportMatrix.row`)."""

    i: mi.UInt32
    active: mi.Bool
    it: mi.SurfaceInteraction3f  # position and geometric normal: the shadow ray's origin
    beta: mi.Spectrum
    depth: mi.UInt32
    lambert: mi.Bool
    f0: mi.Spectrum  # Lambertian rows: f(w_i, n) |cos| at the normal
    ns: mi.Vector3f  # Lambertian rows: the shading normal on the side of w_i
    si: mi.SurfaceInteraction3f  # other rows: the full interaction for the BSDF call
    bsdf: mi.BSDFPtr


class ShadowRay(NamedTuple):
    """The shadow ray of an element: towards ``p``, or along ``w`` where ``is_dir``."""

    p: mi.Point3f
    w: mi.Vector3f
    is_dir: mi.Bool
    active: mi.Bool


class Tile(NamedTuple):
    """A tile of (row, slot) lanes of :meth:`TransportMatrix.accumulate`."""

    rows: mi.UInt32  # positions (in the row order) of the tile's rows
    pos: mi.UInt32  # each lane's row position
    i: mi.UInt32  # each lane's row (gather point)
    k: mi.UInt32  # each lane's slot
    cols: int  # slots per row in this tile
    src: mi.UInt32 | None  # slot-major tiles: the lane of each row-major position
    end: int  # rows done after this tile


class TransportMatrix:
    """The m x n transport matrix A of a scene, gather points x VPLs, evaluated lazily.

    Args:
        scene: the Mitsuba scene (for shadow rays).
        gp: gather points (rows).
        vpls: virtual point lights (columns).
        clamp: distance clamp as a fraction of the camera region's diagonal
            (:attr:`lightslice_mi.core.region.CameraRegion.diagonal`).
        max_depth: longest path length; elements whose path would be longer are zero.
        chunk: elements per fused kernel launch.
    """

    def __init__(self, scene: mi.Scene, gp: GatherPoints, vpls: VPLs, clamp: float, max_depth: int,
                 chunk: int = DEFAULT_CHUNK) -> None:
        self.scene = scene
        self.gp = gp
        self.vpls = vpls
        self.max_depth = max_depth
        bbox = scene.bbox()
        #: the scene's diagonal (the light tree's length scale)
        self.diagonal = float(dr.norm(bbox.extents())) if bbox.valid() else 1.0
        self.region = camera_region(scene, gp)
        self.d_min = clamp * self.region.diagonal
        #: d_min^2 as an opaque value, not a kernel literal: it follows the gather points' box, and a
        #: literal would compile every kernel that evaluates A anew for each frame size and scene
        self.d_min2 = dr.opaque(mi.Float, self.d_min * self.d_min)
        self.chunk = int(chunk)
        self.stats = ElementStats()
        kinds = set(np.unique(np.asarray(vpls.kind)).tolist()) if vpls.count else set()
        self.has_indirect = VPLKind.INDIRECT in kinds
        self.has_point = VPLKind.POINT in kinds
        # Shading normals on the side of w_i, for the closed-form Lambertian BSDFs.
        self._gp_ns = _side_normal(gp.si)
        self._vp_ns = _side_normal(vpls.si)
        dr.eval(self._gp_ns, self._vp_ns)
        shapes = scene.shapes()
        glass = [passes_light(shape.bsdf()) for shape in shapes]
        #: some shape of the scene lets shadow rays through (:func:`passes_light`)
        self.glass = any(glass)
        if self.glass:
            self._opaque_scene, self._glass_scene = _split_scene(scene, glass)
            # where the scene could not be split, the glass is recognised by its shape
            self._glass_shapes = ([] if self._glass_scene is not None else
                                  [mi.ShapePtr(sh) for sh, g in zip(shapes, glass, strict=True) if g])
            self._glass_boxes = _glass_boxes([sh for sh, g in zip(shapes, glass, strict=True) if g],
                                             self.diagonal)
        self.progress: Callable[[str, float], None] | None = None

    @property
    def m(self) -> int:
        return self.gp.m

    @property
    def n(self) -> int:
        return self.vpls.count

    # ------------------------------------------------------------------------------------------
    def row(self, i: mi.UInt32, active: mi.Bool | bool = True) -> Row:
        """What A(i, .) needs of gather points ``i`` (gathered once for any number of columns)."""
        gp = self.gp
        active = mi.Bool(active) & dr.gather(mi.Bool, gp.valid, i, active)
        # A light interaction (position + geometric normal) is all the shadow ray needs; the full
        # SurfaceInteraction is only gathered for non-Lambertian gather points (BSDF call).
        it = dr.zeros(mi.SurfaceInteraction3f)
        it.p = dr.gather(mi.Point3f, gp.si.p, i, active)
        it.n = dr.gather(mi.Normal3f, gp.si.n, i, active)
        lambert = dr.gather(mi.Bool, gp.lambert, i, active)
        lam, exact = active & lambert, active & ~lambert
        return Row(i, active, it, dr.gather(mi.Spectrum, gp.throughput, i, active),
                   dr.gather(mi.UInt32, gp.depth, i, active), lambert,
                   dr.gather(mi.Spectrum, gp.f0, i, lam), dr.gather(mi.Vector3f, self._gp_ns, i, lam),
                   dr.gather(mi.SurfaceInteraction3f, gp.si, i, exact),
                   dr.gather(mi.BSDFPtr, gp.bsdf, i, exact))

    def element(self, i: mi.UInt32, j: mi.UInt32, active: mi.Bool | bool = True,
                visibility: bool = True) -> mi.Spectrum:
        """A(i, j) for index arrays i, j (symbolic; nothing is evaluated here).

        ``visibility=False`` drops V (used by lightcuts' bounds).
        """
        return self.element_at(self.row(i, active), j, True, visibility)[0]

    def element_at(self, row: Row, j: mi.UInt32, active: mi.Bool | bool = True,
                   visibility: bool = True, leave=None) -> tuple[mi.Spectrum, ShadowRay]:
        """A(i, j) for the gather points of ``row`` (:meth:`row`) and columns j, and the shadow ray
        V(i, j) needs (traced here unless ``visibility=False``: :meth:`visible` traces it later).
        ``leave(j, ray)`` (a :data:`LeaveFor`'s test) drops pairs from the VPL's position and
        direction, before the BSDF calls and the ray."""
        vp = self.vpls
        active = row.active & active
        it = row.it
        kind = dr.gather(mi.UInt32, vp.kind, j, active)
        p = dr.gather(mi.Point3f, vp.p, j, active)
        nv = dr.gather(mi.Vector3f, vp.n, j, active)
        intensity = dr.gather(mi.Spectrum, vp.intensity, j, active)
        v_depth = dr.gather(mi.UInt32, vp.depth, j, active)

        is_dir = kind == VPLKind.DIRECTIONAL
        d = p - it.p
        dist2 = dr.squared_norm(d)
        w = dr.select(is_dir, nv, d * dr.rsqrt(dr.maximum(dist2, 1e-30)))
        geom = dr.select(is_dir, 1.0, dr.rcp(dr.maximum(dist2, self.d_min2)))
        if leave is not None:
            active &= ~leave(j, ShadowRay(p, w, is_dir, active))
        active &= (v_depth + row.depth + 2) <= self.max_depth

        # Emission of the VPL towards the gather point (direction -w).
        cos_l = -dr.dot(nv, w)
        emit = dr.select(kind == VPLKind.SURFACE, dr.maximum(cos_l, 0.0), 1.0) * intensity

        # Skip the VPL-side virtual calls entirely when no VPL needs them (a masked vcall still costs).
        is_ind = active & (kind == VPLKind.INDIRECT)
        if self.has_indirect:
            emit = dr.select(is_ind, emit * self._vpl_bsdf(j, w, is_ind), emit)
        is_point = active & (kind == VPLKind.POINT)
        if self.has_point:
            emit = dr.select(is_point, emit * self._point_emission(it, j, is_point), emit)
        active &= dr.any(emit > 0.0)
        f = self._gather_bsdf(row, w, active)
        value = row.beta * f * emit * geom
        active &= dr.any(value > 0.0)
        ray = ShadowRay(p, w, is_dir, active)
        if visibility:
            v = self.visibility(row, ray)
            value = value * v
            active &= dr.any(v > 0.0)
        return dr.select(active, value, 0.0), ray

    def element_kept(self, row: Row, j: mi.UInt32, active: mi.Bool,
                     leave=None) -> tuple[mi.Spectrum, mi.Bool]:
        """:meth:`element_at` with a ``leave`` test (a :data:`LeaveFor`'s), and the mask of the
        pairs of ``active`` it did not leave out (the pairs a stage counts as its own)."""
        if leave is None:
            return self.element_at(row, j, active)[0], active
        kept = [active]

        def left(j: mi.UInt32, ray: ShadowRay) -> mi.Bool:
            out = leave(j, ray)
            kept[0] = active & ~out
            return out

        value, _ = self.element_at(row, j, active, leave=left)
        return value, kept[0]

    def visibility(self, row: Row, ray: ShadowRay) -> mi.Spectrum:
        """V(i, j) of a shadow ray of :meth:`element_at` (0 where the ray is inactive)."""
        if not self.glass:
            return mi.Spectrum(dr.select(self._unoccluded(row.it, ray.p, ray.w, ray.is_dir, ray.active),
                                         1.0, 0.0))
        return self._transmittance(row.it, ray.p, ray.w, ray.is_dir, ray.active)

    def _unoccluded(self, it: mi.SurfaceInteraction3f, p: mi.Point3f, w: mi.Vector3f, is_dir: mi.Bool,
                    active: mi.Bool) -> mi.Bool:
        """V(i, j) as a plain shadow ray from ``it`` to the VPL at ``p`` (along ``w`` if directional)."""
        return mi.Bool(active) & ~self.scene.ray_test(_shadow_ray(it, p, w, is_dir), active)

    def _transmittance(self, it: mi.SurfaceInteraction3f, p: mi.Point3f, w: mi.Vector3f,
                       is_dir: mi.Bool, active: mi.Bool) -> mi.Spectrum:
        """V(i, j) through glass (module docstring): 0 if an opaque surface is in the way, else the
        product of the transmittances of the glass surfaces the shadow ray crosses.

        The opaque test is an any-hit query against the scene without its glass, the crossings
        closest-hit queries against the glass alone: both cost about what a plain shadow ray does.
        Where the scene could not be split, closest hits against the whole scene find both.
        """
        split = self._glass_scene is not None
        query = self._glass_scene if split else self.scene
        glass_shapes = self._glass_shapes
        ctx = mi.BSDFContext(mi.TransportMode.Importance,
                             mi.BSDFFlags.DeltaTransmission | mi.BSDFFlags.Null)
        ray = _shadow_ray(it, p, w, is_dir)
        active = mi.Bool(active)
        if split:
            active &= ~self._opaque_scene.ray_test(ray, active)
        v = dr.select(active, mi.Spectrum(1.0), mi.Spectrum(0.0))
        if split:  # a packet whose rays all pass by the glass skips the loop
            active &= _crosses_boxes(ray, self._glass_boxes)

        def cond(ray, v, crossings, active):
            return active

        def body(ray, v, crossings, active):
            pi = query.ray_intersect_preliminary(ray, False, active)
            hit = active & pi.is_valid()
            through = hit & (crossings < MAX_GLASS_CROSSINGS)
            if not split:
                is_glass = mi.Bool(False)
                for shape in glass_shapes:
                    is_glass |= pi.shape == shape
                through &= is_glass
            si = pi.compute_surface_interaction(ray, mi.RayFlags.All, through)
            # The ray leaves a pane at the angle it entered (not the refracted one, which would give
            # total internal reflection); F(theta_t, 1 / eta) = F(theta_i, eta): evaluate from outside.
            si.wi = dr.select(si.wi.z < 0.0, -si.wi, si.wi)
            bs, weight = si.bsdf().sample(ctx, si, 0.5, mi.Point2f(0.5), through)
            through &= bs.pdf > 0.0
            # Interreflections between a pane's two faces: a pair of interfaces transmits
            # (1 - F)^2 / (1 - F^2) = (1 - F) / (1 + F), not (1 - F)^2. A thin sheet's BSDF (eta 1)
            # already includes them.
            f_r = mi.fresnel(si.wi.z, bs.eta)[0]
            weight = dr.select(bs.eta != 1.0, weight * dr.rsqrt(dr.maximum(1.0 - f_r * f_r, 1e-6)), weight)
            v = dr.select(through, v * weight, dr.select(hit, 0.0, v))
            ray = dr.select(through, _shadow_ray(si, p, w, is_dir), ray)
            return ray, v, crossings + 1, through

        _, v, _, _ = dr.while_loop((ray, v, mi.UInt32(0), active), cond, body,
                                   labels=("ray", "v", "crossings", "active"), label="glass_shadow_ray")
        return v

    def shadow_ray_only(self, i: mi.UInt32, j: mi.UInt32, active: mi.Bool | bool = True,
                        glass: bool = False) -> mi.Spectrum:
        """V(i, j) alone, with only the gathers the ray needs: the raw ray cost of the pairs (i, j),
        what :meth:`element` is measured against (``accumulate(..., raw=True)``). A plain ``ray_test``
        (1 or 0) on the whole scene, or with ``glass`` the queries V makes through glass (the same
        as the plain test in a scene without glass)."""
        it = dr.zeros(mi.SurfaceInteraction3f)
        it.p = dr.gather(mi.Point3f, self.gp.si.p, i, active)
        it.n = dr.gather(mi.Normal3f, self.gp.si.n, i, active)
        p = dr.gather(mi.Point3f, self.vpls.p, j, active)
        w = dr.gather(mi.Vector3f, self.vpls.n, j, active)
        is_dir = dr.gather(mi.UInt32, self.vpls.kind, j, active) == VPLKind.DIRECTIONAL
        if glass and self.glass:
            return self._transmittance(it, p, w, is_dir, mi.Bool(active))
        return mi.Spectrum(dr.select(self._unoccluded(it, p, w, is_dir, active), 1.0, 0.0))

    def _gather_bsdf(self, row: Row, w: mi.Vector3f, active: mi.Bool) -> mi.Spectrum:
        """f_i(w_o, w) |cos| at the row's gather points: closed form where Lambertian, else the BSDF call."""
        f_lambert = row.f0 * dr.maximum(dr.dot(row.ns, w), 0.0)
        exact = active & ~row.lambert
        si = row.si
        return dr.select(row.lambert, f_lambert, row.bsdf.eval(mi.BSDFContext(), si, si.to_local(w), exact))

    def _vpl_bsdf(self, j: mi.UInt32, w: mi.Vector3f, active: mi.Bool) -> mi.Spectrum:
        """f_s(w_i, -w) |cos| of INDIRECT VPLs, in importance mode (the VPL is a light-path vertex)."""
        vp = self.vpls
        lambert = dr.gather(mi.Bool, vp.lambert, j, active)
        lam = active & lambert
        f_lambert = dr.gather(mi.Spectrum, vp.f0, j, lam) * \
            dr.maximum(-dr.dot(dr.gather(mi.Vector3f, self._vp_ns, j, lam), w), 0.0)
        exact = active & ~lambert
        vsi = dr.gather(mi.SurfaceInteraction3f, vp.si, j, exact)
        vbsdf = dr.gather(mi.BSDFPtr, vp.bsdf, j, exact)
        ctx = mi.BSDFContext(mi.TransportMode.Importance)
        return dr.select(lambert, f_lambert, vbsdf.eval(ctx, vsi, vsi.to_local(-w), exact))

    def _point_emission(self, it: mi.SurfaceInteraction3f, j: mi.UInt32, active: mi.Bool) -> mi.Spectrum:
        """Radiant intensity of POINT VPLs towards ``it`` (a spot's falloff included), without 1/d^2."""
        emitter = dr.gather(mi.EmitterPtr, self.vpls.emitter, j, active)
        ds, spec = emitter.sample_direction(mi.Interaction3f(it), mi.Point2f(0.5), active)
        # sample_direction returns I / d^2: undo 1/d^2, the clamped geometry term applies it.
        return spec * dr.square(ds.dist)

    # ------------------------------------------------------------------------------------------
    def accumulate(self, cols_per_row: int, pairs: PairFn | None, rows: int | None = None,
                   stage: str = "elements", out: mi.Spectrum | None = None,
                   order: mi.UInt32 | None = None, raw: bool | str = False, slot_major: bool = True,
                   evaluate: EvalFn | None = None) -> mi.Spectrum:
        """sum_k w(i, k) A(i, j(i, k)) for every row i < ``rows`` (or every row listed in ``order``),
        k < ``cols_per_row``.

        ``pairs(i, k) -> (j, w, active)`` maps (row, slot) index arrays to the column, a weight and a
        mask: e.g. k itself for the brute-force row sum, or a slice's k-th cluster representative.

        Lanes are slot-major by default: consecutive lanes are consecutive rows of ``order`` at the same
        slot k. When neighbouring rows share their k-th column (the gather points of one slice and
        sample, sorted together by :func:`coherent_order`), a SIMD packet's shadow rays leave from
        nearby points towards the same VPL, which Embree traces several times faster than a packet of
        unrelated rays; each tile is then evaluated into a buffer and summed per row in a fixed order
        by a second kernel, so the result does not depend on thread timing. ``slot_major=False`` puts a
        row's slots in consecutive lanes instead: better where the rows are scattered (a pixel subset)
        and the slots are columns along the VPLs' Morton curve. Tiles hold at most ``self.chunk``
        elements; offsets are opaque so every tile reuses one compiled kernel. ``raw=True`` traces only
        the shadow rays of the same pairs (:meth:`shadow_ray_only`), ``raw="glass"`` them and their
        queries through glass. ``evaluate(i, k) -> (value, mask)``
        replaces ``pairs`` where a stage computes its slots' weighted values itself (one shadow ray
        per slot whose mask is set).
        """
        rows = self.m if rows is None else rows
        out = dr.zeros(mi.Spectrum, rows) if out is None else out
        count = rows if order is None else dr.width(order)
        if count == 0 or cols_per_row == 0:
            return out
        active_pairs = dr.zeros(mi.UInt32, count)
        total = count * cols_per_row
        done = 0
        t0 = time.perf_counter()
        for tile in self._lane_tiles(count, cols_per_row, order, slot_major):
            i, cur_k = tile.i, tile.cols
            if evaluate is not None:
                value, act = evaluate(i, tile.k)
            else:
                j, w, act = pairs(i, tile.k)
                value = (self.shadow_ray_only(i, j, act, glass=raw == "glass") if raw else
                         self.element(i, j, act) * w)
            hit = dr.select(act, mi.UInt32(1), mi.UInt32(0))
            if tile.src is not None:  # row-major re-read of the slot-major tile: one block per row
                dr.eval(value, hit)
                value, hit = dr.gather(mi.Spectrum, value, tile.src), dr.gather(mi.UInt32, hit, tile.src)
            if cur_k > 1:
                value = dr.block_reduce(dr.ReduceOp.Add, value, cur_k, mode="symbolic")
                hit = dr.block_reduce(dr.ReduceOp.Add, hit, cur_k, mode="symbolic")
            target = tile.rows if order is None else dr.gather(mi.UInt32, order, tile.rows)
            dr.scatter_reduce(dr.ReduceOp.Add, out, value, target)
            dr.scatter_reduce(dr.ReduceOp.Add, active_pairs, hit, tile.rows)
            dr.eval(out, active_pairs)
            del value, hit
            done += dr.width(tile.rows) * cur_k
            if self.progress is not None:
                # dr.eval only queues the kernel: wait for it, so the bar shows finished work
                dr.sync_thread()
                self.progress(stage, done / total)
        dr.sync_thread()
        requested = int(np.sum(np.asarray(active_pairs, dtype=np.int64)))
        self.stats.add(stage, requested, time.perf_counter() - t0)
        return out

    def accumulate_kept(self, cols_per_row: int, order: mi.UInt32, evaluate: EvalFn,
                        keep: Callable[[mi.UInt32, mi.UInt32], mi.Bool], stage: str,
                        out: mi.Spectrum) -> mi.Spectrum:
        """:meth:`accumulate`'s ``evaluate`` form over only the (row, slot) lanes where ``keep(i, k)``.

        A first kernel per tile evaluates ``keep`` and compacts the kept lanes, in the tile's
        slot-major order; ``evaluate`` then runs on them alone. Where most lanes are dropped and the
        rest cost many operations each, the SIMD packets of the second kernel hold only lanes with
        work. Each row's kept values are summed in lane order (``np.bincount``), so the result does
        not depend on thread timing.
        """
        count = dr.width(order)
        if count == 0 or cols_per_row == 0:
            return out
        requested, done, total = 0, 0, count * cols_per_row
        t0 = time.perf_counter()
        for tile in self._lane_tiles(count, cols_per_row, order, True):
            cur = dr.width(tile.rows)
            sel = dr.compress(keep(tile.i, tile.k))
            if dr.width(sel):
                value, act = evaluate(dr.gather(mi.UInt32, tile.i, sel), dr.gather(mi.UInt32, tile.k, sel))
                local = dr.gather(mi.UInt32, tile.pos, sel) - dr.opaque(mi.UInt32, tile.end - cur)
                dr.eval(value, act, local)
                loc = np.asarray(local)
                sums = [np.bincount(loc, np.asarray(value[c]), cur).astype(np.float32) for c in range(3)]
                target = dr.gather(mi.UInt32, order, tile.rows)
                dr.scatter_reduce(dr.ReduceOp.Add, out, mi.Spectrum(*sums), target)
                dr.eval(out)
                requested += int(np.count_nonzero(np.asarray(act)))
            done += cur * tile.cols
            if self.progress is not None:
                self.progress(stage, done / total)
        dr.sync_thread()
        self.stats.add(stage, requested, time.perf_counter() - t0)
        return out

    def accumulate_rows(self, cols_per_row: int, pairs_for: RowPairs, order: mi.UInt32 | None = None,
                        stage: str = "elements", out: mi.Spectrum | None = None,
                        leave_for: LeaveFor | None = None) -> mi.Spectrum:
        """:meth:`accumulate` with the slots in a loop inside the kernel: one lane per row of ``order``
        (default: every row) and run of its slots, so the row's data (:meth:`row`, and what
        ``pairs_for`` and ``leave_for`` need of it) is gathered once for all its columns and its sum
        stays in a register (no per-element buffer). A pair that ``leave_for``'s test leaves out
        costs no BSDF call or ray and is not counted.

        Consecutive lanes are consecutive rows at the same slot, so where rows share their k-th
        column (a slice's gather points of one sample, :func:`coherent_order`; every row in a brute
        force) a SIMD packet's shadow rays at each step leave from nearby points towards one VPL.
        With fewer rows than ``MIN_LANES`` the slots are split into runs, one lane each, so that every
        thread has work; the runs' sums are added in order. The result does not depend on thread timing.
        """
        count = self.m if order is None else dr.width(order)
        out = dr.zeros(mi.Spectrum, self.m) if out is None else out
        if count == 0 or cols_per_row == 0:
            return out
        t0 = time.perf_counter()
        requested = 0
        runs = max(1, min(cols_per_row, -(-MIN_LANES // count)))
        per_run = -(-cols_per_row // runs)
        rows_per_launch = max(1, ROWS_PER_LAUNCH // runs)
        for r0 in range(0, count, rows_per_launch):
            cur = min(rows_per_launch, count - r0)
            lane = dr.arange(mi.UInt32, cur * runs)
            run = lane // dr.opaque(mi.UInt32, cur)
            pos = lane - run * dr.opaque(mi.UInt32, cur) + dr.opaque(mi.UInt32, r0)
            i = pos if order is None else dr.gather(mi.UInt32, order, pos)
            k0 = run * dr.opaque(mi.UInt32, per_run)
            k1 = dr.minimum(k0 + dr.opaque(mi.UInt32, per_run), dr.opaque(mi.UInt32, cols_per_row))
            row = self.row(i)
            slots = pairs_for(i, row)
            leave = leave_for(i, row) if leave_for is not None else None

            def body(k, acc, hits, row=row, slots=slots, leave=leave):
                j, w, ok = slots(k)
                value, kept = self.element_kept(row, j, ok, leave)
                return k + 1, acc + value * w, hits + dr.select(kept, mi.UInt32(1), mi.UInt32(0))

            width = cur * runs
            state = (mi.UInt32(k0), dr.zeros(mi.Spectrum, width), dr.zeros(mi.UInt32, width))
            _, acc, hits = dr.while_loop(state, lambda k, *_, k1=k1: k < k1, body)
            if runs > 1:  # run-major lanes: re-read row by row, then sum each row's runs in order
                dr.eval(acc)
                rl = dr.arange(mi.UInt32, width)
                rr = rl // dr.opaque(mi.UInt32, runs)
                src = (rl - rr * dr.opaque(mi.UInt32, runs)) * dr.opaque(mi.UInt32, cur) + rr
                acc = dr.block_reduce(dr.ReduceOp.Add, dr.gather(mi.Spectrum, acc, src), runs,
                                      mode="symbolic")
                i = dr.gather(mi.UInt32, i, dr.arange(mi.UInt32, cur))
            dr.scatter_reduce(dr.ReduceOp.Add, out, acc, i)
            total = dr.sum(mi.UInt64(hits), mode="evaluated")  # a launch may hold >= 2^32 pairs
            dr.eval(out, total)
            requested += int(total[0]) if dr.width(total) else 0
            if self.progress is not None:
                dr.sync_thread()
                self.progress(stage, (r0 + cur) / count)
        dr.sync_thread()
        self.stats.add(stage, requested, time.perf_counter() - t0)
        return out

    def _lane_tiles(self, count: int, cols: int, order: mi.UInt32 | None, slot_major: bool):
        """Tiles of at most ``chunk`` (row, slot) lanes for :meth:`accumulate`.

        Yields :class:`Tile` records (opaque offsets: every tile reuses one compiled kernel).
        """
        if slot_major:
            nr = min(count, max(MIN_TILE_ROWS, self.chunk // cols))
            nk = min(cols, max(1, self.chunk // nr))
        else:
            nk = min(cols, self.chunk)
            nr = max(1, min(count, self.chunk // nk))
        for r0 in range(0, count, nr):
            cur_r = min(nr, count - r0)
            local = dr.arange(mi.UInt32, cur_r) + dr.opaque(mi.UInt32, r0)
            for k0 in range(0, cols, nk):
                cur_k = min(nk, cols - k0)
                lane = dr.arange(mi.UInt32, cur_r * cur_k)
                if slot_major:
                    k = lane // dr.opaque(mi.UInt32, cur_r)
                    pos = lane - k * dr.opaque(mi.UInt32, cur_r) + dr.opaque(mi.UInt32, r0)
                    row = lane // dr.opaque(mi.UInt32, cur_k)
                    src = (lane - row * dr.opaque(mi.UInt32, cur_k)) * dr.opaque(mi.UInt32, cur_r) + row
                else:
                    row = lane // dr.opaque(mi.UInt32, cur_k)
                    k = lane - row * dr.opaque(mi.UInt32, cur_k)
                    pos, src = row + dr.opaque(mi.UInt32, r0), None
                i = pos if order is None else dr.gather(mi.UInt32, order, pos)
                yield Tile(local, pos, i, k + dr.opaque(mi.UInt32, k0), cur_k, src, r0 + cur_r)

    def row_sums(self, stage: str = "brute_force") -> mi.Spectrum:
        """Exact I(i) = sum_j A(i, j) for all rows (the reference)."""
        n = self.n

        def pairs_for(i, row):
            return lambda k: (k, mi.Float(1.0), k < n)

        return self.accumulate_rows(n, pairs_for, stage=stage)

    def rows_tensor(self, row_idx: mi.UInt32, stage: str = "rows", mono: bool = False) -> mi.TensorXf:
        """Full rows A(row_idx, :) as a device tensor of shape (r, n, C): C = 3 (RGB), or 1 (a mono
        variant, or the rows' luminance with ``mono``).

        Each chunk is evaluated, then copied into the tensor's storage on the device, so the r x n
        rows never make a round trip through host memory (a scatter from inside the shadow-ray
        kernel is slower: docs/design.md).
        """
        r, n = dr.width(row_idx), self.n
        channels = 1 if mono else dr.size_v(mi.Spectrum)
        if r == 0 or n == 0:
            return mi.TensorXf(dr.zeros(mi.Float, 0), shape=(r, n, channels))
        if r * n * channels >= 2**32:
            raise LightsliceError(f"rows: {r} x {n} x {channels} elements exceed 32-bit indexing; "
                                  "use fewer rows or VPLs")
        flat = dr.empty(mi.Float, r * n * channels)
        t0 = time.perf_counter()
        for row, i, j, done in self._full_row_tiles(row_idx):
            value = self.element(i, j, True)
            if mono:
                value = [luminance(value)]
            dr.eval(value)
            base = (row * dr.opaque(mi.UInt32, n) + j) * channels
            for c in range(channels):
                dr.scatter(flat, value[c], base + c)
            dr.eval(flat)
            if self.progress is not None:
                dr.sync_thread()
                self.progress(stage, done)
        dr.sync_thread()
        self.stats.add(stage, r * n, time.perf_counter() - t0)
        return mi.TensorXf(flat, shape=(r, n, channels))

    def column_sums(self, row_idx: mi.UInt32, stage: str) -> np.ndarray:
        """Per column j, sum over rows i in ``row_idx`` of the luminance of A(i, j) (float64, (n,)).

        Lanes are row-major (a row's consecutive columns: VPLs along a Morton curve, coherent rays
        from one point); each tile is evaluated, then re-read column by column and summed by one
        ``block_reduce`` per column, so the sum has a fixed order (atomic float adds from many
        threads would not be deterministic).
        """
        r, n = dr.width(row_idx), self.n
        sums = dr.zeros(mi.Float, n)
        if r == 0 or n == 0:
            return np.zeros(n)
        t0 = time.perf_counter()
        nk = max(1, min(n, self.chunk // r))
        for k0 in range(0, n, nk):
            cur_k = min(nk, n - k0)
            idx = dr.arange(mi.UInt32, cur_k * r)
            row = idx // dr.opaque(mi.UInt32, cur_k)
            i = dr.gather(mi.UInt32, row_idx, row)
            j = idx - row * dr.opaque(mi.UInt32, cur_k) + dr.opaque(mi.UInt32, k0)
            value = luminance(self.element(i, j, True))
            dr.eval(value)
            col = idx // dr.opaque(mi.UInt32, r)
            src = (idx - col * dr.opaque(mi.UInt32, r)) * dr.opaque(mi.UInt32, cur_k) + col
            summed = dr.gather(mi.Float, value, src)
            summed = dr.block_reduce(dr.ReduceOp.Add, summed, r, mode="symbolic") if r > 1 else summed
            dr.scatter(sums, summed, dr.arange(mi.UInt32, cur_k) + dr.opaque(mi.UInt32, k0))
            dr.eval(sums)
            del value, summed
        dr.sync_thread()
        self.stats.add(stage, r * n, time.perf_counter() - t0)
        return np.array(sums, dtype=np.float64)

    def _full_row_tiles(self, row_idx: mi.UInt32):
        """Row-major tiles of at most ``chunk`` elements over rows ``row_idx`` x all n columns.

        Yields (local row, gather-point index i, column j, share of the rows done after this tile).
        """
        r = dr.width(row_idx)
        for tile in self._lane_tiles(r, self.n, row_idx, slot_major=False):
            yield tile.pos, tile.i, tile.k, tile.end / r

    def rows(self, row_idx: mi.UInt32, stage: str = "rows") -> np.ndarray:
        """Full rows A(row_idx, :) as a float32 numpy array of shape (r, n, C) (see :meth:`rows_tensor`)."""
        return np.asarray(self.rows_tensor(row_idx, stage)).reshape(
            dr.width(row_idx), self.n, dr.size_v(mi.Spectrum))
