"""Lightcuts: light tree (lightslice_mi.lightcuts.tree) and the ``lightcuts`` integrator.

Every image is compared with the brute-force ``vpl`` integrator rendered from the *same loaded scene*
and seed: Mitsuba may order a scene's emitters differently from one load to the next, which changes
the VPL set.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import lightslice_mi  # noqa: F401  (LLVM, variant, plugin registration)
from lightslice_mi.core.color import luminance_np
from lightslice_mi.core.vpl import VPLKind
from lightslice_mi.errors import LightsliceError
from lightslice_mi.lightcuts import tree as lt

SCENES = "/work/shared/scenes"
CBOX = f"{SCENES}/cbox/cbox.xml"


def luminance(img: np.ndarray) -> np.ndarray:
    return img[..., :3] @ np.array([0.212671, 0.715160, 0.072169])


def avg_rel_error(img: np.ndarray, ref: np.ndarray) -> float:
    """mean |Y - Y_ref| / max(Y_ref, 0.01 mean(Y_ref))."""
    y, yr = luminance(img), luminance(ref)
    return float(np.mean(np.abs(y - yr) / np.maximum(yr, 0.01 * yr.mean())))


def lightcuts(**props):
    return mi.load_dict({"type": "lightcuts", **props})


def render(integrator, scene, seed: int = 0) -> np.ndarray:
    return np.array(integrator.render(scene, seed=seed))


@pytest.fixture(scope="module")
def cbox():
    """Cornell box, 32x32, 2 spp, max_depth 3, with its 2000-VPL brute-force reference."""
    scene = mi.load_file(CBOX, integrator="lightcuts", max_depth=3, spp=2, resx=32, resy=32)
    vpl = mi.load_dict({"type": "vpl", "num_vpls": 2000, "max_depth": 3})
    return scene, render(vpl, scene, seed=3)


# -------------------------------------------------------------------------------------------------
# Integrator against the reference
# -------------------------------------------------------------------------------------------------
def test_unlimited_cut_equals_vpl_reference(cbox):
    scene, ref = cbox
    integ = lightcuts(num_vpls=2000, max_depth=3, error=1e-9, max_cut=0)
    img = render(integ, scene, seed=3)
    assert avg_rel_error(img, ref) < 1e-4
    assert np.abs(img - ref).max() <= 1e-4 * ref.max()
    st = integ.last_stats
    assert st["max_cut"] == 2000  # unlimited: n
    assert st["largest_cut"] <= 2000


def test_generous_budget_within_3_percent(cbox):
    scene, ref = cbox
    integ = lightcuts(num_vpls=2000, max_depth=3, error=0.002, max_cut=2000)
    img = render(integ, scene, seed=3)
    err = avg_rel_error(img, ref)
    assert err <= 0.03, err
    st = integ.last_stats
    # Far fewer shadow rays than brute force (32 x 32 x 2 x 2000).
    assert st["shadow_rays"] < 0.75 * 32 * 32 * 2 * 2000


def test_default_budget_and_stats(cbox):
    scene, ref = cbox
    integ = lightcuts(num_vpls=2000, max_depth=3)
    img = render(integ, scene, seed=3)
    assert avg_rel_error(img, ref) <= 0.03
    st = integ.last_stats
    assert st["error"] == 0.01 and st["max_cut"] == 1000
    assert 1 <= st["avg_cut_size"] <= 1000 and st["largest_cut"] <= 1000
    assert set(st["times"]) >= {"tree", "cuts", "gather", "vpls", "total"}
    assert st["kernel_by_stage"]["cuts"]["elements"] == st["cuts_rays"] == st["shadow_rays"]
    assert "error = 0.01" in str(integ) and "max_cut = 1000" in str(integ)


def test_max_cut_is_respected(cbox):
    scene, ref = cbox
    integ = lightcuts(num_vpls=2000, max_depth=3, error=1e-6, max_cut=16)
    img = render(integ, scene, seed=3)
    st = integ.last_stats
    assert st["largest_cut"] <= 16
    assert st["shadow_rays"] <= 16 * 32 * 32 * 2
    # Unbiased but coarse: the mean stays close.
    assert abs(img[..., :3].mean() / ref[..., :3].mean() - 1) < 0.1


def _glossy_point_scene() -> mi.Scene:
    """Point and spot lights, a rough plastic wall and a rough conductor cube on a diffuse floor."""
    T = mi.ScalarTransform4f
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 60,
                   "to_world": T().look_at(origin=[0, 1, 4], target=[0, 0.5, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 32, "height": 24, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 2}},
        "floor": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90).scale(3),
                  "bsdf": {"type": "diffuse"}},
        "wall": {"type": "rectangle", "to_world": T().translate([0, 0, -1.5]).scale(3),
                 "bsdf": {"type": "roughplastic", "alpha": 0.2}},
        "cube": {"type": "cube", "to_world": T().translate([0.3, 0.3, 0]).scale(0.3),
                 "bsdf": {"type": "roughconductor", "alpha": 0.1}},
        "point": {"type": "point", "position": [-0.8, 1.5, 0.5],
                  "intensity": {"type": "rgb", "value": [4, 3, 2]}},
        "spot": {"type": "spot", "to_world": T().look_at(origin=[1, 2, 1], target=[0, 0, 0], up=[0, 1, 0]),
                 "intensity": {"type": "rgb", "value": [10, 10, 10]}, "cutoff_angle": 25},
    })


def test_point_spot_and_glossy_scene():
    """POINT VPLs (a spot's peak on its axis), glossy receivers and glossy VPLs (a conductor whose
    BSDF vanishes at the normal must still be drawn as a representative)."""
    scene = _glossy_point_scene()
    ref = render(mi.load_dict({"type": "vpl", "num_vpls": 1000, "max_depth": 3}), scene)
    exact = render(lightcuts(num_vpls=1000, max_depth=3, error=1e-9, max_cut=0), scene)
    assert np.abs(exact - ref).mean() < 1e-4 * ref.mean()
    img = render(lightcuts(num_vpls=1000, max_depth=3, error=0.01, max_cut=1000), scene)
    assert avg_rel_error(img, ref) < 0.03
    assert abs(img.mean() / ref.mean() - 1) < 0.01


@pytest.mark.parametrize("path", ["staircase2/scene.xml", "sponza/sunsky.xml"])
def test_real_scene_mean_radiance(path):
    """Oriented (area lights, glossy VPLs) and directional (sun and sky) light trees."""
    scene = mi.load_file(f"{SCENES}/{path}", integrator="lightcuts", max_depth=8, spp=1, resx=64, resy=36)
    ref = render(mi.load_dict({"type": "vpl", "num_vpls": 10000, "max_depth": 8}), scene)
    integ = lightcuts(num_vpls=10000, max_depth=8, error=0.01, max_cut=1000)
    img = render(integ, scene)
    ratio = img[..., :3].mean() / ref[..., :3].mean()
    assert abs(ratio - 1) < 0.05, ratio
    assert integ.last_stats["shadow_rays"] < 0.5 * 64 * 36 * 10000


# -------------------------------------------------------------------------------------------------
# Properties
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("props, word", [
    ({"error": 0.0}, "error"),
    ({"error": -0.5}, "error"),
    ({"error": float("nan")}, "error"),
    ({"error": float("inf")}, "error"),
    ({"error": "big"}, "error"),
    ({"max_cut": -1}, "max_cut"),
    ({"max_cut": 2.5}, "max_cut"),
    ({"num_vpls": 0}, "num_vpls"),
])
def test_bad_properties_raise(props, word):
    from lightslice_mi.integrators.lightcuts import LightcutsIntegrator

    p = mi.Properties("lightcuts")
    for k, val in props.items():
        p[k] = val
    with pytest.raises(LightsliceError, match=f"lightcuts: property '{word}'"):
        LightcutsIntegrator(p)
    # Through the plugin registry the message survives (wrapped by Mitsuba).
    with pytest.raises(Exception, match=word):
        lightcuts(**props)


def test_tiny_error_and_unlimited_cut_are_accepted():
    integ = lightcuts(error=1e-9, max_cut=0)
    assert integ.error == 1e-9 and integ.max_cut == 0


# -------------------------------------------------------------------------------------------------
# Light tree
# -------------------------------------------------------------------------------------------------
def _random_vpls(n: int, seed: int, directional: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    kind = np.full(n, VPLKind.SURFACE, dtype=np.uint32)
    kind[:directional] = VPLKind.DIRECTIONAL
    levels = lt.LOBE_LEVELS
    return {
        "kind": kind, "p": rng.uniform(-1, 1, size=(n, 3)), "normal": nrm,
        "intensity": rng.uniform(0.1, 2.0, size=(n, 3)), "e": np.ones((n, 3)), "sd": np.ones((n, 3)),
        "sg": np.zeros((n, levels, 3)), "lobe": nrm, "two_sided": np.zeros(n, dtype=bool),
    }


@pytest.mark.parametrize("middle", [True, False])
def test_tree_structure(middle):
    v = _random_vpls(1000, 1, directional=100)
    T = lt.build_light_tree(v, normal_scale=0.3, seed=2, middle=middle)
    assert T.virtual[T.root] and T.virtual.sum() == 1  # oriented + directional trees
    n = 1000
    leaves = T.left < 0
    reachable = np.zeros(T.num_nodes, dtype=bool)
    stack = [T.root]
    while stack:
        k = stack.pop()
        reachable[k] = True
        if T.left[k] >= 0:
            stack += [T.left[k], T.left[k] + 1]
    # Every VPL is exactly one reachable leaf.
    assert sorted(T.rep[leaves & reachable]) == list(range(n))
    w = luminance_np(v["intensity"])
    assert T.weight[T.root] == pytest.approx(w.sum())
    inner = np.nonzero((T.left >= 0) & reachable & (np.arange(T.num_nodes) != T.root))[0]
    for k in inner:
        a, b = T.left[k], T.left[k] + 1
        assert T.weight[k] == pytest.approx(T.weight[a] + T.weight[b])
        assert T.rep[k] in (T.rep[a], T.rep[b])
        assert T.directional[a] == T.directional[k] == T.directional[b]
        assert np.all(T.bmin[k] <= np.minimum(T.bmin[a], T.bmin[b]) + 1e-6)
        assert np.all(T.bmax[k] >= np.maximum(T.bmax[a], T.bmax[b]) - 1e-6)
    # Normal cones bound their members' normals.
    for k in inner[:200]:
        if T.directional[k]:
            continue
        members = _members(T, k)
        cos = v["normal"][members] @ T.axis[k]
        assert np.all(cos >= T.cos_cone[k] - 1e-5)


def _members(T: lt.LightTree, k: int) -> list[int]:
    out, stack = [], [k]
    while stack:
        j = stack.pop()
        if T.left[j] < 0:
            out.append(int(T.rep[j]))
        else:
            stack += [T.left[j], T.left[j] + 1]
    return out


def test_representative_probability_is_proportional_to_weight():
    """P(rep_C = j) = w_j / W_C, which makes (W_C / w_rep) A(i, rep) unbiased."""
    v = _random_vpls(6, 3)
    v["intensity"] = np.array([[1, 1, 1], [2, 2, 2], [3, 3, 3], [0.5, 0.5, 0.5], [4, 4, 4], [1.5, 1.5, 1.5]])
    counts = np.zeros(6)
    trials = 3000
    for seed in range(trials):
        T = lt.build_light_tree(v, normal_scale=0.3, seed=seed)
        counts[T.rep[T.root]] += 1
    w = luminance_np(v["intensity"])
    expected = w / w.sum() * trials
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected) + 5)


def test_build_size():
    v = _random_vpls(100_000, 4)
    T = lt.build_light_tree(v, normal_scale=0.3, seed=0)
    assert T.num_nodes == 2 * 100_000 - 1


def test_bounds_are_conservative_for_diffuse_cornell_box(cbox):
    """node bound >= exact unshadowed cluster sum, for every node and a few gather points."""
    from lightslice_mi.core.gather import sample_gather_points
    from lightslice_mi.core.kernel import TransportMatrix
    from lightslice_mi.core.vpl import generate_vpls
    from lightslice_mi.lightcuts.bounds import Receivers, node_bound

    scene, _ = cbox
    integ = lightcuts(num_vpls=1000, max_depth=3)
    sensor = scene.sensors()[0]
    sampler, _ = integ.prepare(sensor=sensor, seed=0, spp=1)
    gp = sample_gather_points(integ, scene, sensor, sampler, 3)
    vpls = generate_vpls(scene, 1000, 3, 0)
    A = TransportMatrix(scene, gp, vpls, integ.clamp, 3)
    T = lt.light_tree_from_vpls(vpls, A.diagonal, 0)
    Td = T.to_dr()
    N, n = T.num_nodes, vpls.count
    valid = np.nonzero(np.array(gp.valid))[0]
    order = np.argsort(-T.depth, kind="stable")
    for gi in valid[:: max(1, len(valid) // 6)][:6]:
        b = np.array(node_bound(Td, Receivers(A, dr.full(mi.UInt32, int(gi), N)), dr.arange(mi.UInt32, N)))
        row = luminance(np.array(A.element(dr.full(mi.UInt32, int(gi), n), dr.arange(mi.UInt32, n), True,
                                           visibility=False)).T)
        sums = np.zeros(N)
        leaves = T.left < 0
        sums[leaves] = row[T.rep[leaves]]
        for k in order:
            if T.left[k] >= 0:
                sums[k] = sums[T.left[k]] + sums[T.left[k] + 1]
        assert np.all(b >= sums * (1 - 1e-4) - 1e-7), (gi, np.max(sums - b))
        assert math.isfinite(float(b[T.left >= 0].max()))
