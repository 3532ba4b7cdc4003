"""Stages 3-5 of LightSlice: Initial Light Clustering, Per-Slice Cluster Refinement, Per-Slice
Reconstruction (paper, Sec. 3), plus the MRCS pieces (Hasan et al. 2007) built from the same kernels.

Notation: R is the r x n reduced matrix (``mi.TensorXf`` of shape (r, n, 3), RGB); column p of R is the
vector R_p of length 3r with norm ||R_p||. L_i is the local matrix of slice S_i: rows {i} U neighbours(i)
of R, so a column L_p^i has 3(k+1) entries. Clusters C_k are sets of columns (lights).

Eq. (2) distance between columns:   d(p, q) = ||x_p|| ||x_q|| ||x̄_p - x̄_q||^2
Eq. (1) summed over pairs of a cluster has the closed form

    sum_{p,q in C} d(p, q) = 2 (W^2 - ||S||^2),   W = sum_{p in C} ||x_p||,  S = sum_{p in C} x_p,

so this module uses cost(C) = W^2 - ||S||^2 (half of the pair sum): a cluster is summarised by W and S.

Implementation notes (why the code looks the way it does):

* **Initial clustering** (Hasan's multi-set sampling): centres are drawn with probability proportional
  to alpha_p = ||R_p|| sum_q ||R_q|| - R_p . sum_q R_q (the cost of p against all columns); every
  nonzero column joins the centre minimising eq. (2). Distances use a random projection of the
  normalised columns to ``proj_dim`` dimensions (a balanced count sketch: every coordinate of R_p goes
  to one of the dims with a random sign, so projecting costs O(r n), not O(r n proj_dim)); norms are
  exact. The n x c distance search is one kernel over the columns with a loop over the centres.
* **Refinement in lock step**: one step splits the worst cluster of *every* slice of a batch with
  ~25 kernels and 4 host synchronisations; the Python loop runs (budget - initial clusters) times per
  batch, not per slice. Per slice the splittable columns are a permutation in which every cluster is
  a contiguous range; a split projects the range on the line, bins it (``nbins`` bins between the
  extreme projections), picks the cut minimising cost(left) + cost(right) from per-bin W and S, and
  stably partitions the range (prefix sums) so that the left part becomes a prefix. The exact W and S
  of the two parts come from one sum over the *smaller* part (the other is parent minus it), which
  matters because the cost-optimal cut often peels a few columns off a large cluster.
* **Cost of a step** is bound by gathers: the local columns of a batch are copied once into a compact
  array (two float32 per uint64, so one 64-bit gather fetches two coordinates), and a lane of the
  projection / sum kernels handles a chunk of <= 32 columns of one range, keeping the line direction
  and the partial sums in registers (no atomics on contended addresses).
* **Columns with L_p^i = 0** carry no cost in slice i and cannot be split off usefully. Each cluster
  range is stored as [splittable columns | columns with L_p = 0]; only the first part enters the
  split kernels. When a cluster is split, its zero-L tail stays with the part that keeps the cluster's
  id (the right, higher-projection part, which is adjacent to the tail in memory). Every column thus
  stays in exactly one cluster of every slice, which is what the unbiased estimator needs: the weights
  (sum_{p in C} ||R_p||) / ||R_j|| of Per-Slice Reconstruction are sums over *all* members of the final
  cluster, zero-L tail included, and representatives are drawn from all of them. ``min_local_share``
  optionally treats the locally faintest columns (holding that share of sum ||L_p^i||) the same way.
* **Determinism**: no floating-point atomics decide anything. Sums are sequential float64 loops or
  prefix sums, min/max reductions are exact, sorts and partitions are stable, and random numbers are
  keyed by (seed, slice, step) or (seed, slice, cluster, sample), so results do not depend on batching.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.color import REFINEMENT_WEIGHTS
from lightslice_mi.core.rng import Stream, numpy_rng
from lightslice_mi.errors import LightsliceError
from lightslice_mi.lightslice.slicing import segment_ids

#: Number of bins along the projection line when searching the best cut of a split.
DEFAULT_BINS = 32
#: A cluster whose cost is below this fraction of W^2 counts as cost 0 (float32 input precision).
_REL_COST_EPS = 1e-6
#: Local row loops with at most this many rows are unrolled in Python (one fused kernel).
_UNROLL_ROWS = 16
#: Default of ``refine_clusters(min_local_share=...)``.
DEFAULT_MIN_LOCAL_SHARE = 1e-3
#: Default of ``refine_clusters(cut_sample=...)``.
DEFAULT_CUT_SAMPLE = 64
#: Default memory budget (bytes) for the per-batch refinement state.
DEFAULT_BATCH_BYTES = 2_000_000_000
#: Per-slice refinement clusters the luminance of L_i's columns (k+1 coordinates) instead of RGB (3(k+1))
#: when L_i has at least LUMINANCE_MIN_ROWS rows (with one row every luminance column is the same
#: direction, and nothing could be split).
DEFAULT_LUMINANCE = True
LUMINANCE_MIN_ROWS = 4


@dataclass
class PerSliceClusters:
    """Per-slice light clusters and their representatives (Per-Slice Reconstruction).

    The estimate of sample t of a gather point x in slice i is
    sum_k rep_weight[(i*c_max + k)*s + t] * A(x, rep_col[(i*c_max + k)*s + t]).

    Attributes:
        rep_col: (r * c_max * s,) representative column (VPL) of cluster k of slice i for sample t,
            index ``(i*c_max + k)*s + t``; 0 in unused slots.
        rep_weight: same shape: (sum_{p in C_k} ||R_p||) / ||R_j||; 0 in unused slots.
        c_max: max number of clusters with a representative over all slices (slot stride).
        num_reps: s, representatives per cluster.
        num_clusters: (r,) clusters with a representative (nonzero global norm) per slice.
        stats: counters and timings ("steps", "entries_visited", "t_setup", "t_refine", "t_reps", ...).
        assignment: optional (r, n) cluster id of every column in every slice (only when requested).
    """

    rep_col: mi.UInt32
    rep_weight: mi.Float
    c_max: int
    num_reps: int
    num_clusters: np.ndarray
    stats: dict = field(default_factory=dict)
    assignment: np.ndarray | None = None


# ------------------------------------------------------------------------------------------------
# small helpers


def _shape_rn(R) -> tuple[int, int]:
    if not isinstance(R, mi.TensorXf):
        raise LightsliceError(
            f"clustering: R must be an mi.TensorXf of shape (r, n, 3), got {type(R).__name__}")
    if len(R.shape) != 3 or R.shape[2] != 3:
        raise LightsliceError(f"clustering: R must have shape (r, n, 3), got {tuple(R.shape)}")
    r, n = int(R.shape[0]), int(R.shape[1])
    if r < 1 or n < 1:
        raise LightsliceError(f"clustering: R must have r >= 1 rows and n >= 1 columns, got {tuple(R.shape)}")
    if r * n * 3 >= 2**32:
        raise LightsliceError(
            f"clustering: R with {r} x {n} x 3 entries exceeds 32-bit indexing; use fewer rows")
    return r, n


def _u32(a) -> mi.UInt32:
    return mi.UInt32(np.ascontiguousarray(a, dtype=np.uint32))


def _f32(a) -> mi.Float:
    return mi.Float(np.ascontiguousarray(a, dtype=np.float32))


def _f64(a) -> mi.Float64:
    return mi.Float64(np.ascontiguousarray(a, dtype=np.float64))


def _luminance(R_arr: mi.Float, base: mi.UInt32, active: mi.Bool | bool = True) -> mi.Float:
    """Rec. 709 luminance of the RGB element of R stored at ``base`` (its red channel)."""
    y = mi.Float(0.0)
    for c in range(3):
        y = dr.fma(dr.gather(mi.Float, R_arr, base + c, active), float(REFINEMENT_WEIGHTS[c]), y)
    return y


def _np(x) -> np.ndarray:
    return np.asarray(x.numpy())


def _splitmix64(x: mi.UInt64) -> mi.UInt64:
    """splitmix64 finaliser: a counter-based hash, so random numbers are keyed, not sequential."""
    x = mi.UInt64(x) + mi.UInt64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> 30)) * mi.UInt64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> 27)) * mi.UInt64(0x94D049BB133111EB)
    return x ^ (x >> 31)


def _uniform64(key: mi.UInt64, seed: int) -> mi.Float64:
    """Uniform [0, 1) double from a 64-bit key and a seed."""
    seq = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, Stream.COUNT_SKETCH])
    s = int(seq.generate_state(1, np.uint64)[0])
    h = _splitmix64(mi.UInt64(key) ^ mi.UInt64(s))
    return mi.Float64(h >> 11) * (1.0 / 9007199254740992.0)


def _for_rows(nr: int, state: tuple, body):
    """Run ``state = body(k, *state)`` for local rows k = 0..nr-1 (unrolled when small, else a loop)."""
    if nr <= _UNROLL_ROWS:
        for k in range(nr):
            state = body(mi.UInt32(k), *state)
        return state

    def cond(k, *st):
        return k < nr

    def bd(k, *st):
        return (k + 1, *body(k, *st))

    out = dr.while_loop((mi.UInt32(0), *state), cond, bd)
    return tuple(out[1:])


#: Copy the compact columns back into permutation order once the split steps have visited this many
#: times the number of compact columns since the last copy (the copy costs about one such visit).
_REORDER_FRACTION = 2.0
#: Entries per lane of the chunked segment reductions.
_CHUNK = 32
def _chunk_plan(counts: np.ndarray, ch: int):
    """Cut consecutive groups of ``counts`` entries into chunks of <= ``ch``.

    Returns (group, start, length) per chunk; start is the global offset of the chunk's first entry.
    Empty groups have no chunk. O(#chunks) numpy bookkeeping.
    """
    counts = np.asarray(counts, np.int64)
    nch = (counts + ch - 1) // ch
    grp = np.repeat(np.arange(len(counts)), nch)
    first = np.concatenate([[0], np.cumsum(nch)[:-1]])
    k = np.arange(int(nch.sum())) - np.repeat(first, nch)
    off = np.concatenate([[0], np.cumsum(counts)[:-1]])
    start = off[grp] + k * ch
    return grp, start, np.minimum(ch, counts[grp] - k * ch)


def _segment_minmax(values: mi.Float, c_seg: np.ndarray, c_start: np.ndarray, c_len: np.ndarray, K: int):
    """Min and max of ``values`` over K contiguous segments, given their chunk plan.

    One lane per chunk scans it sequentially; chunk results are min/max-scattered into the K segments
    (exact, order-independent, and only one atomic per chunk, so no contention).
    """
    C = len(c_seg)
    clen, cst = _u32(c_len), _u32(c_start)

    def body(k, lo, hi):
        v = dr.gather(mi.Float, values, cst + k)
        return k + 1, dr.minimum(lo, v), dr.maximum(hi, v)

    _, lo, hi = dr.while_loop((dr.zeros(mi.UInt32, C), dr.full(mi.Float, np.inf, C),
                               dr.full(mi.Float, -np.inf, C)),
                              lambda k, lo, hi: k < clen, body)
    tmin = dr.full(mi.Float, np.inf, K)
    tmax = dr.full(mi.Float, -np.inf, K)
    sg = _u32(c_seg)
    dr.scatter_reduce(dr.ReduceOp.Min, tmin, lo, sg)
    dr.scatter_reduce(dr.ReduceOp.Max, tmax, hi, sg)
    dr.eval(tmin, tmax)
    return tmin, tmax


def _cost(W: np.ndarray, S: np.ndarray, nz: np.ndarray) -> np.ndarray:
    """cost(C) = W^2 - ||S||^2 (float64); 0 for clusters with < 2 splittable columns or cost ~ 0."""
    c = W * W - np.einsum("...d,...d->...", S, S)
    return np.where((nz >= 2) & (c > _REL_COST_EPS * W * W), c, 0.0)


def column_norms(R: mi.TensorXf) -> mi.Float:
    """||R_p|| for every column p (float64 accumulation over the 3r entries)."""
    return _column_norms_dot(R, None)[0]


def _column_norms_dot(R: mi.TensorXf, S: mi.Float | None):
    """(||R_p||, R_p . S) for every column; ``S`` is a 3r vector (or None). One loop over rows."""
    r, n = _shape_rn(R)
    Ra = R.array
    p = dr.arange(mi.UInt32, n)
    n2 = dr.zeros(mi.Float64, n)
    dot = dr.zeros(mi.Float64, n)

    def body(j, n2, dot):
        base = (j * n + p) * 3
        for c in range(3):
            v = mi.Float64(dr.gather(mi.Float, Ra, base + c))
            n2 = n2 + v * v
            if S is not None:
                dot = dot + v * mi.Float64(dr.gather(mi.Float, S, j * 3 + c))
        return n2, dot

    j = dr.zeros(mi.UInt32, n)
    j, n2, dot = dr.while_loop((j, n2, dot), lambda j, *_: j < r,
                               lambda j, n2, dot: (j + 1, *body(j, n2, dot)))
    w = mi.Float(dr.sqrt(n2))
    dr.eval(w, dot)
    return w, dot


def _row_sums(R: mi.TensorXf, chunk: int = 1024) -> mi.Float:
    """sum_p R_p as a 3r vector (index j*3 + c): each lane sums a chunk of one (row, channel) in
    float64, the chunks are added on the host in order. Deterministic, unlike atomic scatter-adds."""
    r, n = _shape_rn(R)
    nch = -(-n // chunk)
    lane = dr.arange(mi.UInt32, r * 3 * nch)
    jc = lane // nch
    k0 = (lane - jc * nch) * chunk
    k1 = dr.minimum(k0 + chunk, n)
    base = (jc // 3) * (n * 3) + jc % 3
    _, acc = dr.while_loop((k0, dr.zeros(mi.Float64, r * 3 * nch)), lambda k, a: k < k1,
                           lambda k, a: (k + 1, a + mi.Float64(dr.gather(mi.Float, R.array, base + k * 3))))
    return _f32(_np(acc).astype(np.float64).reshape(r * 3, nch).sum(1))


def _count_sketch(R: mi.TensorXf, w: mi.Float, proj_dim: int,
                  rng: np.random.Generator) -> tuple[mi.Float, int]:
    """Random projection of the normalised columns R̄_p to D dims, stored dim-major (D*n,).

    A balanced count sketch: the 3r coordinates are randomly permuted and cut into D groups, each
    coordinate enters its group's dim with a random sign. E ||P R̄_p||^2 = 1 and inner products are
    preserved in expectation, like a dense Gaussian projection, at O(r n) cost. When 3r <= proj_dim the
    columns are used unprojected.
    """
    r, n = _shape_rn(R)
    dims = 3 * r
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
    coord_dr, sign_dr = _u32(coord), _f32(sign)
    lane = dr.arange(mi.UInt32, D * n)
    d = lane // n
    p = lane - d * n
    acc = dr.zeros(mi.Float, D * n)
    Ra = R.array
    for k in range(g) if g <= _UNROLL_ROWS else ():
        z = dr.gather(mi.UInt32, coord_dr, d * g + k)
        s = dr.gather(mi.Float, sign_dr, d * g + k)
        acc += s * dr.gather(mi.Float, Ra, ((z // 3) * n + p) * 3 + z % 3, s != 0)
    if g > _UNROLL_ROWS:
        def body(k, acc):
            z = dr.gather(mi.UInt32, coord_dr, d * g + k)
            s = dr.gather(mi.Float, sign_dr, d * g + k)
            return k + 1, acc + s * dr.gather(mi.Float, Ra, ((z // 3) * n + p) * 3 + z % 3, s != 0)

        _, acc = dr.while_loop((dr.zeros(mi.UInt32, D * n), acc), lambda k, a: k < g, body)
    wp = dr.gather(mi.Float, w, p)
    P = dr.select(wp > 0, acc / wp, 0.0)
    dr.eval(P)
    return P, D


# ------------------------------------------------------------------------------------------------
# 1. Initial Light Clustering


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
    r, n = _shape_rn(R)
    if int(num_clusters) < 1:
        raise LightsliceError(f"initial_clusters: num_clusters must be >= 1, got {num_clusters!r}")
    if int(proj_dim) < 1:
        raise LightsliceError(f"initial_clusters: proj_dim must be >= 1, got {proj_dim!r}")
    rng = numpy_rng(seed, Stream.INITIAL_CLUSTERING)
    rowsum = _row_sums(R)  # sum_q R_q, a 3r vector
    w, dot = _column_norms_dot(R, rowsum)
    w_np = _np(w).astype(np.float64)
    stats = {"t_norms": time.perf_counter() - t0}
    nonzero = w_np > 0
    if not nonzero.any():
        out = (dr.zeros(mi.UInt32, n), 1)
        return (*out, stats) if return_stats else out
    alpha = dr.maximum(mi.Float64(w) * float(w_np.sum()) - dot, 0.0)
    if not float(dr.max(alpha)[0]) > 0:
        alpha = mi.Float64(w)
    cdf = dr.prefix_reduce(dr.ReduceOp.Add, mi.Float64(alpha), exclusive=False)
    total = float(_np(dr.gather(mi.Float64, cdf, mi.UInt32(n - 1)))[0])
    target = _f64(rng.random(int(num_clusters)) * total)
    drawn = dr.binary_search(0, n - 1, lambda i: dr.gather(mi.Float64, cdf, i) <= target)
    centres = np.unique(_np(mi.UInt32(drawn)))  # (a Python int when n == 1)
    centres = centres[nonzero[centres]]  # (a zero-width cdf step cannot be hit, but be safe)
    C = len(centres)

    t1 = time.perf_counter()
    P, D = _count_sketch(R, w, int(proj_dim), rng)
    stats["t_project"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    cen = _u32(centres)
    dd = dr.arange(mi.UInt32, D * C)
    pc = dr.gather(mi.Float, P, (dd // C) * n + dr.gather(mi.UInt32, cen, dd % C))  # dim-major (D, C)
    pc_np = _np(pc).reshape(D, C).astype(np.float64)
    cn2 = _f32((pc_np**2).sum(0))
    cw = _f32(w_np[centres])
    pc = _f32(pc_np.reshape(-1))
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
    dr.scatter_reduce(dr.ReduceOp.Add, counts, mi.UInt32(1), assign)
    counts_np = _np(counts)
    remap = np.cumsum(counts_np > 0) - 1
    assign = dr.gather(mi.UInt32, _u32(remap), assign)
    dr.eval(assign)
    count = int((counts_np > 0).sum())
    stats["t_assign"] = time.perf_counter() - t2
    stats["t_total"] = time.perf_counter() - t0
    stats["centres_drawn"] = C
    stats["centres"] = centres
    return (assign, count, stats) if return_stats else (assign, count)


# ------------------------------------------------------------------------------------------------
# 2-3. Per-slice refinement and representatives: shared batch machinery


@dataclass
class _Global:
    """Quantities of R and of the global clustering shared by all batches."""

    R: mi.TensorXf
    r: int
    n: int
    gnorm: mi.Float       # ||R_p||, column order
    order: mi.UInt32      # columns sorted by global cluster (stable): position q -> column p
    g_start: np.ndarray   # (cG+1,) range of every global cluster in q order
    cG: int
    gq: mi.UInt32         # global cluster of position q
    gnorm_q: mi.Float     # ||R_p|| in q order
    n_pos: int            # columns with ||R_p|| > 0
    rep_init: int         # global clusters with a nonzero weight
    gnorm_sum: float      # sum_p ||R_p|| (float64)
    n2q: mi.Float | None = None  # (r*n,) ||R_{j,p}||^2 per row j, columns in q order
    ch: int = 3           # coordinates per row of a local column: 3 (RGB) or 1 (luminance)


def _prepare_global(R: mi.TensorXf, assign: mi.UInt32, luminance: bool = False) -> _Global:
    r, n = _shape_rn(R)
    assign = mi.UInt32(assign)
    if dr.width(assign) != n:
        raise LightsliceError(f"clustering: assign has {dr.width(assign)} entries, R has n = {n} columns")
    a_np = _np(assign)
    cG = int(a_np.max()) + 1
    counts = np.bincount(a_np, minlength=cG)
    if (counts == 0).any():
        raise LightsliceError(
            "clustering: assign must use contiguous cluster ids 0..count-1 (some are empty)")
    gnorm = column_norms(R)
    order = dr.argsort(assign)  # stable: within a cluster, columns stay in index order
    g_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    gq = dr.gather(mi.UInt32, assign, order)
    gnorm_q = dr.gather(mi.Float, gnorm, order)
    dr.eval(order, gq, gnorm_q)
    gn = _np(gnorm)
    gw = np.bincount(a_np, weights=gn.astype(np.float64), minlength=cG)
    # per-row squared norms of every column, in q order: ||L_p^i||^2 is a sum of k+1 of them
    lane = dr.arange(mi.UInt32, r * n)
    j = lane // n
    base = (j * n + dr.gather(mi.UInt32, order, lane - j * n)) * 3
    n2q = mi.Float(0.0)
    if luminance:
        n2q = dr.square(_luminance(R.array, base))
    else:
        for ch in range(3):
            v = dr.gather(mi.Float, R.array, base + ch)
            n2q = dr.fma(v, v, n2q)
    dr.eval(n2q)
    return _Global(R, r, n, gnorm, order, g_start, cG, gq, gnorm_q, int((gn > 0).sum()), int((gw > 0).sum()),
                   float(gw.sum()), n2q, 1 if luminance else 3)


def _local_norms(gl: _Global, rows_b: np.ndarray) -> mi.Float:
    """||L_p^i|| for every (slice i of the batch, position q): the square root of the sum of the
    per-row squared norms of its k+1 rows (float64 accumulation, stored as float32)."""
    B, nr = rows_b.shape
    n = gl.n
    rows_dr = _u32(rows_b.reshape(-1))
    lane = dr.arange(mi.UInt32, B * n)
    i_l = lane // n
    q_l = lane - i_l * n

    def body(k, acc):
        row = dr.gather(mi.UInt32, rows_dr, i_l * nr + k)
        return (acc + mi.Float64(dr.gather(mi.Float, gl.n2q, row * n + q_l)),)

    (n2,) = _for_rows(nr, (dr.zeros(mi.Float64, B * n),), body)
    w = mi.Float(dr.sqrt(n2))
    dr.eval(w)
    return w


def _splittable(w_iq: mi.Float, B: int, n: int, min_share: float) -> mi.Bool:
    """Columns that enter the split machinery: ||L_p^i|| > 0 and, if ``min_share`` > 0, not among the
    smallest columns of the slice that together hold at most ``min_share`` of sum_p ||L_p^i||.

    The threshold is a power of two found from a per-slice histogram of float exponents with an
    upper-bound mass per bin, so the excluded columns hold <= ``min_share`` of the slice's local
    norm. Integer counts only: deterministic.
    """
    flag = w_iq > 0
    if min_share <= 0:
        dr.eval(flag)
        return flag
    i_l = dr.arange(mi.UInt32, B * n) // n
    ex = dr.reinterpret_array(mi.UInt32, w_iq) >> 23  # biased exponent: w < 2^(ex - 126)
    hist = dr.zeros(mi.UInt32, B * 256)
    # integer atomics: order-independent; "Direct" measured fastest for this histogram
    dr.scatter_reduce(dr.ReduceOp.Add, hist, mi.UInt32(1), i_l * 256 + ex, flag, mode=dr.ReduceMode.Direct)
    tot = _np(dr.block_sum(mi.Float64(w_iq), n, mode="evaluated")).astype(np.float64)  # no float atomics
    upper = _np(hist).astype(np.float64).reshape(B, 256) * np.exp2(np.arange(256) - 126.0)[None, :]
    e_cut = (np.cumsum(upper, axis=1) <= min_share * tot[:, None]).sum(1)  # exclude exponents < e_cut
    flag = flag & (ex >= dr.gather(mi.UInt32, _u32(e_cut), i_l))
    dr.eval(flag)
    return flag


def _plan_batches(gl: _Global, rows: np.ndarray, min_share: float, budget_bytes: int):
    """Greedy batches of consecutive slices whose refinement state fits ``budget_bytes``.

    A pre-pass computes the local norms ||L_p^i|| and the splittable columns E_i of every slice; a
    slice then costs ~32 bytes per column (full state, local norms and set-up temporaries) plus
    (8 ceil((dim+2)/2) + 12) bytes per splittable column (the compact state). The pre-pass keeps
    its norms and flags (5 bytes per entry of R's r x n, a fraction of R itself) so that no batch
    computes them again: returns ``(batches, pre)`` with ``pre(a, b)`` -> (norms, flags) of slices
    a..b-1.
    """
    nsl, nr = rows.shape
    n = gl.n
    npk = (gl.ch * nr + 2) // 2
    chunk = int(max(1, min(nsl, 400_000_000 // (12 * n))))
    E = np.zeros(nsl, np.int64)
    keep = nsl * n < 2**32
    w_all = dr.empty(mi.Float, nsl * n) if keep and chunk < nsl else None
    f_all = dr.empty(mi.Bool, nsl * n) if w_all is not None else None
    w = flag = None
    for a in range(0, nsl, chunk):
        b = min(nsl, a + chunk)
        w = _local_norms(gl, rows[a:b])
        flag = _splittable(w, b - a, n, min_share)
        E[a:b] = _np(dr.block_sum(mi.UInt32(flag), n)).astype(np.int64)
        if w_all is not None:
            dst = dr.arange(mi.UInt32, (b - a) * n) + a * n
            dr.scatter(w_all, w, dst)
            dr.scatter(f_all, flag, dst)
            dr.eval(w_all, f_all)
    if keep and w_all is None:  # one chunk: it holds every slice
        w_all, f_all = w, flag
    cost = 32 * n + E * (8 * npk + 12)
    out, a = [], 0
    while a < nsl:
        b, acc = a, 0
        while b < nsl and (b == a or acc + cost[b] <= budget_bytes):
            acc += cost[b]
            b += 1
        out.append((a, b))
        a = b

    def pre(a: int, b: int):
        if w_all is None:
            return None
        if a == 0 and b == nsl:
            return w_all, f_all
        src = dr.arange(mi.UInt32, (b - a) * n) + a * n
        wb, fb = dr.gather(mi.Float, w_all, src), dr.gather(mi.Bool, f_all, src)
        dr.eval(wb, fb)
        return wb, fb

    return out, pre


def _unpack(v: mi.UInt64):
    """The two float32 stored in a packed uint64 (low word first)."""
    return (dr.reinterpret_array(mi.Float, mi.UInt32(v & 0xFFFFFFFF)),
            dr.reinterpret_array(mi.Float, mi.UInt32(v >> 32)))


class _Packed:
    """Compact local columns: floats (L_0, ..., L_{dim-1}, ||L||, 0-pad) two per uint64 word (so one
    64-bit gather fetches two coordinates), word-major: one array per word for small dim, one flat
    array (index m*E + e) for large dim (MRCS: all rows), where the word index can be dynamic."""

    def __init__(self, dim: int, E: int):
        self.dim, self.E = dim, E
        self.npk = (dim + 2) // 2
        self.split = dim <= 3 * _UNROLL_ROWS
        self.words: list = []
        self.flat: mi.UInt64 | None = None
        self.E_op = dr.opaque(mi.UInt32, max(E, 1))

    def word(self, e: mi.UInt32, m) -> mi.UInt64:
        """Word m (Python int, or UInt32 array for the flat layout) of entries e."""
        if self.split:
            return dr.gather(mi.UInt64, self.words[m], e)
        return dr.gather(mi.UInt64, self.flat, m * self.E_op + e)

    def floats(self, e: mi.UInt32) -> list:
        """All 2*npk floats of entries e (small dim only)."""
        out = []
        for m in range(self.npk):
            out.extend(_unpack(self.word(e, m)))
        return out


def _range_sums(cP: _Packed, dim: int, idx: mi.UInt32 | None, starts: np.ndarray,
                lens: np.ndarray) -> np.ndarray:
    """(K, dim+1) float64 sums over K contiguous position ranges [starts, starts+lens) of the packed
    compact entries (see :meth:`_Batch._compact`), entry e = ``idx[pos]`` (or e = pos without idx):
    coordinates 0..dim-1 = sum L_p, coordinate dim = sum ||L_p||.

    Ranges are cut into chunks of <= _CHUNK; a lane sums one chunk sequentially in float64 (all dim+1
    sums in registers for small dim, else one lane per (chunk, coordinate)); chunks are then added per
    range in order. Deterministic, no atomics, bounded loop lengths.
    """
    starts = np.asarray(starts, np.int64)
    lens = np.asarray(lens, np.int64)
    K = len(starts)
    nd = dim + 1
    out = np.zeros((K, nd))
    c_rng, c_off, c_len = _chunk_plan(lens, _CHUNK)
    C = len(c_rng)
    if C == 0:
        return out
    c_start = starts[c_rng] + (c_off - np.concatenate([[0], np.cumsum(lens)[:-1]])[c_rng])
    cst, clen = _u32(c_start), _u32(c_len)

    def entry(pos):
        return pos if idx is None else dr.gather(mi.UInt32, idx, pos)

    if cP.split:
        def body(k, *acc):
            vals = cP.floats(entry(cst + k))
            return (k + 1, *[acc[d] + mi.Float64(vals[d]) for d in range(nd)])

        res = dr.while_loop((dr.zeros(mi.UInt32, C), *[dr.zeros(mi.Float64, C) for _ in range(nd)]),
                            lambda k, *a: k < clen, body)
        dr.eval(res[1:])
        csum = np.stack([_np(a) for a in res[1:]], axis=1).astype(np.float64)
    else:
        lane = dr.arange(mi.UInt32, C * nd)
        ci = lane // nd
        dd = lane - ci * nd
        lc = dr.gather(mi.UInt32, clen, ci)
        sc = dr.gather(mi.UInt32, cst, ci)
        word, hi = dd >> 1, (dd & 1) != 0

        def body1(k, acc):
            lo_v, hi_v = _unpack(cP.word(entry(sc + k), word))
            return k + 1, acc + mi.Float64(dr.select(hi, hi_v, lo_v))

        _, csum = dr.while_loop((dr.zeros(mi.UInt32, C * nd), dr.zeros(mi.Float64, C * nd)),
                                lambda k, a: k < lc, body1)
        csum = _np(csum).astype(np.float64).reshape(C, nd)
    first = np.concatenate([[True], c_rng[1:] != c_rng[:-1]])
    out[c_rng[first]] = np.add.reduceat(csum, np.nonzero(first)[0], axis=0)
    return out


def _best_cuts(cP: _Packed, dim: int, nbins: int, s_e: mi.UInt32, s_key: mi.UInt32, ss_start: np.ndarray,
               ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best cut of every split cluster from its sampled columns, on the device (small dim only).

    The samples are sorted by key = segment * nbins + bin (``s_e``: their compact entries, ``s_key``:
    their keys), so segment a owns [ss_start[a], ss_start[a] + ns[a]). One lane per segment sums W and
    S over its samples, then walks them again accumulating the left part and evaluates
    cost(left) + cost(right) at the end of every non-empty bin (float64, sequential: deterministic).
    Returns (bcut, ok): the bin of the first minimum over cuts with both sides non-empty (nbins if none).
    """
    A = len(ns)
    st, ln = _u32(ss_start), _u32(ns)
    end = st + ln
    nd = dim + 1

    def total(k, *acc):
        vals = cP.floats(dr.gather(mi.UInt32, s_e, k))
        return (k + 1, *[acc[d] + mi.Float64(vals[d]) for d in range(nd)])

    res = dr.while_loop((mi.UInt32(st), *[dr.zeros(mi.Float64, A) for _ in range(nd)]),
                        lambda k, *a: k < end, total)
    S_tot, W_tot = res[1:1 + dim], res[1 + dim]
    base = dr.arange(mi.UInt32, A) * nbins

    def walk(k, cnt, best, bcut, *acc):
        vals = cP.floats(dr.gather(mi.UInt32, s_e, k))
        acc = [acc[d] + mi.Float64(vals[d]) for d in range(nd)]
        cnt = cnt + 1
        key = dr.gather(mi.UInt32, s_key, k)
        has_next = k + 1 < end
        nxt = dr.gather(mi.UInt32, s_key, k + 1, has_next)
        boundary = ~has_next | (nxt != key)
        wl = acc[dim]
        wr = W_tot - wl
        sl2 = mi.Float64(0.0)
        sr2 = mi.Float64(0.0)
        for d in range(dim):
            sl2 = dr.fma(acc[d], acc[d], sl2)
            r_d = S_tot[d] - acc[d]
            sr2 = dr.fma(r_d, r_d, sr2)
        cost = dr.maximum(wl * wl - sl2, 0.0) + dr.maximum(wr * wr - sr2, 0.0)
        better = boundary & (cnt < ln) & (cost < best)
        return (k + 1, cnt, dr.select(better, cost, best), dr.select(better, key - base, bcut), *acc)

    res = dr.while_loop((mi.UInt32(st), dr.zeros(mi.UInt32, A), dr.full(mi.Float64, np.inf, A),
                         dr.full(mi.UInt32, nbins, A), *[dr.zeros(mi.Float64, A) for _ in range(nd)]),
                        lambda k, *a: k < end, walk)
    bcut = _np(res[3]).astype(np.int64)
    return bcut, bcut < nbins


class _Batch:
    """Lock-step refinement state of a batch of B slices (Per-Slice Cluster Refinement).

    Two layouts of the columns of every slice i:

    * the *full state* ``state_q[i*n:(i+1)*n]``: a permutation of the positions q (global-cluster
      order) in which every cluster is the range [fstart, fstart + len): first its ``nz`` splittable
      columns, then its tail of columns with (near-)zero L_p^i. Used for the representatives.
    * the *compact state*: the splittable (slice, q) of the batch with their local vectors, stored once
      and never moved (``cq``, ``cw`` = ||L_p^i||, ``cL`` = L_p^i entry-major, so one column's
      coordinates share two cache lines), and a permutation ``sp`` of them in which cluster k of
      slice i is the range [cstart, cstart + nz). Splits only permute ``sp``.

    The cluster table (cstart, fstart, nz, len, W, S, cost) lives in numpy, O(B x clusters x dim).
    """

    def __init__(self, gl: _Global, slices_b: np.ndarray, n_slices: int, rows_b: np.ndarray, budget: int,
                 seed: int, nbins: int, min_share: float, sample: int, stats: dict, pre=None,
                 local_share: float = 0.0):
        self.gl, self.slices_b, self.n_slices = gl, slices_b, n_slices
        self.local_share = float(local_share)
        self.budget, self.seed, self.nbins, self.stats = budget, int(seed), int(nbins), stats
        self.sample = int(sample)
        n = gl.n
        B, nr = rows_b.shape
        self.B, self.nr, self.dim, self.n = B, nr, gl.ch * nr, n
        t0 = time.perf_counter()
        if B * n >= 2**32:
            raise LightsliceError(
                f"refine_clusters: batch of {B} slices x {n} columns too large; lower batch_slices")
        self.rl_dr = _u32(rows_b.reshape(-1))  # global rows of each slice's local matrix
        w_iq, flag = pre if pre is not None else (None, None)
        if w_iq is None:
            w_iq = _local_norms(gl, rows_b)
            flag = _splittable(w_iq, B, n, float(min_share))
        nzc, nz_before = self._layout(flag)
        self._compact(w_iq, flag)
        # the representatives' draw needs ||L_p^i|| again when it mixes in the local norms
        self.w_iq = w_iq if self.local_share > 0 else None
        del w_iq, flag
        self.cstart0 = self.cbase[:, None] + nz_before  # compact start of (slice, global cluster)
        sums = _range_sums(self.cP, self.dim, None, self.cstart0.reshape(-1),
                           nzc.reshape(-1)).reshape(B, gl.cG, self.dim + 1)
        self._init_table(nzc, sums[:, :, self.dim], sums[:, :, :self.dim])
        stats["t_setup"] += time.perf_counter() - t0
        stats["splittable_entries"] = stats.get("splittable_entries", 0) + self.E

    # -- set-up ------------------------------------------------------------------------------
    def _layout(self, flag: mi.Bool):
        """Full state: per slice, positions in global-cluster order, splittable columns first in each
        cluster. Returns the splittable counts per (slice, g) and the counts before each g."""
        gl, B, n, cG = self.gl, self.B, self.n, self.gl.cG
        fl = mi.UInt32(flag)
        ex = dr.block_prefix_sum(fl, n)  # exclusive, restarts at every slice
        dr.eval(ex)
        gs, ge = gl.g_start[:-1], gl.g_start[1:]
        ib = np.repeat(np.arange(B), cG)
        nz_before = _np(dr.gather(mi.UInt32, ex, _u32(ib * n + np.tile(gs, B)))).astype(np.int64)
        nz_upto = _np(dr.gather(mi.UInt32, ex + fl, _u32(ib * n + np.tile(ge - 1, B)))).astype(np.int64)
        nzc = (nz_upto - nz_before).reshape(B, cG)
        lane = dr.arange(mi.UInt32, B * n)
        i_l = lane // n
        q_l = lane - i_l * n
        g_of_q = dr.gather(mi.UInt32, gl.gq, q_l)
        gs_q = dr.gather(mi.UInt32, _u32(gs), g_of_q)
        rank_nz = ex - dr.gather(mi.UInt32, ex, i_l * n + gs_q)
        nzc_q = dr.gather(mi.UInt32, _u32(nzc.reshape(-1)), i_l * cG + g_of_q)
        pos = i_l * n + gs_q + dr.select(flag, rank_nz, nzc_q + (q_l - gs_q - rank_nz))
        self.state_q = dr.empty(mi.UInt32, B * n)
        dr.scatter(self.state_q, q_l, pos)
        dr.eval(self.state_q)
        return nzc, nz_before.reshape(B, cG)

    def _compact(self, w_iq: mi.Float, flag: mi.Bool) -> None:
        """Compact state: the splittable (slice, q) in (slice, q) order, with their L vectors."""
        n, nr, dim = self.n, self.nr, self.dim
        idx = dr.compress(flag)
        E = dr.width(idx)
        if E * dim >= 2**32:
            raise LightsliceError(f"refine_clusters: {E} x {dim} local entries exceed 32-bit indexing; "
                                  "lower batch_slices")
        self.E = E
        cP = _Packed(dim, E)
        self.cP, self.npk = cP, cP.npk
        if E == 0:  # no splittable column in the whole batch
            self.cq, self.cw, self.sp = mi.UInt32(), mi.Float(), mi.UInt32()
            self.cbase = np.zeros(self.B, np.int64)
            return
        ci = idx // n
        self.cq = idx - ci * n
        self.cw = dr.gather(mi.Float, w_iq, idx)
        self.sp = dr.arange(mi.UInt32, E)
        R_arr = self.gl.R.array

        ch = self.gl.ch

        def coord(ce, pe, we, d):
            """Float d of the packed entry: L_d (d < dim), ||L|| (d == dim), 0 beyond."""
            dc = dr.minimum(d, dim - 1)
            row = dr.gather(mi.UInt32, self.rl_dr, ce * nr + dc // ch)
            if ch == 3:
                v = dr.gather(mi.Float, R_arr, (row * n + pe) * 3 + dc % 3, d < dim)
            else:
                v = _luminance(R_arr, (row * n + pe) * 3, d < dim)
            return dr.select(d == dim, we, dr.select(d < dim, v, 0.0))

        def pack(lo, hi):
            return (mi.UInt64(dr.reinterpret_array(mi.UInt32, lo))
                    | (mi.UInt64(dr.reinterpret_array(mi.UInt32, hi)) << 32))

        if cP.split:
            # one lane per entry computes all its words: the index gathers are shared
            pe = dr.gather(mi.UInt32, self.gl.order, self.cq)  # column index p
            for m in range(cP.npk):
                d0, d1 = mi.UInt32(2 * m), mi.UInt32(2 * m + 1)
                cP.words.append(pack(coord(ci, pe, self.cw, d0), coord(ci, pe, self.cw, d1)))
            dr.eval(cP.words)
        else:
            lane = dr.arange(mi.UInt32, E * cP.npk)
            m = lane // cP.E_op
            e = lane - m * cP.E_op
            ce = dr.gather(mi.UInt32, ci, e)
            pe = dr.gather(mi.UInt32, self.gl.order, dr.gather(mi.UInt32, self.cq, e))
            we = dr.gather(mi.Float, self.cw, e)
            cP.flat = pack(coord(ce, pe, we, 2 * m), coord(ce, pe, we, 2 * m + 1))
            dr.eval(cP.flat)
        dr.eval(self.cq, self.cw, self.sp)
        counts = _np(dr.block_sum(mi.UInt32(flag), n)).astype(np.int64)
        self.cbase = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)

    def _init_table(self, nzc: np.ndarray, W0: np.ndarray, S0: np.ndarray) -> None:
        gl, B, cG = self.gl, self.B, self.gl.cG
        # every split needs a cluster with >= 2 splittable columns: bound the steps (and the table)
        max_split = int(np.maximum(nzc - 1, 0).sum(1).max()) if nzc.size else 0
        self.steps_max = max(0, min(self.budget - gl.rep_init, max_split))
        cm = cG + self.steps_max
        self.cstart = np.zeros((B, cm), np.int64)
        self.fstart = np.zeros((B, cm), np.int64)
        self.nz = np.zeros((B, cm), np.int64)
        self.len = np.zeros((B, cm), np.int64)
        self.W = np.zeros((B, cm))
        self.S = np.zeros((B, cm, self.dim))
        self.cost = np.zeros((B, cm))
        self.cstart[:, :cG] = self.cstart0
        self.fstart[:, :cG] = gl.g_start[:-1]
        self.len[:, :cG] = np.diff(gl.g_start)
        self.nz[:, :cG] = nzc
        self.W[:, :cG] = W0
        self.S[:, :cG] = S0
        self.cost[:, :cG] = _cost(W0, S0, nzc)
        self.ncl = np.full(B, cG, np.int64)
        self.nrep = np.full(B, gl.rep_init, np.int64)
        self._since_reorder = 0

    # -- refinement ------------------------------------------------------------------------------
    def refine(self) -> None:
        """Split the worst cluster of every slice, in lock step, until budgets or costs run out."""
        t1 = time.perf_counter()
        rows = np.arange(self.B)
        step = 0
        while step < self.steps_max:
            kbest = np.argmax(self.cost, axis=1)
            act = np.nonzero((self.nrep < self.budget) & (self.cost[rows, kbest] > 0))[0]
            if len(act) == 0:
                break
            if self._since_reorder > _REORDER_FRACTION * self.E:
                self._reorder()
            self._split(step, act, kbest[act])
            step += 1
        self.stats["steps"] = max(self.stats["steps"], step)
        self.stats["t_refine"] += time.perf_counter() - t1

    def _split(self, step: int, act: np.ndarray, kk: np.ndarray) -> None:
        """One lock-step split of cluster kk[a] of slice act[a], for all a at once.

        Per column of a split cluster: one projection (dim + 2 gathers) and a stable partition; the
        cut is searched on at most ``sample`` columns per cluster (all of them for smaller clusters);
        the exact W and S of the two parts come from a sum over the smaller part only.
        """
        dim, nbins = self.dim, self.nbins
        A = len(act)
        st = self.stats
        s0 = self.cstart[act, kk]
        nz = self.nz[act, kk]
        T = int(nz.sum())
        # the split ranges, concatenated ("T-array"); segment a = slice act[a]
        seg_start = np.concatenate([[0], np.cumsum(nz)[:-1]])
        seg = segment_ids(seg_start, T)
        local = dr.arange(mi.UInt32, T) - dr.gather(mi.UInt32, _u32(seg_start), seg)
        posC = local + dr.gather(mi.UInt32, _u32(s0), seg)
        eT = dr.gather(mi.UInt32, self.sp, posC)
        wT = dr.gather(mi.Float, self.cw, eT)
        dr.eval(local, posC, eT, wT)

        # 1. draw two columns per cluster with probability proportional to ||L_p||  [sync 1]
        ab = dr.gather(mi.UInt32, eT, self._draw_two(step, act, seg_start, nz, wT))
        npk = self.npk
        words = [self.cP.word(ab, m) for m in range(npk)]
        dr.eval(words)
        v = np.stack([_np(wd).astype(np.uint64) for wd in words], axis=1)  # (2A, npk)
        L_ab = v.view(np.float32).astype(np.float64).reshape(A, 2, 2 * npk)
        L_ab = L_ab[:, :, :dim] / L_ab[:, :, dim:dim + 1]
        dirv = L_ab[:, 1] - L_ab[:, 0]
        bad = (dirv**2).sum(1) < 1e-12
        if bad.any():  # same column (or direction) drawn twice: use the line to the cluster's mean
            mean = self.S[act[bad], kk[bad]] / self.W[act[bad], kk[bad]][:, None]
            dirv[bad] = mean - L_ab[bad, 0]
        dnorm = np.sqrt((dirv**2).sum(1))

        # 2. project the normalised columns L̄_p on the line; bin of every column between the extreme
        #    projections of its cluster (halves of the range when all projections are equal)
        tproj, tmin, tmax = self._project(seg_start, nz, eT, wT, _f32(dirv.reshape(-1)))
        span = tmax - tmin
        ok_span = span > _f32(1e-7 * dnorm)
        inv = dr.select(ok_span, nbins / dr.select(ok_span, span, 1.0), 0.0)
        bin_lin = dr.minimum(mi.UInt32(dr.floor((tproj - dr.gather(mi.Float, tmin, seg))
                                                * dr.gather(mi.Float, inv, seg))), nbins - 1)
        bin_half = dr.select(local < dr.gather(mi.UInt32, _u32(nz // 2), seg), mi.UInt32(0), mi.UInt32(1))
        binT = dr.select(dr.gather(mi.Bool, ok_span, seg), bin_lin, bin_half)
        dr.eval(binT)

        # 3. W and S per (cluster, bin) on a systematic sample of <= `sample` columns per cluster
        #    (scaling a cluster's sample does not move its best cut, so no weights are needed)  [sync 2]
        ns = np.minimum(nz, self.sample)
        ss_start = np.concatenate([[0], np.cumsum(ns)[:-1]])
        NS = int(ns.sum())
        sseg = segment_ids(ss_start, NS)
        j = dr.arange(mi.UInt32, NS) - dr.gather(mi.UInt32, _u32(ss_start), sseg)
        ns_l = dr.gather(mi.UInt32, _u32(ns), sseg)
        nz_l = dr.gather(mi.UInt32, _u32(nz), sseg)
        # floor(j nz / ns) in float64 is exact here; no integer division by array values (x86 traps
        # on a zero divisor in the padding lanes of a SIMD packet)
        jj = mi.UInt32(dr.floor(mi.Float64(j) * mi.Float64(nz_l) / mi.Float64(ns_l)))
        s_tidx_dr = dr.gather(mi.UInt32, _u32(seg_start), sseg) + jj  # T index of each sampled column
        skey = dr.gather(mi.UInt32, binT, s_tidx_dr) + sseg * nbins
        sperm = dr.argsort(skey)
        s_e = dr.gather(mi.UInt32, eT, dr.gather(mi.UInt32, s_tidx_dr, sperm))  # sorted by (seg, bin)
        if self.cP.split:
            # one lane per cluster walks its sorted sample and finds the cut
            s_key = dr.gather(mi.UInt32, skey, sperm)
            dr.eval(s_key, s_e)
            # 4. best cut: minimise cost(left) + cost(right) over bin boundaries, both sides non-empty
            bcut, ok = _best_cuts(self.cP, dim, nbins, s_e, s_key, ss_start, ns)
        else:
            scnt = dr.zeros(mi.UInt32, A * nbins)
            dr.scatter_reduce(dr.ReduceOp.Add, scnt, mi.UInt32(1), skey)
            dr.eval(scnt, s_e)
            scnt_np = _np(scnt).astype(np.int64).reshape(A, nbins)
            slot_start = np.concatenate([[0], np.cumsum(scnt_np.reshape(-1))[:-1]])
            bsum = _range_sums(self.cP, dim, s_e, slot_start, scnt_np.reshape(-1)).reshape(A, nbins, dim + 1)

            # 4. best cut: minimise cost(left) + cost(right) over bin boundaries, both sides non-empty
            cum = np.cumsum(bsum, axis=1)
            ccnt = np.cumsum(scnt_np, axis=1)
            Wl, Sl = cum[:, :, dim], cum[:, :, :dim]
            Wr, Sr = Wl[:, -1:] - Wl, Sl[:, -1:, :] - Sl
            tot = np.maximum(Wl * Wl - (Sl * Sl).sum(-1), 0) + np.maximum(Wr * Wr - (Sr * Sr).sum(-1), 0)
            valid = (ccnt > 0) & (ccnt < ns[:, None])
            bcut = np.argmin(np.where(valid, tot, np.inf), axis=1)
            ok = valid[np.arange(A), bcut]
            bcut = np.where(ok, bcut, nbins)  # no valid cut: nothing goes left (cluster is then frozen)

        # 5. stable partition of every range: columns with bin <= cut first  [sync 3: left counts]
        left = binT <= dr.gather(mi.UInt32, _u32(bcut), seg)
        pre = dr.prefix_sum(mi.UInt32(left))
        dr.eval(pre)
        seg_end = seg_start + nz - 1
        last = _u32(seg_end)
        pl = _np(dr.gather(mi.UInt32, pre, last) + mi.UInt32(dr.gather(mi.Bool, left, last))).astype(np.int64)
        pb = _np(dr.gather(mi.UInt32, pre, _u32(seg_start))).astype(np.int64)
        nl = pl - pb
        rank = pre - dr.gather(mi.UInt32, _u32(pb), seg)
        newpos = dr.gather(mi.UInt32, _u32(s0), seg) + dr.select(
            left, rank, dr.gather(mi.UInt32, _u32(nl), seg) + local - rank)
        dr.scatter(self.sp, eT, newpos)
        dr.eval(self.sp)

        # 6. exact W, S of the smaller part (a prefix or a suffix of the range); the other part is
        #    the parent minus it  [sync 4]
        ok = ok & (nl > 0) & (nl < nz)
        small_left = nl <= nz - nl
        sm_start = np.where(small_left, s0, s0 + nl)
        sm_len = np.where(ok, np.where(small_left, nl, nz - nl), 0)
        sm = _range_sums(self.cP, dim, self.sp, sm_start, sm_len)
        pW, pS = self.W[act, kk], self.S[act, kk]
        wl = np.where(small_left, sm[:, dim], pW - sm[:, dim])
        sl = np.where(small_left[:, None], sm[:, :dim], pS - sm[:, :dim])
        wr, sr = pW - wl, pS - sl

        # 7. table: the left part becomes a new cluster, the right part keeps the id (and the tail of
        #    (near-)zero-L columns that follows it in the full state)
        self.cost[act[~ok], kk[~ok]] = 0.0  # unsplittable
        a, k, nl = act[ok], kk[ok], nl[ok]
        wl, sl, wr, sr = wl[ok], sl[ok], wr[ok], sr[ok]
        new = self.ncl[a]
        self.cstart[a, new] = self.cstart[a, k]
        self.fstart[a, new] = self.fstart[a, k]
        self.nz[a, new] = nl
        self.len[a, new] = nl
        self.W[a, new] = wl
        self.S[a, new] = sl
        self.cost[a, new] = _cost(wl, sl, nl)
        self.cstart[a, k] += nl
        self.fstart[a, k] += nl
        self.nz[a, k] -= nl
        self.len[a, k] -= nl
        self.W[a, k] = wr
        self.S[a, k] = sr
        self.cost[a, k] = _cost(wr, sr, self.nz[a, k])
        self.ncl[a] += 1
        self.nrep[a] += 1
        st["entries_visited"] += T
        self._since_reorder += T

    def _reorder(self) -> None:
        """Store the compact columns in their current permutation order (then ``sp`` = identity).

        Partitions scatter a cluster's columns over its former range; copying them back into position
        order (plain gathers into lane-indexed arrays, no scatters) makes the split kernels read every
        range sequentially again. Word by word, so the extra memory is one word array.
        """
        if self.E == 0:
            return
        sp, cP = self.sp, self.cP
        if cP.split:
            for m in range(cP.npk):
                cP.words[m] = dr.gather(mi.UInt64, cP.words[m], sp)
                dr.eval(cP.words[m])
        else:
            lane = dr.arange(mi.UInt32, self.E * cP.npk)
            m = lane // cP.E_op
            src = m * cP.E_op + dr.gather(mi.UInt32, sp, lane - m * cP.E_op)
            cP.flat = dr.gather(mi.UInt64, cP.flat, src)
            dr.eval(cP.flat)
        self.cq = dr.gather(mi.UInt32, self.cq, sp)
        self.cw = dr.gather(mi.Float, self.cw, sp)
        self.sp = dr.arange(mi.UInt32, self.E)
        dr.eval(self.cq, self.cw, self.sp)
        self._since_reorder = 0
        self.stats["reorders"] = self.stats.get("reorders", 0) + 1

    def _project(self, seg_start, nz, eT, wT, dir_dr):
        """t_p = L_p . dir / ||L_p|| for the T columns, and min/max of t per segment.

        Small local matrices: one lane per chunk of <= _CHUNK columns of a segment keeps the line
        direction in registers (dim + 2 gathers per column). Large ones (MRCS, all rows): one lane per
        column with a loop over the coordinates.
        """
        dim = self.dim
        A, T = len(nz), dr.width(eT)
        c_seg, c_off, c_len = _chunk_plan(nz, _CHUNK)
        cP = self.cP
        if not cP.split:
            seg = segment_ids(seg_start, T)

            def body(d, acc):
                lo, hi = _unpack(cP.word(eT, d >> 1))
                return d + 1, dr.fma(dr.select((d & 1) != 0, hi, lo),
                                     dr.gather(mi.Float, dir_dr, seg * dim + d), acc)

            _, acc = dr.while_loop((dr.zeros(mi.UInt32, T), dr.zeros(mi.Float, T)),
                                   lambda d, a: d < dim, body)
            tproj = acc / wT
            dr.eval(tproj)
            return (tproj, *_segment_minmax(tproj, c_seg, c_off, c_len, A))
        C = len(c_seg)
        cs = _u32(c_seg)
        coff, clen = _u32(c_off), _u32(c_len)
        dvec = [dr.gather(mi.Float, dir_dr, cs * dim + d) for d in range(dim)]
        tproj = dr.empty(mi.Float, T)

        def body(k, lo, hi):
            c = coff + k
            vals = cP.floats(dr.gather(mi.UInt32, eT, c))
            acc = mi.Float(0.0)
            for d in range(dim):
                acc = dr.fma(vals[d], dvec[d], acc)
            t = acc / vals[dim]
            dr.scatter(tproj, t, c)
            return k + 1, dr.minimum(lo, t), dr.maximum(hi, t)

        _, lo, hi = dr.while_loop(
            (dr.zeros(mi.UInt32, C), dr.full(mi.Float, np.inf, C), dr.full(mi.Float, -np.inf, C)),
            lambda k, lo, hi: k < clen, body)
        tmin = dr.full(mi.Float, np.inf, A)
        tmax = dr.full(mi.Float, -np.inf, A)
        dr.scatter_reduce(dr.ReduceOp.Min, tmin, lo, cs)
        dr.scatter_reduce(dr.ReduceOp.Max, tmax, hi, cs)
        dr.eval(tproj, tmin, tmax)
        return tproj, tmin, tmax

    def _draw_two(self, step: int, act: np.ndarray, seg_start: np.ndarray, nz: np.ndarray,
                  wT: mi.Float) -> mi.UInt32:
        """T-array indices of two columns per segment drawn with probability ||L_p|| (inverse cdf).

        The uniforms are keyed by (seed, step, slice), so a slice's draws do not depend on its batch.
        """
        cdf = dr.prefix_reduce(dr.ReduceOp.Add, mi.Float64(wT), exclusive=False)
        dr.eval(cdf)
        rng = numpy_rng(self.seed, Stream.REFINEMENT, step)
        uu = rng.random((self.n_slices, 2))[self.slices_b[act]]
        lo2 = _u32(np.repeat(seg_start, 2))
        nz2 = _u32(np.repeat(nz, 2))
        end = dr.gather(mi.Float64, cdf, lo2 + nz2 - 1)
        beg = dr.select(lo2 > 0, dr.gather(mi.Float64, cdf, lo2 - 1, lo2 > 0), 0.0)
        tgt = beg + _f64(uu.reshape(-1)) * (end - beg)
        dr.eval(tgt)
        k = dr.binary_search(
            0, self.n, lambda k: (k < nz2) & (dr.gather(mi.Float64, cdf, lo2 + k, k < nz2) <= tgt))
        return lo2 + dr.minimum(k, nz2 - 1)

    def _finalize_state(self) -> None:
        """Copy the final order of the splittable columns into the full state (ranges map affinely)."""
        if self.cq is None:
            return
        if self.E:
            gl, n, B, cG = self.gl, self.n, self.B, self.gl.cG
            counts = np.diff(np.concatenate([self.cbase, [self.E]]))
            nzs = np.nonzero(counts > 0)[0]  # slices with splittable columns (segments must be non-empty)
            ci = dr.gather(mi.UInt32, _u32(nzs), segment_ids(self.cbase[nzs], self.E))
            pos = dr.arange(mi.UInt32, self.E)
            q = dr.gather(mi.UInt32, self.cq, self.sp)
            g = dr.gather(mi.UInt32, gl.gq, q)
            # the offset of a position within its (slice, g) range is the same in both layouts
            off_tab = (np.arange(B)[:, None] * n + gl.g_start[None, :-1] - self.cstart0).reshape(-1)
            dr.scatter(self.state_q, q, pos + dr.gather(mi.UInt32, _u32(off_tab), ci * cG + g))
            dr.eval(self.state_q)
        self.cq = self.cw = self.cP = self.sp = None  # free the compact state

    # -- Per-Slice Reconstruction ----------------------------------------------------------------
    def representatives(self, num_reps: int, c_max: int, out_col: mi.UInt32, out_w: mi.Float) -> np.ndarray:
        """Draw ``num_reps`` representatives per cluster over all its members, with probability
        proportional to the global norm ||R_j|| (the paper), or, with ``local_share`` = a > 0, to the
        mixture (1 - a) ||R_j|| / sum_p ||R_p|| + a ||L_j^i|| / sum_p ||L_p^i|| of the global and the
        slice's local norm (the local norm follows the slice's own rows, e.g. a glossy highlight seen
        only there; the global part keeps every column with ||R_j|| > 0 drawable).

        Writes slot (slice*c_max + k)*s + t of ``out_col``/``out_w``; returns the clusters with a
        representative per slice.

        The norms are drawn from as integers, q_j = ceil(||R_j|| 2^61 / sum_p ||R_p||) (0 stays 0), whose
        prefix sums are exact: a float scan is not associative across its parallel blocks, so an
        all-zero cluster could get a weight of a few ulps (and a representative) and the cdf could
        step backwards. The weight sum_C q / q_j is exactly the inverse of the draw probability.
        """
        t2 = time.perf_counter()
        gl, B, n = self.gl, self.B, self.n
        self._finalize_state()
        # sum_j q_j <= 2^61 + n per slice: no uint64 overflow, and 2^61 / sum ||R|| units keep even a
        # column holding 1e-12 of the total norm within 1e-6 of its exact share
        a_loc = self.local_share
        scale = (1.0 - a_loc) * (2.0**61) / gl.gnorm_sum if gl.gnorm_sum > 0 else 0.0
        qn = mi.UInt64(dr.ceil(mi.Float64(dr.gather(mi.Float, gl.gnorm_q, self.state_q)) * scale))
        if a_loc > 0:
            # sum_j q_j <= 2^61 + 2n: the two parts hold (1 - a) and a of 2^61
            lsum = _np(dr.block_sum(mi.Float64(self.w_iq), n, mode="evaluated")).astype(np.float64)
            lscale = np.where(lsum > 0, a_loc * (2.0**61) / np.where(lsum > 0, lsum, 1.0), 0.0)
            i_l = dr.arange(mi.UInt32, B * n) // n
            wl = mi.Float64(dr.gather(mi.Float, self.w_iq, i_l * n + self.state_q))
            qn += mi.UInt64(dr.ceil(wl * dr.gather(mi.Float64, mi.Float64(lscale), i_l)))
            self.w_iq = None
        Pin = dr.block_prefix_sum(qn, n, exclusive=False)
        dr.eval(Pin)
        ncl_max = int(self.ncl.max())
        exists = np.arange(ncl_max)[None, :] < self.ncl[:, None]
        st = np.where(exists, self.fstart[:, :ncl_max], 0)
        ln = np.where(exists, self.len[:, :ncl_max], 0)
        base_pos = np.arange(B)[:, None] * n + st
        end_pos = base_pos + np.maximum(ln, 1) - 1
        P_end = _np(dr.gather(mi.UInt64, Pin, _u32(end_pos.reshape(-1)))).astype(np.uint64)
        P_end = P_end.reshape(B, ncl_max)
        P_beg = _np(dr.gather(mi.UInt64, Pin, _u32(np.maximum(base_pos - 1, 0).reshape(-1))))
        P_beg = P_beg.astype(np.uint64)
        P_beg = np.where(st > 0, P_beg.reshape(B, ncl_max), np.uint64(0))
        # sum_{p in C} q_p
        Wc = np.where(exists & (ln > 0), P_end - P_beg, np.uint64(0)).astype(np.uint64)
        has_rep = Wc > 0
        num_cl = has_rep.sum(1)
        if (num_cl > c_max).any():
            raise LightsliceError(
                f"refine_clusters: internal error, {num_cl.max()} clusters > c_max = {c_max}")
        slot_of = np.cumsum(has_rep, axis=1) - 1
        bi, ki = np.nonzero(has_rep)
        L = len(bi) * num_reps
        if L > 0:
            lane = dr.arange(mi.UInt32, L)
            cidx = lane // num_reps
            t = lane - cidx * num_reps
            gslice = self.slices_b[bi]
            key_np = (gslice.astype(np.uint64) << np.uint64(40)) | (ki.astype(np.uint64) << np.uint64(16))
            uu = _uniform64(dr.gather(mi.UInt64, mi.UInt64(key_np), cidx) | mi.UInt64(t), self.seed)
            beg = dr.gather(mi.UInt64, mi.UInt64(P_beg[bi, ki]), cidx)
            wcl = dr.gather(mi.UInt64, mi.UInt64(Wc[bi, ki]), cidx)
            start_l = dr.gather(mi.UInt32, _u32(base_pos[bi, ki]), cidx)
            len_l = dr.gather(mi.UInt32, _u32(ln[bi, ki]), cidx)
            off = dr.minimum(mi.UInt64(dr.floor(uu * mi.Float64(wcl))), wcl - 1)
            target = beg + off
            kf = dr.binary_search(
                0, n, lambda k: (k < len_l) & (dr.gather(mi.UInt64, Pin, start_l + k, k < len_l) <= target))
            kf = dr.minimum(kf, len_l - 1)
            j = start_l + kf
            prev = dr.select(kf > 0, dr.gather(mi.UInt64, Pin, j - 1, kf > 0), beg)
            width = dr.gather(mi.UInt64, Pin, j) - prev
            # weight = sum_C q / q_j: exactly the inverse of the probability with which j was drawn,
            # so the estimator is unbiased (q_j ~ ||R_j||, sum_C q ~ sum_{p in C} ||R_p||)
            wgt = dr.select(width > 0, mi.Float64(wcl) / mi.Float64(width), 0.0)
            col = dr.gather(mi.UInt32, gl.order, dr.gather(mi.UInt32, self.state_q, j))
            out_slot = (dr.gather(mi.UInt32, _u32(gslice * c_max + slot_of[bi, ki]), cidx) * num_reps + t)
            dr.scatter(out_col, col, out_slot)
            dr.scatter(out_w, mi.Float(wgt), out_slot)
            dr.eval(out_col, out_w)
        self.stats["t_reps"] += time.perf_counter() - t2
        return num_cl

    def assignment(self) -> np.ndarray:
        """(B, n) cluster id of every column in every slice (ids: global ones, then split-off ones)."""
        B, n = self.B, self.n
        self._finalize_state()
        ncl_max = int(self.ncl.max())
        ids = np.arange(ncl_max)
        exists = ids[None, :] < self.ncl[:, None]
        st = np.where(exists, self.fstart[:, :ncl_max], np.iinfo(np.int64).max)
        ln = np.where(exists, self.len[:, :ncl_max], 0)
        o = np.argsort(st, axis=1, kind="stable")  # clusters tile each slice's range when sorted by start
        pos_id = dr.repeat(_u32(np.take_along_axis(np.broadcast_to(ids, (B, ncl_max)), o, 1).reshape(-1)),
                           _u32(np.take_along_axis(ln, o, 1).reshape(-1)))
        lane = dr.arange(mi.UInt32, B * n)
        a_out = dr.zeros(mi.UInt32, B * n)
        dr.scatter(a_out, pos_id, (lane // n) * n + dr.gather(mi.UInt32, self.gl.order, self.state_q))
        return _np(a_out).reshape(B, n).copy()


def _new_stats() -> dict:
    return {"steps": 0, "entries_visited": 0, "t_setup": 0.0, "t_refine": 0.0, "t_reps": 0.0, "batches": 0}


def _check_common(num_reps: int, seed) -> int:
    if int(num_reps) < 1 or int(num_reps) >= 2**16:
        raise LightsliceError(f"clustering: num_reps must be in 1..65535, got {num_reps!r}")
    try:
        int(seed)
    except (TypeError, ValueError):
        raise LightsliceError(f"clustering: seed must be an integer, got {seed!r}") from None
    return int(num_reps)


def _shrink(col: mi.UInt32, wgt: mi.Float, r: int, c_alloc: int, c_max: int, s: int):
    """Re-stride the slot arrays from ``c_alloc`` to the ``c_max`` actually used."""
    if c_max == c_alloc:
        return col, wgt
    lane = dr.arange(mi.UInt32, r * c_max * s)
    i = lane // (c_max * s)
    rest = lane - i * (c_max * s)
    src = i * (c_alloc * s) + rest
    col, wgt = dr.gather(mi.UInt32, col, src), dr.gather(mi.Float, wgt, src)
    dr.eval(col, wgt)
    return col, wgt


def _use_luminance(luminance: bool | None, local_rows: int) -> bool:
    if luminance is None:
        return DEFAULT_LUMINANCE and local_rows >= LUMINANCE_MIN_ROWS
    return bool(luminance)


def _run(R, rows: np.ndarray, assign, budget: int, seed: int, num_reps: int, batch_slices, nbins: int,
         want_assign: bool, min_share: float = 0.0, sample: int = 0,
         local_share: float = 0.0, luminance: bool = False) -> PerSliceClusters:
    t0 = time.perf_counter()
    stats = _new_stats()
    gl = _prepare_global(R, assign, luminance)
    stats["t_prepare"] = time.perf_counter() - t0
    nsl = rows.shape[0]
    c_alloc = max(1, min(max(int(budget), gl.rep_init), gl.n_pos))
    out_col = dr.zeros(mi.UInt32, nsl * c_alloc * num_reps)
    out_w = dr.zeros(mi.Float, nsl * c_alloc * num_reps)
    sample = int(sample) if int(sample) > 0 else 2**31  # 0: search the cut on all columns
    if batch_slices is None:
        t1 = time.perf_counter()
        batches, pre = _plan_batches(gl, rows, min_share, DEFAULT_BATCH_BYTES)
        stats["t_plan"] = time.perf_counter() - t1
    else:
        if int(batch_slices) < 1:
            raise LightsliceError(f"refine_clusters: batch_slices must be >= 1, got {batch_slices!r}")
        bs = int(batch_slices)
        batches = [(a, min(nsl, a + bs)) for a in range(0, nsl, bs)]

        def pre(a: int, b: int):
            return None
    stats["t_setup"] += time.perf_counter() - t0
    num_cl = np.zeros(nsl, np.int64)
    assignment = np.zeros((nsl, gl.n), np.uint32) if want_assign else None
    for a, b in batches:
        batch = _Batch(gl, np.arange(a, b), nsl, rows[a:b], int(budget), seed, nbins, min_share, sample,
                       stats, pre(a, b), local_share)
        batch.refine()
        if want_assign:
            assignment[a:b] = batch.assignment()
        num_cl[a:b] = batch.representatives(num_reps, c_alloc, out_col, out_w)
        del batch
        stats["batches"] += 1
    c_max = max(1, int(num_cl.max()))
    out_col, out_w = _shrink(out_col, out_w, nsl, c_alloc, c_max, num_reps)
    stats["t_total"] = time.perf_counter() - t0
    stats["batch_slices"] = max(b - a for a, b in batches)
    stats["initial_clusters"] = gl.cG
    return PerSliceClusters(out_col, out_w, c_max, num_reps, num_cl, stats, assignment)


def refine_clusters(R: mi.TensorXf, neighbors: np.ndarray, assign: mi.UInt32, num_clusters_per_slice: int,
                    seed: int, batch_slices: int | None = None, num_reps: int = 1, nbins: int = DEFAULT_BINS,
                    min_local_share: float = DEFAULT_MIN_LOCAL_SHARE, cut_sample: int = DEFAULT_CUT_SAMPLE,
                    return_assignment: bool = False, local_share: float = 0.0,
                    luminance: bool | None = None) -> PerSliceClusters:
    """Per-Slice Cluster Refinement + Per-Slice Reconstruction representatives, all slices in lock step.

    Every slice i starts from the global clusters ``assign`` (C_k^{L_i} = C_k^R) and repeatedly splits
    its highest-cost cluster (cost from L_i = rows {i} U neighbors[i] of R) until it has
    ``num_clusters_per_slice`` clusters with a representative or its highest cost is 0. A split draws two
    columns with probability proportional to ||L_p||, projects the cluster's normalised columns on the
    line through them, and cuts at the bin boundary (``nbins`` bins between the extreme projections)
    minimising cost(left) + cost(right); all projections equal -> half/half split.

    Then each cluster gets ``num_reps`` representatives j drawn with probability proportional to the
    global norm ||R_j|| among all its columns, each with weight (sum_{p in C} ||R_p||) / ||R_j||
    (with ``local_share`` > 0: proportional to a mixture of the global and the local norm ||L_j^i||,
    weight the inverse of that probability; see :meth:`_Batch.representatives`).
    Clusters whose columns all have ||R_j|| = 0 get none. A budget below the number of initial
    clusters leaves the initial clusters unchanged (clusters are never merged).

    Two approximations, on by default, make the refinement several times cheaper; neither affects
    unbiasedness (any partition of the columns gives an unbiased estimator, and weights are exact):
    ``min_local_share`` leaves the locally faintest columns of a slice (together <= that share of
    sum_p ||L_p^i||) in their global cluster like zero-L columns, and ``cut_sample`` searches the cut
    of a cluster with more columns than that on a systematic sample of them (the two parts' W and S
    are still exact). Set both to 0 for the exact algorithm.

    Args:
        R: reduced matrix (r, n, 3).
        neighbors: (r, k) int array of neighbour slices
            (see :func:`lightslice_mi.lightslice.slicing.neighbors`).
        assign: (n,) global cluster ids 0..c-1 (from :func:`initial_clusters`).
        num_clusters_per_slice: budget of clusters with a representative per slice.
        seed: random seed (results do not depend on ``batch_slices``).
        batch_slices: slices refined together; default: as many as keep the state under
            ``DEFAULT_BATCH_BYTES`` (2 GB), planned from the slices' splittable column counts.
        num_reps: s, representatives per cluster (= gather points per pixel).
        nbins: bins of the cut search.
        min_local_share: share of the local norm left unsplit per slice (0: only exact zeros).
        cut_sample: columns on which the cut of a large cluster is searched (0: all columns).
        return_assignment: also return the (r, n) per-slice cluster ids (small problems only).
        local_share: share of the representatives' draw probability that follows the local norm
            ||L_j^i|| instead of the global ||R_j|| (0: the paper's global norm).
        luminance: cluster the luminance of L_i's columns (k+1 coordinates) rather than RGB (3(k+1));
            None: ``DEFAULT_LUMINANCE`` when L_i has >= ``LUMINANCE_MIN_ROWS`` rows.
    """
    r, n = _shape_rn(R)
    num_reps = _check_common(num_reps, seed)
    nb = np.asarray(neighbors)
    if nb.ndim != 2 or nb.shape[0] != r:
        raise LightsliceError(f"refine_clusters: neighbors must have shape (r={r}, k), got {nb.shape}")
    if nb.size and (nb.min() < 0 or nb.max() >= r):
        raise LightsliceError(f"refine_clusters: neighbors must hold slice indices in 0..{r - 1}")
    if int(num_clusters_per_slice) < 1:
        raise LightsliceError(
            f"refine_clusters: num_clusters_per_slice must be >= 1, got {num_clusters_per_slice!r}")
    if int(nbins) < 2:
        raise LightsliceError(f"refine_clusters: nbins must be >= 2, got {nbins!r}")
    rows = np.concatenate([np.arange(r)[:, None], nb.astype(np.int64)], axis=1)
    if not 0.0 <= float(min_local_share) < 1.0:
        raise LightsliceError(f"refine_clusters: min_local_share must be in [0, 1), got {min_local_share!r}")
    if not 0.0 <= float(local_share) < 1.0:
        raise LightsliceError(f"refine_clusters: local_share must be in [0, 1), got {local_share!r}")
    return _run(R, rows, assign, int(num_clusters_per_slice), seed, num_reps, batch_slices, int(nbins),
                return_assignment, float(min_local_share), int(cut_sample), float(local_share),
                _use_luminance(luminance, rows.shape[1]))


def select_representatives_global(R: mi.TensorXf, assign: mi.UInt32, num_reps: int, seed: int
                                  ) -> PerSliceClusters:
    """MRCS reconstruction: one cluster set for the whole image, ``num_reps`` representatives per cluster.

    Same sampling and weights as :func:`refine_clusters` (probability ||R_j||, weight
    sum_{p in C} ||R_p|| / ||R_j||), returned as a :class:`PerSliceClusters` with a single "slice"
    (r = 1): index ``k*s + t``.
    """
    r, n = _shape_rn(R)
    num_reps = _check_common(num_reps, seed)
    rows = np.zeros((1, 1), np.int64)  # local rows are irrelevant without refinement
    return _run(R, rows, assign, 0, seed, num_reps, 1, DEFAULT_BINS, False)


def _projected_matrix(R: mi.TensorXf, proj_dim: int, seed: int) -> mi.TensorXf:
    """(ceil(D/3), n, 3) tensor whose column p is ||R_p|| * (count-sketch projection of R̄_p to D dims):
    the reduced columns in D dimensions with exact norms, as MRCS clusters them."""
    r, n = _shape_rn(R)
    w = column_norms(R)
    rng = numpy_rng(seed, Stream.MRCS_SPLIT)
    P, D = _count_sketch(R, w, int(proj_dim), rng)
    rows = -(-D // 3)
    lane = dr.arange(mi.UInt32, rows * n * 3)
    j = lane // (3 * n)
    rem = lane - j * (3 * n)
    p = rem // 3
    d = j * 3 + (rem - p * 3)
    v = dr.gather(mi.Float, P, d * n + p, d < D) * dr.gather(mi.Float, w, p)
    out = mi.TensorXf(dr.select(d < D, v, 0.0), (rows, n, 3))
    dr.eval(out)
    return out


def split_clusters_global(R: mi.TensorXf, assign: mi.UInt32, target_count: int, seed: int,
                          nbins: int = DEFAULT_BINS, proj_dim: int | None = 48,
                          min_local_share: float = DEFAULT_MIN_LOCAL_SHARE,
                          cut_sample: int = DEFAULT_CUT_SAMPLE) -> tuple[mi.UInt32, int]:
    """MRCS top-down splitting: split the highest-cost cluster until ``target_count`` clusters with
    nonzero weight exist or every cost is 0.

    The per-slice kernels applied to a single "slice" whose local matrix is all of R. As in the MRCS
    authors' code the columns are first randomly projected to ``proj_dim`` dimensions (exact norms
    kept; ``None``: use all 3r coordinates, much slower for large r); ``min_local_share`` and
    ``cut_sample`` as in :func:`refine_clusters` (0 and 0 for the exact algorithm). Only the
    partition comes from the projection: draw representatives with
    :func:`select_representatives_global` on the original R.

    Returns:
        (assign, count): new cluster ids (n,) in 0..count-1 (ids of ``assign`` are kept, new clusters
        appended) and their number (a zero-norm cluster, if any, included).
    """
    r, n = _shape_rn(R)
    if int(target_count) < 1:
        raise LightsliceError(f"split_clusters_global: target_count must be >= 1, got {target_count!r}")
    if proj_dim is not None and int(proj_dim) < 1:
        raise LightsliceError(f"split_clusters_global: proj_dim must be >= 1 or None, got {proj_dim!r}")
    if proj_dim is not None and 3 * r > int(proj_dim):
        R = _projected_matrix(R, int(proj_dim), seed)
        r = R.shape[0]
    rows = np.arange(r, dtype=np.int64)[None, :]
    res = _run(R, rows, assign, int(target_count), seed, 1, 1, int(nbins), True, float(min_local_share),
               int(cut_sample))
    a = res.assignment[0]
    return mi.UInt32(a), int(a.max()) + 1
