"""Stage 4c: every gather point's near field, summed exactly apart from the slices' estimate.

A representative j_k of cluster C_k stands for the whole cluster in row i: its term is
w_k A(i, j_k) with w_k = sum_{p in C_k} ||R_p|| / ||R_j|| (eq. 4). The element A(i, j) falls with
the clamped geometry term G = 1 / max(d^2, d_min^2), d = |x_i - y_j|, so where x_i lies within a few
d_min of j_k its element is far above what the cluster's other VPLs give x_i, and the term is a
bright blob on the gather points around j_k. The slices' rows of R, one gather point per slice, see
such a VPL only by chance, so the refinement cannot split it off. The row sum is split by distance:

    I(i) = sum_{j in N_i} A(i, j)  +  sum_{j not in N_i} A(i, j),
    N_i = {j positional : |x_i - y_j| < rho},  rho = ``near_field`` x d_min.

The first sum is evaluated exactly (one shadow ray per pair); the second is LightSlice's estimate of
the masked matrix A(i, j) [j not in N_i]: the rows of R are masked the same way, a representative in
N_i contributes nothing to row i, and a resampling gather point (stage 5b) gives its candidates in
N_i no weight. Both parts are unbiased, so the sum is. Pairs inside a lobe cone (the gather point's
K_i or a VPL's) stay with the cones, which sum them.

The VPLs near a group of gather points come from a uniform grid of cell side rho over the
positional VPLs: each group (:func:`~lightslice_mi.lightslice.lobes.point_groups`, 16 gather points
of one slice) lists the VPLs of the cells within one side of its members, and each member tests
that list (:func:`near_lists`, :func:`near_sums`).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.kernel import LeaveFor, TransportMatrix
from lightslice_mi.core.vpl import VPLKind
from lightslice_mi.lightslice.arrays import count_into
from lightslice_mi.lightslice.lobes import decode_lanes, lane_chunks, mask_rows, point_groups

#: Default of ``near_field``: the radius rho of every gather point's exact near field, in units of
#: the clamp distance d_min (0: no near field). A VPL just outside it gives at most 1/16 of the
#: clamped maximum of G (docs/design.md, "Near field").
NEAR_FIELD = 4.0
#: Groups whose near lists are built and summed at once (their lists are held together).
GROUP_BATCH = 1 << 12


@dataclass(frozen=True)
class NearField:
    """The near fields N_i of radius ``radius`` (world units, ``near_field`` x d_min)."""

    radius: float

    def holds(self, A: TransportMatrix, i: mi.UInt32, j: mi.UInt32, active: mi.Bool | bool = True) -> mi.Bool:
        """Whether VPL j lies in N_i: positional and closer to gather point i than the radius."""
        x = dr.gather(mi.Point3f, A.gp.si.p, i, active)
        y = dr.gather(mi.Point3f, A.vpls.p, j, active)
        is_dir = dr.gather(mi.UInt32, A.vpls.kind, j, active) == VPLKind.DIRECTIONAL
        return mi.Bool(active) & self.holds_at(x, y, is_dir)

    def holds_at(self, x: mi.Point3f, y: mi.Point3f, is_dir: mi.Bool) -> mi.Bool:
        """:meth:`holds` for a gather point at x and a VPL at y (directional where ``is_dir``), from
        what the caller has gathered already."""
        return ~is_dir & (dr.squared_norm(x - y) < dr.opaque(mi.Float, self.radius ** 2))


def near_field(A: TransportMatrix, factor: float) -> NearField | None:
    """N_i of radius ``factor`` x d_min, or None where ``factor`` is 0 or A has no positional VPL."""
    if factor <= 0 or A.n == 0 or not np.any(np.asarray(A.vpls.kind) != VPLKind.DIRECTIONAL):
        return None
    return NearField(float(factor * A.d_min))


def _distinct_cells(owner: np.ndarray, first: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct (owner, cell key) pairs, in owner then key order, of the points' ``keys`` (one row of
    cells per point, -1 for none; ``owner`` sorted, owner k's points from ``first[k]`` on): each
    owner's cells sorted in a row of their own, a much shorter sort than one over all pairs."""
    n = len(owner)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rank = np.arange(n) - first[owner]
    width = keys.shape[1]
    sentinel = np.iinfo(np.int64).max
    rows = np.full((len(first) - 1, (int(rank.max()) + 1) * width), sentinel, np.int64)
    cols = rank[:, None] * width + np.arange(width)
    rows[owner[:, None], cols] = np.where(keys >= 0, keys, sentinel)
    rows.sort(axis=1)
    new = np.ones(rows.shape, bool)
    new[:, 1:] = rows[:, 1:] != rows[:, :-1]
    new &= rows != sentinel
    own, col = np.nonzero(new)
    return own.astype(np.int64), rows[own, col]


