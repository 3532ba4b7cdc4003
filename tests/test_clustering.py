"""Light clustering (lightslice_mi/lightslice/{clustering,refinement,split_kernels,representatives}.py,
lightslice_mi/mrcs/clustering.py): initial clustering, per-slice refinement and
representatives, checked against numpy references and the estimator's invariants on synthetic
transport matrices with local structure."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest

import lightslice_mi  # noqa: F401  (selects libLLVM before drjit is used)
from lightslice_mi.core.color import REFINEMENT_WEIGHTS
from lightslice_mi.errors import LightsliceError
from lightslice_mi.lightslice import clustering as CL
from lightslice_mi.lightslice import refinement as RF
from lightslice_mi.lightslice import slicing as SL
from lightslice_mi.lightslice import split_kernels as SK
from lightslice_mi.mrcs import clustering as MC

mi.set_variant("llvm_ad_rgb")

# ------------------------------------------------------------------------------------------------
# synthetic scenes and a reconstruction helper


def synth_matrix(m=1500, n=1200, seed=0, rooms=4, cross=0.0, bright=0.02):
    """A = m x n x 3 transport matrix of floor gather points lit by VPLs above them: 1/d^2 makes the
    lighting local, "rooms" (no visibility across walls) make it block-sparse, a few VPLs are bright."""
    rng = np.random.default_rng(seed)
    gp = rng.random((m, 2))
    vp = np.concatenate([rng.random((n, 2)), rng.uniform(0.03, 0.4, (n, 1))], 1)
    room_g = (gp[:, 0] * rooms).astype(int) * rooms + (gp[:, 1] * rooms).astype(int)
    room_v = (vp[:, 0] * rooms).astype(int) * rooms + (vp[:, 1] * rooms).astype(int)
    inten = np.where(rng.random(n) < bright, 30.0, np.exp(rng.normal(-3, 1.0, n)))
    col = rng.uniform(0.2, 1.0, (n, 3))
    d = np.concatenate([gp, np.zeros((m, 1))], 1)[:, None, :] - vp[None]
    d2 = (d**2).sum(-1)
    cos = vp[None, :, 2] / np.sqrt(d2)
    vis = (room_g[:, None] == room_v[None, :]) | (rng.random((m, n)) < cross)
    A = (inten[None, :, None] * col[None] * (cos * cos / np.maximum(d2, 1e-4) * vis)[:, :, None])
    x6 = np.concatenate([gp, np.zeros((m, 1)), np.tile([0.0, 0.0, 0.125], (m, 1))], 1)
    return A.astype(np.float32), x6.astype(np.float32)


class Scene:
    def __init__(self, m=1500, n=1200, seed=0, max_slice=40, **kw):
        self.A, x6 = synth_matrix(m, n, seed, **kw)
        self.m, self.n = m, n
        self.sl = SL.build_slices(x6, True, max_slice)
        self.r = self.sl.count
        self.sid = self.sl.slice_id.numpy()
        self.reps = SL.sample_representatives(self.sl, 1).numpy()
        self.Rn = self.A[self.reps]
        self.R = mi.TensorXf(self.Rn)
        self.nb = SL.neighbors(self.sl.centers, 8)
        self.gnorm = np.sqrt((self.Rn.astype(np.float64) ** 2).sum((0, 2)))
        self.exact = self.A.astype(np.float64).sum(1)

    def reconstruct(self, res, per_slice=True):
        """Per-Slice Reconstruction: est(x) = 1/s sum_t sum_k w_kt A(x, j_kt) for x in slice i."""
        s, c = res.num_reps, res.c_max
        col = res.rep_col.numpy().reshape(-1, c * s)
        w = res.rep_weight.numpy().reshape(-1, c * s).astype(np.float64)
        est = np.zeros((self.m, 3))
        for i in range(self.r):
            mem = np.nonzero(self.sid == i)[0]
            k = i if per_slice else 0
            est[mem] = (self.A[mem][:, col[k]] * w[k][None, :, None]).sum(1) / s
        return est

    def relerr(self, est):
        return float(np.sqrt(((est - self.exact) ** 2).sum() / (self.exact**2).sum()))

    def local(self, i):
        """L_i as (n, 3(k+1)) column vectors."""
        rows = np.concatenate([[i], self.nb[i]])
        return self.Rn[rows].astype(np.float64).transpose(1, 0, 2).reshape(self.n, -1)


@pytest.fixture(scope="module")
def scene():
    return Scene()


def cluster_cost(L, labels):
    """sum_k cost(C_k) = sum_k (sum ||L_p||)^2 - ||sum L_p||^2 (half of eq. (1) with eq. (2))."""
    w = np.linalg.norm(L, axis=1)
    K = labels.max() + 1
    W = np.bincount(labels, weights=w, minlength=K)
    S = np.zeros((K, L.shape[1]))
    np.add.at(S, labels, L)
    return float((W**2 - (S**2).sum(1)).sum())


# ------------------------------------------------------------------------------------------------
# initial clustering


def test_column_norms(scene):
    np.testing.assert_allclose(CL.column_norms(scene.R).numpy(), scene.gnorm, rtol=1e-5)


def test_initial_clusters_exact_distances(scene):
    # proj_dim >= 3r: no projection, so the assignment must be the exact eq. (2) argmin
    assign, count, st = CL.initial_clusters(scene.R, 30, seed=2, proj_dim=3 * scene.r, return_stats=True)
    a = assign.numpy()
    cen = st["centres"]
    X = scene.Rn.astype(np.float64).transpose(1, 0, 2).reshape(scene.n, -1)
    w = np.linalg.norm(X, axis=1)
    Xb = X / np.where(w > 0, w, 1)[:, None]
    d = w[:, None] * w[None, cen] * ((Xb[:, None, :] - Xb[None, cen, :]) ** 2).sum(-1)
    best = d.min(1)
    # the chosen centre attains the minimum (up to float32 rounding), ties allowed
    nz = w > 0
    chosen_cluster_centre = {}
    for k, c in enumerate(cen):
        chosen_cluster_centre.setdefault(a[c], k)
    got = np.array([d[p, chosen_cluster_centre[a[p]]] for p in np.nonzero(nz)[0]])
    assert np.all(got <= best[nz] * (1 + 1e-3) + 1e-9 * best[nz].max())
    assert count <= 31 and a.max() == count - 1
    assert len(np.unique(a)) == count


def test_initial_clusters_projected_is_close_to_exact(scene):
    X = scene.Rn.astype(np.float64).transpose(1, 0, 2).reshape(scene.n, -1)
    exact, _ = CL.initial_clusters(scene.R, 40, seed=3, proj_dim=3 * scene.r)
    proj, _ = CL.initial_clusters(scene.R, 40, seed=3, proj_dim=50)
    c_exact = cluster_cost(X, exact.numpy())
    c_proj = cluster_cost(X, proj.numpy())
    assert c_proj <= 1.25 * c_exact
    # both are much better than one cluster
    assert c_exact < 0.5 * cluster_cost(X, np.zeros(scene.n, np.int64))


def test_initial_clusters_zero_columns_and_determinism():
    rng = np.random.default_rng(0)
    Rn = rng.random((5, 300, 3)).astype(np.float32) ** 4
    Rn[:, ::7] = 0  # zero-norm columns
    R = mi.TensorXf(Rn)
    a1, c1 = CL.initial_clusters(R, 20, seed=5)
    a2, c2 = CL.initial_clusters(R, 20, seed=5)
    a3, _ = CL.initial_clusters(R, 20, seed=6)
    a1 = a1.numpy()
    np.testing.assert_array_equal(a1, a2.numpy())
    assert c1 == c2 and (a1 != a3.numpy()).any()
    zero = np.zeros(300, bool)
    zero[::7] = True
    assert len(np.unique(a1[zero])) == 1 and not np.isin(a1[~zero], a1[zero]).any()
    assert sorted(np.unique(a1)) == list(range(c1))
    # all-zero matrix: a single cluster
    a0, c0 = CL.initial_clusters(mi.TensorXf(np.zeros((3, 10, 3), np.float32)), 5, seed=1)
    assert c0 == 1 and (a0.numpy() == 0).all()


def test_initial_clusters_errors():
    with pytest.raises(LightsliceError):
        CL.initial_clusters(mi.TensorXf(np.zeros((3, 10), np.float32)), 5, seed=1)
    with pytest.raises(LightsliceError):
        CL.initial_clusters(mi.TensorXf(np.ones((3, 10, 3), np.float32)), 0, seed=1)


# ------------------------------------------------------------------------------------------------
# refinement and representatives


def check_weights(scene, res, assignment, global_assign=None):
    """rep weight * ||R_j|| == sum of ||R_p|| over the rep's cluster; reps belong to their cluster."""
    s, c = res.num_reps, res.c_max
    col = res.rep_col.numpy().reshape(-1, c, s)
    w = res.rep_weight.numpy().reshape(-1, c, s)
    for i in range(col.shape[0]):
        nc = res.num_clusters[i]
        assert (w[i, nc:] == 0).all()
        lab = assignment[i]
        Wc = np.bincount(lab, weights=scene.gnorm)
        for k in range(nc):
            cl = lab[col[i, k]]
            assert len(np.unique(cl)) == 1  # the s reps of a slot share the cluster
            np.testing.assert_allclose(w[i, k] * scene.gnorm[col[i, k]], Wc[cl[0]], rtol=1e-4)
        # every cluster with a nonzero weight got exactly one slot
        assert len(np.unique(lab[col[i, :nc, 0]])) == nc == (Wc > 0).sum()


