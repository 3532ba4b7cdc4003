"""Every gather point's near field summed exactly (lightslice_mi.lightslice.near_field): the lists
hold every near VPL, the sums are the exact near pairs, and the split estimate stays unbiased."""

from __future__ import annotations

from types import SimpleNamespace

import drjit as dr
import mitsuba as mi
import numpy as np
from conftest import load, render

from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.core.vpl import VPLKind
from lightslice_mi.lightslice.lobes import glossy_without_cone, point_groups
from lightslice_mi.lightslice.near_field import _Grid, mask_near, near_field, near_lists, near_sums
from lightslice_mi.lightslice.pipeline import (
    Reduced,
    cluster_columns,
    reconstruct,
    refine_slices,
    sample_slices,
    slice_gather_points,
)
from lightslice_mi.lightslice.resampling import COMPACT, DEFENSIVE, Resampling


def _matrix(w: int = 64, h: int = 36, vpls: int = 3000) -> TransportMatrix:
    scene = load("staircase2/scene.xml", w, h, 1)
    _, integ = render(scene, {"type": "lightslice", "num_vpls": vpls, "vpl_candidates": 1})
    return TransportMatrix(scene, integ.last_gather, integ.last_vpls, integ.clamp, integ.max_depth)


def _near_pairs(A: TransportMatrix, radius: float) -> np.ndarray:
    """(m, n) bool: VPL j positional and closer to gather point i than ``radius`` (numpy)."""
    x = np.asarray(A.gp.si.p, np.float64).T
    y = np.asarray(A.vpls.p, np.float64).T
    positional = np.asarray(A.vpls.kind) != VPLKind.DIRECTIONAL
    near = np.concatenate([np.linalg.norm(x[a:a + 256, None, :] - y[None], axis=2) < radius
                           for a in range(0, len(x), 256)])
    return near & positional[None] & np.asarray(A.gp.valid)[:, None]


def test_near_lists_hold_every_near_vpl():
    A = _matrix(vpls=20000)
    near = near_field(A, 6.0)
    truth = _near_pairs(A, near.radius * (1 - 1e-4))
    assert truth.sum() > 5 * A.m  # the test is not vacuous
    slice_id = np.where(np.asarray(A.gp.valid), np.arange(A.m) // 97, 1 << 30).astype(np.int64)
    group_id, group_slice = point_groups(slice_id < (1 << 30), slice_id)
    seen = 0
    for _, _, gids, local, start, cand in near_lists(A, near, group_id, len(group_slice)):
        for i, g in zip(gids, local, strict=True):
            listed = set(cand[start[g]:start[g + 1]].tolist())
            need = set(np.nonzero(truth[i])[0].tolist())
            assert need <= listed, (i, len(need - listed))
            seen += 1
    assert seen == int(np.sum(slice_id < (1 << 30)))


def test_near_lists_of_points_whose_cells_hold_no_vpl_in_reach():
    # one VPL in cell (0, 0, 0) of side 1: the first point's cells include it but the VPL is 1.8 away
    A = SimpleNamespace(vpls=SimpleNamespace(p=mi.Point3f([0.9], [0.5], [0.5]),
                                             kind=mi.UInt32([int(VPLKind.INDIRECT)])))
    grid = _Grid(A, 1.0)
    start, cand = grid.lists(np.array([[-0.9, 0.5, 0.5]]), np.zeros(1, np.int64), 1)
    assert start.tolist() == [0, 0] and len(cand) == 0
    start, cand = grid.lists(np.array([[-0.9, 0.5, 0.5], [0.2, 0.5, 0.5]]), np.arange(2), 2)
    assert start.tolist() == [0, 0, 1] and cand.tolist() == [0]


def test_near_sums_are_the_exact_near_pairs():
    A = _matrix(48, 27, vpls=20000)
    near = near_field(A, 4.0)
    slice_id = np.where(np.asarray(A.gp.valid), 0, 1 << 30).astype(np.int64)
    out = dr.zeros(mi.Spectrum, A.m)
    pairs = near_sums(A, near, slice_id, 1, out)
    truth = _near_pairs(A, near.radius)
    flags = mi.Bool(truth.ravel())
    n = A.n

    def exact(i, k):
        ok = k < n
        return k, mi.Float(1.0), ok & dr.gather(mi.Bool, flags, i * n + k, ok)

    expect = np.asarray(A.accumulate(n, exact), np.float64)
    np.testing.assert_allclose(np.asarray(out, np.float64), expect, rtol=2e-4, atol=1e-7)
    # pairs on the radius itself may fall either way in float32: the counts agree to a few
    assert abs(pairs - int(truth.sum())) <= max(3, int(1e-3 * truth.sum()))
    assert truth.sum() > 2 * A.m


def test_near_split_is_unbiased_on_staircase2():
    # Same gather points, VPLs and R; clusters, representatives and choices vary with the seed. The
    # mean is the near pairs' exact sum plus every other drawable pair: columns with ||R_j|| > 0 for
    # the diffuse rows (R masked by the near field), every column for the glossy rows (defensive
    # candidates), in both cases without the near pairs.
    A = _matrix()
    near = near_field(A, 3.0)
    res = Resampling(1, 8, COMPACT, DEFENSIVE)
    slices, _ = slice_gather_points(A)
    reduced = sample_slices(A, slices, 0, 8)
    R, zeroed = mask_near(A, near, reduced.R, np.asarray(reduced.reps).astype(np.int64))
    reduced = Reduced(R, reduced.reps)
    assert zeroed > 0
    glossy = glossy_without_cone(A.gp, None)
    runs = []
    for seed in range(1, 25):
        initial = cluster_columns(reduced.R, 100, seed)
        clusters, _ = refine_slices(reduced.R, slices, initial, 300, 8, seed, res.slots(A.gp.spp), 0.8,
                                    res.defensive_draws(A))
        est, _ = reconstruct(A, slices, clusters, glossy, res, None, seed, {}, near)
        runs.append(np.asarray(est, np.float64).T.sum(0))
    n = A.n
    norms = np.asarray(reduced.R).reshape(reduced.R.shape[0], n, -1)
    drawable = mi.Bool(np.abs(norms).sum((0, 2)) > 0)
    is_glossy = dr.zeros(mi.Bool, A.m)
    dr.scatter(is_glossy, True, mi.UInt32(glossy.astype(np.uint32)))

    def target_pairs(i, k):
        ok = k < n
        hit = near.holds(A, i, k, ok)
        far = ~hit & (dr.gather(mi.Bool, drawable, k, ok) | dr.gather(mi.Bool, is_glossy, i, ok))
        return k, mi.Float(1.0), ok & (hit | far)

    target = np.asarray(A.accumulate(n, target_pairs), np.float64).T.sum(0)
    runs = np.array(runs)
    mean, se = runs.mean(0), runs.std(0, ddof=1) / np.sqrt(len(runs))
    assert np.all(np.abs(mean - target) <= 4 * se), (mean, target, se)
    assert np.all(se < 0.1 * target)  # the bound is not vacuous
