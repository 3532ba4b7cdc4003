"""Importance-driven VPL selection (Georgiev & Slusallek 2010): unbiased, exact count, useful VPLs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import ROOT, load, render

from lightslice_mi.core.importance import FLOOR, MARGIN_SIGMAS, acceptance, choose
from lightslice_mi.errors import LightsliceError

WINDOW_ENVMAP = ROOT / "scenes" / "window_room" / "envmap.xml"


def _phi(m: int, seed: int = 0) -> np.ndarray:
    """Heavy-tailed importances with many zeros, like a scene where most VPLs miss the camera."""
    rng = np.random.default_rng(seed)
    return np.where(rng.random(m) < 0.7, 0.0, rng.lognormal(0.0, 2.0, m))


def test_acceptance_meets_the_budget_and_the_floor():
    m, n = 40_000, 10_000
    p = acceptance(_phi(m), n)
    assert p.sum() == pytest.approx(n + MARGIN_SIGMAS * math.sqrt(n), rel=1e-6)
    assert p.min() == pytest.approx(FLOOR * n / m)
    assert p.max() == 1.0
    phi = _phi(m)
    order = np.argsort(phi)
    assert np.all(np.diff(p[order]) >= -1e-12)  # more important, kept more often


def test_acceptance_without_any_lit_candidate_is_uniform():
    p = acceptance(np.zeros(1000), 100)
    assert np.allclose(p, p[0]) and p.sum() == pytest.approx(100 + MARGIN_SIGMAS * 10)


def test_choose_is_unbiased_and_keeps_exactly_n():
    """E[sum_kept factor_j x_j] = sum_j x_j for contributions x that the importances only roughly predict."""
    m, n, trials = 4000, 1000, 3000
    phi = _phi(m, 1)
    rng = np.random.default_rng(2)
    x = phi * rng.lognormal(0.0, 1.0, m) + 0.01 * rng.random(m)  # also light where phi is 0
    p = acceptance(phi, n)
    sums, counts = np.empty(trials), np.empty(trials, int)
    for t in range(trials):
        kept, scale = choose(p, n, np.random.default_rng([5, t]))
        sums[t] = (scale * x[kept]).sum()
        counts[t] = len(kept)
    exact = x.sum()
    stderr = sums.std(ddof=1) / math.sqrt(trials)
    assert abs(sums.mean() - exact) < 4.0 * stderr, f"{sums.mean():.2f} +- {stderr:.2f} vs {exact:.2f}"
    assert stderr < 0.01 * exact
    assert np.all(counts == n)


@pytest.fixture(scope="module")
def envmap_room():
    return load(WINDOW_ENVMAP, 32, 18, 2)


def test_selection_keeps_useful_vpls_and_the_mean(envmap_room):
    """Same gather points, VPL seeds varied: the selected set's mean agrees with plain instant
    radiosity's, and more of its VPLs light what the camera sees."""
    means, useful = {}, {}
    for cands in (1, 4):
        vals, shares = [], []
        for k in range(4):
            img, integ = render(envmap_room, {"type": "vpl", "num_vpls": 5000, "vpl_candidates": cands,
                                              "vpl_seed": k}, seed=0)
            vals.append(float(np.mean(img)))
            shares.append(integ.last_stats["vpl_useful_share"])
            assert integ.last_stats["vpls"] == 5000
        means[cands], useful[cands] = np.array(vals), float(np.mean(shares))
    se = math.sqrt(means[1].var(ddof=1) / 4 + means[4].var(ddof=1) / 4)
    assert abs(means[4].mean() - means[1].mean()) < 4.0 * se + 0.01 * means[1].mean()
    assert useful[4] > useful[1] + 0.15, useful


def test_selection_is_deterministic(envmap_room):
    """The same seed selects the same VPLs (the image then agrees up to float summation order)."""
    props = {"type": "vpl", "num_vpls": 3000}
    a, ia = render(envmap_room, props, seed=3)
    b, ib = render(envmap_room, props, seed=3)
    c, ic = render(envmap_room, props, seed=4)
    va, vb, vc = (np.asarray(i.last_vpls.intensity) for i in (ia, ib, ic))
    assert np.array_equal(va, vb) and np.array_equal(np.asarray(ia.last_vpls.p), np.asarray(ib.last_vpls.p))
    assert not np.array_equal(va, vc)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name, value", [("vpl_candidates", 0), ("vpl_candidates", 65), ("vpl_seed", -2)])
def test_selection_property_range(name, value):
    from lightslice_mi.scene import make_integrator

    with pytest.raises(LightsliceError, match=name):
        make_integrator("lightslice", {name: value})
