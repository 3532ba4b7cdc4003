"""Shadow rays through smooth glass (the kernel's V, :mod:`lightslice_mi.core.kernel`)."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest
from conftest import ROOT

from lightslice_mi.core.kernel import passes_light

T = mi.ScalarTransform4f


@pytest.mark.parametrize("bsdf, through", [
    ({"type": "dielectric"}, True), ({"type": "thindielectric"}, True), ({"type": "null"}, True),
    ({"type": "roughdielectric"}, False), ({"type": "diffuse"}, False), ({"type": "conductor"}, False),
    ({"type": "mask", "opacity": 0.5, "bsdf": {"type": "diffuse"}}, False)])
def test_which_surfaces_pass_light(bsdf, through):
    assert passes_light(mi.load_dict(bsdf)) is through


def _pane_scene(pane: dict) -> mi.Scene:
    """A dark floor under a large area light, a glass pane between them covering the light, the camera
    under the pane."""
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 90,
                   "to_world": T().look_at(origin=[0, 1.2, 0.01], target=[0, 0, 0], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 24, "height": 24, "rfilter": {"type": "box"}}},
        "floor": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90).scale(3),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.02}}},
        "light": {"type": "rectangle", "to_world": T().translate([0, 2, 0]).rotate([1, 0, 0], 90).scale(1.5),
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 10.0}}},
        "pane": pane,
    })


SLAB = {"type": "cube", "to_world": T().translate([0, 1.5, 0]).scale([3.5, 0.01, 3.5]),
        "bsdf": {"type": "dielectric"}}
SHEET = {"type": "rectangle", "to_world": T().translate([0, 1.5, 0]).rotate([1, 0, 0], 90).scale(3.5),
         "bsdf": {"type": "thindielectric"}}
OPAQUE = {**SHEET, "bsdf": {"type": "diffuse"}}


@pytest.mark.parametrize("pane", [SLAB, SHEET], ids=["dielectric slab", "thin sheet"])
def test_light_through_a_pane_matches_path(pane):
    """Only light through the pane reaches the floor; ``path`` finds it by BSDF sampling (its noise at
    4096 spp is about 0.1 %)."""
    scene = _pane_scene(pane)
    ref = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": 8}),
                               spp=4096)).mean()
    img = np.asarray(mi.render(scene, integrator=mi.load_dict({"type": "vpl", "num_vpls": 4000,
                                                               "max_depth": 8}), spp=4))
    assert np.isfinite(img).all()
    assert img.mean() / ref == pytest.approx(1.0, abs=0.02)


def test_an_opaque_pane_blocks_the_light():
    img = np.asarray(mi.render(_pane_scene(OPAQUE), integrator=mi.load_dict({"type": "vpl", "num_vpls": 4000,
                                                                             "max_depth": 2}), spp=4))
    assert img.max() == 0.0


def test_glazed_window_room_matches_path():
    """The window room with glass in its windows, lit by an env map: ``vpl`` within 5 % of ``path``
    (without light through the panes the room's direct sky light is lost, about 15 % of its mean)."""
    scene = mi.load_file(str(ROOT / "scenes" / "window_room" / "envmap_glazed.xml"), resx=48, resy=27,
                         spp=4, max_depth=8)
    ref = np.mean([np.asarray(mi.render(scene, spp=1024, seed=10 + k)).mean() for k in range(2)])
    img = np.asarray(mi.load_dict({"type": "vpl", "num_vpls": 20000, "max_depth": 8}).render(scene, spp=4))
    assert img.mean() / ref == pytest.approx(1.0, abs=0.05)


def _pane_and_box(instanced: bool) -> mi.Scene:
    box = {"type": "cube", "bsdf": {"type": "diffuse"}}
    place = T().translate([0.5, 0.3, 0.3]).scale(0.2)
    shapes = ({"group": {"type": "shapegroup", "box": box},
               "inst": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"}, "to_world": place}}
              if instanced else {"box": {**box, "to_world": place}})
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "to_world": T().look_at(origin=[0, 1, 4], target=[0, 0.5, 0],
                                                                  up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 24, "height": 16}},
        "floor": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90).scale(5),
                  "bsdf": {"type": "diffuse"}},
        "pane": {"type": "cube", "to_world": T().translate([0, 1.5, 0.6]).scale([1, 0.01, 1]),
                 "bsdf": {"type": "dielectric"}},
        "light": {"type": "point", "position": [0, 3, 1], "intensity": {"type": "rgb", "value": 10.0}},
        **shapes,
    })


