"""Stage 0b: virtual point lights, the columns of the transport matrix A.

The scene's emitters become n VPLs (Keller 1997 instant radiosity, as in the paper's section 3):

* **Direct VPLs** sample the emitters themselves with stratified samples: the emitter is chosen by
  stratified ``scene.sample_emitter`` (so each emitter gets a share proportional to its sampling
  weight), the 2D sample is a scrambled (0,2)-sequence with a Cranley-Patterson rotation.

  ==========================  =====================  ===============================================
  emitter                     VPL kind               intensity I_j
  ==========================  =====================  ===============================================
  ``area`` (surface)          ``SURFACE`` (oriented) L_e(y) / p_A(y) / N: radiance x area, cosine lobe
  ``envmap``/``sunsky``/
  ``constant``                ``DIRECTIONAL``        L_e(w) / p(w) / N via ``sample_direction`` (the
                                                     sun is importance sampled, never missed)
  ``directional``             ``DIRECTIONAL``        irradiance / N
  ``point``/``spot``          ``POINT``              1 / N; the emitter itself is evaluated in A
  ==========================  =====================  ===============================================

* **Indirect VPLs** come from particle tracing (``scene.sample_emitter_ray``), with Russian roulette,
  depositing a VPL at every non-delta surface hit b = 1 .. max_depth - 2 (path length b + 2 for
  a gather point seen directly), carrying the particle's throughput and evaluated with the surface's
  BSDF in importance mode, so VPLs on rough conductors and plastics reflect correctly. The paths'
  first eight dimensions (emission position and direction, emitter choice, first bounce) are a
  randomised Sobol' set (:func:`~lightslice_mi.core.rng.sobol`): jointly stratified over the paths,
  uniform per path.

Budget split: ``num_vpls`` is the total. With ``max_depth <= 2`` (direct lighting only) every VPL is
direct. Otherwise a share of the budget is direct and the rest indirect: half and half by default;
the integrators choose the share per frame from a pilot (:mod:`lightslice_mi.core.allocation`).
Particle paths are traced in batches until they have deposited at least the indirect part; if they
deposited more, a uniform random subset of exactly that size is kept and re-weighted by
deposited / kept, which keeps the estimate unbiased. Hence ``count == num_vpls`` exactly (fewer
only when the scene's light paths deposit nothing).

Order: the direct VPLs come first, then the indirect ones; :func:`spatially_ordered` sorts each part
along a Morton curve (of positions, or of directions for DIRECTIONAL VPLs), so that consecutive
columns of a row of A are shadow rays towards nearby targets, which Embree traces in coherent packets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.color import luminance
from lightslice_mi.core.gather import lambertian_probe
from lightslice_mi.core.region import CameraRegion
from lightslice_mi.core.rng import PARTICLE_BATCHES, Stream, pcg32, sobol

#: Direct share of the VPL budget when nothing chooses it: half and half.
EVEN_SHARE = 0.5


class VPLKind:
    """How a VPL emits towards a receiver (plain ints: Dr.Jit compares arrays with ints, not enums)."""

    SURFACE = 0  # point on an area emitter: I * max(0, n . w)
    INDIRECT = 1  # particle-path vertex: I * f_s(w_i, w) |n . w|
    DIRECTIONAL = 2  # infinitely distant: constant I along direction n (towards the light)
    POINT = 3  # delta-position emitter (point/spot): evaluated through the emitter


@dataclass
class VPLs:
    """n virtual point lights: the columns of A.

    Attributes:
        kind: :class:`VPLKind` per VPL.
        p: position (unused for DIRECTIONAL).
        n: surface normal (SURFACE, INDIRECT) or unit direction towards the light (DIRECTIONAL).
        intensity: I_j, the VPL's weight (see the module docstring).
        depth: bounces from the emitter (0 for direct VPLs); path length = depth + 2 + delta bounces.
        si: surface interaction of INDIRECT VPLs (``si.wi`` points to the previous path vertex).
        bsdf: BSDF of INDIRECT VPLs (null otherwise).
        emitter: emitter of POINT VPLs (null otherwise).
        lambert, f0: INDIRECT VPL whose BSDF is Lambertian, with its response (importance mode); see
            :func:`lightslice_mi.core.gather.lambertian_probe`.
    """

    kind: mi.UInt32
    p: mi.Point3f
    n: mi.Vector3f
    intensity: mi.Spectrum
    depth: mi.UInt32
    si: mi.SurfaceInteraction3f
    bsdf: mi.BSDFPtr
    emitter: mi.EmitterPtr
    lambert: mi.Bool
    f0: mi.Spectrum
    n_direct: int = 0
    n_indirect: int = 0
    light_paths: int = 0
    stats: dict = field(default_factory=dict)

    @property
    def count(self) -> int:
        """Number of VPLs n (columns of A)."""
        return dr.width(self.kind)

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Host copies of the geometric data (for light trees and pictures)."""
        return {
            "kind": np.array(self.kind),
            "p": np.array(self.p).T.copy(),
            "n": np.array(self.n).T.copy(),
            "intensity": np.array(self.intensity).T.copy(),
            "depth": np.array(self.depth),
        }


