"""Lightcuts' cut search (Walter et al. 2005): per gather point, refine a cut through the light tree.

For every gather point i (row of A) a *cut* partitions the n VPLs into clusters C; the row sum is
estimated as

    I(i) = sum_j A(i, j)  ~  sum_{C in cut} (W_C / w_rep(C)) A(i, rep(C))        (Walter eq. 2)

and the cut is refined from the root, always splitting the cluster with the largest error bound
(:mod:`lightslice_mi.lightcuts.bounds`), until every bound is below ``error`` x the current estimate
Y(I(i)) or the cut holds ``max_cut`` clusters.

Each gather point is one SIMD lane of a single symbolic ``dr.while_loop`` (one kernel
per batch of gather points; no Python loop over pixels or over refinement steps). A lane keeps its
cut in Dr.Jit *local memory*: a binary max-heap of (bound, node, value) for the clusters that can still
be refined; leaves (exact, A(i, j) itself) and clusters with a zero bound leave the heap and their
values are summed (the heap's values are summed exactly at the end; the running sum only steers the
threshold). A step pops the top cluster, replaces it by its two children and pushes those that can be
refined. The child that shares the parent's representative reuses the parent's value scaled by
W_child / W_parent (Walter's trick), so a step traces exactly one shadow ray, for the other child, and
none when that child's bound is zero. The cut starts at a virtual node above the trees (refined first).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from lightslice_mi.backend.jit import llvm_block_size
from lightslice_mi.core.color import luminance
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.lightcuts.bounds import Receivers, node_bound
from lightslice_mi.lightcuts.tree import INVALID, DrLightTree

#: Largest heap per gather point, in clusters: the heap lives in per-lane local memory (stack).
HEAP_CAPACITY = 8192
#: Gather points per kernel launch (progress granularity; memory does not depend on it).
BATCH = 1 << 16
#: Kernel stage name of the cut search.
STAGE = "cuts"
#: Dr.Jit LLVM block size of the cut search: hundreds of loop iterations per lane (see
#: :func:`~lightslice_mi.backend.jit.set_llvm_block_size`).
CUT_BLOCK = 512


@dataclass(frozen=True)
class Cuts:
    """Lightcuts of every gather point: the estimates, cut sizes and what they cost."""

    value: mi.Spectrum   # (m,) estimated row sums I(i)
    sizes: mi.UInt32     # (m,) clusters in each gather point's cut
    rays: int            # shadow rays traced
    seconds: float
    avg_size: float      # over valid gather points
    largest: int
    max_cut: int


def lightcuts(A: TransportMatrix, T: DrLightTree, error: float, max_cut: int,
              progress: Callable[[str, float], None] | None = None) -> Cuts:
    """Cut search for every valid gather point of A, in batches of ``BATCH`` lanes (max_cut 0: n)."""
    t0 = time.perf_counter()
    n = A.n
    max_cut = max_cut if max_cut > 0 else n  # a cut never exceeds n clusters
    cap = max(1, min(max_cut, n, HEAP_CAPACITY))
    out = dr.zeros(mi.Spectrum, A.m)
    sizes = dr.zeros(mi.UInt32, A.m)
    idx = dr.compress(A.gp.valid)
    m_valid = dr.width(idx)
    total_rays = total_cut = largest = 0
    with llvm_block_size(CUT_BLOCK):
        for b0 in range(0, m_valid, BATCH):
            cur = min(BATCH, m_valid - b0)
            i = dr.gather(mi.UInt32, idx, dr.arange(mi.UInt32, cur) + dr.opaque(mi.UInt32, b0))
            value, cut, rays = refine_cuts(A, T, i, error, max_cut, cap)
            # One kernel for the three outputs of the loop (scattering them unevaluated would
            # replay the whole refinement once per output).
            dr.eval(value, cut, rays)
            dr.scatter(out, value, i)
            dr.scatter(sizes, cut, i)
            dr.eval(out, sizes)
            total_rays += int(dr.sum(mi.UInt64(rays))[0]) if dr.width(rays) else 0
            total_cut += int(dr.sum(mi.UInt64(cut))[0]) if dr.width(cut) else 0
            largest = max(largest, int(dr.max(cut)[0]) if dr.width(cut) else 0)
            if progress is not None:
                progress(STAGE, (b0 + cur) / max(m_valid, 1))
    dr.sync_thread()
    secs = time.perf_counter() - t0
    A.stats.add(STAGE, total_rays, secs)
    return Cuts(out, sizes, total_rays, secs, total_cut / max(m_valid, 1), largest, max_cut)


def refine_cuts(A: TransportMatrix, T: DrLightTree, i: mi.UInt32, error: float, max_cut: int,
                cap: int) -> tuple[mi.Spectrum, mi.UInt32, mi.UInt32]:
    """Lightcut of every gather point i (one lane each): (estimate, cut size, shadow rays)."""
    lanes = dr.width(i)
    rcv = Receivers(A, i)
    err = dr.opaque(mi.Float, error)
    max_cut_o = dr.opaque(mi.UInt32, min(max_cut, 0xFFFFFFFF))

    def bound(node: mi.UInt32, active: mi.Bool, probe: mi.Bool | bool = True) -> mi.Float:
        return node_bound(T, rcv, node, active, probe)

    def ratio(node: mi.UInt32, active: mi.Bool) -> mi.Float:
        """W_C / w_rep(C): 1 exactly for leaves."""
        w = dr.gather(mi.Float, T.weight, node, active)
        wr = dr.gather(mi.Float, T.rep_weight, node, active)
        leaf = dr.gather(mi.UInt32, T.left, node, active) == INVALID
        return dr.select(leaf, 1.0, dr.select(wr > 0, w / wr, 0.0))

    # Root: one cluster (a virtual one above the oriented and directional trees if both exist).
    root = dr.zeros(mi.UInt32, lanes) + dr.opaque(mi.UInt32, T.root)
    rep_root = dr.gather(mi.UInt32, T.rep, root)
    v_root = A.element(i, rep_root, True) * ratio(root, True)
    root_leaf = dr.gather(mi.UInt32, T.left, root) == INVALID
    b_root = dr.select(root_leaf, 0.0, bound(root, mi.Bool(True)))
    push_root = b_root > 0
    hb = dr.alloc_local(mi.Float, cap)
    hn = dr.alloc_local(mi.UInt32, cap)
    hv = dr.alloc_local(mi.Spectrum, cap)
    hb[0] = b_root
    hn[0] = root
    hv[0] = v_root
    nheap = dr.select(push_root, mi.UInt32(1), mi.UInt32(0))
    ncut = mi.UInt32(1) + dr.zeros(mi.UInt32, lanes)
    final = dr.select(push_root, 0.0, v_root)
    hsum = dr.select(push_root, v_root, 0.0)
    rays = mi.UInt32(1) + dr.zeros(mi.UInt32, lanes)

    def cond(nheap, ncut, final, hsum, rays, hb, hn, hv):
        top = hb.read(0, nheap > 0)
        return (nheap > 0) & (top > err * luminance(final + hsum)) & (ncut < max_cut_o) & (nheap < cap)

    def body(nheap, ncut, final, hsum, rays, hb, hn, hv):
        node = hn.read(0)
        vpar = hv.read(0)
        left = dr.gather(mi.UInt32, T.left, node)
        right = left + 1
        rep_p = dr.gather(mi.UInt32, T.rep, node)
        same_left = dr.gather(mi.UInt32, T.rep, left) == rep_p
        cs = dr.select(same_left, left, right)
        co = dr.select(same_left, right, left)
        w_n = dr.gather(mi.Float, T.weight, node)
        w_s = dr.gather(mi.Float, T.weight, cs)
        v_s = vpar * dr.select(w_n > 0, w_s / w_n, 0.0)
        leaf_s = dr.gather(mi.UInt32, T.left, cs) == INVALID
        leaf_o = dr.gather(mi.UInt32, T.left, co) == INVALID
        # A leaf sharing the parent's representative is exact: no bound needed. The other child's
        # bound decides whether its ray is traced (and, unless it is a leaf, its refinement).
        b_s = bound(cs, ~leaf_s)
        b_o = bound(co, mi.Bool(True), ~leaf_o)
        trace = b_o > 0
        rep_o = dr.gather(mi.UInt32, T.rep, co)
        v_o = A.element(i, rep_o, trace) * ratio(co, trace)
        rays += dr.select(trace, 1, 0)
        push_s = ~leaf_s & (b_s > 0)
        push_o = ~leaf_o & (b_o > 0)
        zero = dr.zeros(mi.Spectrum, lanes)
        hsum = hsum - vpar + dr.select(push_s, v_s, zero) + dr.select(push_o, v_o, zero)
        final = final + dr.select(push_s, zero, v_s) + dr.select(push_o, zero, v_o)
        ncut += 1

        # Replace the top by the same-rep child, or pop it (move the last entry to the top).
        last = nheap - 1
        xb = dr.select(push_s, b_s, hb.read(last))
        xn = dr.select(push_s, cs, hn.read(last))
        xv = dr.select(push_s, v_s, hv.read(last))
        nheap = dr.select(push_s, nheap, last)
        hb, hn, hv = _replace_top(hb, hn, hv, nheap, (xb, xn, xv), lanes)
        hb, hn, hv = _push(hb, hn, hv, nheap, (b_o, co, v_o), push_o)
        nheap = dr.select(push_o, nheap + 1, nheap)
        return nheap, ncut, final, hsum, rays, hb, hn, hv

    state = (nheap, ncut, final, hsum, rays, hb, hn, hv)
    nheap, ncut, final, hsum, rays, hb, hn, hv = dr.while_loop(state, cond, body)

    # Exact sum of the clusters left in the heap (the running hsum only steered the threshold).
    def sum_cond(k, acc, hv):
        return k < nheap

    def sum_body(k, acc, hv):
        return k + 1, acc + hv.read(k), hv

    _, acc, _ = dr.while_loop((dr.zeros(mi.UInt32, lanes), dr.zeros(mi.Spectrum, lanes), hv),
                              sum_cond, sum_body)
    return final + acc, ncut, rays


def _replace_top(hb, hn, hv, nheap: mi.UInt32, entry: tuple, lanes: int):
    """Max-heap of ``nheap`` (bound, node, value) entries: put ``entry`` at the root and sift it down."""
    xb, xn, xv = entry

    def down_cond(pos, going, hb, hn, hv):
        return going

    def down_body(pos, going, hb, hn, hv):
        c = 2 * pos + 1
        has_c = c < nheap
        has_c2 = (c + 1) < nheap
        bc = hb.read(c, has_c)
        bc2 = hb.read(c + 1, has_c2)
        pick2 = has_c2 & (bc2 > bc)
        cm = dr.select(pick2, c + 1, c)
        bm = dr.select(pick2, bc2, bc)
        move = has_c & (bm > xb)
        hb.write(bm, pos, move)
        hn.write(hn.read(cm, move), pos, move)
        hv.write(hv.read(cm, move), pos, move)
        return dr.select(move, cm, pos), move, hb, hn, hv

    pos, _, hb, hn, hv = dr.while_loop((dr.zeros(mi.UInt32, lanes), nheap > 0, hb, hn, hv),
                                       down_cond, down_body)
    has_any = nheap > 0
    hb.write(xb, pos, has_any)
    hn.write(xn, pos, has_any)
    hv.write(xv, pos, has_any)
    return hb, hn, hv


def _push(hb, hn, hv, nheap: mi.UInt32, entry: tuple, active: mi.Bool):
    """Max-heap of ``nheap`` entries: append ``entry`` where ``active`` and sift it up."""
    b, node, value = entry

    def up_cond(pos, going, hb, hn, hv):
        return going & (pos > 0)

    def up_body(pos, going, hb, hn, hv):
        parent = (pos - 1) // 2
        bp = hb.read(parent)
        move = bp < b
        hb.write(bp, pos, move)
        hn.write(hn.read(parent, move), pos, move)
        hv.write(hv.read(parent, move), pos, move)
        return dr.select(move, parent, pos), move, hb, hn, hv

    pos, _, hb, hn, hv = dr.while_loop((mi.UInt32(nheap), active, hb, hn, hv), up_cond, up_body)
    hb.write(b, pos, active)
    hn.write(node, pos, active)
    hv.write(value, pos, active)
    return hb, hn, hv
