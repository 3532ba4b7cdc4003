"""Near-specular lobes summed exactly (lightslice_mi.lightslice.lobes): the split of the row sums is exact and
lowers LightSlice's error on a glossy scene."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
from conftest import load, render

from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.io import metrics
from lightslice_mi.lightslice.lobes import (
    THIN_BIT,
    Thinning,
    _cone_bounds,
    cone_candidates,
    cone_groups,
    cone_strata,
    cone_sums,
    decode_lanes,
    group_candidates,
    grouped_cone_sums,
    grouped_vpl_cone_sums,
    in_cone,
    in_vpl_cone,
    inner_cones,
    lobe_cones,
    point_groups,
    vpl_cone_candidates,
    vpl_lobe_cones,
)

STAIRCASE = "staircase2/scene.xml"


def _matrix(scene, nv: int):
    _, integ = render(scene, {"type": "lightslice", "num_vpls": nv, "columns": 50})
    A = TransportMatrix(scene, integ.last_gather, integ.last_vpls, integ.clamp, integ.max_depth)
    sid = np.asarray(integ.last_slices.slice_id).astype(np.int64)
    return A, sid, integ.last_slices.count


def _staircase_cones():
    """staircase2 at 32x18 with 3000 VPLs: its matrix, slice ids, gather-point cones and their
    per-slice candidate lists."""
    A, sid, r = _matrix(load(STAIRCASE, 32, 18, 1), 3000)
    cones = lobe_cones(A.gp)
    start, cand = cone_candidates(A, cones, sid, r)
    return A, sid, cones, start, cand


def _cone_draw(A, cones, sid, start, cand, **kw) -> tuple[np.ndarray, int]:
    """One evaluation of the cone sums (per gather point, over the channels) and its pair count."""
    out = dr.zeros(mi.Spectrum, A.m)
    pairs = cone_sums(A, cones, sid, start, cand, out, **kw)
    return np.asarray(out).sum(axis=0), pairs


def _assert_unbiased(draws: list[tuple[np.ndarray, int]], exact: np.ndarray, gids: np.ndarray) -> None:
    """The frame's cone sums, one per seed: their mean is the exact sum within 3 standard errors."""
    total = np.array([d[gids].sum() for d, _ in draws])
    se = total.std(ddof=1) / np.sqrt(len(total))
    assert se > 0  # the draws differ between seeds
    assert abs(total.mean() - exact[gids].sum()) < 3 * se