def take(vpls: VPLs, keep: np.ndarray, scale: np.ndarray | None = None) -> VPLs:
    """The VPLs ``keep`` (indices, the direct ones first) with intensities multiplied by ``scale``."""
    sel = mi.UInt32(keep.astype(np.uint32))
    data = {}
    for f in fields(VPLs):
        if f.name in ("n_direct", "n_indirect", "light_paths", "stats"):
            continue
        x = getattr(vpls, f.name)
        data[f.name] = dr.gather(type(x), x, sel)
    if scale is not None:
        data["intensity"] = data["intensity"] * mi.Float(scale.astype(np.float32))
    dr.eval(*data.values())
    n_direct = int(np.count_nonzero(keep < vpls.n_direct))
    return VPLs(**data, n_direct=n_direct, n_indirect=len(keep) - n_direct,
                light_paths=vpls.light_paths, stats=dict(vpls.stats))


#: Bits per axis of the Morton code of :func:`spatially_ordered`.
MORTON_BITS = 10


def morton_codes(x: np.ndarray) -> np.ndarray:
    """3D Morton codes of points ``x`` (k, 3) scaled to [0, 1]^3."""
    q = np.clip((x * ((1 << MORTON_BITS) - 1)).astype(np.int64), 0, (1 << MORTON_BITS) - 1)
    code = np.zeros(len(x), np.int64)
    for b in range(MORTON_BITS):
        for d in range(3):
            code |= ((q[:, d] >> b) & 1) << (3 * b + d)
    return code


def spatially_ordered(vpls: VPLs) -> VPLs:
    """The same VPLs, direct then indirect as before, each part sorted by kind and along a Morton curve
    of positions in their bounding box (directions on the unit cube for DIRECTIONAL VPLs)."""
    n = vpls.count
    if n < 2:
        return vpls
    kind = np.asarray(vpls.kind).astype(np.int64)
    p = np.asarray(vpls.p, np.float64).T
    d = np.asarray(vpls.n, np.float64).T
    is_dir = kind == VPLKind.DIRECTIONAL
    pos = p[~is_dir] if (~is_dir).any() else np.zeros((1, 3))
    lo, hi = pos.min(0), pos.max(0)
    unit = np.where(is_dir[:, None], 0.5 * (d + 1.0), (p - lo) / np.maximum(hi - lo, 1e-30))
    key = (kind << (3 * MORTON_BITS)) | morton_codes(np.nan_to_num(unit))
    nd = vpls.n_direct
    order = np.concatenate([np.argsort(key[:nd], kind="stable"), nd + np.argsort(key[nd:], kind="stable")])
    return take(vpls, order)


def split_budget(num_vpls: int, max_depth: int, direct_share: float = EVEN_SHARE) -> tuple[int, int]:
    """(direct, indirect) VPL counts for a total budget (module docstring); each part gets at least one
    VPL when there is indirect light."""
    if max_depth <= 2:
        return num_vpls, 0
    n_direct = math.floor(num_vpls * direct_share + 0.5)  # half of an odd budget rounds up
    if num_vpls >= 2:
        n_direct = min(max(n_direct, 1), num_vpls - 1)
    return n_direct, num_vpls - n_direct


