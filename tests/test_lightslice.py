"""LightSlice against the brute-force `vpl` reference (issue 3)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load, render

from lightslice_mi.io import metrics


def test_all_columns_reproduce_reference(cbox_path):
    # columns >= n: every VPL is its own cluster in every slice, with weight 1 -> exact row sums.
    scene = load(cbox_path, 24, 24, 2)
    common = {"num_vpls": 600, "max_depth": 3}
    props = {"type": "lightslice", "columns": 1000, "max_slice_size": 16, **common}
    img, integ = render(scene, props, seed=2)
    ref, _ = render(scene, {"type": "vpl", **common}, seed=2)
    assert integ.last_stats.get("exact")
    np.testing.assert_allclose(img, ref, rtol=2e-4, atol=1e-6)


def test_near_full_budget_is_close_to_reference(cbox_path):
    # One column short of n: the full pipeline runs (slicing, R, clustering, refinement) and must be
    # within a fraction of a percent of the reference.
    scene = load(cbox_path, 24, 24, 2)
    common = {"num_vpls": 600, "max_depth": 3}
    props = {"type": "lightslice", "columns": 599, "max_slice_size": 16, **common}
    img, integ = render(scene, props, seed=2)
    ref, _ = render(scene, {"type": "vpl", **common}, seed=2)
    assert integ.last_stats["slices"] > 10 and not integ.last_stats.get("exact")
    assert metrics.avg_relative_error(img, ref) < 0.01


# sponza/envmap: with importance-selected VPLs most of the 20k VPLs light the view (not 13 %), so
# there is more to approximate than with plain instant radiosity (README, "What selection costs")
@pytest.mark.parametrize("scene_name, bound", [("cbox/cbox.xml", 0.03), ("sponza/sunsky.xml", 0.03),
                                               ("sponza/envmap.xml", 0.04)])
def test_default_error_against_reference(scene_name, bound):
    scene = load(scene_name, 128, 72, 2)
    img, integ = render(scene, {"type": "lightslice", "num_vpls": 20000}, seed=0)
    ref, _ = render(scene, {"type": "vpl", "num_vpls": 20000}, seed=0)
    err = metrics.avg_relative_error(img, ref)
    st = integ.last_stats
    assert err <= bound, f"{scene_name}: LightSlice average relative error {err:.4f} ({st['slices']} slices)"
    assert abs(metrics.mean_radiance_ratio(img, ref) - 1) < 0.03


def test_stats_and_pictures(cbox_path):
    scene = load(cbox_path, 32, 24, 2)
    _, integ = render(scene, {"type": "lightslice", "num_vpls": 2000, "columns": 50, "max_slice_size": 64})
    st = integ.last_stats
    for key in ("slices", "rows", "columns", "vpls", "rays_per_pixel", "shadow_rays"):
        assert key in st
    for key in ("slice_sampling", "initial_clustering", "refinement", "reconstruction", "total"):
        assert st["times"][key] >= 0
    assert st["vpls"] == 2000 and st["columns"] == 50
    # rays = R's rows (r x n) + each slice's gather points x its clusters, so at most r*n + m*columns
    assert st["slice_sampling_rays"] == st["slices"] * 2000
    assert st["shadow_rays"] <= st["slices"] * 2000 + 32 * 24 * 2 * 50
    smap = integ.slice_map()
    assert smap.shape == (24, 32, 3) and smap.dtype == np.uint8
    # one colour per slice: at least as many distinct colours as a fraction of the slices
    assert len(np.unique(smap.reshape(-1, 3), axis=0)) >= min(st["slices"], 8)
    rpic = integ.matrix_picture()
    assert rpic.ndim == 3 and rpic.shape[0] == st["slices"] and rpic.max() > 0


@pytest.mark.parametrize("prop, value", [("columns", 0), ("max_slice_size", -1), ("neighbors", -1),
                                         ("initial_fraction", 0.0), ("initial_fraction", 1.5),
                                         ("local_share", 1.0), ("local_share", -0.1), ("lobes", 1),
                                         ("glossy_samples", 0), ("glossy_samples", 65),
                                         ("glossy_candidates", 0), ("glossy_candidates", 65)])
def test_bad_properties(prop, value):
    from lightslice_mi import LightsliceError
    from lightslice_mi.scene import make_integrator

    with pytest.raises(LightsliceError, match=prop):
        make_integrator("lightslice", {prop: value})


def test_deterministic(cbox_path):
    scene = load(cbox_path, 16, 16, 2)
    props = {"type": "lightslice", "num_vpls": 500, "columns": 40, "max_slice_size": 32}
    a, _ = render(scene, props, seed=4)
    b, _ = render(scene, props, seed=4)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