def test_lobe_split_is_exact():
    # I(i) = sum_{j in K_i} A(i, j) + sum_{j not in K_i} A(i, j): the per-slice candidate lists must
    # hold every VPL of every cone, or the first sum comes out short.
    A, sid, r = _matrix(load(STAIRCASE, 48, 27, 1), 3000)
    cones = lobe_cones(A.gp)
    assert cones.count > 0.1 * A.m  # the polished floor
    start, cand = cone_candidates(A, cones, sid, r)
    lobe = dr.zeros(mi.Spectrum, A.m)
    pairs = cone_sums(A, cones, sid, start, cand, lobe)
    n = A.n

    def outside(i, k):
        return k, mi.Float(1.0), (k < n) & ~in_cone(A, cones, i, k, k < n)

    rest = A.accumulate(n, outside)
    exact = np.asarray(A.row_sums())
    np.testing.assert_allclose(np.asarray(lobe + rest), exact, rtol=2e-4, atol=1e-7)
    # the same pairs as the brute-force test over all VPLs
    idx = dr.arange(mi.UInt32, A.m * n)
    assert pairs == int(dr.count(in_cone(A, cones, idx // n, idx % n))[0]) > 0
    assert float(np.asarray(lobe).sum()) > 0.0


def test_cone_subsets_are_unbiased():
    # Cone sums over a stratified subset of each long candidate list (every q-th candidate from a
    # random first one, weight q): their mean over seeds is the exact cone sum, within its standard
    # error; a budget as long as every list is the exact sum itself.
    A, sid, cones, start, cand = _staircase_cones()

    def sums(budget: int, seed: int) -> tuple[np.ndarray, int]:
        return _cone_draw(A, cones, sid, start, cand, budget=budget, seed=seed)

    exact, all_pairs = sums(0, 0)
    # (float atomics: the sums agree to rounding, not bit for bit)
    np.testing.assert_allclose(sums(int(np.diff(start).max()), 3)[0], exact, rtol=1e-6, atol=1e-9)
    budget = max(1, int(np.diff(start).max()) // 16)
    gids = np.nonzero(np.asarray(cones.cos) < 1.5)[0]
    stride, first = cone_strata(start[sid[gids] + 1] - start[sid[gids]], gids, budget, 0)
    assert stride.max() >= 8 and np.all((first >= 0) & (first < stride))
    draws = [sums(budget, seed) for seed in range(24)]
    assert max(p for _, p in draws) < 0.5 * all_pairs  # fewer pairs evaluated
    _assert_unbiased(draws, exact, gids)
    np.testing.assert_allclose(sums(budget, 5)[0], sums(budget, 5)[0], rtol=1e-6, atol=1e-9)  # per seed


def test_thinned_cone_rings_are_unbiased():
    # The outer ring of each cone thinned by a coin per pair (kept with probability p, weight 1 / p),
    # the inner cone summed in full: the mean over seeds is the exact cone sum within its standard
    # error, every inner pair is kept, and p = 1 gives the exact sums.
    A, sid, cones, start, cand = _staircase_cones()

    def sums(ring: float, seed: int) -> tuple[np.ndarray, int]:
        return _cone_draw(A, cones, sid, start, cand, seed=seed, ring=ring)

    exact, all_pairs = sums(1.0, 0)
    np.testing.assert_allclose(sums(1.0, 3)[0], exact, rtol=1e-6, atol=1e-9)
    gids = np.nonzero(np.asarray(cones.cos) < 1.5)[0]
    n = A.n
    idx = dr.arange(mi.UInt32, A.m * n)
    inner_pairs = int(dr.count(in_cone(A, inner_cones(cones), idx // n, idx % n))[0])
    assert 0 < inner_pairs < 0.6 * all_pairs
    draws = [sums(0.25, seed) for seed in range(24)]
    ring_pairs = all_pairs - inner_pairs
    for _, p in draws:  # the inner pairs and about a quarter of the ring's
        assert abs(p - inner_pairs - 0.25 * ring_pairs) < 5 * np.sqrt(0.25 * 0.75 * ring_pairs)
    _assert_unbiased(draws, exact, gids)
    np.testing.assert_allclose(sums(0.25, 5)[0], sums(0.25, 5)[0], rtol=1e-6, atol=1e-9)  # per seed


def test_sampled_cone_sums_are_unbiased():
    # S draws per cone (cone_sampling): a block of the candidate list by its proxy, then a VPL of the
    # block by its intensity. The mean over seeds is the exact cone sum within its standard error,
    # a list of at most S candidates is summed exactly, and a seed gives the same sums twice.
    A, sid, cones, start, cand = _staircase_cones()
    gid, gsl = cone_groups(cones, sid, len(start) - 1)

    def sums(samples: int, seed: int = 0) -> tuple[np.ndarray, int]:
        out = dr.zeros(mi.Spectrum, A.m)
        rays = grouped_cone_sums(A, cones, gid, gsl, start, cand, out, seed=seed, samples=samples)
        return np.asarray(out).sum(axis=0), rays

    exact, all_pairs = sums(0)
    gids = np.nonzero(np.asarray(cones.cos) < 1.5)[0]
    longest = int(np.diff(start).max())
    np.testing.assert_allclose(sums(longest)[0], exact, rtol=1e-5, atol=1e-9)
    samples = 16
    draws = [sums(samples, seed) for seed in range(32)]
    assert max(p for _, p in draws) < 0.5 * all_pairs
    _assert_unbiased(draws, exact, gids)
    np.testing.assert_allclose(draws[5][0], sums(samples, 5)[0], rtol=1e-6, atol=1e-9)


def test_thinned_sampled_cone_sums_are_unbiased():
    # The groups' lists keep 1 in 4 candidates outside their inner cones (weight 4): shorter lists,
    # and the sampled sums' mean over seeds is still the exact cone sum within its standard error.
    A, sid, cones, start, cand = _staircase_cones()
    count = len(start) - 1
    gid, gsl = cone_groups(cones, sid, count)
    has = gid < len(gsl)
    bounds = _cone_bounds(A, cones, has, gid[has], len(gsl))
    full = group_candidates(A, bounds, gsl, start, cand)[1]
    thinned = group_candidates(A, bounds, gsl, start, cand, Thinning(4, 123, np.arange(len(gsl))))[1]
    flagged = (thinned & THIN_BIT) != 0
    assert 0 < flagged.sum() and len(thinned) < len(full)
    assert np.isin(thinned[~flagged], full).all() and np.isin(thinned[flagged] & (THIN_BIT - 1), full).all()

    def sums(seed: int, thin: int) -> tuple[np.ndarray, int]:
        out = dr.zeros(mi.Spectrum, A.m)
        rays = grouped_cone_sums(A, cones, gid, gsl, start, cand, out, seed=seed, samples=16 if thin else 0,
                                 thin=max(thin, 1))
        return np.asarray(out).sum(axis=0), rays

    exact, _ = sums(0, 0)
    gids = np.nonzero(np.asarray(cones.cos) < 1.5)[0]
    _assert_unbiased([sums(seed, 4) for seed in range(32)], exact, gids)


def test_vpl_lobe_split_is_exact():
    # The transposed split: gather points inside a glossy VPL's emission cone, pairs already in a
    # gather point's cone counted once.
    A, sid, r = _matrix(load(STAIRCASE, 48, 27, 1), 3000)
    cones, vc = lobe_cones(A.gp), vpl_lobe_cones(A)
    assert vc.count > 0.02 * A.n  # VPLs on the polished floor
    start, cand = cone_candidates(A, cones, sid, r)
    v_start, v_cand = vpl_cone_candidates(A, vc, sid, r)
    lobe = dr.zeros(mi.Spectrum, A.m)
    cone_sums(A, cones, sid, start, cand, lobe)

    def only_vc(i, j):
        hit = in_vpl_cone(A, vc, i, j)
        return hit & ~in_cone(A, cones, i, j, hit)

    gids = np.nonzero(sid < r)[0]
    # the per-group lists (each group of gather points against the VPLs whose cone can reach it)
    # give the same pairs as the per-slice ones
    vpl_part = dr.zeros(mi.Spectrum, A.m)
    pairs = cone_sums(A, vc, sid, v_start, v_cand, vpl_part, pred=only_vc, gids=gids)
    v_gid, v_gsl = point_groups(sid < r, sid)
    grouped = dr.zeros(mi.Spectrum, A.m)
    assert grouped_vpl_cone_sums(A, vc, v_gid, v_gsl, v_start, v_cand, grouped, only_vc) == pairs
    np.testing.assert_allclose(np.asarray(grouped), np.asarray(vpl_part), rtol=1e-5, atol=1e-9)
    lobe += vpl_part
    n = A.n

    def outside(i, k):
        act = k < n
        return k, mi.Float(1.0), act & ~in_cone(A, cones, i, k, act) & ~in_vpl_cone(A, vc, i, k, act)

    rest = A.accumulate(n, outside)
    np.testing.assert_allclose(np.asarray(lobe + rest), np.asarray(A.row_sums()), rtol=2e-4, atol=1e-7)
    idx = dr.arange(mi.UInt32, A.m * n)
    i, j = idx // n, idx % n
    valid = dr.gather(mi.UInt32, mi.UInt32(sid.astype(np.uint32)), i) < r
    assert pairs == int(dr.count(valid & only_vc(i, j))[0]) > 0



def test_sampled_vpl_cone_sums_are_unbiased():
    # S draws per gather point among the pairs inside VPL cones (cone_sampling.vpl_proxy): the same
    # pairs as the exact sums (S as long as every list), unbiased over seeds, the same per seed.
    A, sid, r = _matrix(load(STAIRCASE, 48, 27, 1), 12000)
    cones, vc = lobe_cones(A.gp), vpl_lobe_cones(A)
    v_start, v_cand = vpl_cone_candidates(A, vc, sid, r)
    v_gid, v_gsl = point_groups(sid < r, sid)

    def only_vc(i, j):
        hit = in_vpl_cone(A, vc, i, j)
        return hit & ~in_cone(A, cones, i, j, hit)

    def sums(samples: int, seed: int = 0) -> tuple[np.ndarray, int]:
        out = dr.zeros(mi.Spectrum, A.m)
        rays = grouped_vpl_cone_sums(A, vc, v_gid, v_gsl, v_start, v_cand, out, only_vc, seed=seed,
                                     samples=samples, cones=cones)
        return np.asarray(out).sum(axis=0), rays

    exact, all_pairs = sums(0)
    covered, rays = sums(int(np.diff(v_start).max()))
    assert rays == all_pairs > 0
    np.testing.assert_allclose(covered, exact, rtol=1e-5, atol=1e-9)
    draws = [sums(2, seed) for seed in range(32)]
    assert max(p for _, p in draws) < 0.5 * all_pairs
    _assert_unbiased(draws, exact, np.nonzero(sid < r)[0])
    np.testing.assert_allclose(draws[5][0], sums(2, 5)[0], rtol=1e-6, atol=1e-9)


def test_no_lobes_on_lambertian(cbox_path):
    _, integ = render(load(cbox_path, 24, 24, 1), {"type": "lightslice", "num_vpls": 500, "columns": 40})
    assert integ.last_stats["lobe_gather_points"] == 0 and integ.last_stats["lobe_elements"] == 0


def test_lobes_lower_glossy_error():
    """Where gather points have a lobe cone (staircase2's polished floor), the exact cone sums cut
    LightSlice's error against the brute force by more than half, and the whole image is no worse;
    a second render of the same seed is the same image."""
    scene = load(STAIRCASE, 128, 72, 2)
    ref, _ = render(scene, {"type": "vpl", "num_vpls": 20000}, seed=0)
    errs, floor = {}, {}
    for lobes in (True, False):
        img, integ = render(scene, {"type": "lightslice", "num_vpls": 20000, "lobes": lobes}, seed=0)
        # One glossy VPL lighting glossy rows without cones can hold a few % of this 20k-VPL image,
        # and a sampled estimator misses it on some seeds: the frame's mean is checked loosely, the
        # cone pixels' (where the split acts) tightly (docs/design.md, "Tests whose bounds rest on a
        # measurement").
        assert abs(metrics.mean_radiance_ratio(img, ref) - 1) < 0.05
        err = metrics.relative_error_map(img, ref)
        if lobes:  # gather point i is sample i mod spp of pixel i // spp
            # same seed, same image bit for bit: the cone, VPL-cone and near-field sums add each
            # gather point's pairs in a fixed order, and the splat adds in lane order (float
            # atomics from two threads would not)
            assert integ.last_stats.times["near_field"] > 0
            again, _ = render(scene, {"type": "lightslice", "num_vpls": 20000, "lobes": lobes}, seed=0)
            assert np.array_equal(img, again), f"{int(np.sum(img != again))} channel values differ"
            cos = np.asarray(integ.last_result.lobes.cones.cos).reshape(-1, 2)
            mask = (cos < 1.5).any(axis=1).reshape(err.shape)
            assert abs(img[mask].mean() / ref[mask].mean() - 1) < 0.03
        errs[lobes] = float(err.mean())
        floor[lobes] = err
    assert mask.mean() > 0.05, "staircase2's floor has lost its cones"
    on_floor = {k: float(v[mask].mean()) for k, v in floor.items()}
    assert on_floor[True] < 0.5 * on_floor[False], on_floor
    assert errs[True] <= 0.05 and errs[True] < errs[False], errs


def test_near_full_budget_glossy_is_close_to_reference():
    # One column short of n on a glossy scene: the cone sums, the masked R and the glossy gather
    # points' K resampled choices (their slots and 1/K weights) together stay unbiased and beat the
    # paper's pipeline. (Not exact even so: VPLs no sampled row sees share one cluster.)
    scene = load(STAIRCASE, 32, 18, 2)
    # clamp 0.01 of the gather points' box: with only 800 VPLs a shorter clamp's 1/d^2 spikes make the
    # image mean too noisy for a 1 % bound
    # and every generated VPL kept: at 800 VPLs the importance selection's re-weighted VPLs would
    # dominate what this test compares (the selection has its own tests)
    common = {"num_vpls": 800, "max_depth": 8, "columns": 799, "max_slice_size": 16, "clamp": 0.01,
              "vpl_candidates": 1}
    # Medians over three seeds: the resampling's ratio weights give an occasional seed a firefly
    # pixel that holds half its error (docs/design.md, "Tests whose bounds rest on a measurement").
    err, err_paper, mean_off = [], [], []
    for seed in (3, 4, 5):
        ref, _ = render(scene, {"type": "vpl", "num_vpls": 800, "max_depth": 8, "clamp": 0.01,
                                "vpl_candidates": 1}, seed=seed)
        img, integ = render(scene, {"type": "lightslice", "glossy_samples": 3, **common}, seed=seed)
        st = integ.last_stats
        assert st["glossy_gather_points"] > 0 and st["glossy_resampling_rays"] > 0
        assert st["lobe_gather_points"] > 0
        paper, _ = render(scene, {"type": "lightslice", "glossy_samples": 1, "glossy_candidates": 1,
                                   "lobes": False, **common}, seed=seed)
        err.append(metrics.avg_relative_error(img, ref))
        err_paper.append(metrics.avg_relative_error(paper, ref))
        mean_off.append(abs(metrics.mean_radiance_ratio(img, ref) - 1))
    assert np.median(err) < 0.025 and np.median(err) < np.median(err_paper), (err, err_paper)
    assert np.median(mean_off) < 0.01, mean_off


def test_cone_lane_decode_matches_a_search():
    """Lanes of the cone pairs map to their gather point: empty gather points, chunks cut anywhere."""
    rng = np.random.default_rng(1)
    for _ in range(30):
        counts = rng.integers(0, 5, int(rng.integers(1, 50)))
        counts[0] += 1
        off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        total = int(off[-1])
        chunk = int(rng.integers(1, total + 1))
        for l0 in range(0, total, chunk):
            width = min(chunk, total - l0)
            expected = np.searchsorted(off[1:], np.arange(l0, l0 + width), side="right")
            assert (np.asarray(decode_lanes(off, l0, width)) == expected).all()