def _emitter_kind(emitter: mi.Emitter) -> int:
    flags = emitter.flags()
    if flags & (mi.EmitterFlags.Infinite | mi.EmitterFlags.DeltaDirection):
        return VPLKind.DIRECTIONAL
    if flags & mi.EmitterFlags.DeltaPosition:
        return VPLKind.POINT
    if flags & mi.EmitterFlags.Surface:
        return VPLKind.SURFACE
    from lightslice_mi.errors import LightsliceError

    raise LightsliceError(f"unsupported emitter type: {emitter} (flags {int(flags)})")


@dataclass
class EmitterTable:
    """The scene's emitters in a load-independent order, with their estimated power.

    Mitsuba may list a scene's emitters in a different order on every load (shapes load in parallel),
    so VPLs indexed by ``scene.emitters()`` order would differ between two loads of the same file with
    the same seed. Sorting by a geometric key makes the VPLs a function of the scene and the seed only.
    Power (luminance flux) is estimated from ``sample_ray`` weights; VPL budgets and particle emission
    are proportional to it rather than uniform over emitters, so a scene with one bright and twelve
    dim lights spends its VPLs where the light is.
    """

    emitters: mi.EmitterPtr  # sorted
    kinds: np.ndarray
    power: np.ndarray  # luminance flux per emitter (> 0 where it emits)

    @property
    def count(self) -> int:
        return len(self.kinds)


def _emitter_key(emitter: mi.Emitter) -> tuple:
    shape = emitter.get_shape()
    box = shape.bbox() if shape is not None else None
    geo = tuple(float(v) for v in (*box.min, *box.max)) if box is not None else ()
    return (geo, str(emitter))