def test_glass_in_a_scene_with_instances():
    """Mitsuba cannot put an instance into the opaque sub-scene: the whole scene is queried instead,
    with the same image as the same scene without instancing."""
    integ = {"type": "vpl", "num_vpls": 2000, "max_depth": 2}
    flat = np.asarray(mi.render(_pane_and_box(False), integrator=mi.load_dict(integ), spp=2))
    inst = np.asarray(mi.render(_pane_and_box(True), integrator=mi.load_dict(integ), spp=2))
    assert flat.mean() > 0
    assert np.abs(flat - inst).max() <= 1e-4 * flat.max()


def test_glass_box_gate_keeps_every_crossing_ray():
    """The bounding-box gate of the glass queries (``_crosses_boxes``) never drops a segment that enters
    a box, a flat pane's padded one included, and drops those that pass by."""
    from lightslice_mi.core.kernel import _crosses_boxes

    rng = np.random.default_rng(3)
    boxes = [([-0.5, -0.2, -0.3], [0.5, 0.2, 0.3]), ([1.0, -1e-4, -1.0], [3.0, 1e-4, 1.0])]
    o = rng.uniform(-4, 4, (20000, 3))
    d = rng.uniform(-4, 4, (20000, 3))
    d[::7, 1] = 0.0  # rays parallel to a box face
    maxt = np.where(np.arange(20000) % 5 == 0, np.inf, 1.0)
    ray = mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T))
    ray.maxt = mi.Float(maxt)
    gate = np.asarray(_crosses_boxes(ray, boxes))
    def crosses(grow: float) -> np.ndarray:  # Liang-Barsky clipping in float64, boxes grown by ``grow``
        hit = np.zeros(len(o), bool)
        for lo, hi in boxes:
            lo, hi = np.array(lo) - grow, np.array(hi) + grow
            t0, t1 = np.zeros(len(o)), maxt.copy()
            for a in range(3):
                with np.errstate(divide="ignore", invalid="ignore"):
                    ta, tb = (lo[a] - o[:, a]) / d[:, a], (hi[a] - o[:, a]) / d[:, a]
                flat = d[:, a] == 0
                inside = (o[:, a] >= lo[a]) & (o[:, a] <= hi[a])
                t0 = np.where(flat, np.where(inside, t0, np.inf), np.maximum(t0, np.minimum(ta, tb)))
                t1 = np.where(flat, t1, np.minimum(t1, np.maximum(ta, tb)))
            hit |= t0 <= t1
        return hit

    assert gate[crosses(-1e-5)].all()
    assert not gate[~crosses(1e-3)].any()
    assert gate.sum() > 200  # the two directions of the test both have rays


def test_bare_rays_through_glass_are_the_kernels_visibility():
    """``accumulate(..., raw="glass")`` (the benchmarks' bare rays through glass) traces the queries V
    makes: its sums equal the kernel's V on the pane scene, where plain bare rays stop at the pane."""
    import drjit as dr

    from lightslice_mi.core.gather import sample_gather_points
    from lightslice_mi.core.kernel import TransportMatrix
    from lightslice_mi.core.vpl import VPLKind, generate_vpls

    scene = _pane_scene(SLAB)
    integ = mi.load_dict({"type": "vpl", "num_vpls": 500, "max_depth": 2})
    sensor = scene.sensors()[0]
    sampler, _ = integ.prepare(sensor=sensor, seed=0, spp=1)
    gp = sample_gather_points(integ, scene, sensor, sampler, 2)
    vpls = generate_vpls(scene, 500, 2, 0)
    A = TransportMatrix(scene, gp, vpls, integ.clamp, 2)
    assert A.glass
    n = vpls.count

    def pairs(i, k):
        return k, mi.Float(1.0), mi.Bool(True)

    through = np.asarray(A.accumulate(n, pairs, raw="glass"))[0]
    plain = np.asarray(A.accumulate(n, pairs, raw=True))[0]
    i = dr.repeat(dr.arange(mi.UInt32, A.m), n)
    j = dr.tile(dr.arange(mi.UInt32, n), A.m)
    row = A.row(i)
    p = dr.gather(mi.Point3f, vpls.p, j)
    w = dr.gather(mi.Vector3f, vpls.n, j)
    is_dir = dr.gather(mi.UInt32, vpls.kind, j) == VPLKind.DIRECTIONAL
    v = A._transmittance(row.it, p, w, is_dir, row.active)
    v_rows = np.asarray(dr.block_reduce(dr.ReduceOp.Add, v, n))[0]
    valid = np.asarray(gp.valid)
    assert np.allclose(through[valid], v_rows[valid], rtol=1e-4)
    assert plain[valid].max() == 0.0  # every VPL is behind the pane
    assert through[valid].min() > 0.5 * n * 0.9  # most rays reach their VPL through it