class _Grid:
    """The positional VPLs in cells of side ``radius``, sorted by cell key."""

    def __init__(self, A: TransportMatrix, radius: float):
        y = np.asarray(A.vpls.p, np.float64).T
        ids = np.nonzero(np.asarray(A.vpls.kind) != VPLKind.DIRECTIONAL)[0]
        self.h = radius
        cell = np.floor(y[ids] / radius).astype(np.int64)
        self.lo, self.hi = cell.min(0), cell.max(0)
        self.dims = self.hi - self.lo + 1
        key = self._key(cell)
        order = np.argsort(key, kind="stable")
        self.ids, self.keys = ids[order], key[order]
        # in cell order, one array per axis: a cell's VPLs are contiguous
        self.y_axis = [mi.Float64(np.ascontiguousarray(y[self.ids, k])) for k in range(3)]
        self.ids_d = mi.UInt32(self.ids.astype(np.uint32))

    def _key(self, cell: np.ndarray) -> np.ndarray:
        c = cell - self.lo
        return (c[..., 0] * self.dims[1] + c[..., 1]) * self.dims[2] + c[..., 2]

    def _cell_lo(self, key: np.ndarray) -> np.ndarray:
        c = np.stack([key // (self.dims[1] * self.dims[2]), (key // self.dims[2]) % self.dims[1],
                      key % self.dims[2]], 1)
        return (c + self.lo) * self.h

    def lists(self, x: np.ndarray, owner: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
        """CSR over ``count`` owners: the VPLs closer than the cell side to the bounding box of an
        owner's points ``x`` (``owner`` of each, listed owner by owner), a superset of those closer
        than it to one of them. They come from the cells within one side of each point (at most 27 per
        point, whatever the owner's extent), less the cells farther than that from the owner's box."""
        if np.any(np.diff(owner) < 0):
            raise ValueError("near-field lists: points must be listed owner by owner")
        h = self.h
        lo = np.floor((x - h) / h).astype(np.int64)
        hi = np.floor((x + h) / h).astype(np.int64)
        off = np.arange(3)
        # per axis: the point's three cells, and which exist (inside the grid and the point's reach)
        c = lo[:, :, None] + off
        ok = (c <= hi[:, :, None]) & (c >= self.lo[:, None]) & (c <= self.hi[:, None])
        stride = np.array([self.dims[1] * self.dims[2], self.dims[2], 1])
        part = (c - self.lo[:, None]) * stride[:, None]
        key = part[:, 0, :, None, None] + part[:, 1, None, :, None] + part[:, 2, None, None, :]
        valid = ok[:, 0, :, None, None] & ok[:, 1, None, :, None] & ok[:, 2, None, None, :]
        first = np.searchsorted(owner, np.arange(count + 1))
        own, key = _distinct_cells(owner, first, np.where(valid, key, -1).reshape(len(x), 27))
        has_pt = first[1:] > first[:-1]
        box_lo = np.full((count, 3), np.inf)
        box_hi = np.full((count, 3), -np.inf)
        box_lo[has_pt] = np.minimum.reduceat(x, first[:-1][has_pt], axis=0)
        box_hi[has_pt] = np.maximum.reduceat(x, first[:-1][has_pt], axis=0)
        # float32 positions: a margin keeps the list a superset of the kernel's test
        reach2 = (h * (1 + 1e-4) + 1e-6) ** 2
        c_lo = self._cell_lo(key)
        gap = np.maximum(np.maximum(c_lo - box_hi[own], box_lo[own] - (c_lo + h)), 0.0)
        keep_cell = np.sum(gap * gap, axis=1) <= reach2
        own, key = own[keep_cell], key[keep_cell]
        a = np.searchsorted(self.keys, key, side="left")
        n = np.searchsorted(self.keys, key, side="right") - a
        off = np.concatenate([[0], np.cumsum(n)])
        a_d, off_d, own_d = (mi.UInt32(v.astype(np.uint32)) for v in (a, off[:-1], own))
        lo_d = [mi.Float64(np.ascontiguousarray(box_lo[:, ax])) for ax in range(3)]
        hi_d = [mi.Float64(np.ascontiguousarray(box_hi[:, ax])) for ax in range(3)]
        # Expanded on the device: a lane per entry of the cells' ranges, kept where the VPL is within
        # reach of the owner's box (float64, one axis at a time, as the radius test's margin assumes).
        parts, counts = [], dr.zeros(mi.UInt32, count)
        for l0, width in lane_chunks(int(off[-1])):
            seg = decode_lanes(off, l0, width)
            idx = dr.gather(mi.UInt32, a_d, seg) + dr.arange(mi.UInt32, width) + dr.opaque(mi.UInt32, l0) \
                - dr.gather(mi.UInt32, off_d, seg)
            o = dr.gather(mi.UInt32, own_d, seg)
            d2 = mi.Float64(0.0)
            for ax in range(3):
                y = dr.gather(mi.Float64, self.y_axis[ax], idx)
                below = dr.gather(mi.Float64, lo_d[ax], o) - y
                above = y - dr.gather(mi.Float64, hi_d[ax], o)
                g = dr.maximum(dr.maximum(below, above), 0.0)
                d2 = d2 + g * g
            within = d2 <= dr.opaque(mi.Float64, reach2)
            count_into(counts, o, within)  # evaluated with the compress below
            kept = dr.compress(within)
            if dr.width(kept):
                j = dr.gather(mi.UInt32, self.ids_d, dr.gather(mi.UInt32, idx, kept))
                parts.append(np.array(j.numpy()))
        start = np.zeros(count + 1, np.int64)
        start[1:] = np.cumsum(counts.numpy())
        return start, np.concatenate(parts) if parts else np.zeros(0, np.uint32)


def near_lists(A: TransportMatrix, near: NearField, group_id: np.ndarray, count: int
               ) -> Iterator[tuple[int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Batches ``(b0, b1, gids, local, start, cand)`` of at most ``GROUP_BATCH`` groups: the groups
    b0 .. b1 - 1 of :func:`~lightslice_mi.lightslice.lobes.point_groups`, their gather points ``gids``
    group by group (index order within a group), each one's group within the batch (``local``) and
    the CSR of every group's VPLs that may lie in one of its members' N_i."""
    if count == 0:
        return
    grid = _Grid(A, near.radius)
    has = group_id < count
    x = np.asarray(A.gp.si.p, np.float64).T
    members = np.nonzero(has)[0]
    members = members[np.argsort(group_id[members], kind="stable")]
    first = np.searchsorted(group_id[members], np.arange(count + 1))
    for b0 in range(0, count, GROUP_BATCH):
        b1 = min(count, b0 + GROUP_BATCH)
        gids = members[first[b0]:first[b1]]
        local = group_id[gids] - b0
        start, cand = grid.lists(x[gids], local, b1 - b0)
        yield b0, b1, gids, local, start, cand


def near_sums(A: TransportMatrix, near: NearField, slice_id: np.ndarray, num_slices: int, out: mi.Spectrum,
              leave_for: LeaveFor | None = None, stage: str = "near_field") -> int:
    """Add sum_{j in N_i} A(i, j) to ``out[i]`` for every gather point of a slice, except the pairs
    that ``leave_for``'s test leaves out (those of the lobe cones, tested on the element's own
    gathers); returns the pair count (the shadow rays).

    One lane per gather point loops over its group's list, its row gathered once and its sum kept in
    a register (added in list order, so the result does not depend on thread timing). A group's
    members are consecutive lanes: at each step a SIMD packet tests one VPL from nearby points."""
    group_id, group_slice = point_groups(slice_id < num_slices, slice_id)
    pairs = 0
    t0 = time.perf_counter()
    for _, _, gids, local, start, cand in near_lists(A, near, group_id, len(group_slice)):
        if len(cand) == 0:
            continue
        i = mi.UInt32(gids.astype(np.uint32))
        g = mi.UInt32(local.astype(np.uint32))
        start_d, cand_d = mi.UInt32(start.astype(np.uint32)), mi.UInt32(cand)
        row = A.row(i)
        x = row.it.p
        leave = leave_for(i, row) if leave_for is not None else None

        def body(k, acc, hits, row=row, x=x, cand_d=cand_d, leave=leave):
            j = dr.gather(mi.UInt32, cand_d, k)
            y = dr.gather(mi.Point3f, A.vpls.p, j)
            is_dir = dr.gather(mi.UInt32, A.vpls.kind, j) == VPLKind.DIRECTIONAL
            value, kept = A.element_kept(row, j, row.active & near.holds_at(x, y, is_dir), leave)
            return k + 1, acc + value, hits + dr.select(kept, mi.UInt32(1), mi.UInt32(0))

        k1 = dr.gather(mi.UInt32, start_d, g + 1)
        state = (dr.gather(mi.UInt32, start_d, g), dr.zeros(mi.Spectrum, len(gids)),
                 dr.zeros(mi.UInt32, len(gids)))
        _, acc, hits = dr.while_loop(state, lambda k, *_, k1=k1: k < k1, body)
        # each gather point is one lane of one batch: distinct rows, one addition each
        dr.scatter_reduce(dr.ReduceOp.Add, out, acc, i, mode=dr.ReduceMode.Direct)
        total = dr.sum(mi.UInt64(hits), mode="evaluated")
        dr.eval(out, total)
        pairs += int(total[0])
    dr.sync_thread()
    A.stats.add(stage, pairs, time.perf_counter() - t0)
    return pairs


def mask_near(A: TransportMatrix, near: NearField, R: mi.TensorXf,
              reps: np.ndarray) -> tuple[mi.TensorXf, int]:
    """R with R(s, j) = 0 where VPL j lies in the near field of slice s's sampled gather point reps[s],
    and the number of entries zeroed."""
    grid = _Grid(A, near.radius)
    x = np.asarray(A.gp.si.p, np.float64).T[reps]
    start, cand = grid.lists(x, np.arange(len(reps)), len(reps))
    return mask_rows(A, None, R, reps, start, cand, pred=lambda i, j: near.holds(A, i, j))
