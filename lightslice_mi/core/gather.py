"""Stage 0a: gather points, the rows of the transport matrix A.

Each camera sample (pixel x spp) becomes one gather point, i.e. one row of A. Camera rays come from
the film with its reconstruction filter (:meth:`ADIntegrator.sample_rays`); they are followed through
delta (smooth specular) surfaces, so that mirrors and glass show VPL-lit surfaces, until the first
surface with a non-delta component. Emission seen along the way (directly visible lights, the
environment, lights seen in mirrors) is recorded separately: it is not part of A.

The camera's *survey* (:func:`sample_survey`) is a set of gather points of the same kind over the
sensor's whole film, fixed per camera: the VPL stages look at it, not at the render's rows, so a film
crop window or the spp never changes the VPLs of a frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np
from mitsuba.ad.integrators.common import ADIntegrator

from lightslice_mi.core.probes import probe_lanes, probe_launches, probe_rows
from lightslice_mi.core.rng import Stream, pcg32


@dataclass
class GatherPoints:
    """m gather points (rows of A), one per camera sample.

    Attributes:
        si: the first non-delta surface interaction of each camera path (``si.wi`` points back along it).
        bsdf: its BSDF.
        throughput: camera-path weight, the product of the sensor weight and the delta-bounce BSDF weights
            (zero where the path escaped or hit nothing non-delta). Row i of A is scaled by it.
        emission: radiance of emitters seen along the camera path (already weighted); added to the image.
        depth: number of delta bounces before the gather point (used to respect ``max_depth``).
        valid: the path ended on a non-delta surface.
        lambert, f0: the gather BSDF is Lambertian there with response f0 (:func:`lambertian_probe`).
        pos: film positions for splatting.
        wavelengths: sampled wavelengths (unused in RGB variants, kept for ``block.put``).
        spp: samples (gather points) per pixel.
        grid: (width, height) of the pixel grid the gather points cover (gather point i belongs to
            pixel i // spp, row-major), the film's crop plus its border if it samples the border.
        region: the :class:`~lightslice_mi.core.region.CameraRegion` of these points, once computed
            (:func:`lightslice_mi.core.region.camera_region`).
    """

    si: mi.SurfaceInteraction3f
    bsdf: mi.BSDFPtr
    throughput: mi.Spectrum
    emission: mi.Spectrum
    depth: mi.UInt32
    valid: mi.Bool
    lambert: mi.Bool
    f0: mi.Spectrum
    pos: mi.Vector2f
    wavelengths: object
    spp: int
    grid: tuple[int, int] = (0, 0)
    region: object = None

    @property
    def m(self) -> int:
        """Number of gather points (rows of A)."""
        return dr.width(self.valid)


def lambertian_probe(bsdf: mi.BSDFPtr, si: mi.SurfaceInteraction3f, ctx: mi.BSDFContext,
                     active: mi.Bool) -> tuple[mi.Bool, mi.Spectrum]:
    """Detect, per lane, a BSDF that behaves as a Lambertian lobe around ``si.sh_frame``.

    Returns (lambertian, f0) with f0 = f(w_i, n) |cos| at the shading normal on the side of w_i, so
    that f(w_i, w) |cos| = f0 max(0, cos(w) sign(cos w_i)) for every direction w. Three probe
    directions must match that law to 1e-4: glossy lobes, normal maps and other frame-perturbing
    wrappers fail it and keep the exact BSDF call in the matrix kernel. This saves a virtual call per
    matrix element on the (typically most) diffuse rows and columns.
    The four probes of a point are lanes of one BSDF call (:mod:`lightslice_mi.core.probes`).
    """
    probes = np.array([(0.0, 0.0, 1.0), (0.8660254, 0.0, 0.5), (0.0, -0.6, 0.8),
                       (-0.28, 0.96 * 0.5, 0.96 * 0.8660254)], dtype=np.float32)
    table = [mi.Float(probes[:, c]) for c in range(3)]
    P = len(probes)
    n = dr.width(bsdf)
    lambert, f0_out = dr.zeros(mi.Bool, n), dr.zeros(mi.Spectrum, n)
    per_point = dr.width(active) > 1
    for c0, w in probe_launches(n, P):
        k, j = probe_lanes(P, w)
        i = j + dr.opaque(mi.UInt32, c0)
        si_l = dr.gather(mi.SurfaceInteraction3f, si, i)
        act = dr.gather(mi.Bool, active, i) if per_point else mi.Bool(active)
        side = dr.select(mi.Frame3f.cos_theta(si_l.wi) >= 0, 1.0, -1.0)
        x, y, z = (dr.gather(mi.Float, t, k) for t in table)
        f = dr.gather(mi.BSDFPtr, bsdf, i).eval(ctx, si_l, mi.Vector3f(x, y, z * side), act)
        dr.eval(f)
        at = probe_rows(mi.Spectrum, f, P, w)
        item = dr.arange(mi.UInt32, w) + dr.opaque(mi.UInt32, c0)
        f0 = at[0]
        ok = (dr.gather(mi.Bool, active, item) if per_point else mi.Bool(active)) & (dr.max(f0) > 0.0)
        for p in range(1, P):
            ok &= dr.all(dr.abs(at[p] - f0 * float(probes[p, 2])) <= 1e-4 * dr.max(f0) + 1e-12)
        dr.scatter(lambert, ok, item)
        dr.scatter(f0_out, dr.select(ok, f0, 0.0), item)
        dr.eval(lambert, f0_out)
    return lambert, f0_out


def has_non_delta(bsdf: mi.BSDFPtr, active: mi.Bool) -> mi.Bool:
    """True where the BSDF has a diffuse or glossy lobe, i.e. can receive light from a VPL."""
    return mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth) & active


def sample_gather_points(
    integrator: mi.ad.integrators.common.ADIntegrator,
    scene: mi.Scene,
    sensor: mi.Sensor,
    sampler: mi.Sampler,
    max_depth: int,
) -> GatherPoints:
    """Trace camera rays to their gather points.

    A gather point is reached after at most ``max_depth - 1`` delta bounces; paths that need more, or
    that escape, are invalid (zero rows of A) but still carry the emission they saw.
    """
    ray, weight, pos = integrator.sample_rays(scene, sensor, sampler)
    # evaluated apart: the film's size is a literal of the ray generation, which would otherwise
    # fuse into the (large) first-bounce kernel and compile it anew for every frame size
    dr.eval(ray, weight, pos)
    film = sensor.film()
    grid = film.crop_size() + (2 * film.rfilter().border_size() if film.sample_border() else 0)
    return _trace(scene, ray, weight, pos, sampler.next_1d, sampler.next_2d, sampler.schedule_state,
                  max_depth, sampler.sample_count(), (int(grid[0]), int(grid[1])))


def _set_window(sensor: mi.Sensor, offset: tuple[int, int], size: tuple[int, int]) -> None:
    """Set the crop window (offset, size in pixels) of the sensor's film."""
    params = mi.traverse(sensor)
    prefix = next(k for k in params.keys() if k.endswith("film.size"))[: -len("size")]
    params[prefix + "crop_size"] = mi.ScalarVector2u(*size)
    params[prefix + "crop_offset"] = mi.ScalarPoint2u(*offset)
    params.update()


@contextmanager
def crop_window(sensor: mi.Sensor, offset: tuple[int, int], size: tuple[int, int]) -> Iterator[None]:
    """The sensor with its film's crop window set to (offset, size), restored on exit."""
    film = sensor.film()
    old_size, old_offset = film.crop_size(), film.crop_offset()
    old = (int(old_offset[0]), int(old_offset[1])), (int(old_size[0]), int(old_size[1]))
    if old == (tuple(offset), tuple(size)):
        yield
        return
    _set_window(sensor, offset, size)
    try:
        yield
    finally:
        _set_window(sensor, *old)


def sample_survey(scene: mi.Scene, sensor: mi.Sensor, count: int, max_depth: int) -> GatherPoints:
    """Gather points of the sensor's whole film, at ``count`` jittered positions of a square grid
    over it (whatever the film's crop window and spp; a fixed stream).

    They decide where the frame's VPLs go: the camera region (aim and clamp distance) and the pilot
    rows of the VPL split and selection. Taken from the render's own gather points instead, a crop
    window would get a region of its own (a smaller clamp distance, VPLs aimed at the crop), i.e. a
    different estimator from the full frame's, and the VPLs would change with the spp.
    """
    side = math.isqrt(max(count, 1) - 1) + 1
    rng = pcg32(0, side * side, Stream.SURVEY)
    idx = dr.arange(mi.UInt32, side * side)
    cell = mi.Vector2f(mi.Float(idx % side), mi.Float(idx // side))
    uv = (cell + mi.Vector2f(rng.next_float32(), rng.next_float32())) / side
    time = sensor.shutter_open() + sensor.shutter_open_time() * rng.next_float32()
    wavelength = rng.next_float32()
    aperture = (mi.Point2f(rng.next_float32(), rng.next_float32()) if sensor.needs_aperture_sample()
                else mi.Point2f(0.5))
    full = sensor.film().size()
    # the sensor's samples are relative to its crop window
    with crop_window(sensor, (0, 0), (int(full[0]), int(full[1]))):
        ray, weight = sensor.sample_ray_differential(time, wavelength, mi.Point2f(uv), aperture)
        pos = uv * mi.ScalarVector2f(full)
        dr.eval(ray, weight, pos)
    return _trace(scene, ray, mi.Spectrum(weight), pos, rng.next_float32,
                  lambda active: mi.Point2f(rng.next_float32(active), rng.next_float32(active)),
                  lambda: dr.schedule(rng), max_depth, 1, (side, side))


def _trace(scene: mi.Scene, ray: mi.RayDifferential3f, weight: mi.Spectrum, pos: mi.Vector2f,
           next_1d: Callable[[mi.Bool], mi.Float], next_2d: Callable[[mi.Bool], mi.Point2f],
           schedule_rng: Callable[[], None], max_depth: int, spp: int,
           grid: tuple[int, int]) -> GatherPoints:
    """Camera paths from ``ray`` through delta surfaces to their first non-delta surface.

    The random state is evaluated with each bounce (``schedule_rng``), so that every bounce after
    the first starts from stored arrays: its kernel is then the same for each bounce and for either
    random source (a sampler's PCG32, the survey's), and compiles once."""
    width = dr.width(pos)
    throughput = mi.Spectrum(weight)
    emission = mi.Spectrum(0.0)
    depth = mi.UInt32(0)
    active = mi.Bool(True)
    found = mi.Bool(False)
    si_out = dr.zeros(mi.SurfaceInteraction3f, width)
    bsdf_out = dr.zeros(mi.BSDFPtr, width)
    ctx = mi.BSDFContext()

    # A short Python loop: max_depth is small and each bounce is one fused wavefront kernel.
    for bounce in range(max(max_depth, 1)):
        si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=(bounce == 0), active=active)
        emitter = si.emitter(scene, active)
        # Path length bounce+1 must not exceed max_depth (Mitsuba's convention: 1 = visible emitters only).
        emission += dr.select(active, throughput * emitter.eval(si, active), 0.0)
        hit = active & si.is_valid()
        bsdf = si.bsdf(ray)
        gather_here = has_non_delta(bsdf, hit) & (bounce + 2 <= max_depth)
        si_out = dr.select(gather_here, si, si_out)
        bsdf_out = dr.select(gather_here, bsdf, bsdf_out)
        found |= gather_here
        active = hit & ~has_non_delta(bsdf, hit) & (bounce + 2 <= max_depth)
        if bounce + 1 >= max_depth:
            break
        bs, bsdf_weight = bsdf.sample(ctx, si, next_1d(active), next_2d(active), active)
        throughput = dr.select(active, throughput * bsdf_weight, throughput)
        active &= dr.any(throughput != 0.0)
        ray = si.spawn_ray(si.to_world(bs.wo))
        depth = dr.select(active, depth + 1, depth)
        dr.schedule(si_out, bsdf_out, throughput, emission, depth, active, found, ray)
        schedule_rng()
        if not dr.any(active):
            break

    throughput = dr.select(found, throughput, 0.0)
    lambert, f0 = lambertian_probe(bsdf_out, si_out, ctx, found)
    dr.eval(si_out, bsdf_out, throughput, emission, depth, found, pos, lambert, f0)
    return GatherPoints(
        si=si_out,
        bsdf=bsdf_out,
        throughput=throughput,
        emission=emission,
        depth=depth,
        valid=found,
        lambert=lambert,
        f0=f0,
        pos=pos,
        wavelengths=ray.wavelengths,
        spp=spp,
        grid=grid,
    )


def splat(film: mi.Film, gp: GatherPoints, value: mi.Spectrum) -> mi.TensorXf:
    """The film's image of per-gather-point values, through its own reconstruction filter.

    The block's float additions run on one thread: Mitsuba splats with atomic adds, and a pixel that
    gather points on both threads reach (a filter wider than a pixel, or a pixel's samples split
    between the threads' blocks) would get them in either order, so the same seed would give images
    that differ in their last bits. (Dr.Jit splits every launch between the threads, whatever its
    block size.)
    """
    block = film.create_block()
    block.set_coalesce(block.coalesce() and gp.spp >= 4)
    alpha = dr.select(gp.valid | (dr.max(gp.emission) > 0), 1.0, 0.0)
    dr.eval(value, alpha)
    dr.sync_thread()
    threads = dr.thread_count()
    dr.set_thread_count(1)
    try:
        ADIntegrator._splat_to_block(block, film, gp.pos, value=value, weight=1.0, alpha=alpha, aovs=[],
                                     wavelengths=gp.wavelengths)
        dr.eval(block.tensor())
        dr.sync_thread()
    finally:
        dr.set_thread_count(threads)
    film.put_block(block)
    image = film.develop()
    dr.eval(image)
    return image