def emitter_table(scene: mi.Scene, probes: int = 1024, aim: Aim | None = None) -> EmitterTable:
    """Sorted emitters and their power (luminance flux), estimated from ``probes`` rays each.

    Infinite emitters emit through a disk covering the whole scene; with an ``aim`` their power counts
    only the flux through the camera region's disk (:attr:`Aim.power_scale`), the part that can light
    what the camera sees, so a sky over a large site does not take every VPL from the room's lamps.
    """
    ems = sorted(scene.emitters(), key=_emitter_key)
    kinds = np.array([_emitter_kind(e) for e in ems], dtype=np.uint32)
    table = mi.EmitterPtr(ems)
    k_all = dr.arange(mi.UInt32, len(ems) * probes)
    ptr = dr.gather(mi.EmitterPtr, table, k_all // probes)
    k = k_all % probes
    u1 = mi.Point2f(mi.radical_inverse_2(k, mi.UInt32(0)), mi.sobol_2(k, mi.UInt32(0)))
    u2 = mi.Point2f(mi.radical_inverse_2(k, mi.UInt32(0x5BD1E995)), mi.sobol_2(k, mi.UInt32(0x1B873593)))
    _, weight = ptr.sample_ray(0.0, 0.5, u1, u2, mi.Bool(True))
    lum = luminance(weight)
    lum = dr.select(dr.isfinite(lum), dr.maximum(lum, 0.0), 0.0)
    power = np.array(dr.block_reduce(dr.ReduceOp.Add, lum, probes), dtype=np.float64) / probes
    if aim is not None:
        power = np.where(kinds == VPLKind.DIRECTIONAL, power * aim.power_scale, power)
    return EmitterTable(emitters=table, kinds=kinds, power=power)


def allocate(count: int, power: np.ndarray) -> np.ndarray:
    """VPLs per emitter proportional to power (largest remainder), at least one per emitting emitter."""
    emitting = power > 0
    alloc = np.zeros(len(power), dtype=np.int64)
    if not emitting.any() or count <= 0:
        return alloc
    share = np.where(emitting, power / power[emitting].sum(), 0.0) * count
    alloc = np.floor(share).astype(np.int64)
    if count >= emitting.sum():
        alloc[emitting & (alloc == 0)] = 1  # no emitter may be left without VPLs (that would be bias)
    rest = count - alloc.sum()
    if rest > 0:
        alloc[np.argsort(-(share - np.floor(share)), kind="stable")[:rest]] += 1
    while alloc.sum() > count:  # the minimum of one per emitter overshot: trim the largest
        alloc[np.argmax(alloc)] -= 1
    return alloc


def sample_direct_vpls(scene: mi.Scene, table: EmitterTable, count: int, seed: int) -> dict:
    """Direct VPLs on the emitters, as a dict of VPL fields.

    Emitter e gets c_e VPLs proportional to its power (:func:`allocate`), placed by a scrambled
    (0,2)-sequence with a Cranley-Patterson rotation, i.e. stratified over the emitter's domain, and
    each weighted 1 / c_e (the allocation is deterministic: no selection probability).
    """
    alloc = allocate(count, table.power)
    count = int(alloc.sum())
    first = np.concatenate([[0], np.cumsum(alloc)[:-1]])
    emitter_idx = mi.UInt32(np.repeat(np.arange(table.count, dtype=np.uint32), alloc))
    local = mi.UInt32((np.arange(count) - np.repeat(first, alloc)).astype(np.uint32))
    per_emitter = mi.Float(np.repeat(alloc, alloc).astype(np.float32))
    rng = pcg32(seed, 1, Stream.DIRECT_VPLS)
    rot = mi.Point2f(rng.next_float32(), rng.next_float32())
    dr.eval(rot)
    u2 = mi.Point2f(mi.radical_inverse_2(local, mi.UInt32(0)), mi.sobol_2(local, mi.UInt32(0))) + rot
    u2 = u2 - dr.floor(u2)
    emitter = dr.gather(mi.EmitterPtr, table.emitters, emitter_idx)
    kind = dr.gather(mi.UInt32, mi.UInt32(table.kinds), emitter_idx)

    is_surf = kind == VPLKind.SURFACE
    is_dir = kind == VPLKind.DIRECTIONAL
    is_point = kind == VPLKind.POINT

    ps, pos_weight = emitter.sample_position(0.0, u2, is_surf)
    si_e = mi.SurfaceInteraction3f(ps, dr.zeros(mi.Color0f))
    si_e.wi = mi.Vector3f(0, 0, 1)
    le = emitter.eval(si_e, is_surf)

    it = dr.zeros(mi.Interaction3f)
    it.p = mi.Point3f(scene.bbox().center())
    ds, dir_weight = emitter.sample_direction(it, u2, is_dir | is_point)

    scale = dr.rcp(per_emitter)
    intensity = dr.select(is_surf, le * pos_weight, dr.select(is_dir, dir_weight, 1.0)) * scale
    intensity = dr.select(dr.isfinite(intensity), intensity, 0.0)
    p = dr.select(is_surf, ps.p, ds.p)
    n = dr.select(is_surf, mi.Vector3f(ps.n), ds.d)
    return {
        "kind": kind,
        "p": mi.Point3f(p),
        "n": mi.Vector3f(n),
        "intensity": mi.Spectrum(intensity),
        "depth": dr.zeros(mi.UInt32, count),
        "si": dr.zeros(mi.SurfaceInteraction3f, count),
        "bsdf": dr.zeros(mi.BSDFPtr, count),
        "emitter": dr.select(is_point, emitter, dr.zeros(mi.EmitterPtr, count)),
        "lambert": dr.zeros(mi.Bool, count),
        "f0": dr.zeros(mi.Spectrum, count),
    }


#: Aim only when the scene's bounding sphere is at least this many times the camera region's: below,
#: Mitsuba's own disk already puts >= 1/16 of the particles into the region, and the mixture's spread of
#: particle weights (heavier particles away from the region) costs more than the denser region gains.
MIN_AIM_RATIO = 4.0


@dataclass(frozen=True)
class Aim:
    """Where particles from infinite emitters start (:mod:`lightslice_mi.core.region`).

    Disk points are drawn, with probability ``share``, from ``levels`` nested disks about ``center``
    (the camera region's sphere projected along the particle's direction) of radii ``radius`` x 2^k,
    k = 0 .. levels - 1, one chosen uniformly, the largest covering the whole scene; otherwise from the
    disk of the scene's bounding sphere (``scene_center``, ``scene_radius``), Mitsuba's own emission
    disk. The nested disks give a density that falls off as 1 / rho^2 with the distance rho from the
    region, as the solid angle that a surface at rho subtends from the region does: the ground just
    outside a window is sampled densely, the far end of the site sparsely, and no surface of the scene
    is left with a vanishing density (which would give rare, heavy particles). ``share = 0`` is
    Mitsuba's ``sample_ray``.
    """

    center: tuple[float, float, float]
    radius: float
    scene_center: tuple[float, float, float]
    scene_radius: float
    share: float

    @classmethod
    def of(cls, region: CameraRegion | None, share: float) -> Aim | None:
        """The aim for a camera region, or None where aiming does not pay (:data:`MIN_AIM_RATIO`)."""
        if region is None or share <= 0.0 or region.scene_radius < MIN_AIM_RATIO * region.aim_radius:
            return None
        return cls(tuple(float(v) for v in region.aim_center), float(region.aim_radius),
                   tuple(float(v) for v in region.scene_center), float(region.scene_radius), float(share))

    @property
    def levels(self) -> int:
        """Nested disks: radius x 2^(levels - 1) >= the scene's radius + the centres' distance."""
        reach = self.scene_radius + float(np.linalg.norm(np.subtract(self.center, self.scene_center)))
        return 1 + max(0, math.ceil(math.log2(max(reach / self.radius, 1.0))))

    @property
    def power_scale(self) -> float:
        """Share of an infinite emitter's scene-disk flux that crosses the camera region's disk."""
        return min(1.0, (self.radius / self.scene_radius) ** 2)


def sample_infinite_rays(emitter: mi.EmitterPtr, aim: Aim, u_dir: mi.Point2f, u_sel: mi.Float,
                         u_disk: mi.Point2f, active: mi.Bool) -> tuple[mi.Ray3f, mi.Spectrum]:
    """Particles from infinite emitters aimed at the camera region (:class:`Aim`).

    The direction w towards the emitter comes from ``sample_direction`` (weight L(w) / p(w)); the ray
    starts at a point x of the plane perpendicular to w drawn from the mixture
    p_A(x) = s / K sum_k 1[x in D_k] / |D_k| + (1 - s) 1[x in D_scene] / |D_scene| and carries
    L(w) / (p(w) p_A(x)): an unbiased estimate of the flux, since D_scene covers every ray that can
    hit the scene and p_A > 0 on all of it.
    """
    cb = mi.Point3f(*aim.scene_center)
    it = dr.zeros(mi.Interaction3f)
    it.p = cb
    ds, w_dir = emitter.sample_direction(it, u_dir, active)
    d = ds.d
    frame = mi.Frame3f(d)
    cs = mi.Point3f(*aim.center)
    cs = cs - dr.dot(cs - cb, d) * d  # the region's centre projected onto the plane through cb
    disk = mi.warp.square_to_uniform_disk_concentric(u_disk)
    offset = frame.s * disk.x + frame.t * disk.y
    levels, share, rb = aim.levels, aim.share, aim.scene_radius
    nested = u_sel < share
    level = dr.minimum(mi.UInt32(u_sel / share * levels), levels - 1)
    radius = aim.radius * dr.power(2.0, mi.Float(level))
    x = dr.select(nested, cs + radius * offset, cb + rb * offset)
    slack = 1.0 + 1e-5
    pdf = dr.select(dr.squared_norm(x - cb) <= rb * rb * slack, (1.0 - share) / (dr.pi * rb * rb), 0.0)
    rho2 = dr.squared_norm(x - cs)
    for k in range(levels):
        rk = aim.radius * 2.0**k
        pdf += dr.select(rho2 <= rk * rk * slack, share / levels / (dr.pi * rk * rk), 0.0)
    origin = x + d * (rb * 1.01 + dr.norm(cs - cb))
    ray = mi.Ray3f(mi.Point3f(origin), -d)
    weight = dr.select(active & (pdf > 0.0), mi.Spectrum(w_dir) / dr.maximum(pdf, 1e-30), 0.0)
    return ray, weight


def _trace_particles(scene: mi.Scene, table: EmitterTable, paths: int, max_depth: int, seed: int,
                     stream: int, rr_depth: int = 3, aim: Aim | None = None) -> list[dict]:
    """Trace ``paths`` light paths; return per-bounce lists of deposited (compacted) vertices.

    The emitter of a path is chosen proportionally to its power (see :class:`EmitterTable`); paths
    from infinite emitters start on the disks of ``aim`` when it is given (:func:`sample_infinite_rays`).
    """
    rng = pcg32(seed, paths, stream)
    # position, direction, emitter choice, first bounce (lobe, direction): jointly stratified
    u = sobol(seed, stream, paths, 8)
    u_a, u_b, u_sel, u_lobe, u_bsdf = (mi.Point2f(u[0], u[1]), mi.Point2f(u[2], u[3]), u[4], u[5],
                                       mi.Point2f(u[6], u[7]))
    dist = mi.DiscreteDistribution(mi.Float(table.power.astype(np.float32)))
    e_idx, u_rest, pmf = dist.sample_reuse_pmf(u_sel)
    emitter = dr.gather(mi.EmitterPtr, table.emitters, e_idx)
    if aim is not None and (table.kinds == VPLKind.DIRECTIONAL).any():
        infinite = dr.gather(mi.UInt32, mi.UInt32(table.kinds), e_idx) == VPLKind.DIRECTIONAL
        ray, beta = emitter.sample_ray(0.0, u_rest, u_a, u_b, ~infinite)
        # the direction takes u_b (sample_ray's direction sample), the disk u_a; u_rest picks the disk
        ray_i, beta_i = sample_infinite_rays(emitter, aim, u_b, u_rest, u_a, infinite)
        ray = dr.select(infinite, ray_i, ray)
        beta = dr.select(infinite, beta_i, beta)
    else:
        ray, beta = emitter.sample_ray(0.0, u_rest, u_a, u_b, mi.Bool(True))
    beta = mi.Spectrum(beta) / dr.maximum(pmf, 1e-30)
    beta0 = dr.maximum(dr.max(beta), 1e-30)
    active = dr.isfinite(dr.max(beta)) & (dr.max(beta) > 0)
    ctx = mi.BSDFContext(mi.TransportMode.Importance)
    deposits = []
    for bounce in range(1, max_depth - 1):
        si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=False, active=active)
        active &= si.is_valid()
        bsdf = si.bsdf(ray)
        store = active & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
        dr.eval(si, bsdf, beta, store, active)
        sel = dr.compress(store)
        if dr.width(sel) > 0:
            deposits.append({
                "si": dr.gather(mi.SurfaceInteraction3f, si, sel),
                "bsdf": dr.gather(mi.BSDFPtr, bsdf, sel),
                "beta": dr.gather(mi.Spectrum, beta, sel),
                "depth": bounce,
            })
        if bounce + 1 > max_depth - 2:
            break
        # The draws are evaluated apart, and roulette is switched by an opaque flag, so that every
        # bounce's sampling kernel is the same one (compiled once, not once per kind of bounce).
        if bounce == 1:
            u1, u2 = u_lobe, u_bsdf
        else:
            u1 = rng.next_float32()
            u2 = mi.Point2f(rng.next_float32(), rng.next_float32())
        roulette = bounce >= rr_depth
        u_rr = rng.next_float32() if roulette else dr.zeros(mi.Float, paths)
        dr.eval(u1, u2, u_rr, rng)
        bs, w = bsdf.sample(ctx, si, u1, u2, active)
        beta = beta * w
        active &= dr.max(beta) > 0
        on = dr.opaque(mi.Bool, roulette)
        q = dr.minimum(dr.max(beta) / beta0, 0.95)
        beta = dr.select(on, beta / dr.maximum(q, 1e-8), beta)
        active &= ~on | (u_rr < q)
        ray = si.spawn_ray(si.to_world(bs.wo))
        dr.eval(ray, beta, active, rng)
        if not dr.any(active):
            break
    return deposits


