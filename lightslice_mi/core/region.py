"""Stage 0a': the region the camera sees, which VPL emission aims at and the distance clamp scales with.

A scene's bounding box says little about where light matters: a room on a site plan, a courtyard under a
sky dome or a corner of a large hall have boxes tens of times larger than what the camera sees. Two
rules of the VPL core depend on that length scale, so both take it from the camera's gather points
instead: from its survey (:func:`lightslice_mi.core.gather.sample_survey`, over the whole film), so a
crop window or another spp of the frame keeps them:

* **Aim of infinite emitters.** Particles from an env map, sun/sky, constant or directional emitter
  start on a disk perpendicular to their direction. Mitsuba's ``sample_ray`` uses a disk covering the
  whole scene's bounding sphere, so on a site plan nearly every particle lands on the ground outside.
  :func:`lightslice_mi.core.vpl.sample_infinite_rays` draws the disk point instead, with probability
  ``aim_share``, from nested disks about :attr:`CameraRegion.aim_center` (radii
  :attr:`CameraRegion.aim_radius` x 2^k, the largest covering the scene), otherwise from the scene's
  disk, weighted by the inverse of the mixture density, so the VPL estimator stays unbiased. It aims
  only where the scene is much larger than the region (:data:`lightslice_mi.core.vpl.MIN_AIM_RATIO`).
* **Distance clamp.** d_min = ``clamp`` x :attr:`CameraRegion.diagonal`, the diagonal of the box the
  gather points fill, not of the scene.

The aim region is the robust box of the gather points *and* of one BSDF-sampled bounce from them: by
reciprocity, the surfaces those bounces reach are where the VPLs that light the camera's points
(at path length 3 and up) lie, e.g. the ground just outside a window. Boxes are taken between the
``QUANTILE`` and ``1 - QUANTILE`` quantiles per axis, so the few gather points on a distant ground or
horizon seen through a window (a few percent of the frame) do not inflate them.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.gather import GatherPoints
from lightslice_mi.core.rng import Stream, pcg32

#: Gather points sampled to find the region (and the bounce rays traced from them).
REGION_SAMPLES = 1 << 16
#: Per-axis quantile that bounds the robust boxes (both tails).
QUANTILE = 0.05
#: Fewer valid gather points than this: the camera sees (almost) nothing, use the scene's box.
MIN_POINTS = 64


@dataclass(frozen=True)
class CameraRegion:
    """Where the camera looks, from its gather points (module docstring).

    Attributes:
        lo, hi: robust box of the gather points.
        diagonal: its diagonal (the clamp's length scale).
        aim_center, aim_radius: bounding sphere of the robust box of gather points and their first
            bounces (the aim of infinite emitters).
        scene_center, scene_radius: the scene's bounding sphere (Mitsuba's emission disk).
        from_scene: True where the camera saw too little and the scene's box stands in for the region.
    """

    lo: np.ndarray
    hi: np.ndarray
    diagonal: float
    aim_center: np.ndarray
    aim_radius: float
    scene_center: np.ndarray
    scene_radius: float
    from_scene: bool = False

    def summary(self) -> dict:
        """JSON-ready fields for the render stats."""
        return {"diagonal": self.diagonal, "aim_center": [float(v) for v in self.aim_center],
                "aim_radius": self.aim_radius, "scene_radius": self.scene_radius,
                "from_scene": self.from_scene}


def scene_region(scene: mi.Scene) -> CameraRegion:
    """The region of a camera that sees the whole scene: its bounding box and sphere."""
    box = scene.bbox()
    if not box.valid():
        lo = hi = np.zeros(3)
    else:
        lo, hi = np.array(box.min, dtype=np.float64), np.array(box.max, dtype=np.float64)
    center = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
    return CameraRegion(lo=lo, hi=hi, diagonal=2.0 * radius, aim_center=center, aim_radius=radius,
                        scene_center=center, scene_radius=radius, from_scene=True)


def _robust_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (np.quantile(points, QUANTILE, axis=0), np.quantile(points, 1.0 - QUANTILE, axis=0))


def camera_region(scene: mi.Scene, gp: GatherPoints) -> CameraRegion:
    """The region of a set of gather points (computed once, then cached on ``gp.region``).

    A function of the gather points alone (its bounce rays use a fixed stream), so every stage and
    every hand-run pipeline that shares the gather points sees the same region.
    """
    if gp.region is None:
        gp.region = _camera_region(scene, gp)
    return gp.region


def _camera_region(scene: mi.Scene, gp: GatherPoints) -> CameraRegion:
    whole = scene_region(scene)
    valid = dr.compress(gp.valid)
    count = dr.width(valid)
    if count < MIN_POINTS:
        return whole
    take = min(count, REGION_SAMPLES)
    # An even stride over the valid gather points (image order): every part of the frame is represented.
    pick = dr.gather(mi.UInt32, valid, mi.UInt32(np.linspace(0, count - 1, take).astype(np.uint32)))
    si = dr.gather(mi.SurfaceInteraction3f, gp.si, pick)
    bsdf = dr.gather(mi.BSDFPtr, gp.bsdf, pick)
    rng = pcg32(0, take, Stream.REGION)
    bs, weight = bsdf.sample(mi.BSDFContext(), si, rng.next_float32(),
                             mi.Point2f(rng.next_float32(), rng.next_float32()), mi.Bool(True))
    bounced = dr.any(weight > 0.0)
    hit = scene.ray_intersect(si.spawn_ray(si.to_world(bs.wo)), bounced)
    ok = bounced & hit.is_valid()
    dr.eval(si.p, hit.p, ok)

    p_gather = np.asarray(si.p, dtype=np.float64).T
    p_hit = np.asarray(hit.p, dtype=np.float64).T[np.asarray(ok, dtype=bool)]
    lo, hi = _robust_box(p_gather)
    alo, ahi = _robust_box(np.concatenate([p_gather, p_hit])) if len(p_hit) else (lo, hi)
    diagonal = float(np.linalg.norm(hi - lo))
    if not np.isfinite(diagonal) or diagonal <= 1e-6 * whole.diagonal:
        return whole
    center = 0.5 * (alo + ahi)
    radius = 0.5 * float(np.linalg.norm(ahi - alo))
    return CameraRegion(lo=lo, hi=hi, diagonal=diagonal, aim_center=center,
                        aim_radius=max(radius, 0.5 * diagonal), scene_center=whole.scene_center,
                        scene_radius=whole.scene_radius)
