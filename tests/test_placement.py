"""VPLs where the camera looks: aimed infinite emitters, the region clamp, the usefulness share (issue 11)."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from conftest import ROOT, load, render, render_mitsuba

from lightslice_mi.core.region import CameraRegion, scene_region
from lightslice_mi.core.vpl import Aim, sample_infinite_rays
from lightslice_mi.errors import LightsliceError
from lightslice_mi.io import metrics

WINDOW_SUNSKY = ROOT / "scenes" / "window_room" / "sunsky.xml"


def _aim(center, radius, scene_radius, share=0.9) -> Aim:
    return Aim(center=tuple(center), radius=radius, scene_center=(0.0, 0.0, 0.0), scene_radius=scene_radius,
               share=share)


@pytest.mark.parametrize("center, share", [((20.0, 1.0, -10.0), 0.9), ((-60.0, 0.0, 40.0), 0.9),
                                           ((20.0, 1.0, -10.0), 1.0)])
def test_aimed_rays_carry_the_exact_flux(center, share):
    """A sphere of radius a under a constant sky L receives 4 pi^2 a^2 L, wherever the disks aim."""
    a, L = 1.5, 2.0
    scene = mi.load_dict({
        "type": "scene",
        "target": {"type": "sphere", "center": [20.0, 1.0, -10.0], "radius": a},
        "far": {"type": "sphere", "center": [-70.0, 0.0, 50.0], "radius": 0.1},  # makes the scene large
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": L}},
    })
    sky = mi.EmitterPtr([e for e in scene.emitters()][0])
    n = 1 << 23
    rng = np.random.default_rng(3)
    u = [mi.Float(rng.random(n).astype(np.float32)) for _ in range(5)]
    sphere = scene.bbox().bounding_sphere()
    aim = Aim(center=center, radius=2.0, scene_center=tuple(float(v) for v in sphere.center),
              scene_radius=float(sphere.radius), share=share)
    ray, weight = sample_infinite_rays(dr.gather(mi.EmitterPtr, sky, dr.zeros(mi.UInt32, n)), aim,
                                       mi.Point2f(u[0], u[1]), u[2], mi.Point2f(u[3], u[4]), mi.Bool(True))
    si = scene.ray_intersect(ray)
    hit = si.is_valid() & (dr.norm(si.p - mi.Point3f(20.0, 1.0, -10.0)) < a + 1e-3)
    per_ray = np.where(np.asarray(hit), np.asarray(weight[0], dtype=np.float64), 0.0)
    flux, stderr = per_ray.mean(), per_ray.std() / np.sqrt(n)
    exact = 4.0 * np.pi**2 * a * a * L
    assert stderr < 0.05 * exact
    assert abs(flux - exact) < 4.0 * stderr, f"flux {flux:.3f} +- {stderr:.3f} vs exact {exact:.3f}"


def test_aim_levels_cover_the_scene():
    aim = _aim((30.0, 0.0, 0.0), 1.0, 100.0)
    assert aim.radius * 2 ** (aim.levels - 1) >= 100.0 + 30.0
    assert _aim((0.0, 0.0, 0.0), 100.0, 100.0).levels == 1


@pytest.fixture(scope="module")
def window_scene():
    return load(WINDOW_SUNSKY, 32, 18, 2)


def test_window_room_vpl_matches_path(window_scene):
    img, integ = render(window_scene, {"type": "vpl", "num_vpls": 20000}, seed=0)
    ref = render_mitsuba(window_scene, "path", spp=4096, max_depth=8, seed=7)
    ratio = metrics.mean_radiance_ratio(img, ref)
    assert abs(ratio - 1.0) <= 0.05, f"window room: vpl / path mean radiance = {ratio:.4f}"
    stats = integ.last_stats
    assert stats["vpl_useful_share"] >= 0.4, stats["vpl_useful_share"]
    assert not stats["region"]["from_scene"]
    # the camera region is the room, not the 120 m site
    assert stats["region"]["diagonal"] < 12.0
    assert stats["clamp_distance"] == pytest.approx(0.005 * stats["region"]["diagonal"])


def test_region_falls_back_to_the_scene(cbox_path):
    scene = load(cbox_path, 4, 4, 1)
    whole = scene_region(scene)
    assert isinstance(whole, CameraRegion) and whole.from_scene
    assert whole.diagonal == pytest.approx(float(dr.norm(scene.bbox().extents())), rel=1e-5)


def _closed_room(ground: bool) -> mi.Scene:
    white = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.6}}}
    d = {
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 70,
                   "to_world": mi.ScalarTransform4f().look_at([0, 1.2, 1.5], [0, 1.0, -1.0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 24, "height": 16, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 2}},
        "room": {"type": "cube", "bsdf": white,
                 "to_world": mi.ScalarTransform4f().translate([0, 1.25, 0]).scale([2.0, 1.25, 2.0])},
        "lamp": {"type": "rectangle", "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 8.0}},
                 "to_world": mi.ScalarTransform4f().translate([0, 2.45, 0]).rotate([1, 0, 0], 90)
                 .scale(0.3)},
    }
    if ground:
        d["ground"] = {"type": "rectangle", "bsdf": {"type": "diffuse"},
                       "to_world": mi.ScalarTransform4f().translate([0, -0.5, 0]).rotate([1, 0, 0], -90)
                       .scale(200.0)}
    return mi.load_dict(d)


def test_clamp_does_not_see_the_site():
    """A closed room renders the same with or without a 400 m ground plane around it."""
    props = {"type": "vpl", "num_vpls": 4000, "clamp": 0.02}
    img_a, integ_a = render(_closed_room(False), props, seed=2)
    img_b, integ_b = render(_closed_room(True), props, seed=2)
    clamp_a, clamp_b = (i.last_stats["clamp_distance"] for i in (integ_a, integ_b))
    assert clamp_a == pytest.approx(clamp_b, rel=1e-6)
    # the scene's diagonal grows 100x with the ground: a scene-relative clamp would differ by as much
    assert integ_b.last_stats["region"]["scene_radius"] > 50 * integ_a.last_stats["region"]["scene_radius"]
    err = metrics.avg_relative_error(img_b, img_a)
    assert err < 1e-3, f"closed room with / without the ground: {err:.2e}"


@pytest.mark.parametrize("plugin", ["vpl", "lightslice"])
@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_aim_share_range(plugin, value):
    from lightslice_mi.scene import make_integrator

    with pytest.raises(LightsliceError, match="aim_share"):
        make_integrator(plugin, {"aim_share": value})
