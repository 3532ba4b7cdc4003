"""Stage 3 of LightSlice (paper, Sec. 3): Initial Light Clustering of the columns of R.

Notation: R is the r x n reduced matrix (``mi.TensorXf`` of shape (r, n, C): C = 1, its luminance, as
LightSlice samples it, or C = 3, RGB); column p of R is the vector R_p of length Cr with norm ||R_p||.
Clusters C_k are sets of columns (lights).

Eq. (2) distance between columns:   d(p, q) = ||x_p|| ||x_q|| ||x̄_p - x̄_q||^2
Eq. (1) summed over pairs of a cluster has the closed form

    sum_{p,q in C} d(p, q) = 2 (W^2 - ||S||^2),   W = sum_{p in C} ||x_p||,  S = sum_{p in C} x_p,

so the clustering stages use cost(C) = W^2 - ||S||^2 (half of the pair sum): a cluster is summarised
by W and S (:mod:`.split_kernels`).

Initial clustering is Hasan's multi-set sampling: centres are drawn with probability proportional to
alpha_p = ||R_p|| sum_q ||R_q|| - R_p . sum_q R_q (the cost of p against all columns); every nonzero
column joins the centre minimising eq. (2). Distances use a random projection of the normalised
columns to ``proj_dim`` dimensions (a balanced count sketch: every coordinate of R_p goes to one of the
dims with a random sign, so projecting costs O(r n), not O(r n proj_dim)); norms are exact. The n x c
distance search is one kernel over the columns with a loop over the centres. Sums are sequential
float64 loops (no floating-point atomics), so the result is deterministic per seed.
"""

from __future__ import annotations

import time

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.rng import Stream, numpy_rng
from lightslice_mi.errors import LightsliceError
from lightslice_mi.lightslice.arrays import (
    UNROLL_ROWS,
    channels,
    check_reduced,
    count_into,
    f32,
    f64,
    to_np,
    u32,
)


def column_norms(R: mi.TensorXf) -> mi.Float:
    """||R_p|| for every column p (float64 accumulation over the Cr entries)."""
    return column_norms_dot(R, None)[0]


def column_norms_dot(R: mi.TensorXf, S: mi.Float | None):
    """(||R_p||, R_p . S) for every column; ``S`` is a Cr vector (or None). One loop over rows."""
    r, n = check_reduced(R)
    C = channels(R)
    Ra = R.array
    p = dr.arange(mi.UInt32, n)
    n2 = dr.zeros(mi.Float64, n)
    dot = dr.zeros(mi.Float64, n)

    def body(j, n2, dot):
        base = (j * n + p) * C
        for c in range(C):
            v = mi.Float64(dr.gather(mi.Float, Ra, base + c))
            n2 = n2 + v * v
            if S is not None:
                dot = dot + v * mi.Float64(dr.gather(mi.Float, S, j * C + c))
        return n2, dot

    j = dr.zeros(mi.UInt32, n)
    j, n2, dot = dr.while_loop((j, n2, dot), lambda j, *_: j < r,
                               lambda j, n2, dot: (j + 1, *body(j, n2, dot)))
    w = mi.Float(dr.sqrt(n2))
    dr.eval(w, dot)
    return w, dot