def sample_indirect_vpls(scene: mi.Scene, table: EmitterTable, count: int, max_depth: int,
                         seed: int, aim: Aim | None = None) -> tuple[dict, int]:
    """Indirect VPLs by particle tracing (module docstring); returns fields and the number of paths."""
    chunks: list[dict] = []
    deposited = 0
    paths = 0
    batch = max(count, 1024)
    for attempt in range(PARTICLE_BATCHES):
        got = _trace_particles(scene, table, batch, max_depth, seed, Stream.PARTICLES + attempt,
                               aim=aim)
        paths += batch
        chunks += got
        deposited += sum(dr.width(c["beta"]) for c in got)
        if deposited >= count:
            break
        # Estimate how many more paths fill the budget, with a margin; cap the growth.
        per_path = deposited / paths
        batch = int(min(8 * batch, math.ceil((count - deposited) / max(per_path, 1e-3) * 1.1) + 64))
    if deposited == 0:
        return {}, paths

    si = _concat([c["si"] for c in chunks])
    bsdf = _concat([c["bsdf"] for c in chunks])
    beta = _concat([c["beta"] for c in chunks])
    depth = _concat([dr.full(mi.UInt32, c["depth"], dr.width(c["beta"])) for c in chunks])
    weight = 1.0 / paths
    if deposited > count:
        # Uniform subset without replacement, re-weighted: unbiased (Russian roulette over VPLs).
        subset = np.random.default_rng(seed + Stream.VPL_SUBSET)
        keep = np.sort(subset.choice(deposited, size=count, replace=False))
        sel = mi.UInt32(keep.astype(np.uint32))
        si, bsdf, beta, depth = (dr.gather(type(x), x, sel) for x in (si, bsdf, beta, depth))
        weight *= deposited / count
    n = dr.width(depth)
    lambert, f0 = lambertian_probe(bsdf, si, mi.BSDFContext(mi.TransportMode.Importance), mi.Bool(True))
    return {
        "kind": dr.full(mi.UInt32, VPLKind.INDIRECT, n),
        "p": mi.Point3f(si.p),
        "n": mi.Vector3f(si.n),
        "intensity": beta * dr.opaque(mi.Float, weight),
        "depth": depth,
        "si": si,
        "bsdf": bsdf,
        "emitter": dr.zeros(mi.EmitterPtr, n),
        "lambert": lambert,
        "f0": f0,
    }, paths