def test_refine_invariants(scene):
    assign, c0 = CL.initial_clusters(scene.R, 30, seed=1)
    res = RF.refine_clusters(scene.R, scene.nb, assign, 80, seed=4, num_reps=3, return_assignment=True)
    assert res.rep_col.numpy().shape == (scene.r * res.c_max * 3,)
    assert (res.num_clusters == 80).all() and res.c_max == 80
    asg = res.assignment
    g = assign.numpy()
    for i in range(0, scene.r, 5):
        # local clusters only split global ones, and the total local cost went down
        for k in np.unique(asg[i]):
            assert len(np.unique(g[asg[i] == k])) == 1
        L = scene.local(i)
        assert cluster_cost(L, asg[i]) < 0.8 * cluster_cost(L, g)
    check_weights(scene, res, asg)


def test_refine_deterministic_and_batch_independent(scene):
    assign, _ = CL.initial_clusters(scene.R, 25, seed=1)
    a = RF.refine_clusters(scene.R, scene.nb, assign, 60, seed=9, num_reps=2)
    b = RF.refine_clusters(scene.R, scene.nb, assign, 60, seed=9, num_reps=2, batch_slices=7)
    c = RF.refine_clusters(scene.R, scene.nb, assign, 60, seed=10, num_reps=2)
    np.testing.assert_array_equal(a.rep_col.numpy(), b.rep_col.numpy())
    np.testing.assert_array_equal(a.rep_weight.numpy(), b.rep_weight.numpy())
    assert b.stats["batches"] > 1
    assert (a.rep_col.numpy() != c.rep_col.numpy()).any()


