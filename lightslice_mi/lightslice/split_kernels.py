"""Stage 4b, Per-Slice Cluster Refinement: the kernels of one split (cost, projection, cut search, sums).

A split projects a cluster's normalised columns on a line, bins them (``nbins`` bins between the
extreme projections), picks the cut minimising cost(left) + cost(right) from per-bin W and S
(cost(C) = W^2 - ||S||^2, eq. (1)), and the driver partitions the range (:mod:`.refinement`).

The cost of a step is bound by gathers: the local columns of a batch are copied once into a compact
array (:class:`Packed`: two float32 per uint64, so one 64-bit gather fetches two coordinates), and a
lane of the projection / sum kernels handles a chunk of <= ``CHUNK`` columns of one range, keeping the
line direction and the partial sums in registers (no atomics on contended addresses). Sums are
sequential float64 loops and min/max reductions are exact: nothing depends on thread timing.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.lightslice.arrays import CHUNK, UNROLL_ROWS, chunk_plan, f64, to_np, u32
from lightslice_mi.lightslice.slicing import segment_ids

#: Number of bins along the projection line when searching the best cut of a split.
DEFAULT_BINS = 32
#: A cluster whose cost is below this fraction of W^2 counts as cost 0 (float32 input precision).
REL_COST_EPS = 1e-6


def segment_minmax(values: mi.Float, c_seg: np.ndarray, c_start: np.ndarray, c_len: np.ndarray, K: int):
    """Min and max of ``values`` over K contiguous segments, given their chunk plan.

    One lane per chunk scans it sequentially; chunk results are min/max-scattered into the K segments
    (exact, order-independent, and only one atomic per chunk, so no contention).
    """
    C = len(c_seg)
    clen, cst = u32(c_len), u32(c_start)

    def body(k, lo, hi):
        v = dr.gather(mi.Float, values, cst + k)
        return k + 1, dr.minimum(lo, v), dr.maximum(hi, v)

    _, lo, hi = dr.while_loop((dr.zeros(mi.UInt32, C), dr.full(mi.Float, np.inf, C),
                               dr.full(mi.Float, -np.inf, C)),
                              lambda k, lo, hi: k < clen, body)
    tmin = dr.full(mi.Float, np.inf, K)
    tmax = dr.full(mi.Float, -np.inf, K)
    sg = u32(c_seg)
    dr.scatter_reduce(dr.ReduceOp.Min, tmin, lo, sg)
    dr.scatter_reduce(dr.ReduceOp.Max, tmax, hi, sg)
    dr.eval(tmin, tmax)
    return tmin, tmax


def cluster_cost(W: np.ndarray, S: np.ndarray, nz: np.ndarray) -> np.ndarray:
    """cost(C) = W^2 - ||S||^2 (float64); 0 for clusters with < 2 splittable columns or cost ~ 0."""
    c = W * W - np.einsum("...d,...d->...", S, S)
    return np.where((nz >= 2) & (c > REL_COST_EPS * W * W), c, 0.0)


def unpack(v: mi.UInt64):
    """The two float32 stored in a packed uint64 (low word first)."""
    return (dr.reinterpret_array(mi.Float, mi.UInt32(v & 0xFFFFFFFF)),
            dr.reinterpret_array(mi.Float, mi.UInt32(v >> 32)))


class Packed:
    """Compact local columns: floats (L_0, ..., L_{dim-1}, ||L||, 0-pad) two per uint64 word (so one
    64-bit gather fetches two coordinates), word-major: one array per word for small dim, one flat
    array (index m*E + e) for large dim (MRCS: all rows), where the word index can be dynamic."""

    def __init__(self, dim: int, E: int):
        self.dim, self.E = dim, E
        self.npk = (dim + 2) // 2
        self.split = dim <= 3 * UNROLL_ROWS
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
            out.extend(unpack(self.word(e, m)))
        return out


def range_sums(cP: Packed, dim: int, idx: mi.UInt32 | None, starts: np.ndarray,
                lens: np.ndarray) -> np.ndarray:
    """(K, dim+1) float64 sums over K contiguous position ranges [starts, starts+lens) of the packed
    compact entries (see :meth:`Batch._compact`), entry e = ``idx[pos]`` (or e = pos without idx):
    coordinates 0..dim-1 = sum L_p, coordinate dim = sum ||L_p||.

    Ranges are cut into chunks of <= CHUNK; a lane sums one chunk sequentially in float64 (all dim+1
    sums in registers for small dim, else one lane per (chunk, coordinate)); chunks are then added per
    range in order. Deterministic, no atomics, bounded loop lengths.
    """
    starts = np.asarray(starts, np.int64)
    lens = np.asarray(lens, np.int64)
    K = len(starts)
    nd = dim + 1
    out = np.zeros((K, nd))
    c_rng, c_off, c_len = chunk_plan(lens, CHUNK)
    C = len(c_rng)
    if C == 0:
        return out
    c_start = starts[c_rng] + (c_off - np.concatenate([[0], np.cumsum(lens)[:-1]])[c_rng])
    cst, clen = u32(c_start), u32(c_len)

    def entry(pos):
        return pos if idx is None else dr.gather(mi.UInt32, idx, pos)

    if cP.split:
        def body(k, *acc):
            vals = cP.floats(entry(cst + k))
            return (k + 1, *[acc[d] + mi.Float64(vals[d]) for d in range(nd)])

        res = dr.while_loop((dr.zeros(mi.UInt32, C), *[dr.zeros(mi.Float64, C) for _ in range(nd)]),
                            lambda k, *a: k < clen, body)
        dr.eval(res[1:])
        csum = np.stack([to_np(a) for a in res[1:]], axis=1).astype(np.float64)
    else:
        lane = dr.arange(mi.UInt32, C * nd)
        ci = lane // nd
        dd = lane - ci * nd
        lc = dr.gather(mi.UInt32, clen, ci)
        sc = dr.gather(mi.UInt32, cst, ci)
        word, hi = dd >> 1, (dd & 1) != 0

        def body1(k, acc):
            lo_v, hi_v = unpack(cP.word(entry(sc + k), word))
            return k + 1, acc + mi.Float64(dr.select(hi, hi_v, lo_v))

        _, csum = dr.while_loop((dr.zeros(mi.UInt32, C * nd), dr.zeros(mi.Float64, C * nd)),
                                lambda k, a: k < lc, body1)
        csum = to_np(csum).astype(np.float64).reshape(C, nd)
    first = np.concatenate([[True], c_rng[1:] != c_rng[:-1]])
    out[c_rng[first]] = np.add.reduceat(csum, np.nonzero(first)[0], axis=0)
    return out


def best_cuts(cP: Packed, dim: int, nbins: int, s_e: mi.UInt32, s_key: mi.UInt32, ss_start: np.ndarray,
               ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best cut of every split cluster from its sampled columns, on the device (small dim only).

    The samples are sorted by key = segment * nbins + bin (``s_e``: their compact entries, ``s_key``:
    their keys), so segment a owns [ss_start[a], ss_start[a] + ns[a]). One lane per segment sums W and
    S over its samples, then walks them again accumulating the left part and evaluates
    cost(left) + cost(right) at the end of every non-empty bin (float64, sequential: deterministic).
    Returns (bcut, ok): the bin of the first minimum over cuts with both sides non-empty (nbins if none).
    """
    A = len(ns)
    st, ln = u32(ss_start), u32(ns)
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
    bcut = to_np(res[3]).astype(np.int64)
    return bcut, bcut < nbins