def _concat(parts: list):
    """Concatenate Dr.Jit arrays (or structs) of the same type."""
    if len(parts) == 1:
        return parts[0]
    tp = type(parts[0])
    sizes = [dr.width(x) for x in parts]
    out = dr.zeros(tp, sum(sizes))
    offset = 0
    for x, s in zip(parts, sizes, strict=True):
        dr.scatter(out, x, dr.arange(mi.UInt32, s) + dr.opaque(mi.UInt32, offset))
        offset += s
    dr.eval(out)
    return out


def generate_vpls(scene: mi.Scene, num_vpls: int, max_depth: int, seed: int,
                  region: CameraRegion | None = None, aim_share: float = 0.0,
                  direct_share: float = EVEN_SHARE) -> VPLs:
    """All n VPLs of a scene, deterministic for a given seed (direct first, then indirect, each part
    :func:`spatially_ordered`).

    With a camera ``region`` and ``aim_share > 0``, particles from infinite emitters are aimed at it
    (:class:`Aim`); ``aim_share = 0`` emits them as Mitsuba's ``sample_ray`` does. ``direct_share`` is
    the direct part of the budget (:mod:`lightslice_mi.core.allocation` chooses it per frame).
    """
    n_direct, n_indirect = split_budget(num_vpls, max_depth, direct_share)
    aim = Aim.of(region, aim_share)
    table = emitter_table(scene, aim=aim)
    if not (table.power > 0).any():
        from lightslice_mi.progress import warn

        warn("the scene's emitters emit no power: the image is black")
    parts = [sample_direct_vpls(scene, table, n_direct, seed)]
    n_direct = dr.width(parts[0]["kind"])
    paths = 0
    if n_indirect > 0 and (table.power > 0).any():
        ind, paths = sample_indirect_vpls(scene, table, n_indirect, max_depth, seed, aim)
        if ind:
            parts.append(ind)
    # one kernel for each part's fields: concatenated one at a time, a part's unevaluated fields would
    # each repeat its emitter or BSDF calls in a kernel of their own
    dr.eval(*(v for p in parts for v in p.values()))
    data = {k: _concat([p[k] for p in parts]) for k in parts[0]}
    dr.eval(*data.values())
    n_ind = dr.width(data["kind"]) - n_direct
    return spatially_ordered(VPLs(**data, n_direct=n_direct, n_indirect=n_ind, light_paths=paths))