def test_refine_to_singletons_is_exact():
    # generic dense matrix: with a budget >= n every column ends in its own cluster, weight 1
    rng = np.random.default_rng(2)
    r, n = 6, 50
    Rn = (rng.random((r, n, 3)) + 0.01).astype(np.float32)
    R = mi.TensorXf(Rn)
    nb = SL.neighbors(rng.random((r, 6)), 2)
    assign, _ = CL.initial_clusters(R, 5, seed=0)
    res = RF.refine_clusters(R, nb, assign, n + 10, seed=1, num_reps=2, min_local_share=0, cut_sample=0)
    assert (res.num_clusters == n).all() and res.c_max == n
    col = res.rep_col.numpy().reshape(r, n, 2)
    w = res.rep_weight.numpy().reshape(r, n, 2)
    for i in range(r):
        assert sorted(col[i, :, 0]) == list(range(n))
        np.testing.assert_array_equal(col[i, :, 0], col[i, :, 1])
    np.testing.assert_allclose(w, 1.0, rtol=1e-6)
    # hence the reconstruction of any row is its exact row sum
    A = rng.random((20, n, 3))
    est = (A[:, col[0, :, 0]] * w[0, :, 0][None, :, None]).sum(1)
    np.testing.assert_allclose(est, A.sum(1), rtol=1e-5)


