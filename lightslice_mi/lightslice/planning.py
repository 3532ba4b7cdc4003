"""Stage 4a, Per-Slice Cluster Refinement: what every batch shares, and how slices are batched.

L_i is the local matrix of slice S_i: rows {i} U neighbours(i) of R, so a column L_p^i has 3(k+1)
entries (k+1 in luminance mode). :func:`prepare_global` sorts the columns by global cluster C_k^R
(the refinement's starting partition) and copies the coordinates of the rows the slices use in that
order, so that the batches need neither R nor anything else of it; ||L_p^i|| of any slice comes from
the k+1 rows' coordinates (:func:`local_norms`).

Columns with L_p^i = 0 carry no cost in slice i and cannot be split off usefully; ``min_local_share``
optionally treats the locally faintest columns (holding that share of sum ||L_p^i||) the same way
(:func:`splittable`). :func:`plan_batches` groups consecutive slices whose refinement state fits a
memory budget (``DEFAULT_BATCH_BYTES``), from their splittable column counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.errors import LightsliceError
from lightslice_mi.lightslice.arrays import (
    channels,
    check_reduced,
    count_into,
    for_rows,
    luminance_at,
    to_np,
    u32,
)
from lightslice_mi.lightslice.clustering import column_norms

#: Default of ``refine_clusters(min_local_share=...)``.
DEFAULT_MIN_LOCAL_SHARE = 1e-3
#: Default memory budget (bytes) for the per-batch refinement state.
DEFAULT_BATCH_BYTES = 1_000_000_000
#: Resident bytes per column of a slice in a batch (full state, local norms, set-up temporaries).
BATCH_BYTES_PER_COLUMN = 44
#: Bytes per (slice, column) of the pre-pass's norms and flags that :func:`plan_batches` keeps.
PREPASS_BYTES_PER_ENTRY = 5
#: The pre-pass keeps them for the batches up to this size; beyond, every batch computes its own again.
KEEP_PREPASS_BYTES = 2_000_000_000
#: Per-slice refinement clusters the luminance of L_i's columns (k+1 coordinates) instead of RGB (3(k+1))
#: when L_i has at least LUMINANCE_MIN_ROWS rows (with one row every luminance column is the same
#: direction, and nothing could be split).
DEFAULT_LUMINANCE = True
LUMINANCE_MIN_ROWS = 4


@dataclass
class GlobalColumns:
    """Quantities of R and of the global clustering shared by all batches.

    The local matrices read R only through ``coords``: the rows the slices use, columns in q order
    (global-cluster order), ``ch`` coordinates each, so that a batch needs neither R itself nor its
    rows no slice uses (R may be freed once this record exists).
    """

    r: int                # rows of ``coords`` (the rows the slices use)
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
    coords: mi.Float      # (r*n*ch,) L coordinates: index (j*n + q)*ch + c
    ch: int = 3           # coordinates per row of a local column: 3 (RGB) or 1 (luminance)


def prepare_global(R: mi.TensorXf, assign: mi.UInt32, luminance: bool = False,
                   used_rows: np.ndarray | None = None, gnorm: mi.Float | None = None) -> GlobalColumns:
    """The shared record for refining the columns of R from the clusters ``assign``.

    ``used_rows``: the rows of R that the local matrices use (default: all); the record's row j is
    R's row ``used_rows[j]``. An R of luminance (C = 1) has one coordinate per row whatever
    ``luminance`` says; an RGB R has three, or their luminance with ``luminance``. ``gnorm``: the
    column norms ||R_j|| when R holds only some rows of the whole reduced matrix.
    """
    r, n = check_reduced(R)
    C = channels(R)
    assign = mi.UInt32(assign)
    if dr.width(assign) != n:
        raise LightsliceError(f"clustering: assign has {dr.width(assign)} entries, R has n = {n} columns")
    a_np = to_np(assign)
    cG = int(a_np.max()) + 1
    counts = np.bincount(a_np, minlength=cG)
    if (counts == 0).any():
        raise LightsliceError(
            "clustering: assign must use contiguous cluster ids 0..count-1 (some are empty)")
    gnorm = column_norms(R) if gnorm is None else mi.Float(gnorm)
    order = dr.argsort(assign)  # stable: within a cluster, columns stay in index order
    g_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    gq = dr.gather(mi.UInt32, assign, order)
    gnorm_q = dr.gather(mi.Float, gnorm, order)
    dr.eval(order, gq, gnorm_q)
    gn = to_np(gnorm)
    gw = np.bincount(a_np, weights=gn.astype(np.float64), minlength=cG)
    used = np.arange(r) if used_rows is None else np.asarray(used_rows, np.int64)
    ch = 3 if C == 3 and not luminance else 1
    ru = len(used)
    lane = dr.arange(mi.UInt32, ru * n * ch)
    e = lane // ch
    j = e // n
    base = (dr.gather(mi.UInt32, u32(used), j) * n + dr.gather(mi.UInt32, order, e - j * n)) * C
    if C == 3 and ch == 1:
        coords = luminance_at(R.array, base)
    else:
        coords = dr.gather(mi.Float, R.array, base + (lane - e * ch))
    dr.eval(coords)
    return GlobalColumns(ru, n, gnorm, order, g_start, cG, gq, gnorm_q, int((gn > 0).sum()),
                         int((gw > 0).sum()), float(gw.sum()), coords, ch)


def local_norms(gl: GlobalColumns, rows_b: np.ndarray) -> mi.Float:
    """||L_p^i|| for every (slice i of the batch, position q): the square root of the sum of the
    squared coordinates of its k+1 rows (float64 accumulation, stored as float32)."""
    B, nr = rows_b.shape
    n, ch = gl.n, gl.ch
    rows_dr = u32(rows_b.reshape(-1))
    lane = dr.arange(mi.UInt32, B * n)
    i_l = lane // n
    q_l = lane - i_l * n

    def body(k, acc):
        base = (dr.gather(mi.UInt32, rows_dr, i_l * nr + k) * n + q_l) * ch
        for c in range(ch):
            v = mi.Float64(dr.gather(mi.Float, gl.coords, base + c))
            acc = dr.fma(v, v, acc)
        return (acc,)

    (n2,) = for_rows(nr, (dr.zeros(mi.Float64, B * n),), body)
    w = mi.Float(dr.sqrt(n2))
    dr.eval(w)
    return w


def splittable(w_iq: mi.Float, B: int, n: int, min_share: float) -> mi.Bool:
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
    count_into(hist, i_l * 256 + ex, flag)
    tot = to_np(dr.block_sum(mi.Float64(w_iq), n, mode="evaluated")).astype(np.float64)  # no float atomics
    upper = to_np(hist).astype(np.float64).reshape(B, 256) * np.exp2(np.arange(256) - 126.0)[None, :]
    e_cut = (np.cumsum(upper, axis=1) <= min_share * tot[:, None]).sum(1)  # exclude exponents < e_cut
    flag = flag & (ex >= dr.gather(mi.UInt32, u32(e_cut), i_l))
    dr.eval(flag)
    return flag


def plan_batches(gl: GlobalColumns, rows: np.ndarray, min_share: float, budget_bytes: int):
    """Greedy batches of consecutive slices whose refinement state fits ``budget_bytes``.

    A pre-pass computes the local norms ||L_p^i|| and the splittable columns E_i of every slice; a
    slice then costs ``BATCH_BYTES_PER_COLUMN`` per column (full state, local norms and set-up
    temporaries, as measured: docs/design.md) plus
    (8 ceil((dim+2)/2) + 12) bytes per splittable column (the compact state). The pre-pass keeps
    its norms and flags (``PREPASS_BYTES_PER_ENTRY`` per (slice, column), up to ``KEEP_PREPASS_BYTES``)
    so that no batch computes them again: returns ``(batches, pre)`` with ``pre(a, b)`` -> (norms,
    flags) of slices a..b-1, or None where they were not kept.
    """
    nsl, nr = rows.shape
    n = gl.n
    npk = (gl.ch * nr + 2) // 2
    chunk = int(max(1, min(nsl, 400_000_000 // (12 * n))))
    E = np.zeros(nsl, np.int64)
    keep = nsl * n < 2**32 and keeps_prepass(nsl, n)
    w_all = dr.empty(mi.Float, nsl * n) if keep and chunk < nsl else None
    f_all = dr.empty(mi.Bool, nsl * n) if w_all is not None else None
    w = flag = None
    for a in range(0, nsl, chunk):
        b = min(nsl, a + chunk)
        w = local_norms(gl, rows[a:b])
        flag = splittable(w, b - a, n, min_share)
        E[a:b] = to_np(dr.block_sum(mi.UInt32(flag), n)).astype(np.int64)
        if w_all is not None:
            dst = dr.arange(mi.UInt32, (b - a) * n) + a * n
            dr.scatter(w_all, w, dst)
            dr.scatter(f_all, flag, dst)
            dr.eval(w_all, f_all)
    if keep and w_all is None:  # one chunk: it holds every slice
        w_all, f_all = w, flag
    cost = BATCH_BYTES_PER_COLUMN * n + E * (8 * npk + 12)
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


def keeps_prepass(slices: int, n: int) -> bool:
    """Whether :func:`plan_batches` keeps the pre-pass's norms and flags of ``slices`` x ``n`` entries."""
    return PREPASS_BYTES_PER_ENTRY * slices * n <= KEEP_PREPASS_BYTES


def use_luminance(luminance: bool | None, local_rows: int) -> bool:
    if luminance is None:
        return DEFAULT_LUMINANCE and local_rows >= LUMINANCE_MIN_ROWS
    return bool(luminance)
