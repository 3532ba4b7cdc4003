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
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.kernel import TransportMatrix, add_rows
from lightslice_mi.core.vpl import VPLKind
from lightslice_mi.lightslice.lobes import cone_pairs, decode_lanes, lane_chunks, mask_rows, point_groups

#: Default of ``near_field``: the radius rho of every gather point's exact near field, in units of
#: the clamp distance d_min (0: no near field). A VPL just outside it gives at most 1/16 of the
#: clamped maximum of G (docs/design.md, "Near field").
NEAR_FIELD = 4.0
#: Groups whose near lists are built and summed at once (their lists are held together).
GROUP_BATCH = 1 << 12
#: Pair predicate (i, j, active) -> Bool.
PairPred = Callable[..., mi.Bool]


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

    def _key(self, cell: np.ndarray) -> np.ndarray:
        c = cell - self.lo
        return (c[..., 0] * self.dims[1] + c[..., 1]) * self.dims[2] + c[..., 2]

    def _cell_lo(self, key: np.ndarray) -> np.ndarray:
        c = np.stack([key // (self.dims[1] * self.dims[2]), (key // self.dims[2]) % self.dims[1],
                      key % self.dims[2]], 1)
        return (c + self.lo) * self.h

    def lists(self, x: np.ndarray, owner: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
        """CSR over ``count`` owners: the VPLs closer than the cell side to the bounding box of an
        owner's points ``x`` (``owner`` of each), a superset of those closer than it to one of them.
        They come from the cells within one side of each point (at most 27 per point, whatever the
        owner's extent), less the cells farther than that from the owner's box."""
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
        own = np.broadcast_to(owner[:, None, None, None], key.shape)[valid]
        key = key[valid]
        cells = int(self.dims.prod())
        if cells * max(count, 1) < (1 << 62):
            both = np.unique(own * cells + key)
            own, key = both // cells, both % cells
        else:
            order = np.lexsort((key, own))
            own, key = own[order], key[order]
            first = np.ones(len(key), bool)
            first[1:] = (own[1:] != own[:-1]) | (key[1:] != key[:-1])
            own, key = own[first], key[first]
        box_lo = np.full((count, 3), np.inf)
        box_hi = np.full((count, 3), -np.inf)
        np.minimum.at(box_lo, owner, x)
        np.maximum.at(box_hi, owner, x)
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
        idx_parts, own_parts = [], []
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
            kept = dr.compress(d2 <= dr.opaque(mi.Float64, reach2))
            idx, o = dr.gather(mi.UInt32, idx, kept), dr.gather(mi.UInt32, o, kept)
            dr.eval(idx, o)
            idx_parts.append(idx.numpy().astype(np.int64))
            own_parts.append(np.array(o.numpy()))
        idx = np.concatenate(idx_parts) if idx_parts else np.zeros(0, np.int64)
        own_c = np.concatenate(own_parts) if own_parts else np.zeros(0, np.uint32)
        start = np.zeros(count + 1, np.int64)
        start[1:] = np.cumsum(np.bincount(own_c, minlength=count))
        return start, self.ids[idx].astype(np.uint32)


def near_lists(A: TransportMatrix, near: NearField, group_id: np.ndarray, count: int
               ) -> Iterator[tuple[int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Batches ``(b0, b1, gids, local, start, cand)`` of at most ``GROUP_BATCH`` groups: the groups
    b0 .. b1 - 1 of :func:`~lightslice_mi.lightslice.lobes.point_groups`, their gather points, each
    gather point's group within the batch (b1 - b0 outside it) and the CSR of every group's VPLs
    that may lie in one of its members' N_i."""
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
        start, cand = grid.lists(x[gids], group_id[gids] - b0, b1 - b0)
        gids = np.sort(gids)
        local = np.full(len(group_id), b1 - b0, np.int64)
        local[gids] = group_id[gids] - b0
        yield b0, b1, gids, local, start, cand


def near_sums(A: TransportMatrix, near: NearField, slice_id: np.ndarray, num_slices: int, out: mi.Spectrum,
              leave: PairPred | None = None, stage: str = "near_field") -> int:
    """Add sum_{j in N_i} A(i, j) to ``out[i]`` for every gather point of a slice, except the pairs
    ``leave(i, j)`` (those of the lobe cones); returns the pair count (the shadow rays)."""
    group_id, group_slice = point_groups(slice_id < num_slices, slice_id)

    def pred(i: mi.UInt32, j: mi.UInt32) -> mi.Bool:
        hit = near.holds(A, i, j)
        return hit & ~leave(i, j, hit) if leave is not None else hit

    pairs = 0
    t0 = time.perf_counter()
    for _, _, gids, local, start, cand in near_lists(A, near, group_id, len(group_slice)):
        for _, i, j in cone_pairs(A, None, gids, local[gids], start, cand, pred):
            add_rows(out, A.element(i, j), i)
            pairs += dr.width(i)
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
