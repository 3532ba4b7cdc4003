"""The direct / indirect split of the VPL budget (Neyman allocation from a pilot VPL set)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import ROOT, load, render

from lightslice_mi.core.allocation import MIN_SHARE, neyman_share, spreads
from lightslice_mi.core.vpl import EVEN_SHARE, split_budget
from lightslice_mi.errors import LightsliceError

WINDOW_SUNSKY = ROOT / "scenes" / "window_room" / "sunsky.xml"


def test_neyman_share_follows_the_spreads_within_its_bounds():
    assert neyman_share(1.0, 3.0) == pytest.approx(0.25)
    assert neyman_share(0.0, 5.0) == MIN_SHARE
    assert neyman_share(5.0, 0.0) == 1.0 - MIN_SHARE
    assert neyman_share(0.0, 0.0) == EVEN_SHARE
    assert neyman_share(float("nan"), 1.0) == EVEN_SHARE


def test_spreads_are_the_parts_relative_row_variances():
    """s_k^2 = sum_s N_k^2 Var_j(A(s, j)) / I(s)^2: a part whose VPLs all give a row the same value has
    no spread, and the spread is invariant to the image's scale."""
    rng = np.random.default_rng(0)
    direct = np.tile(rng.random((6, 1)), (1, 50))  # every direct VPL lights a row alike
    indirect = rng.lognormal(0.0, 1.0, (6, 150))
    rows = np.concatenate([direct, indirect], axis=1)
    s_d, s_i = spreads(rows, 50)
    assert s_d == pytest.approx(0.0, abs=1e-9)
    total = rows.sum(axis=1)
    expected = math.sqrt(np.sum(150**2 * indirect.var(axis=1) / total**2))
    assert s_i == pytest.approx(expected, rel=1e-9)
    assert spreads(rows * 1e3, 50)[1] == pytest.approx(s_i, rel=1e-9)
    assert spreads(np.zeros((4, 10)), 5) == (0.0, 0.0)


def test_split_budget_keeps_the_total_and_one_vpl_per_part():
    assert split_budget(1000, 8) == (500, 500)
    assert split_budget(1000, 8, 0.1) == (100, 900)
    assert split_budget(1000, 2, 0.1) == (1000, 0)
    assert split_budget(10, 8, 0.01) == (1, 9)
    assert split_budget(10, 8, 0.99) == (9, 1)


@pytest.fixture(scope="module")
def sun_room():
    return load(WINDOW_SUNSKY, 32, 18, 2)


def test_the_split_follows_the_pilot_and_keeps_the_mean(sun_room):
    """In a room lit through its windows the bounced light is the noisy part: the pilot gives it more
    VPLs than half, and the image mean (same gather points, VPL seeds varied)
    agrees with the half-and-half split's."""
    means: dict[float, list[float]] = {0.5: [], -1.0: []}
    for share in means:
        for k in range(4):
            img, integ = render(sun_room, {"type": "vpl", "num_vpls": 4000, "vpl_direct_share": share,
                                           "vpl_seed": k}, seed=0)
            means[share].append(float(np.mean(img)))
            stats = integ.last_stats
            assert stats["vpls"] == 4000
            if share < 0:
                assert MIN_SHARE <= stats["vpl_direct_share"] < 0.4, stats["vpl_direct_share"]
            else:
                assert "vpl_direct_share" not in stats
    a, b = np.array(means[0.5]), np.array(means[-1.0])
    se = math.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    assert abs(a.mean() - b.mean()) < 4.0 * se + 0.01 * a.mean(), (a, b)


@pytest.mark.parametrize("value", [0.0, -0.5, 1.0, -2.0])
def test_direct_share_property_range(value):
    from lightslice_mi.scene import make_integrator

    with pytest.raises(LightsliceError, match="vpl_direct_share"):
        make_integrator("vpl", {"vpl_direct_share": value})