def test_budget_below_initial_keeps_global_clusters(scene):
    assign, c0 = CL.initial_clusters(scene.R, 30, seed=1)
    res = RF.refine_clusters(scene.R, scene.nb, assign, 5, seed=1, return_assignment=True)
    assert res.stats["steps"] == 0
    g = assign.numpy()
    for i in range(scene.r):
        np.testing.assert_array_equal(res.assignment[i], g)


@pytest.mark.parametrize("exact", [True, False])
def test_unbiased_reconstruction(exact):
    sc = Scene(m=600, n=500, seed=3, max_slice=40, rooms=3, cross=0.02)
    assign, _ = CL.initial_clusters(sc.R, 12, seed=1)
    opts = {"min_local_share": 0, "cut_sample": 0} if exact else {"min_local_share": 1e-2, "cut_sample": 16}
    K = 32
    tot = []
    per_slice = []
    for s in range(K):
        # RGB clustering: unbiasedness does not depend on the partition, and this synthetic matrix
        # (a random hue per VPL) makes luminance clusters mix hues, whose heavier-tailed per-slice
        # estimates need many more than 32 samples for a z-test (the draw itself is checked below)
        est = sc.reconstruct(RF.refine_clusters(sc.R, sc.nb, assign, 40, seed=100 + s, luminance=False,
                                                **opts))
        tot.append(est.sum())
        per_slice.append(np.bincount(sc.sid, weights=est.sum(1), minlength=sc.r))
    tot = np.array(tot)
    exact_tot = sc.exact[:, :].sum()
    assert abs(tot.mean() - exact_tot) < 4 * tot.std(ddof=1) / np.sqrt(K) + 1e-6 * exact_tot
    ps = np.array(per_slice)
    ex_ps = np.bincount(sc.sid, weights=sc.exact.sum(1), minlength=sc.r)
    z = (ps.mean(0) - ex_ps) / (ps.std(0, ddof=1) / np.sqrt(K) + 1e-12 * ex_ps.max())
    assert np.mean(np.abs(z) < 3.5) > 0.9  # per-slice means agree with the exact sums


def test_local_share_weights_are_inverse_mixture_probabilities(scene):
    # draw probability of j in cluster C of slice i: q_j / sum_C q with
    # q = (1 - a) ||R_j|| / sum ||R|| + a ||L_j^i|| / sum ||L^i||; the weight is its inverse
    a = 0.5
    assign, _ = CL.initial_clusters(scene.R, 30, seed=1)
    res = RF.refine_clusters(scene.R, scene.nb, assign, 80, seed=4, num_reps=2, return_assignment=True,
                             local_share=a)
    plain = RF.refine_clusters(scene.R, scene.nb, assign, 80, seed=4, num_reps=2, return_assignment=True)
    np.testing.assert_array_equal(res.assignment, plain.assignment)  # only the draw changes
    s, c = res.num_reps, res.c_max
    col = res.rep_col.numpy().reshape(-1, c, s)
    w = res.rep_weight.numpy().reshape(-1, c, s)
    differs = 0
    for i in range(scene.r):
        # the local norms of the (default) luminance clustering
        lum = scene.local(i).reshape(scene.n, -1, 3) @ REFINEMENT_WEIGHTS
        lnorm = np.sqrt((lum**2).sum(1))
        q = (1 - a) * scene.gnorm / scene.gnorm.sum() + a * lnorm / lnorm.sum()
        lab = res.assignment[i]
        Qc = np.bincount(lab, weights=q)
        nc = res.num_clusters[i]
        for k in range(nc):
            j = col[i, k]
            np.testing.assert_allclose(w[i, k] * q[j], Qc[lab[j[0]]], rtol=1e-4)
        differs += int((col[i, :nc] != plain.rep_col.numpy().reshape(-1, c, s)[i, :nc]).any())
    assert differs > 0


