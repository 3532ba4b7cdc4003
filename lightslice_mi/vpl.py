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
  BSDF in importance mode, so VPLs on rough conductors and plastics reflect correctly.

Budget split: ``num_vpls`` is the total. With ``max_depth <= 2`` (direct lighting only) every VPL is
direct. Otherwise half of the budget is direct and half indirect. Particle paths are traced in batches
until they have deposited at least the indirect half; if they deposited more, a uniform random subset
of exactly that size is kept and re-weighted by deposited / kept, which keeps the estimate unbiased.
Hence ``count == num_vpls`` exactly (fewer only when the scene's light paths deposit nothing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from .gather import lambertian_probe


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
            :func:`lightslice_mi.gather.lambertian_probe`.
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


def split_budget(num_vpls: int, max_depth: int) -> tuple[int, int]:
    """(direct, indirect) VPL counts for a total budget (module docstring)."""
    if max_depth <= 2:
        return num_vpls, 0
    n_direct = (num_vpls + 1) // 2
    return n_direct, num_vpls - n_direct


def _rng(seed: int, size: int, stream: int) -> mi.PCG32:
    """Independent PCG32 streams: one per lane, a different sequence per (seed, stream)."""
    state = (seed * 0x9E3779B97F4A7C15 + stream * 0xD1B54A32D192ED03) & 0xFFFFFFFFFFFFFFFF
    seq = dr.arange(mi.UInt64, size) + mi.UInt64(stream << 40)
    return mi.PCG32(size, initstate=mi.UInt64(state), initseq=seq)


def _emitter_kind(emitter: mi.Emitter) -> int:
    flags = emitter.flags()
    if flags & (mi.EmitterFlags.Infinite | mi.EmitterFlags.DeltaDirection):
        return VPLKind.DIRECTIONAL
    if flags & mi.EmitterFlags.DeltaPosition:
        return VPLKind.POINT
    if flags & mi.EmitterFlags.Surface:
        return VPLKind.SURFACE
    from .errors import LightsliceError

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


def emitter_table(scene: mi.Scene, probes: int = 1024) -> EmitterTable:
    """Sorted emitters and their power (luminance flux), estimated from ``probes`` rays each."""
    ems = sorted(scene.emitters(), key=_emitter_key)
    kinds = np.array([_emitter_kind(e) for e in ems], dtype=np.uint32)
    table = mi.EmitterPtr(ems)
    k_all = dr.arange(mi.UInt32, len(ems) * probes)
    ptr = dr.gather(mi.EmitterPtr, table, k_all // probes)
    k = k_all % probes
    u1 = mi.Point2f(mi.radical_inverse_2(k, mi.UInt32(0)), mi.sobol_2(k, mi.UInt32(0)))
    u2 = mi.Point2f(mi.radical_inverse_2(k, mi.UInt32(0x5BD1E995)), mi.sobol_2(k, mi.UInt32(0x1B873593)))
    _, weight = ptr.sample_ray(0.0, 0.5, u1, u2, mi.Bool(True))
    lum = mi.luminance(weight) if dr.size_v(mi.Spectrum) == 3 else weight[0]
    lum = dr.select(dr.isfinite(lum), dr.maximum(lum, 0.0), 0.0)
    power = np.array(dr.block_reduce(dr.ReduceOp.Add, lum, probes), dtype=np.float64) / probes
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
    rng = _rng(seed, 1, 1)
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


def _trace_particles(scene: mi.Scene, table: EmitterTable, paths: int, max_depth: int, seed: int,
                     stream: int, rr_depth: int = 3) -> list[dict]:
    """Trace ``paths`` light paths; return per-bounce lists of deposited (compacted) vertices.

    The emitter of a path is chosen proportionally to its power (see :class:`EmitterTable`).
    """
    rng = _rng(seed, paths, stream)
    dist = mi.DiscreteDistribution(mi.Float(table.power.astype(np.float32)))
    e_idx, u_rest, pmf = dist.sample_reuse_pmf(rng.next_float32())
    emitter = dr.gather(mi.EmitterPtr, table.emitters, e_idx)
    ray, beta = emitter.sample_ray(0.0, u_rest, mi.Point2f(rng.next_float32(), rng.next_float32()),
                                   mi.Point2f(rng.next_float32(), rng.next_float32()), mi.Bool(True))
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
        dr.eval(si, bsdf, beta, store)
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
        bs, w = bsdf.sample(ctx, si, rng.next_float32(), mi.Point2f(rng.next_float32(), rng.next_float32()),
                            active)
        beta = beta * w
        active &= dr.max(beta) > 0
        if bounce >= rr_depth:
            q = dr.minimum(dr.max(beta) / beta0, 0.95)
            survive = rng.next_float32() < q
            beta = beta / dr.maximum(q, 1e-8)
            active &= survive
        ray = si.spawn_ray(si.to_world(bs.wo))
        dr.eval(ray, beta, active, rng)
        if not dr.any(active):
            break
    return deposits


def sample_indirect_vpls(scene: mi.Scene, table: EmitterTable, count: int, max_depth: int,
                         seed: int) -> tuple[dict, int]:
    """Indirect VPLs by particle tracing (module docstring); returns fields and the number of paths."""
    chunks: list[dict] = []
    deposited = 0
    paths = 0
    batch = max(count, 1024)
    for attempt in range(16):
        got = _trace_particles(scene, table, batch, max_depth, seed, stream=2 + attempt)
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
        keep = np.sort(np.random.default_rng(seed + 7).choice(deposited, size=count, replace=False))
        sel = mi.UInt32(keep.astype(np.uint32))
        si, bsdf, beta, depth = (dr.gather(type(x), x, sel) for x in (si, bsdf, beta, depth))
        weight *= deposited / count
    n = dr.width(depth)
    lambert, f0 = lambertian_probe(bsdf, si, mi.BSDFContext(mi.TransportMode.Importance), mi.Bool(True))
    return {
        "kind": dr.full(mi.UInt32, VPLKind.INDIRECT, n),
        "p": mi.Point3f(si.p),
        "n": mi.Vector3f(si.n),
        "intensity": beta * weight,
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
        dr.scatter(out, x, dr.arange(mi.UInt32, s) + offset)
        offset += s
    dr.eval(out)
    return out


def generate_vpls(scene: mi.Scene, num_vpls: int, max_depth: int, seed: int) -> VPLs:
    """All n VPLs of a scene, deterministic for a given seed (direct first, then indirect)."""
    n_direct, n_indirect = split_budget(num_vpls, max_depth)
    table = emitter_table(scene)
    if not (table.power > 0).any():
        from .progress import warn

        warn("the scene's emitters emit no power: the image is black")
    parts = [sample_direct_vpls(scene, table, n_direct, seed)]
    n_direct = dr.width(parts[0]["kind"])
    paths = 0
    if n_indirect > 0 and (table.power > 0).any():
        ind, paths = sample_indirect_vpls(scene, table, n_indirect, max_depth, seed)
        if ind:
            parts.append(ind)
    fields = {k: _concat([p[k] for p in parts]) for k in parts[0]}
    dr.eval(*fields.values())
    n_ind = dr.width(fields["kind"]) - n_direct
    return VPLs(**fields, n_direct=n_direct, n_indirect=n_ind, light_paths=paths)
