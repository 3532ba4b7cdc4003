"""The brute-force `vpl` reference against Mitsuba's own integrators (issue 2)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load, render, render_mitsuba

from lightslice_mi.io import metrics


@pytest.fixture(scope="module")
def cbox_direct(cbox_path):
    scene = load(cbox_path, 32, 32, 256)
    img, integ = render(scene, {"type": "vpl", "num_vpls": 5000, "max_depth": 2}, seed=1)
    return scene, img, integ


@pytest.mark.parametrize("reference", ["path", "direct"])
def test_direct_lighting_matches_mitsuba(cbox_direct, reference):
    scene, img, _ = cbox_direct
    ref = render_mitsuba(scene, reference, spp=8192 if reference == "path" else 4096,
                         max_depth=2 if reference == "path" else None, seed=3)
    err = metrics.avg_relative_error(img, ref)
    assert err <= 0.02, f"vpl(max_depth=2) vs {reference}: average relative error {err:.4f}"
    assert abs(metrics.mean_radiance_ratio(img, ref) - 1) < 0.01


@pytest.mark.parametrize("scene_name, size", [("cbox/cbox.xml", (32, 32)), ("sponza/envmap.xml", (48, 27))])
def test_global_illumination_mean_matches_path(scene_name, size):
    scene = load(scene_name, *size, 16)
    img, integ = render(scene, {"type": "vpl", "num_vpls": 20000, "max_depth": 8}, seed=1)
    assert integ.last_stats["vpls_indirect"] > 0
    ref = render_mitsuba(scene, "path", spp=2048, max_depth=8, seed=5)
    ratio = metrics.mean_radiance_ratio(img, ref)
    # the clamp loses some energy in corners; the bound leaves room for it (docs/design.md)
    assert abs(ratio - 1) <= 0.03, f"{scene_name}: vpl / path mean radiance = {ratio:.4f}"


def test_same_seed_same_image(cbox_path):
    scene = load(cbox_path, 16, 16, 2)
    props = {"type": "vpl", "num_vpls": 400, "max_depth": 4}
    a, ia = render(scene, props, seed=7)
    b, ib = render(scene, props, seed=7)
    c, _ = render(scene, props, seed=8)
    va, vb = ia.last_vpls.to_numpy(), ib.last_vpls.to_numpy()
    for key in va:
        assert np.array_equal(va[key], vb[key]), f"VPL field {key} differs for the same seed"
    # The film's filtered splatting adds with parallel atomics: last-bit differences only (as Mitsuba's own).
    assert np.allclose(a, b, rtol=1e-5, atol=1e-7)
    assert np.abs(a - c).max() > 1e-3


def test_stats_are_reported(cbox_path):
    scene = load(cbox_path, 16, 16, 2)
    _, integ = render(scene, {"type": "vpl", "num_vpls": 1000, "max_depth": 4})
    s = integ.last_stats
    assert s["vpls"] == 1000 and s["vpls_direct"] + s["vpls_indirect"] == 1000
    assert s["shadow_rays"] == 16 * 16 * 2 * 1000
    assert s["rays_per_pixel"] == pytest.approx(2 * 1000)
    assert set(s["times"]) >= {"gather", "vpls", "total"}