def _norm_mixture(sc, i: int, a: float) -> np.ndarray:
    """The representatives' draw weights in slice i: (1 - a) ||R_j|| / sum ||R|| + a ||L_j^i|| / sum
    ||L^i||, the local norms from the (default) luminance clustering."""
    lum = sc.local(i).reshape(sc.n, -1, 3) @ REFINEMENT_WEIGHTS
    lnorm = np.sqrt((lum**2).sum(1))
    return (1 - a) * sc.gnorm / sc.gnorm.sum() + a * lnorm / lnorm.sum()


@pytest.mark.parametrize("local_share,defensive", [(0.0, 0.0), (0.5, 0.0), (0.5, 0.5)])
def test_representative_draw_frequencies(local_share, defensive):
    # the default (luminance) refinement: within every cluster, the draws hit each column with
    # frequency p_j = q_j / sum_C q (q = global norm, mixed with the local norm when local_share > 0)
    # and weigh 1 / p_j; with a defensive share b, slots lo.. follow p' = (1 - b) p + b I / sum_C I
    # (the power I), and the first lo slots stay the draws without it
    sc = Scene(m=600, n=500, seed=3, max_slice=40, rooms=3, cross=0.02)
    assign, _ = CL.initial_clusters(sc.R, 12, seed=1)
    S, lo = 4000, 1000
    power = np.random.default_rng(5).random(sc.n) ** 4  # a spread of powers, none zero
    d = RF.DefensiveDraws(mi.Float(power.astype(np.float32)), defensive, lo, S) if defensive else None
    res = RF.refine_clusters(sc.R, sc.nb, assign, 40, seed=100, num_reps=S, return_assignment=True,
                             local_share=local_share, defensive=d)
    col = res.rep_col.numpy().reshape(-1, res.c_max, S)
    w = res.rep_weight.numpy().reshape(-1, res.c_max, S)
    drawn = slice(lo, S) if d else slice(0, S)
    if d:
        plain = RF.refine_clusters(sc.R, sc.nb, assign, 40, seed=100, num_reps=S, local_share=local_share)
        np.testing.assert_array_equal(col[..., :lo], plain.rep_col.numpy().reshape(col.shape)[..., :lo])
        np.testing.assert_array_equal(w[..., :lo], plain.rep_weight.numpy().reshape(w.shape)[..., :lo])
    devs = []
    for i in range(sc.r):
        q = _norm_mixture(sc, i, local_share)
        lab = res.assignment[i]
        for k in range(res.num_clusters[i]):
            mem = np.nonzero(lab == lab[col[i, k, 0]])[0]
            p = (1 - defensive) * q[mem] / q[mem].sum() + defensive * power[mem] / power[mem].sum()
            j = col[i, k, drawn]
            assert np.isin(j, mem).all()
            at = np.searchsorted(mem, j)
            np.testing.assert_allclose(w[i, k, drawn] * p[at], 1.0, rtol=1e-4)
            f = np.bincount(at, minlength=len(mem)) / len(j)
            devs.append(np.abs(f - p) / np.sqrt(p * (1 - p) / len(j) + 1e-9))
    devs = np.concatenate(devs)
    assert len(devs) > 1000 and devs.max() < 6.5 and devs.mean() < 1.0


def test_local_share_reconstruction_is_unbiased():
    sc = Scene(m=600, n=500, seed=3, max_slice=40, rooms=3, cross=0.02)
    assign, _ = CL.initial_clusters(sc.R, 12, seed=1)
    K = 32
    tot = np.array([sc.reconstruct(RF.refine_clusters(sc.R, sc.nb, assign, 40, seed=100 + s,
                                                      local_share=0.7)).sum() for s in range(K)])
    exact_tot = sc.exact.sum()
    assert abs(tot.mean() - exact_tot) < 4 * tot.std(ddof=1) / np.sqrt(K) + 1e-6 * exact_tot


