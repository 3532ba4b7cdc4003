"""Stage 4, Per-Slice Cluster Refinement (paper, Sec. 3): the lock-step driver.

Every slice i starts from the global clusters (C_k^{L_i} = C_k^R) and repeatedly splits its
highest-cost cluster, the cost coming from its local matrix L_i (:mod:`.planning`). One step splits
the worst cluster of *every* slice of a batch with ~25 kernels (:mod:`.split_kernels`) and 4 host
synchronisations; the Python loop runs (budget - initial clusters) times per batch, not per slice.

Per slice the splittable columns are a permutation in which every cluster is a contiguous range; a
split stably partitions the range (prefix sums) so that the left part becomes a prefix. The exact W
and S of the two parts come from one sum over the *smaller* part (the other is parent minus it), which
matters because the cost-optimal cut often peels a few columns off a large cluster.

Each cluster range is stored as [splittable columns | columns with L_p = 0]; only the first part enters
the split kernels. When a cluster is split, its zero-L tail stays with the part that keeps the
cluster's id (the right, higher-projection part, adjacent to the tail in memory). Every column thus
stays in exactly one cluster of every slice, which is what the unbiased estimator needs
(:mod:`.representatives`).

Determinism: sorts and partitions are stable, and random numbers are keyed by (seed, slice, step), so
results do not depend on batching.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.rng import Stream, numpy_rng
from lightslice_mi.errors import LightsliceError
from lightslice_mi.lightslice.arrays import check_reduced, count_into, f32, to_np, u32
from lightslice_mi.lightslice.planning import (
    DEFAULT_BATCH_BYTES,
    DEFAULT_MIN_LOCAL_SHARE,
    GlobalColumns,
    local_norms,
    plan_batches,
    prepare_global,
    splittable,
    use_luminance,
)
from lightslice_mi.lightslice.representatives import DefensiveDraws, draw_representatives, shrink_slots
from lightslice_mi.lightslice.slicing import segment_ids
from lightslice_mi.lightslice.split_kernels import (
    DEFAULT_BINS,
    Packed,
    best_cuts,
    cluster_cost,
    draw_two,
    project,
    range_sums,
)

#: Default of ``refine_clusters(cut_sample=...)``.
DEFAULT_CUT_SAMPLE = 64
#: Copy the compact columns back into permutation order once the split steps have visited this many
#: times the number of compact columns since the last copy (the copy costs about one such visit).
_REORDER_FRACTION = 2.0


@dataclass(frozen=True)
class _Ranges:
    """The clusters split in one lock-step step, their splittable columns concatenated (T-array)."""

    s0: np.ndarray         # (A,) compact start of each split cluster
    nz: np.ndarray         # (A,) its splittable columns
    T: int                 # sum of nz
    seg_start: np.ndarray  # (A,) start of segment a in the T-array
    seg: mi.UInt32         # (T,) segment of every T entry
    local: mi.UInt32       # (T,) position within its segment
    eT: mi.UInt32          # (T,) compact entry
    wT: mi.Float           # (T,) ||L_p^i||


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


class Batch:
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

    def __init__(self, gl: GlobalColumns, slices_b: np.ndarray, n_slices: int, rows_b: np.ndarray,
                 budget: int, seed: int, nbins: int, min_share: float, sample: int, stats: dict, pre=None,
                 local_share: float = 0.0, ids_b: np.ndarray | None = None):
        # slices_b: the batch's output positions; ids_b: their ids among all n_slices slices, which key
        # the random numbers (a subset of the slices is refined as in the whole)
        self.gl, self.slices_b, self.n_slices = gl, slices_b, n_slices
        self.ids_b = slices_b if ids_b is None else ids_b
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
        self.rl_dr = u32(rows_b.reshape(-1))  # global rows of each slice's local matrix
        w_iq, flag = pre if pre is not None else (None, None)
        if w_iq is None:
            w_iq = local_norms(gl, rows_b)
            flag = splittable(w_iq, B, n, float(min_share))
        nzc, nz_before = self._layout(flag)
        self._compact(w_iq, flag)
        # the representatives' draw needs ||L_p^i|| again when it mixes in the local norms
        self.w_iq = w_iq if self.local_share > 0 else None
        del w_iq, flag
        self.cstart0 = self.cbase[:, None] + nz_before  # compact start of (slice, global cluster)
        sums = range_sums(self.cP, self.dim, None, self.cstart0.reshape(-1),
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
        nz_before = to_np(dr.gather(mi.UInt32, ex, u32(ib * n + np.tile(gs, B)))).astype(np.int64)
        nz_upto = to_np(dr.gather(mi.UInt32, ex + fl, u32(ib * n + np.tile(ge - 1, B)))).astype(np.int64)
        nzc = (nz_upto - nz_before).reshape(B, cG)
        lane = dr.arange(mi.UInt32, B * n)
        i_l = lane // n
        q_l = lane - i_l * n
        g_of_q = dr.gather(mi.UInt32, gl.gq, q_l)
        gs_q = dr.gather(mi.UInt32, u32(gs), g_of_q)
        rank_nz = ex - dr.gather(mi.UInt32, ex, i_l * n + gs_q)
        nzc_q = dr.gather(mi.UInt32, u32(nzc.reshape(-1)), i_l * cG + g_of_q)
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
        cP = Packed(dim, E)
        self.cP, self.npk = cP, cP.npk
        if E == 0:  # no splittable column in the whole batch
            self.cq, self.cw, self.sp = mi.UInt32(), mi.Float(), mi.UInt32()
            self.cbase = np.zeros(self.B, np.int64)
            return
        ci = idx // n
        self.cq = idx - ci * n
        self.cw = dr.gather(mi.Float, w_iq, idx)
        self.sp = dr.arange(mi.UInt32, E)
        X, ch = self.gl.coords, self.gl.ch

        def coord(ce, qe, we, d):
            """Float d of the packed entry: L_d (d < dim), ||L|| (d == dim), 0 beyond."""
            dc = dr.minimum(d, dim - 1)
            row = dr.gather(mi.UInt32, self.rl_dr, ce * nr + dc // ch)
            v = dr.gather(mi.Float, X, (row * n + qe) * ch + dc % ch, d < dim)
            return dr.select(d == dim, we, dr.select(d < dim, v, 0.0))

        def pack(lo, hi):
            return (mi.UInt64(dr.reinterpret_array(mi.UInt32, lo))
                    | (mi.UInt64(dr.reinterpret_array(mi.UInt32, hi)) << 32))

        if cP.split:
            # one lane per entry computes all its words: the index gathers are shared
            for m in range(cP.npk):
                d0, d1 = mi.UInt32(2 * m), mi.UInt32(2 * m + 1)
                cP.words.append(pack(coord(ci, self.cq, self.cw, d0), coord(ci, self.cq, self.cw, d1)))
            dr.eval(cP.words)
        else:
            lane = dr.arange(mi.UInt32, E * cP.npk)
            m = lane // cP.E_op
            e = lane - m * cP.E_op
            ce = dr.gather(mi.UInt32, ci, e)
            qe = dr.gather(mi.UInt32, self.cq, e)
            we = dr.gather(mi.Float, self.cw, e)
            cP.flat = pack(coord(ce, qe, we, 2 * m), coord(ce, qe, we, 2 * m + 1))
            dr.eval(cP.flat)
        dr.eval(self.cq, self.cw, self.sp)
        counts = to_np(dr.block_sum(mi.UInt32(flag), n)).astype(np.int64)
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
        self.cost[:, :cG] = cluster_cost(W0, S0, nzc)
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
        rg = self._ranges(act, kk)
        dirv, dnorm = self._line(step, act, kk, rg)
        binT = self._bins(rg, dirv, dnorm)
        bcut, ok = self._best_cut(rg, binT)
        nl = self._partition(rg, binT, bcut)
        self._update_table(act, kk, rg, nl, ok & (nl > 0) & (nl < rg.nz))
        self.stats["entries_visited"] += rg.T
        self._since_reorder += rg.T

    def _ranges(self, act: np.ndarray, kk: np.ndarray) -> _Ranges:
        """The split clusters' splittable columns, concatenated (the "T-array"; segment a = slice act[a])."""
        s0 = self.cstart[act, kk]
        nz = self.nz[act, kk]
        T = int(nz.sum())
        seg_start = np.concatenate([[0], np.cumsum(nz)[:-1]])
        seg = segment_ids(seg_start, T)
        local = dr.arange(mi.UInt32, T) - dr.gather(mi.UInt32, u32(seg_start), seg)
        eT = dr.gather(mi.UInt32, self.sp, local + dr.gather(mi.UInt32, u32(s0), seg))
        wT = dr.gather(mi.Float, self.cw, eT)
        dr.eval(local, eT, wT)
        return _Ranges(s0, nz, T, seg_start, seg, local, eT, wT)

    def _line(self, step: int, act: np.ndarray, kk: np.ndarray, rg: _Ranges) -> tuple[np.ndarray, np.ndarray]:
        """Phase 1: the split line of every cluster, through two columns drawn with probability
        proportional to ||L_p|| (to the cluster's mean when both have one direction)  [sync 1]."""
        dim, A = self.dim, len(act)
        uu = numpy_rng(self.seed, Stream.REFINEMENT, step).random((self.n_slices, 2))[self.ids_b[act]]
        ab = dr.gather(mi.UInt32, rg.eT, draw_two(rg.wT, rg.seg_start, rg.nz, uu, self.n))
        words = [self.cP.word(ab, m) for m in range(self.npk)]
        dr.eval(words)
        v = np.stack([to_np(wd).astype(np.uint64) for wd in words], axis=1)  # (2A, npk)
        L_ab = v.view(np.float32).astype(np.float64).reshape(A, 2, 2 * self.npk)
        L_ab = L_ab[:, :, :dim] / L_ab[:, :, dim:dim + 1]
        dirv = L_ab[:, 1] - L_ab[:, 0]
        bad = (dirv**2).sum(1) < 1e-12
        if bad.any():  # same column (or direction) drawn twice: use the line to the cluster's mean
            mean = self.S[act[bad], kk[bad]] / self.W[act[bad], kk[bad]][:, None]
            dirv[bad] = mean - L_ab[bad, 0]
        return dirv, np.sqrt((dirv**2).sum(1))

    def _bins(self, rg: _Ranges, dirv: np.ndarray, dnorm: np.ndarray) -> mi.UInt32:
        """Phase 2: project the normalised columns L̄_p on the line; bin of every column between the
        extreme projections of its cluster (halves of the range when all projections are equal)."""
        nbins, seg = self.nbins, rg.seg
        tproj, tmin, tmax = project(self.cP, self.dim, rg.seg_start, rg.nz, rg.eT, rg.wT,
                                    f32(dirv.reshape(-1)))
        span = tmax - tmin
        ok_span = span > f32(1e-7 * dnorm)
        inv = dr.select(ok_span, nbins / dr.select(ok_span, span, 1.0), 0.0)
        bin_lin = dr.minimum(mi.UInt32(dr.floor((tproj - dr.gather(mi.Float, tmin, seg))
                                                * dr.gather(mi.Float, inv, seg))), nbins - 1)
        first_half = rg.local < dr.gather(mi.UInt32, u32(rg.nz // 2), seg)
        bin_half = dr.select(first_half, mi.UInt32(0), mi.UInt32(1))
        binT = dr.select(dr.gather(mi.Bool, ok_span, seg), bin_lin, bin_half)
        dr.eval(binT)
        return binT

    def _best_cut(self, rg: _Ranges, binT: mi.UInt32) -> tuple[np.ndarray, np.ndarray]:
        """Phases 3-4: W and S per (cluster, bin) on a systematic sample of <= ``sample`` columns per
        cluster (scaling a cluster's sample does not move its best cut, so no weights are needed), then
        the bin boundary minimising cost(left) + cost(right), both sides non-empty  [sync 2].
        Returns (bcut, ok); bcut = nbins where no cut is valid (nothing goes left)."""
        dim, nbins, A = self.dim, self.nbins, len(rg.nz)
        ns = np.minimum(rg.nz, self.sample)
        ss_start = np.concatenate([[0], np.cumsum(ns)[:-1]])
        NS = int(ns.sum())
        sseg = segment_ids(ss_start, NS)
        j = dr.arange(mi.UInt32, NS) - dr.gather(mi.UInt32, u32(ss_start), sseg)
        ns_l = dr.gather(mi.UInt32, u32(ns), sseg)
        nz_l = dr.gather(mi.UInt32, u32(rg.nz), sseg)
        # floor(j nz / ns) in float64 is exact here; no integer division by array values (x86 traps
        # on a zero divisor in the padding lanes of a SIMD packet)
        jj = mi.UInt32(dr.floor(mi.Float64(j) * mi.Float64(nz_l) / mi.Float64(ns_l)))
        s_tidx_dr = dr.gather(mi.UInt32, u32(rg.seg_start), sseg) + jj  # T index of each sampled column
        skey = dr.gather(mi.UInt32, binT, s_tidx_dr) + sseg * nbins
        sperm = dr.argsort(skey)
        s_e = dr.gather(mi.UInt32, rg.eT, dr.gather(mi.UInt32, s_tidx_dr, sperm))  # sorted by (seg, bin)
        if self.cP.split:
            # one lane per cluster walks its sorted sample and finds the cut
            s_key = dr.gather(mi.UInt32, skey, sperm)
            dr.eval(s_key, s_e)
            return best_cuts(self.cP, dim, nbins, s_e, s_key, ss_start, ns)
        scnt = dr.zeros(mi.UInt32, A * nbins)
        count_into(scnt, skey)
        dr.eval(scnt, s_e)
        scnt_np = to_np(scnt).astype(np.int64).reshape(A, nbins)
        slot_start = np.concatenate([[0], np.cumsum(scnt_np.reshape(-1))[:-1]])
        bsum = range_sums(self.cP, dim, s_e, slot_start, scnt_np.reshape(-1)).reshape(A, nbins, dim + 1)
        cum = np.cumsum(bsum, axis=1)
        ccnt = np.cumsum(scnt_np, axis=1)
        Wl, Sl = cum[:, :, dim], cum[:, :, :dim]
        Wr, Sr = Wl[:, -1:] - Wl, Sl[:, -1:, :] - Sl
        tot = np.maximum(Wl * Wl - (Sl * Sl).sum(-1), 0) + np.maximum(Wr * Wr - (Sr * Sr).sum(-1), 0)
        valid = (ccnt > 0) & (ccnt < ns[:, None])
        bcut = np.argmin(np.where(valid, tot, np.inf), axis=1)
        ok = valid[np.arange(A), bcut]
        return np.where(ok, bcut, nbins), ok

    def _partition(self, rg: _Ranges, binT: mi.UInt32, bcut: np.ndarray) -> np.ndarray:
        """Phase 5: stable partition of every range, columns with bin <= cut first; returns the left
        counts  [sync 3]."""
        seg = rg.seg
        left = binT <= dr.gather(mi.UInt32, u32(bcut), seg)
        pre = dr.prefix_sum(mi.UInt32(left))
        dr.eval(pre)
        last = u32(rg.seg_start + rg.nz - 1)
        pl = to_np(dr.gather(mi.UInt32, pre, last) + mi.UInt32(dr.gather(mi.Bool, left, last)))
        pl = pl.astype(np.int64)
        pb = to_np(dr.gather(mi.UInt32, pre, u32(rg.seg_start))).astype(np.int64)
        nl = pl - pb
        rank = pre - dr.gather(mi.UInt32, u32(pb), seg)
        newpos = dr.gather(mi.UInt32, u32(rg.s0), seg) + dr.select(
            left, rank, dr.gather(mi.UInt32, u32(nl), seg) + rg.local - rank)
        dr.scatter(self.sp, rg.eT, newpos)
        dr.eval(self.sp)
        return nl

    def _update_table(self, act: np.ndarray, kk: np.ndarray, rg: _Ranges, nl: np.ndarray,
                      ok: np.ndarray) -> None:
        """Phases 6-7: exact W, S of the smaller part (a prefix or a suffix of the range; the other part
        is the parent minus it)  [sync 4]; the left part becomes a new cluster, the right part keeps
        the id (and the tail of (near-)zero-L columns that follows it in the full state)."""
        dim, s0, nz = self.dim, rg.s0, rg.nz
        small_left = nl <= nz - nl
        sm_start = np.where(small_left, s0, s0 + nl)
        sm_len = np.where(ok, np.where(small_left, nl, nz - nl), 0)
        sm = range_sums(self.cP, dim, self.sp, sm_start, sm_len)
        pW, pS = self.W[act, kk], self.S[act, kk]
        wl = np.where(small_left, sm[:, dim], pW - sm[:, dim])
        sl = np.where(small_left[:, None], sm[:, :dim], pS - sm[:, :dim])
        wr, sr = pW - wl, pS - sl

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
        self.cost[a, new] = cluster_cost(wl, sl, nl)
        self.cstart[a, k] += nl
        self.fstart[a, k] += nl
        self.nz[a, k] -= nl
        self.len[a, k] -= nl
        self.W[a, k] = wr
        self.S[a, k] = sr
        self.cost[a, k] = cluster_cost(wr, sr, self.nz[a, k])
        self.ncl[a] += 1
        self.nrep[a] += 1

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

    def finalize_state(self) -> None:
        """Copy the final order of the splittable columns into the full state (ranges map affinely)."""
        if self.cq is None:
            return
        if self.E:
            gl, n, B, cG = self.gl, self.n, self.B, self.gl.cG
            counts = np.diff(np.concatenate([self.cbase, [self.E]]))
            nzs = np.nonzero(counts > 0)[0]  # slices with splittable columns (segments must be non-empty)
            ci = dr.gather(mi.UInt32, u32(nzs), segment_ids(self.cbase[nzs], self.E))
            pos = dr.arange(mi.UInt32, self.E)
            q = dr.gather(mi.UInt32, self.cq, self.sp)
            g = dr.gather(mi.UInt32, gl.gq, q)
            # the offset of a position within its (slice, g) range is the same in both layouts
            off_tab = (np.arange(B)[:, None] * n + gl.g_start[None, :-1] - self.cstart0).reshape(-1)
            dr.scatter(self.state_q, q, pos + dr.gather(mi.UInt32, u32(off_tab), ci * cG + g))
            dr.eval(self.state_q)
        self.cq = self.cw = self.cP = self.sp = None  # free the compact state

    # -- Per-Slice Reconstruction ----------------------------------------------------------------

    def assignment(self) -> np.ndarray:
        """(B, n) cluster id of every column in every slice (ids: global ones, then split-off ones)."""
        B, n = self.B, self.n
        self.finalize_state()
        ncl_max = int(self.ncl.max())
        ids = np.arange(ncl_max)
        exists = ids[None, :] < self.ncl[:, None]
        st = np.where(exists, self.fstart[:, :ncl_max], np.iinfo(np.int64).max)
        ln = np.where(exists, self.len[:, :ncl_max], 0)
        o = np.argsort(st, axis=1, kind="stable")  # clusters tile each slice's range when sorted by start
        pos_id = dr.repeat(u32(np.take_along_axis(np.broadcast_to(ids, (B, ncl_max)), o, 1).reshape(-1)),
                           u32(np.take_along_axis(ln, o, 1).reshape(-1)))
        lane = dr.arange(mi.UInt32, B * n)
        a_out = dr.zeros(mi.UInt32, B * n)
        dr.scatter(a_out, pos_id, (lane // n) * n + dr.gather(mi.UInt32, self.gl.order, self.state_q))
        return to_np(a_out).reshape(B, n).copy()


@dataclass(frozen=True)
class SliceSubset:
    """Some slices of a render refined on their own (e.g. one distributed task): their ``slice_ids``
    among all ``count`` slices, and the norms ||R_j|| of the whole R (the draw probabilities need them;
    the task holds only the rows of R its local matrices use)."""

    slice_ids: np.ndarray
    count: int
    column_norms: np.ndarray


def new_stats() -> dict:
    return {"steps": 0, "entries_visited": 0, "t_setup": 0.0, "t_refine": 0.0, "t_reps": 0.0, "batches": 0}


def check_num_reps(num_reps: int, seed) -> int:
    if int(num_reps) < 1 or int(num_reps) >= 2**16:
        raise LightsliceError(f"clustering: num_reps must be in 1..65535, got {num_reps!r}")
    try:
        int(seed)
    except (TypeError, ValueError):
        raise LightsliceError(f"clustering: seed must be an integer, got {seed!r}") from None
    return int(num_reps)


def run_batches(R: mi.TensorXf, rows: np.ndarray, assign: mi.UInt32, *, budget: int, seed: int,
                num_reps: int, batch_slices: int | None, nbins: int = DEFAULT_BINS, want_assign: bool = False,
                min_share: float = 0.0, sample: int = 0, local_share: float = 0.0,
                luminance: bool = False, subset: SliceSubset | None = None,
                stratified: bool = False, defensive: DefensiveDraws | None = None) -> PerSliceClusters:
    """Refine every slice (rows[i]: the rows of R forming L_i) from the clusters ``assign`` to
    ``budget`` clusters, in batches of slices (planned from the memory budget when ``batch_slices`` is
    None), and draw ``num_reps`` representatives per cluster (``stratified``, ``defensive``: see
    :func:`~lightslice_mi.lightslice.representatives.draw_representatives`); the driver behind
    :func:`refine_clusters` and MRCS's global split and representatives. With ``subset``, R holds
    only some rows of the whole reduced matrix and ``rows`` only some of its slices
    (:func:`refine_subset`)."""
    t0 = time.perf_counter()
    stats = new_stats()
    # the local matrices need only the rows the slices use (MRCS's representatives: none of them)
    used = np.unique(rows)
    rows = np.searchsorted(used, rows)
    gl = prepare_global(R, assign, luminance, used, None if subset is None else subset.column_norms)
    stats["t_prepare"] = time.perf_counter() - t0
    if defensive is not None and not (0 <= defensive.lo <= defensive.hi <= num_reps
                                      and 0.0 <= defensive.share < 1.0):
        raise LightsliceError(f"refine_clusters: defensive slots {defensive.lo}..{defensive.hi} of "
                              f"{num_reps} with share {defensive.share!r} (must lie in [0, 1))")
    power_q = defensive.quantized(gl.order) if defensive is not None else None
    nsl = rows.shape[0]
    c_alloc = max(1, min(max(int(budget), gl.rep_init), gl.n_pos))
    out_col = dr.zeros(mi.UInt32, nsl * c_alloc * num_reps)
    out_w = dr.zeros(mi.Float, nsl * c_alloc * num_reps)
    sample = int(sample) if int(sample) > 0 else 2**31  # 0: search the cut on all columns
    if batch_slices is None:
        t1 = time.perf_counter()
        batches, pre = plan_batches(gl, rows, min_share, DEFAULT_BATCH_BYTES)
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
        ids = None if subset is None else subset.slice_ids[a:b]
        batch = Batch(gl, np.arange(a, b), nsl if subset is None else subset.count, rows[a:b], int(budget),
                      seed, nbins, min_share, sample, stats, pre(a, b), local_share, ids)
        batch.refine()
        if want_assign:
            assignment[a:b] = batch.assignment()
        num_cl[a:b] = draw_representatives(batch, num_reps, c_alloc, out_col, out_w, stratified, defensive,
                                           power_q)
        del batch
        stats["batches"] += 1
    c_max = max(1, int(num_cl.max()))
    out_col, out_w = shrink_slots(out_col, out_w, nsl, c_alloc, c_max, num_reps)
    stats["t_total"] = time.perf_counter() - t0
    stats["batch_slices"] = max(b - a for a, b in batches)
    stats["initial_clusters"] = gl.cG
    return PerSliceClusters(out_col, out_w, c_max, num_reps, num_cl, stats, assignment)


def refine_clusters(R: mi.TensorXf, neighbors: np.ndarray, assign: mi.UInt32, num_clusters_per_slice: int,
                    seed: int, batch_slices: int | None = None, num_reps: int = 1, nbins: int = DEFAULT_BINS,
                    min_local_share: float = DEFAULT_MIN_LOCAL_SHARE, cut_sample: int = DEFAULT_CUT_SAMPLE,
                    return_assignment: bool = False, local_share: float = 0.0,
                    luminance: bool | None = None,
                    defensive: DefensiveDraws | None = None) -> PerSliceClusters:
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
    weight the inverse of that probability; see
    :func:`~lightslice_mi.lightslice.representatives.draw_representatives`).
    Clusters whose columns all have ||R_j|| = 0 get none. A budget below the number of initial
    clusters leaves the initial clusters unchanged (clusters are never merged).

    Two approximations, on by default, make the refinement several times cheaper; neither affects
    unbiasedness (any partition of the columns gives an unbiased estimator, and weights are exact):
    ``min_local_share`` leaves the locally faintest columns of a slice (together <= that share of
    sum_p ||L_p^i||) in their global cluster like zero-L columns, and ``cut_sample`` searches the cut
    of a cluster with more columns than that on a systematic sample of them (the two parts' W and S
    are still exact). Set both to 0 for the exact algorithm.

    Args:
        R: reduced matrix (r, n, C), C = 1 (luminance) or 3 (RGB).
        neighbors: (r, k) int array of neighbour slices
            (see :func:`lightslice_mi.lightslice.slicing.neighbors`).
        assign: (n,) global cluster ids 0..c-1 (from :func:`initial_clusters`).
        num_clusters_per_slice: budget of clusters with a representative per slice.
        seed: random seed (results do not depend on ``batch_slices``).
        batch_slices: slices refined together; default: as many as keep the state under
            ``DEFAULT_BATCH_BYTES`` (1 GB), planned from the slices' splittable column counts.
        num_reps: s, representatives per cluster (= gather points per pixel).
        nbins: bins of the cut search.
        min_local_share: share of the local norm left unsplit per slice (0: only exact zeros).
        cut_sample: columns on which the cut of a large cluster is searched (0: all columns).
        return_assignment: also return the (r, n) per-slice cluster ids (small problems only).
        local_share: share of the representatives' draw probability that follows the local norm
            ||L_j^i|| instead of the global ||R_j|| (0: the paper's global norm).
        luminance: cluster the luminance of L_i's columns (k+1 coordinates) rather than RGB (3(k+1));
            None: ``DEFAULT_LUMINANCE`` when L_i has >= ``LUMINANCE_MIN_ROWS`` rows.
        defensive: slots of every cluster drawn from a defensive mixture with the VPLs' power
            (:class:`~lightslice_mi.lightslice.representatives.DefensiveDraws`; None: none).
    """
    r, n = check_reduced(R)
    num_reps = check_num_reps(num_reps, seed)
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
    return run_batches(R, rows, assign, budget=int(num_clusters_per_slice), seed=seed, num_reps=num_reps,
                       batch_slices=batch_slices, nbins=int(nbins), want_assign=return_assignment,
                       min_share=float(min_local_share), sample=int(cut_sample),
                       local_share=float(local_share), luminance=use_luminance(luminance, rows.shape[1]),
                       defensive=defensive)


def refine_subset(R_rows: mi.TensorXf, local_rows: np.ndarray, subset: SliceSubset, assign: mi.UInt32,
                  num_clusters_per_slice: int, seed: int, num_reps: int = 1,
                  local_share: float = 0.0, defensive: DefensiveDraws | None = None) -> PerSliceClusters:
    """:func:`refine_clusters` for the slices ``subset.slice_ids`` only, from the rows of R their local
    matrices use: ``local_rows[b]`` lists slice b's rows L_i (its own first, then its neighbours') as
    indices into ``R_rows``. Slice b's clusters and representatives are those the whole render gives
    slice ``subset.slice_ids[b]`` (random numbers are keyed by the slice's id), in output slot b."""
    check_reduced(R_rows)
    rows = np.asarray(local_rows, np.int64)
    ids = np.asarray(subset.slice_ids, np.int64)
    if rows.ndim != 2 or rows.shape[0] != len(ids):
        raise LightsliceError(
            f"refine_subset: local_rows must have shape ({len(ids)}, k + 1), got {rows.shape}")
    if len(ids) and (ids.min() < 0 or ids.max() >= subset.count):
        raise LightsliceError(f"refine_subset: slice ids must lie in 0..{subset.count - 1}")
    return run_batches(R_rows, rows, assign, budget=int(num_clusters_per_slice), seed=seed,
                       num_reps=check_num_reps(num_reps, seed), batch_slices=None,
                       min_share=DEFAULT_MIN_LOCAL_SHARE, sample=DEFAULT_CUT_SAMPLE,
                       local_share=float(local_share), luminance=use_luminance(None, rows.shape[1]),
                       subset=subset, defensive=defensive)
