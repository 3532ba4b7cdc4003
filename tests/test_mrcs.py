"""MRCS against the brute-force `vpl` reference (issue 4)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load, render

from lightslice_mi.io import metrics


def test_all_columns_reproduce_reference(cbox_path):
    scene = load(cbox_path, 24, 24, 2)
    common = {"num_vpls": 600, "max_depth": 3}
    img, _ = render(scene, {"type": "mrcs", "rows": 300, "columns": 1000, **common}, seed=2)
    ref, _ = render(scene, {"type": "vpl", **common}, seed=2)
    np.testing.assert_allclose(img, ref, rtol=2e-4, atol=1e-6)


def test_generous_budget_cornell_box(cbox_path):
    scene = load(cbox_path, 64, 64, 2)
    img, _ = render(scene, {"type": "mrcs", "num_vpls": 10000, "rows": 600, "columns": 3000}, seed=0)
    ref, _ = render(scene, {"type": "vpl", "num_vpls": 10000}, seed=0)
    err = metrics.avg_relative_error(img, ref)
    assert err <= 0.03, f"MRCS generous budget: {err:.4f}"


def test_moderate_budget_real_scene():
    scene = load("sponza/sunsky.xml", 96, 54, 1)
    img, integ = render(scene, {"type": "mrcs", "num_vpls": 10000, "rows": 300, "columns": 900}, seed=0)
    ref, _ = render(scene, {"type": "vpl", "num_vpls": 10000}, seed=0)
    ratio = metrics.mean_radiance_ratio(img, ref)
    assert abs(ratio - 1) <= 0.05, f"MRCS mean radiance ratio {ratio:.4f}"
    st = integ.last_stats
    assert st["rows"] == 300 and st["shadow_rays"] == st["row_sampling_rays"] + st["columns_rays"]


@pytest.mark.parametrize("prop, value", [("rows", 0), ("columns", 0), ("num_vpls", 0), ("clamp", -1.0)])
def test_bad_properties(prop, value):
    from lightslice_mi import LightsliceError
    from lightslice_mi.scene import make_integrator

    with pytest.raises(LightsliceError, match=prop):
        make_integrator("mrcs", {prop: value})