def test_refinement_beats_global_clusters_at_equal_count(scene):
    assign, _ = CL.initial_clusters(scene.R, 30, seed=1)
    # MRCS-style global clusters with the same count: sampling then global top-down splitting
    g0, _ = CL.initial_clusters(scene.R, 70, seed=1)
    g_assign, g_count = MC.split_clusters_global(scene.R, g0, 100, seed=1)
    ref, glob = [], []
    for s in range(6):
        res = RF.refine_clusters(scene.R, scene.nb, assign, 100, seed=s)
        ref.append(scene.relerr(scene.reconstruct(res)))
        gres = MC.select_representatives_global(scene.R, g_assign, 1, seed=s)
        assert gres.num_clusters[0] == 100
        glob.append(scene.relerr(scene.reconstruct(gres, per_slice=False)))
    assert np.mean(ref) < 0.85 * np.mean(glob)


@pytest.mark.parametrize("proj_dim", [48, None])
def test_split_clusters_global(scene, proj_dim):
    # proj_dim=None: cost on all 3r coordinates (the kernels' large-dimension code path)
    X = scene.Rn.astype(np.float64).transpose(1, 0, 2).reshape(scene.n, -1)
    a0, c0 = CL.initial_clusters(scene.R, 20, seed=2)
    a1, c1 = MC.split_clusters_global(scene.R, a0, 60, seed=3, proj_dim=proj_dim)
    a0n, a1n = a0.numpy(), a1.numpy()
    assert c1 == 60 + (c0 - len(np.unique(a0n[scene.gnorm > 0])))  # + the zero-norm cluster if any
    assert sorted(np.unique(a1n)) == list(range(c1))
    assert (a1n[a0n < c0] < c1).all()
    for k in range(c1):
        assert len(np.unique(a0n[a1n == k])) == 1  # only splits
    assert cluster_cost(X, a1n) < 0.7 * cluster_cost(X, a0n)


def test_refine_with_many_neighbours(scene):
    # 20 neighbours: 63 coordinates per local column, the kernels' large-dimension code path
    nb = SL.neighbors(scene.sl.centers, 20)
    assign, _ = CL.initial_clusters(scene.R, 30, seed=1)
    res = RF.refine_clusters(scene.R, nb, assign, 70, seed=4, num_reps=2, return_assignment=True)
    assert (res.num_clusters == 70).all()
    check_weights(scene, res, res.assignment)
    fast = RF.refine_clusters(scene.R, scene.nb, assign, 70, seed=4)
    assert scene.relerr(scene.reconstruct(res)) < 3 * scene.relerr(scene.reconstruct(fast)) + 0.05


def test_select_representatives_global_weights(scene):
    a0, c0 = CL.initial_clusters(scene.R, 25, seed=2)
    res = MC.select_representatives_global(scene.R, a0, 4, seed=1)
    assert res.rep_col.numpy().shape == (res.c_max * 4,)
    check_weights(scene, res, a0.numpy()[None, :])


def _one_cluster(norms: list[float]) -> mi.TensorXf:
    """A reduced matrix of one row whose columns have the given norms (grey, so every norm is exact)."""
    Rn = np.repeat(np.asarray(norms, np.float32)[None, :, None], 3, axis=2) / np.sqrt(3.0)
    return mi.TensorXf(Rn.astype(np.float32))


def test_a_clusters_representatives_are_stratified():
    # column 0 holds 3/4 of the cluster's norm: of 4 stratified draws (u, u + 1/4, u + 2/4, u + 3/4
    # mod 1) exactly 3 land on it for every seed; independent draws would give 0-4 of them
    R = _one_cluster([3.0, 0.5, 0.25, 0.25])
    assign = mi.UInt32(np.zeros(4, np.uint32))
    for seed in range(40):
        col = MC.select_representatives_global(R, assign, 4, seed=seed).rep_col.numpy()[:4]
        assert (col == 0).sum() == 3, (seed, col)


