"""Glossy gather points resample inside clusters (lightslice_mi.lightslice.resampling): unbiased on a
crafted matrix and on a glossy scene, and exactly the shared estimator where it does not apply."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from conftest import load, render

from lightslice_mi.core.kernel import Row, ShadowRay, TransportMatrix
from lightslice_mi.lightslice.lobes import glossy_without_cone, mirror
from lightslice_mi.lightslice.pipeline import (
    cluster_columns,
    reconstruct,
    refine_slices,
    sample_slices,
    slice_gather_points,
)
from lightslice_mi.lightslice.resampling import (
    COMPACT,
    DEFENSIVE,
    ClusterSpread,
    Resampling,
    candidates_for,
    lobe_widths,
    resample_eval,
)
from lightslice_mi.lightslice.slicing import INVALID_SLICE


class CraftedMatrix:
    """A (m, n) matrix with a visibility table, behind the two calls the resampling makes."""

    def __init__(self, unshadowed: np.ndarray, visible: np.ndarray) -> None:
        self.m, self.n = unshadowed.shape[:2]
        self.f = [mi.Float(unshadowed[..., c].ravel().astype(np.float32)) for c in range(3)]
        self.v = mi.Bool(visible.ravel())

    def row(self, i, active=True):
        z = dr.zeros(mi.Float, dr.width(i))
        return Row(i, mi.Bool(active), None, None, None, None, None, None, None, z)

    def element_at(self, row, j, active=True, visibility=True):
        idx = row.i * self.n + j
        act = row.active & active
        value = mi.Spectrum(*(dr.gather(mi.Float, f, idx, act) for f in self.f))
        act &= dr.any(value > 0)
        # the pair's flat index rides in the ray's target, where visibility() reads it back
        ray = ShadowRay(mi.Point3f(mi.Float(idx), 0, 0), mi.Vector3f(0), mi.Bool(False), act)
        return dr.select(act, value, 0.0), ray

    def visibility(self, row, ray):
        v = ray.active & dr.gather(mi.Bool, self.v, mi.UInt32(ray.p.x), ray.active)
        return mi.Spectrum(dr.select(v, 1.0, 0.0))


def _crafted(seed: int = 0):
    rng = np.random.default_rng(seed)
    m, n = 6, 40
    # a glossy-like row: most of its sum in a few columns, which p (a smooth norm) does not favour
    f = rng.random((m, n, 3)) * 0.05
    for i in range(m):
        f[i, rng.choice(n, 3, replace=False)] += rng.random((3, 3)) * 4
    f[:, 5] = 0.0  # a column with p > 0 and no contribution
    vis = rng.random((m, n)) > 0.3
    p = rng.random(n) + 0.1
    p /= p.sum()
    return f, vis, p


def _estimate(A, p, res: Resampling, seed: int, spp: int = 1) -> np.ndarray:
    """One cluster (all n columns) in one slice: candidates ~ p from seed, the resampled estimate."""
    draws = np.random.default_rng(1000 + seed).choice(A.n, size=spp * res.draws, p=p)
    rep_col = mi.UInt32(draws.astype(np.uint32))
    rep_w = mi.Float((1.0 / p[draws]).astype(np.float32))
    slice_id = dr.zeros(mi.UInt32, A.m)
    evaluate = resample_eval(A, slice_id, rep_col, rep_w, 1, spp, res, seed, INVALID_SLICE)
    i = dr.repeat(dr.arange(mi.UInt32, A.m), res.K)
    lane = dr.tile(dr.arange(mi.UInt32, res.K), A.m)
    value, ok = evaluate(i, lane)
    return np.asarray(dr.block_sum(value, res.K)).T.reshape(A.m, 3)  # block_sum: (3, m) -> per row


def test_resampled_estimate_is_unbiased_on_a_crafted_matrix():
    f, vis, p = _crafted()
    A = CraftedMatrix(f, vis)
    exact = (f * vis[..., None]).sum(1)
    for res in (Resampling(1, 8), Resampling(2, 4)):
        runs = np.stack([_estimate(A, p, res, s) for s in range(3000)])
        mean, se = runs.mean(0), runs.std(0) / np.sqrt(len(runs))
        assert np.all(np.abs(mean - exact) <= 4 * se + 1e-6), (res, np.abs(mean - exact) / se)


def test_resampling_beats_the_shared_representative_on_a_crafted_matrix():
    f, vis, p = _crafted()
    A = CraftedMatrix(f, vis)
    shared = np.stack([_estimate(A, p, Resampling(1, 1), s) for s in range(1000)]).std(0)
    resampled = np.stack([_estimate(A, p, Resampling(1, 8), s) for s in range(1000)]).std(0)
    assert np.mean(resampled) < 0.6 * np.mean(shared), (resampled.mean(), shared.mean())


def test_one_candidate_is_the_shared_estimator():
    # M = 1: A(i, j_1) / p(j_1), the paper's estimate with the same representative
    f, vis, p = _crafted()
    A = CraftedMatrix(f, vis)
    for s in range(20):
        draw = np.random.default_rng(1000 + s).choice(A.n, size=1, p=p)[0]
        expect = f[:, draw] * vis[:, draw, None] / np.float32(p[draw]).astype(np.float64)
        np.testing.assert_allclose(_estimate(A, p, Resampling(1, 1), s), expect, rtol=1e-5, atol=1e-7)


def _solve(A: TransportMatrix, seed: int, res: Resampling, columns: int = 40):
    """LightSlice's stages with R from seed 0 and everything after it from ``seed``."""
    slices, _ = slice_gather_points(A)
    reduced = sample_slices(A, slices, 0, 8)
    initial = cluster_columns(reduced.R, columns // 3, seed)
    glossy = glossy_without_cone(A.gp, None)
    clusters, _ = refine_slices(reduced.R, slices, initial, columns, 8, seed, res.slots(A.gp.spp), 0.8,
                                res.defensive_draws(A))
    estimate, _ = reconstruct(A, slices, clusters, glossy, res, None, seed, {})
    return np.asarray(estimate, np.float64).T, glossy, reduced


def _glossy_matrix(w: int = 64, h: int = 36):
    scene = load("staircase2/scene.xml", w, h, 1)
    # a wide clamp: the test compares means, and 1/d^2 spikes of single VPLs only widen their spread
    _, integ = render(scene, {"type": "lightslice", "num_vpls": 3000, "vpl_candidates": 1, "clamp": 0.05})
    return TransportMatrix(scene, integ.last_gather, integ.last_vpls, integ.clamp, integ.max_depth)


@pytest.mark.parametrize("defensive", [0.0, DEFENSIVE])
def test_resampled_estimate_is_unbiased_on_staircase2(defensive):
    # Same gather points, VPLs and R; the clusters, candidates and choices vary with the seed. Every
    # column with ||R_j|| > 0 is drawable, so the mean is sum_{j: ||R_j|| > 0} A(i, j); with the
    # defensive candidates also every other column of a cluster that has one.
    A = _glossy_matrix()
    runs = []
    for seed in range(1, 41):
        # with the scouts: the compact clusters take one candidate, the others eight
        est, glossy, reduced = _solve(A, seed, Resampling(1, 8, COMPACT, defensive), columns=300)
        runs.append(est[glossy].sum(0))
    assert len(glossy) > 0.1 * A.m
    norms = np.asarray(reduced.R).reshape(reduced.R.shape[0], A.n, -1)
    drawable = mi.Bool(np.abs(norms).sum((0, 2)) > 0)
    if defensive:
        drawable = mi.Bool(True) | drawable
    n = A.n

    def pairs(i, k):
        return k, mi.Float(1.0), (k < n) & dr.gather(mi.Bool, drawable, k, k < n)

    target = np.asarray(A.accumulate(n, pairs), np.float64).T[glossy].sum(0)
    runs = np.array(runs)
    mean, se = runs.mean(0), runs.std(0, ddof=1) / np.sqrt(len(runs))
    assert np.all(np.abs(mean - target) <= 4 * se), (mean, target, se)
    assert np.all(se < 0.1 * target)  # the bound is not vacuous


@pytest.mark.parametrize("defensive", [0.0, DEFENSIVE])
def test_lambertian_rows_keep_the_shared_representatives_exactly(defensive):
    # The diffuse gather points' estimates do not change when the glossy ones resample: the same
    # representatives (slot t of each cluster) and the same kernel (to float rounding: without the
    # glossy rows the tiles of the sum cut a row's slots elsewhere).
    A = _glossy_matrix(48, 27)
    shared, glossy, _ = _solve(A, 3, Resampling(1, 1))
    resampled, _, _ = _solve(A, 3, Resampling(1, 8, 0.0, defensive))
    diffuse = np.setdiff1d(np.arange(A.m), glossy)
    np.testing.assert_allclose(resampled[diffuse], shared[diffuse], rtol=1e-6, atol=1e-9)
    assert not np.array_equal(resampled[glossy], shared[glossy])


def test_compact_clusters_take_one_candidate():
    # x at the origin, shading normal +z, seen from +z: the mirror axis is +z; lobe width 0.1 rad
    n = 6
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.wi = mi.Vector3f(0, 0, 1)
    axis = si.to_world(mirror(si))
    # (mode, center, radius): along the axis small / wide, off the axis wide, directional small /
    # wide, mixed
    mode = mi.UInt32([1, 1, 1, 2, 2, 0])
    center = mi.Vector3f([0, 0, 10, 0, 0, 0], [0, 0, 0, 0, 0, 0], [10, 10, 1, 1, 1, 10])
    radius = mi.Float([0.1, 1.0, 1.0, 0.01, 0.05, 0.0])
    spread = ClusterSpread(mode, center, radius, dr.full(mi.Float, 0.1, n), axis)
    ids = dr.arange(mi.UInt32, n)
    got = np.asarray(candidates_for(spread, si.p, ids, ids, 8, 0.25, mi.Bool(True)))
    np.testing.assert_array_equal(got, [1, 8, 1, 1, 8, 8])
    assert 0.1 / 10 < 0.25 * 0.1 < 1.0 / 10  # the first two sit on either side of the bound


def _plane_gather_points(alpha: float):
    from lightslice_mi.core.gather import sample_gather_points

    scene = mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": mi.ScalarTransform4f().look_at([0, -3, 2], [0, 0, 0], [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16}},
        "plane": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(5),
                  "bsdf": {"type": "roughconductor", "alpha": alpha}},
        "light": {"type": "point", "position": [0, 0, 3]},
    })
    integ = mi.load_dict({"type": "vpl", "num_vpls": 10, "max_depth": 2})
    sensor = scene.sensors()[0]
    sampler, _ = integ.prepare(sensor=sensor, seed=0, spp=1)
    return scene, sample_gather_points(integ, scene, sensor, sampler, 2)  # the scene owns the BSDFs