def project(cP: Packed, dim: int, seg_start: np.ndarray, nz: np.ndarray, eT: mi.UInt32, wT: mi.Float,
            dir_dr: mi.Float) -> tuple[mi.Float, mi.Float, mi.Float]:
    """t_p = L_p . dir / ||L_p|| for the T columns, and min/max of t per segment.

    Small local matrices: one lane per chunk of <= CHUNK columns of a segment keeps the line
    direction in registers (dim + 2 gathers per column). Large ones (MRCS, all rows): one lane per
    column with a loop over the coordinates.
    """
    A, T = len(nz), dr.width(eT)
    c_seg, c_off, c_len = chunk_plan(nz, CHUNK)
    if not cP.split:
        seg = segment_ids(seg_start, T)

        def body(d, acc):
            lo, hi = unpack(cP.word(eT, d >> 1))
            return d + 1, dr.fma(dr.select((d & 1) != 0, hi, lo),
                                 dr.gather(mi.Float, dir_dr, seg * dim + d), acc)

        _, acc = dr.while_loop((dr.zeros(mi.UInt32, T), dr.zeros(mi.Float, T)),
                               lambda d, a: d < dim, body)
        tproj = acc / wT
        dr.eval(tproj)
        return (tproj, *segment_minmax(tproj, c_seg, c_off, c_len, A))
    C = len(c_seg)
    cs = u32(c_seg)
    coff, clen = u32(c_off), u32(c_len)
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


def draw_two(wT: mi.Float, seg_start: np.ndarray, nz: np.ndarray, uu: np.ndarray, n: int) -> mi.UInt32:
    """T-array indices of two columns per segment drawn with probability ||L_p|| (inverse cdf), from
    the uniforms ``uu`` (A, 2), keyed by the caller (seed, step, slice) so that a slice's draws do not
    depend on its batch."""
    cdf = dr.prefix_reduce(dr.ReduceOp.Add, mi.Float64(wT), exclusive=False)
    dr.eval(cdf)
    lo2 = u32(np.repeat(seg_start, 2))
    nz2 = u32(np.repeat(nz, 2))
    end = dr.gather(mi.Float64, cdf, lo2 + nz2 - 1)
    beg = dr.select(lo2 > 0, dr.gather(mi.Float64, cdf, lo2 - 1, lo2 > 0), 0.0)
    tgt = beg + f64(uu.reshape(-1)) * (end - beg)
    dr.eval(tgt)
    k = dr.binary_search(
        0, n, lambda k: (k < nz2) & (dr.gather(mi.Float64, cdf, lo2 + k, k < nz2) <= tgt))
    return lo2 + dr.minimum(k, nz2 - 1)