def test_each_stratified_representative_is_drawn_in_proportion_to_the_norms():
    # the marginal of every sample t alone is q_j / sum_C q (each gather point's estimate unbiased)
    norms = np.array([4.0, 2.0, 1.0, 1.0])
    R = _one_cluster(list(norms))
    assign = mi.UInt32(np.zeros(4, np.uint32))
    K, s = 600, 3
    cols = np.array([MC.select_representatives_global(R, assign, s, seed=k).rep_col.numpy()[:s]
                     for k in range(K)])
    p = norms / norms.sum()
    for t in range(s):
        f = np.bincount(cols[:, t], minlength=4) / K
        assert (np.abs(f - p) < 4 * np.sqrt(p * (1 - p) / K)).all(), (t, f, p)


def test_min_local_share_and_cut_sample_keep_invariants(scene):
    # RGB clustering: the approximations are measured against the exact algorithm on the same
    # coordinates (this matrix's random hue per VPL is a worst case for luminance clustering)
    assign, _ = CL.initial_clusters(scene.R, 30, seed=1)
    exact = RF.refine_clusters(scene.R, scene.nb, assign, 80, seed=4, min_local_share=0, cut_sample=0,
                               luminance=False)
    res = RF.refine_clusters(scene.R, scene.nb, assign, 80, seed=4, min_local_share=1e-2, cut_sample=16,
                             return_assignment=True, luminance=False)
    assert res.stats["splittable_entries"] < exact.stats["splittable_entries"]
    # few columns stay splittable per slice here, so some slices run out of cost before the budget
    assert (res.num_clusters <= 80).all() and np.mean(res.num_clusters == 80) > 0.8
    check_weights(scene, res, res.assignment)
    e_exact = np.mean([scene.relerr(scene.reconstruct(RF.refine_clusters(
        scene.R, scene.nb, assign, 80, seed=s, min_local_share=0, cut_sample=0, luminance=False)))
        for s in range(4)])
    e_fast = np.mean([scene.relerr(scene.reconstruct(
        RF.refine_clusters(scene.R, scene.nb, assign, 80, seed=s, min_local_share=1e-2, cut_sample=16,
                           luminance=False)))
        for s in range(4)])
    assert e_fast < 1.5 * e_exact


def test_refine_errors(scene):
    assign, _ = CL.initial_clusters(scene.R, 10, seed=1)
    with pytest.raises(LightsliceError):
        RF.refine_clusters(scene.R, scene.nb[:-1], assign, 20, seed=1)
    with pytest.raises(LightsliceError):
        RF.refine_clusters(scene.R, scene.nb, assign, 0, seed=1)
    with pytest.raises(LightsliceError):
        RF.refine_clusters(scene.R, scene.nb, mi.UInt32(np.zeros(5, np.uint32)), 20, seed=1)
    with pytest.raises(LightsliceError):
        RF.refine_clusters(scene.R, scene.nb, assign, 20, seed=1, num_reps=0)
    with pytest.raises(LightsliceError):
        RF.refine_clusters(scene.R, scene.nb, assign, 20, seed=1, min_local_share=1.5)
    with pytest.raises(LightsliceError, match="local_share"):
        RF.refine_clusters(scene.R, scene.nb, assign, 20, seed=1, local_share=1.0)