def row_sums(R: mi.TensorXf, chunk: int = 1024) -> mi.Float:
    """sum_p R_p as a Cr vector (index j*C + c): each lane sums a chunk of one (row, channel) in
    float64, the chunks are added on the host in order. Deterministic, unlike atomic scatter-adds."""
    r, n = check_reduced(R)
    C = channels(R)
    nch = -(-n // chunk)
    lane = dr.arange(mi.UInt32, r * C * nch)
    jc = lane // nch
    k0 = (lane - jc * nch) * chunk
    k1 = dr.minimum(k0 + chunk, n)
    base = (jc // C) * (n * C) + jc % C
    _, acc = dr.while_loop((k0, dr.zeros(mi.Float64, r * C * nch)), lambda k, a: k < k1,
                           lambda k, a: (k + 1, a + mi.Float64(dr.gather(mi.Float, R.array, base + k * C))))
    return f32(to_np(acc).astype(np.float64).reshape(r * C, nch).sum(1))


def count_sketch(R: mi.TensorXf, w: mi.Float, proj_dim: int,
                  rng: np.random.Generator) -> tuple[mi.Float, int]:
    """Random projection of the normalised columns R̄_p to D dims, stored dim-major (D*n,).

    A balanced count sketch: the 3r coordinates are randomly permuted and cut into D groups, each
    coordinate enters its group's dim with a random sign. E ||P R̄_p||^2 = 1 and inner products are
    preserved in expectation, like a dense Gaussian projection, at O(r n) cost. When Cr <= proj_dim the
    columns are used unprojected.
    """
    r, n = check_reduced(R)
    C = channels(R)
    dims = C * r
    if dims <= proj_dim:
        D, g = dims, 1
        coord = np.arange(dims)
        sign = np.ones(dims, np.float32)
    else:
        D = int(proj_dim)
        g = -(-dims // D)
        perm = rng.permutation(dims)
        coord = np.full(D * g, 0, np.int64)
        sign = np.zeros(D * g, np.float32)
        # deal coordinates round-robin so that group sizes differ by at most one
        slot = np.arange(dims)
        grp, k = slot % D, slot // D
        coord[grp * g + k] = perm
        sign[grp * g + k] = rng.choice(np.array([-1.0, 1.0], np.float32), dims)
    coord_dr, sign_dr = u32(coord), f32(sign)
    lane = dr.arange(mi.UInt32, D * n)
    d = lane // n
    p = lane - d * n
    acc = dr.zeros(mi.Float, D * n)
    Ra = R.array
    for k in range(g) if g <= UNROLL_ROWS else ():
        z = dr.gather(mi.UInt32, coord_dr, d * g + k)
        s = dr.gather(mi.Float, sign_dr, d * g + k)
        acc += s * dr.gather(mi.Float, Ra, ((z // C) * n + p) * C + z % C, s != 0)
    if g > UNROLL_ROWS:
        def body(k, acc):
            z = dr.gather(mi.UInt32, coord_dr, d * g + k)
            s = dr.gather(mi.Float, sign_dr, d * g + k)
            return k + 1, acc + s * dr.gather(mi.Float, Ra, ((z // C) * n + p) * C + z % C, s != 0)

        _, acc = dr.while_loop((dr.zeros(mi.UInt32, D * n), acc), lambda k, a: k < g, body)
    wp = dr.gather(mi.Float, w, p)
    P = dr.select(wp > 0, acc / wp, 0.0)
    dr.eval(P)
    return P, D


def initial_clusters(R: mi.TensorXf, num_clusters: int, seed: int, proj_dim: int = 50,
                     return_stats: bool = False):
    """Initial Light Clustering of the columns of R (eq. (1)-(2)) by Hasan's multi-set sampling.

    Draws ``num_clusters`` centres with replacement, with probability proportional to alpha_p
    (||R_p|| if all alpha are 0), merges duplicates, and assigns every nonzero column to the centre
    minimising d(p, centre) of eq. (2) (distances on the projected normalised columns, exact norms).
    Zero-norm columns form one extra cluster of their own. Empty clusters are removed and ids compacted,
    so the result has at most ``num_clusters + 1`` clusters (fewer when draws coincide).

    Returns:
        (assign, count): ``mi.UInt32`` (n,) cluster id per column in 0..count-1, and count
        (plus a stats dict when ``return_stats``). Deterministic per seed.
    """
    t0 = time.perf_counter()
    r, n = check_reduced(R)
    if int(num_clusters) < 1:
        raise LightsliceError(f"initial_clusters: num_clusters must be >= 1, got {num_clusters!r}")
    if int(proj_dim) < 1:
        raise LightsliceError(f"initial_clusters: proj_dim must be >= 1, got {proj_dim!r}")
    rng = numpy_rng(seed, Stream.INITIAL_CLUSTERING)
    rowsum = row_sums(R)  # sum_q R_q, a Cr vector
    w, dot = column_norms_dot(R, rowsum)
    w_np = to_np(w).astype(np.float64)
    stats = {"t_norms": time.perf_counter() - t0}
    nonzero = w_np > 0
    if not nonzero.any():
        out = (dr.zeros(mi.UInt32, n), 1)
        return (*out, stats) if return_stats else out
    alpha = dr.maximum(mi.Float64(w) * dr.opaque(mi.Float64, float(w_np.sum())) - dot, 0.0)
    if not float(dr.max(alpha)[0]) > 0:
        alpha = mi.Float64(w)
    cdf = dr.prefix_reduce(dr.ReduceOp.Add, mi.Float64(alpha), exclusive=False)
    total = float(to_np(dr.gather(mi.Float64, cdf, mi.UInt32(n - 1)))[0])
    target = f64(rng.random(int(num_clusters)) * total)
    drawn = dr.binary_search(0, n - 1, lambda i: dr.gather(mi.Float64, cdf, i) <= target)
    centres = np.unique(to_np(mi.UInt32(drawn)))  # (a Python int when n == 1)
    centres = centres[nonzero[centres]]  # (a zero-width cdf step cannot be hit, but be safe)
    C = len(centres)

    t1 = time.perf_counter()
    P, D = count_sketch(R, w, int(proj_dim), rng)
    stats["t_project"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    cen = u32(centres)
    dd = dr.arange(mi.UInt32, D * C)
    pc = dr.gather(mi.Float, P, (dd // C) * n + dr.gather(mi.UInt32, cen, dd % C))  # dim-major (D, C)
    pc_np = to_np(pc).reshape(D, C).astype(np.float64)
    cn2 = f32((pc_np**2).sum(0))
    cw = f32(w_np[centres])
    pc = f32(pc_np.reshape(-1))
    p = dr.arange(mi.UInt32, n)
    pp = [dr.gather(mi.Float, P, d * n + p) for d in range(D)]
    pn2 = mi.Float(0.0)
    for v in pp:
        pn2 = dr.fma(v, v, pn2)
    Cop = dr.opaque(mi.UInt32, C)

    def body(c, best, bidx):
        dotp = mi.Float(0.0)
        for d in range(D):
            dotp = dr.fma(pp[d], dr.gather(mi.Float, pc, d * Cop + c), dotp)
        dist = dr.gather(mi.Float, cw, c) * dr.maximum(pn2 + dr.gather(mi.Float, cn2, c) - 2.0 * dotp, 0.0)
        better = dist < best
        return c + 1, dr.select(better, dist, best), dr.select(better, c, bidx)

    _, _, bidx = dr.while_loop(
        (dr.zeros(mi.UInt32, n), dr.full(mi.Float, np.inf, n), dr.zeros(mi.UInt32, n)),
        lambda c, b, i: c < Cop, body)
    assign = dr.select(w > 0, bidx, Cop)  # zero-norm columns: one extra cluster
    counts = dr.zeros(mi.UInt32, C + 1)
    count_into(counts, assign)
    counts_np = to_np(counts)
    remap = np.cumsum(counts_np > 0) - 1
    assign = dr.gather(mi.UInt32, u32(remap), assign)
    dr.eval(assign)
    count = int((counts_np > 0).sum())
    stats["t_assign"] = time.perf_counter() - t2
    stats["t_total"] = time.perf_counter() - t0
    stats["centres_drawn"] = C
    stats["centres"] = centres
    return (assign, count, stats) if return_stats else (assign, count)
