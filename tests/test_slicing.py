"""Matrix Slicing and Slice Sampling (lightslice_mi/lightslice/slicing.py) against numpy references."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest

import lightslice_mi  # noqa: F401  (selects libLLVM before drjit is used)
from lightslice_mi.errors import LightsliceError
from lightslice_mi.lightslice import slicing as S

mi.set_variant("llvm_ad_rgb")


def _points(m, seed=0, invalid=0.1):
    rng = np.random.default_rng(seed)
    P = rng.random((m, 3)).astype(np.float32)
    N = rng.normal(size=(m, 3))
    N = (N / np.linalg.norm(N, axis=1, keepdims=True)).astype(np.float32)
    valid = rng.random(m) >= invalid
    return P, N, valid


def _embed(P, N, valid, scale=0.125):
    p = mi.Point3f(*[mi.Float(P[:, i]) for i in range(3)])
    n = mi.Normal3f(*[mi.Float(N[:, i]) for i in range(3)])
    return S.embed_6d(p, n, mi.Bool(valid), scale)


def test_embed_6d_values_and_invalid():
    P, N, valid = _points(500)
    x = np.stack([c.numpy() for c in _embed(P, N, valid, 0.5)], 1)
    ref = np.concatenate([P, 0.5 * N], 1)
    np.testing.assert_allclose(x[valid], ref[valid], rtol=1e-6)
    assert (x[~valid] == 0).all()
    with pytest.raises(LightsliceError):
        _embed(P, N, valid, float("nan"))


def test_build_slices_partition_properties():
    P, N, valid = _points(20000, seed=1)
    x = _embed(P, N, valid)
    sl = S.build_slices(x, mi.Bool(valid), 100)
    sid = sl.slice_id.numpy()
    assert (sid[~valid] == S.INVALID_SLICE).all()
    assert (sid[valid] < sl.count).all()
    assert sl.sizes.max() <= 100 and sl.sizes.min() >= 1
    assert sl.sizes.sum() == valid.sum()
    np.testing.assert_array_equal(np.bincount(sid[valid], minlength=sl.count), sl.sizes)
    # order / offsets describe the same partition
    order = sl.order.numpy()
    for i in [0, sl.count // 2, sl.count - 1]:
        mem = order[sl.offsets[i]:sl.offsets[i + 1]]
        assert (sid[mem] == i).all()
    X = np.stack([c.numpy() for c in x], 1).astype(np.float64)
    cen = np.zeros((sl.count, 6))
    np.add.at(cen, sid[valid], X[valid])
    np.testing.assert_allclose(sl.centers, cen / sl.sizes[:, None], atol=1e-6)


def test_build_slices_follow_widest_axis_centre_cuts():
    # 1D data along x (other coords constant): every slice must be an interval of x and, for a uniform
    # grid, the centre cut of a node [a, b] of the grid produces slices of equal size
    m = 64
    X = np.zeros((m, 6), np.float32)
    X[:, 0] = np.arange(m)[::-1]  # reversed, to make sure the input order is irrelevant
    sl = S.build_slices(X, True, 4)
    sid = sl.slice_id.numpy()
    xs = X[:, 0]
    assert sl.count == 16 and (sl.sizes == 4).all()
    for i in range(sl.count):
        v = np.sort(xs[sid == i])
        assert np.all(np.diff(v) == 1)  # contiguous interval
    # slice ids follow the kd-tree's left-to-right order
    mins = [xs[sid == i].min() for i in range(sl.count)]
    assert np.all(np.diff(mins) > 0)


def test_build_slices_widest_axis_is_used():
    rng = np.random.default_rng(3)
    X = np.zeros((4000, 6), np.float32)
    X[:, 1] = rng.random(4000) * 10.0  # y is by far the widest axis
    X[:, 0] = rng.random(4000) * 0.1
    sl = S.build_slices(X, True, 3000)  # exactly one split: at the centre of y
    assert sl.count == 2
    sid = sl.slice_id.numpy()
    centre = 0.5 * (X[:, 1].min() + X[:, 1].max())
    np.testing.assert_array_equal(sid, (X[:, 1] >= centre).astype(np.uint32))


def test_build_slices_degenerate_points_terminate():
    X = np.ones((1000, 6), np.float32)
    X[500:] = 2.0  # two clusters of identical points
    sl = S.build_slices(X, True, 10)
    assert sl.sizes.max() <= 10 and sl.sizes.sum() == 1000
    sid = sl.slice_id.numpy()
    # identical points are only ever split by halves: no slice mixes the two groups
    assert all(len(np.unique(X[sid == i, 0])) == 1 for i in range(sl.count))


def test_build_slices_deterministic_and_input_forms():
    P, N, valid = _points(5000, seed=4)
    x = _embed(P, N, valid)
    a = S.build_slices(x, mi.Bool(valid), 50)
    b = S.build_slices(x, mi.Bool(valid), 50)
    np.testing.assert_array_equal(a.slice_id.numpy(), b.slice_id.numpy())
    X = np.stack([c.numpy() for c in x], 1)
    c = S.build_slices(X, valid, 50)
    d = S.build_slices(mi.TensorXf(X), mi.Bool(valid), 50)
    np.testing.assert_array_equal(a.slice_id.numpy(), c.slice_id.numpy())
    np.testing.assert_array_equal(a.slice_id.numpy(), d.slice_id.numpy())


def test_build_slices_errors_and_empty():
    with pytest.raises(LightsliceError):
        S.build_slices(np.zeros((10, 6), np.float32), True, 0)
    with pytest.raises(LightsliceError):
        S.build_slices(np.zeros((10, 5), np.float32), True, 4)
    sl = S.build_slices(np.zeros((10, 6), np.float32), mi.Bool(np.zeros(10, bool)), 4)
    assert sl.count == 0 and (sl.slice_id.numpy() == S.INVALID_SLICE).all()


def _brute_neighbors(c, k):
    d2 = ((c[:, None] - c[None]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    idx = np.broadcast_to(np.arange(len(c)), d2.shape)
    return np.lexsort((idx, d2), axis=1)[:, :k]


def test_neighbors_against_brute_force():
    rng = np.random.default_rng(5)
    c = rng.random((700, 6))
    nb = S.neighbors(c, 8, chunk=128)
    np.testing.assert_array_equal(nb, _brute_neighbors(c, 8))
    # ties (a regular grid) are broken by the smaller index
    g = np.stack(np.meshgrid(np.arange(6), np.arange(6)), -1).reshape(-1, 2).astype(float)
    g = np.concatenate([g, np.zeros((36, 4))], 1)
    np.testing.assert_array_equal(S.neighbors(g, 4), _brute_neighbors(g, 4))
    # fewer slices than k: all others
    small = S.neighbors(c[:5], 8)
    assert small.shape == (5, 4)
    assert all(set(small[i]) == set(range(5)) - {i} for i in range(5))
    assert S.neighbors(c[:1], 8).shape == (1, 0)


def test_sample_representatives():
    P, N, valid = _points(3000, seed=6)
    sl = S.build_slices(_embed(P, N, valid), mi.Bool(valid), 40)
    sid = sl.slice_id.numpy()
    a = S.sample_representatives(sl, 7).numpy()
    np.testing.assert_array_equal(sid[a], np.arange(sl.count))
    np.testing.assert_array_equal(a, S.sample_representatives(sl, 7).numpy())
    assert (a != S.sample_representatives(sl, 8).numpy()).any()
    # uniform over the members: every member of slice 0 is drawn about equally often
    counts = np.zeros(len(sid), np.int64)
    for s in range(400):
        counts[S.sample_representatives(sl, s).numpy()[0]] += 1
    mem = np.nonzero(sid == 0)[0]
    assert counts[mem].sum() == 400 and counts[mem].min() > 0


def test_slice_map_colors():
    sid = np.array([0, 0, 1, 2, S.INVALID_SLICE, 1], np.uint32)
    col = np.array(S.slice_map_colors(mi.UInt32(sid)))  # (3, m)
    assert col.shape == (3, 6)
    np.testing.assert_array_equal(col[:, 0], col[:, 1])
    np.testing.assert_array_equal(col[:, 2], col[:, 5])
    assert (col[:, 4] == 0).all()
    assert (col[:, :4] >= 0.2).all() and (col <= 1.0).all()
    assert not np.allclose(col[:, 0], col[:, 2])