def test_degenerate_inputs():
    # all-zero matrix: one cluster, no representative anywhere
    R0 = mi.TensorXf(np.zeros((4, 20, 3), np.float32))
    a, c = CL.initial_clusters(R0, 5, seed=1)
    nb = np.array([[1], [0], [3], [2]])
    res = RF.refine_clusters(R0, nb, a, 10, seed=1)
    assert c == 1 and (res.num_clusters == 0).all() and res.rep_weight.numpy().sum() == 0
    # a single column, a single slice
    Rn = np.zeros((3, 1, 3), np.float32)
    Rn[0, 0] = 1
    a, c = CL.initial_clusters(mi.TensorXf(Rn), 5, seed=1)
    res = RF.refine_clusters(mi.TensorXf(Rn), np.array([[1], [2], [0]]), a, 4, seed=1)
    np.testing.assert_array_equal(res.rep_weight.numpy(), 1.0)
    R1 = mi.TensorXf(np.random.default_rng(0).random((1, 30, 3)).astype(np.float32))
    a, c = CL.initial_clusters(R1, 5, seed=1)
    res = RF.refine_clusters(R1, np.zeros((1, 0), np.int64), a, 12, seed=1, num_reps=3)
    assert res.num_clusters[0] == 12


def test_best_cuts_match_a_brute_force_search():
    # the device cut search of a split step against the obvious numpy search over bin boundaries
    rng = np.random.default_rng(5)
    dim, nbins = 6, 8
    ns = rng.integers(1, 40, size=9)
    ns[0] = 1  # a single sample has no valid cut
    E = int(ns.sum())
    L = rng.random((E, dim)).astype(np.float32) * rng.random((E, 1)).astype(np.float32)
    w = np.sqrt((L.astype(np.float64) ** 2).sum(1)).astype(np.float32)
    F = np.zeros((E, 2 * ((dim + 2) // 2)), np.float32)
    F[:, :dim], F[:, dim] = L, w
    cP = SK.Packed(dim, E)
    u = F.view(np.uint32).astype(np.uint64)
    cP.words = [mi.UInt64(u[:, 2 * m] | (u[:, 2 * m + 1] << np.uint64(32))) for m in range(cP.npk)]
    seg = np.repeat(np.arange(len(ns)), ns)
    bins = rng.integers(0, nbins, size=E)
    key = seg * nbins + bins
    order = np.argsort(key, kind="stable")
    start = np.concatenate([[0], np.cumsum(ns)[:-1]])
    bcut, ok = SK.best_cuts(cP, dim, nbins, mi.UInt32(order.astype(np.uint32)),
                             mi.UInt32(key[order].astype(np.uint32)), start, ns)
    for a in range(len(ns)):
        sel = seg == a
        best, arg = np.inf, nbins
        for b in range(nbins):
            left = sel & (bins <= b)
            right = sel & (bins > b)
            if left.sum() == 0 or right.sum() == 0:
                continue
            c = sum(max(w[m].astype(np.float64).sum() ** 2 - (L[m].astype(np.float64).sum(0) ** 2).sum(), 0)
                    for m in (left, right))
            if c < best * (1 - 1e-9):
                best, arg = c, b
        assert bcut[a] == arg and ok[a] == (arg < nbins), (a, bcut[a], arg)


def test_all_zero_cluster_never_gets_a_representative():
    # norms over 11 orders of magnitude and a large zero-norm cluster: a float prefix sum's rounding
    # once gave that cluster a few ulps of weight, one slot too many and an internal error
    rng = np.random.default_rng(4)
    r, n, k = 3, 100_000, 20_000
    Rn = np.zeros((r, n, 3), np.float32)
    nzcol = rng.choice(n, k, replace=False)
    Rn[:, nzcol] = rng.random((r, k, 3)).astype(np.float32) * (10.0 ** rng.uniform(-8, 3, k))[None, :, None]
    R = mi.TensorXf(Rn)
    assign, count = CL.initial_clusters(R, 300, seed=4)
    res = MC.select_representatives_global(R, assign, 2, seed=3)
    gnorm = np.sqrt((Rn.astype(np.float64) ** 2).sum((0, 2)))
    a = assign.numpy()
    Wc = np.bincount(a, weights=gnorm, minlength=count)
    assert res.num_clusters[0] == (Wc > 0).sum() == count - 1
    col = res.rep_col.numpy().reshape(res.c_max, 2)
    w = res.rep_weight.numpy().reshape(res.c_max, 2)
    assert (gnorm[col] > 0).all()
    np.testing.assert_allclose(w * gnorm[col], Wc[a[col]], rtol=1e-4)