def test_lobe_widths_follow_the_roughness():
    widths = []
    for alpha in (0.05, 0.15, 0.4):
        _scene, gp = _plane_gather_points(alpha)
        ids = np.nonzero(np.asarray(gp.valid & ~gp.lambert))[0]
        assert len(ids) > 100
        widths.append(float(np.median(np.asarray(lobe_widths(gp, ids))[ids])))
    assert widths[0] < widths[1] < widths[2], widths


def test_kept_lanes_sum_like_the_masked_lanes():
    # accumulate_kept evaluates only the kept lanes: the same row sums and pair count as accumulate
    # over every lane with the dropped ones masked, and the same bits on a second run
    A = _glossy_matrix(48, 27)
    n, cols = A.n, 37
    order = mi.UInt32(np.random.default_rng(0).permutation(A.m).astype(np.uint32))

    def keep(i, k):
        return ((i * 5 + k * 3) % 7) < 2

    def evaluate(i, k):
        act = keep(i, k)
        return A.element(i, (i * 31 + k * 7) % n, act), act

    masked = A.accumulate(cols, None, order=order, evaluate=evaluate, stage="masked")
    kept = [A.accumulate_kept(cols, order, evaluate, keep, "kept", dr.zeros(mi.Spectrum, A.m))
            for _ in range(2)]
    expect = np.asarray(masked, np.float64)
    assert np.abs(expect).max() > 0
    np.testing.assert_allclose(np.asarray(kept[0], np.float64), expect, rtol=1e-5, atol=1e-6 * expect.max())
    np.testing.assert_array_equal(np.asarray(kept[0]), np.asarray(kept[1]))
    assert A.stats.by_stage["kept"][0] == 2 * A.stats.by_stage["masked"][0] > 0
