"""Stages 1-2 of LightSlice: Matrix Slicing and Slice Sampling (paper, Sec. 3).

*Matrix Slicing.* The m gather points (rows of the transport matrix A) are mapped to a 6D space
(position, normal * s) and partitioned top-down by a kd-tree that splits every node at the centre of the
widest axis of its 6D bounding box until each leaf holds at most ``max_slice_size`` points. Each leaf is
a slice S_i, i.e. a block of rows of A whose lighting is likely similar.

*Slice Sampling.* One member of each slice, drawn uniformly, is its representative row; the r sampled
rows form the reduced matrix R (r x n), a stratified sample of A.

The kd-tree is built level by level with a few Dr.Jit kernels per level over all points (per-node
bounding boxes by a chunked scan and ``dr.scatter_reduce`` min/max of the chunks, a stable partition by
prefix sums), never with a Python loop over nodes or points. Nodes are contiguous ranges of a
permutation of the points, so each slice is a contiguous range of :attr:`Slices.order`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.rng import Stream, numpy_rng
from lightslice_mi.errors import LightsliceError

#: Slice id of gather points that belong to no slice (their camera ray hit nothing).
INVALID_SLICE = 0xFFFFFFFF

Coords6 = tuple  # tuple of 6 mi.Float arrays (x, y, z, s*nx, s*ny, s*nz)


@dataclass
class Slices:
    """The slices S_0 .. S_{r-1} of the gather points.

    Attributes:
        slice_id: (m,) slice of every gather point, contiguous ids 0..r-1; ``INVALID_SLICE`` for
            invalid points.
        count: r, the number of slices.
        centers: (r, 6) mean 6D embedding of the members of each slice.
        sizes: (r,) number of members l_i of each slice.
        order: (sum l_i,) gather-point indices sorted by slice: slice i is
            ``order[offsets[i]:offsets[i+1]]``.
        offsets: (r+1,) start of each slice in ``order``.
        levels: depth of the kd-tree (number of splitting rounds).
    """

    slice_id: mi.UInt32
    count: int
    centers: np.ndarray
    sizes: np.ndarray
    order: mi.UInt32
    offsets: np.ndarray
    levels: int = 0


def embed_6d(p: mi.Point3f, n: mi.Normal3f, valid: mi.Bool, scale: float) -> Coords6:
    """Map gather points to the 6D slicing space (position, normal * ``scale``).

    The caller passes ``scale`` = mean bounding-box extent / 8 (the authors' choice), which weighs a
    90-degree change of normal like a move of ~1/6 of the scene. Invalid points (``valid`` False: the
    camera ray hit nothing) get coordinates 0; :func:`build_slices` gives them no slice.

    Returns:
        A tuple of six ``mi.Float`` arrays of length m.
    """
    if not np.isfinite(scale) or scale < 0:
        raise LightsliceError(f"embed_6d: scale must be a finite number >= 0, got {scale!r}")
    valid = mi.Bool(valid)
    s = mi.Float(float(scale))
    out = (p.x, p.y, p.z, n.x * s, n.y * s, n.z * s)
    out = tuple(dr.select(valid, mi.Float(c), 0.0) for c in out)
    dr.eval(out)
    return out


def _as_coords(x6d) -> list:
    """Accept a tuple of 6 Float arrays, an ``mi.TensorXf`` (m, 6) or a numpy array (m, 6)."""
    if isinstance(x6d, mi.TensorXf):
        if len(x6d.shape) != 2 or x6d.shape[1] != 6:
            raise LightsliceError(f"build_slices: x6d tensor must have shape (m, 6), got {x6d.shape}")
        m = x6d.shape[0]
        idx = dr.arange(mi.UInt32, m) * 6
        return [dr.gather(mi.Float, x6d.array, idx + d) for d in range(6)]
    if isinstance(x6d, np.ndarray):
        if x6d.ndim != 2 or x6d.shape[1] != 6:
            raise LightsliceError(f"build_slices: x6d array must have shape (m, 6), got {x6d.shape}")
        return [mi.Float(np.ascontiguousarray(x6d[:, d], dtype=np.float32)) for d in range(6)]
    if isinstance(x6d, Sequence) and len(x6d) == 6:
        return [mi.Float(c) for c in x6d]
    raise LightsliceError(
        "build_slices: x6d must be 6 Float arrays, a TensorXf (m, 6) or a numpy (m, 6) array")


def segment_ids(seg_start: np.ndarray, total: int) -> mi.UInt32:
    """Segment index of every element of a concatenation of non-empty segments.

    ``seg_start`` (K,) holds the exclusive prefix sum of the segment sizes (all > 0), ``total`` their sum.
    One scatter of 1s at the segment starts and an inclusive prefix sum: O(total), no search.
    """
    marks = dr.zeros(mi.UInt32, total)
    if len(seg_start) > 1:
        dr.scatter(marks, mi.UInt32(1), mi.UInt32(seg_start[1:].astype(np.uint32)))
    return dr.prefix_reduce(dr.ReduceOp.Add, marks, exclusive=False) if total > 0 else marks


def _segment_sum64(values: mi.Float, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Sums of ``values[starts[k]:ends[k]]`` in float64 (deterministic prefix sums, no atomics)."""
    pre = dr.prefix_reduce(dr.ReduceOp.Add, mi.Float64(values), exclusive=False)
    pre_np = np.concatenate([[0.0], pre.numpy().astype(np.float64)])
    return pre_np[ends] - pre_np[starts]


def _u32(a) -> mi.UInt32:
    return mi.UInt32(np.ascontiguousarray(a, dtype=np.uint32))


#: Points per lane of the per-node bounding-box scan.
_BOX_CHUNK = 256


def _segment_bounds(coords: list, seg_start: np.ndarray, sizes: np.ndarray):
    """(K, 6) min and max of the 6 coordinates over K contiguous segments of the evaluated arrays.

    One lane scans a chunk of <= _BOX_CHUNK points of one segment, then the few chunk results are
    min/max-scattered per segment: exact and order-independent, without the contention of every
    point atomically updating the same node (the top levels hold all points in one or two nodes).
    """
    nch = (sizes + _BOX_CHUNK - 1) // _BOX_CHUNK
    cseg = np.repeat(np.arange(len(sizes)), nch)
    k = np.arange(int(nch.sum())) - np.repeat(np.concatenate([[0], np.cumsum(nch)[:-1]]), nch)
    cst = seg_start[cseg] + k * _BOX_CHUNK
    clen = np.minimum(_BOX_CHUNK, sizes[cseg] - k * _BOX_CHUNK)
    C = len(cseg)
    cst_dr, clen_dr = _u32(cst), _u32(clen)

    def body(j, *st):
        i = cst_dr + j
        v = [dr.gather(mi.Float, c, i) for c in coords]
        return (j + 1, *[dr.minimum(st[d], v[d]) for d in range(6)],
                *[dr.maximum(st[6 + d], v[d]) for d in range(6)])

    init = ([dr.full(mi.Float, np.inf, C) for _ in range(6)]
            + [dr.full(mi.Float, -np.inf, C) for _ in range(6)])
    res = dr.while_loop((dr.zeros(mi.UInt32, C), *init), lambda j, *st: j < clen_dr, body)
    K = len(sizes)
    lo = [dr.full(mi.Float, np.inf, K) for _ in range(6)]
    hi = [dr.full(mi.Float, -np.inf, K) for _ in range(6)]
    cseg_dr = _u32(cseg)
    for d in range(6):
        dr.scatter_reduce(dr.ReduceOp.Min, lo[d], res[1 + d], cseg_dr)
        dr.scatter_reduce(dr.ReduceOp.Max, hi[d], res[7 + d], cseg_dr)
    dr.eval(lo, hi)
    return (np.stack([a.numpy() for a in lo], 1).astype(np.float64),
            np.stack([a.numpy() for a in hi], 1).astype(np.float64))


def build_slices(x6d, valid, max_slice_size: int) -> Slices:
    """Matrix Slicing: top-down 6D kd-tree until every leaf has <= ``max_slice_size`` points.

    Each round splits every node that is still too large at the centre of the widest axis of its
    bounding box (points with coordinate < centre go left). A node whose points are all identical, or
    whose centre cut would leave one side empty (float rounding), is split into halves of its current
    order instead, so every round strictly shrinks every oversized node and the loop terminates.

    Args:
        x6d: 6D coordinates, see :func:`embed_6d` (tuple of 6 Float, TensorXf (m, 6) or numpy (m, 6)).
        valid: (m,) mask, or True; invalid points get slice id ``INVALID_SLICE``.
        max_slice_size: maximal number of gather points per slice (>= 1).
    """
    if int(max_slice_size) < 1:
        raise LightsliceError(f"build_slices: max_slice_size must be >= 1, got {max_slice_size!r}")
    max_slice_size = int(max_slice_size)
    X = _as_coords(x6d)
    m = dr.width(X[0])
    valid = dr.select(mi.Bool(valid), True, False) & dr.full(mi.Bool, True, m)
    # NaN coordinates would never compare "< centre": they are treated as invalid.
    for c in X:
        valid &= dr.isfinite(c)
    idx = dr.compress(valid)
    mv = dr.width(idx)
    if mv == 0:
        return Slices(dr.full(mi.UInt32, INVALID_SLICE, m), 0, np.zeros((0, 6)), np.zeros(0, np.int64),
                      mi.UInt32(), np.zeros(1, np.int64), 0)
    Xv = [dr.gather(mi.Float, c, idx) for c in X]
    dr.eval(Xv)
    # node order: perm[position] = index of the point among the valid ones; the coordinates Xv are
    # permuted along with it, so that each node is a contiguous range of both
    perm = dr.arange(mi.UInt32, mv)
    starts = np.zeros(1, np.int64)
    counts = np.array([mv], np.int64)
    levels = 0
    while True:
        split = counts > max_slice_size
        if not split.any():
            break
        levels += 1
        starts, counts = _split_nodes(perm, Xv, starts, counts, split)

    r = len(counts)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    order = dr.gather(mi.UInt32, idx, perm)
    sid_pos = dr.repeat(dr.arange(mi.UInt32, r), mi.UInt32(counts.astype(np.uint32)))
    slice_id = dr.full(mi.UInt32, INVALID_SLICE, m)
    dr.scatter(slice_id, sid_pos, order)
    centers = np.zeros((r, 6))
    for d in range(6):
        centers[:, d] = _segment_sum64(Xv[d], offsets[:-1], offsets[1:]) / counts  # Xv is in node order
    dr.eval(slice_id, order)
    return Slices(slice_id, r, centers, counts, order, offsets, levels)


def _split_nodes(perm: mi.UInt32, Xv: list, starts: np.ndarray, counts: np.ndarray,
                 split: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One round of :func:`build_slices`: split every node with ``split`` at the centre of its widest
    axis (by index halves where that cannot separate it), partitioning ``perm`` and ``Xv`` in place.
    Returns the new node starts and counts (children replace their parent, so nodes stay sorted)."""
    sp = np.nonzero(split)[0]
    k = len(sp)
    sizes_sp = counts[sp]
    seg_start = np.concatenate([[0], np.cumsum(sizes_sp)[:-1]])
    total = int(sizes_sp.sum())
    seg = segment_ids(seg_start, total)
    seg_start_dr = mi.UInt32(seg_start.astype(np.uint32))
    local = dr.arange(mi.UInt32, total) - dr.gather(mi.UInt32, seg_start_dr, seg)
    pos = dr.gather(mi.UInt32, mi.UInt32(starts[sp].astype(np.uint32)), seg) + local
    pid = dr.gather(mi.UInt32, perm, pos)
    # coordinates are kept in node order (Xv[d][position]): reading a node is sequential
    coords = [dr.gather(mi.Float, Xv[d], pos) for d in range(6)]
    dr.eval(pid, coords)
    lo_np, hi_np = _segment_bounds(coords, seg_start, sizes_sp)
    ext = hi_np - lo_np
    axis = np.argmax(ext, axis=1)
    rows = np.arange(k)
    centre = (0.5 * (lo_np[rows, axis] + hi_np[rows, axis])).astype(np.float32)
    halves = ext[rows, axis] <= 0  # all points identical: split by index halves

    axis_seg = dr.gather(mi.UInt32, mi.UInt32(axis.astype(np.uint32)), seg)
    coord_axis = coords[0]
    for d in range(1, 6):
        coord_axis = dr.select(axis_seg == d, coords[d], coord_axis)
    coord_axis = mi.Float(coord_axis)
    dr.eval(coord_axis)
    half_size = dr.gather(mi.UInt32, mi.UInt32((sizes_sp // 2).astype(np.uint32)), seg)
    centre_seg = dr.gather(mi.Float, mi.Float(centre), seg)

    seg_last = _u32(seg_start + sizes_sp - 1)

    def left_flags(halves_np, coord_axis=coord_axis, half_size=half_size, centre_seg=centre_seg,
                   seg=seg, local=local, seg_last=seg_last, seg_start_dr=seg_start_dr):
        """Left flags, their exclusive prefix sum and the left count of every node (no atomics:
        a node's count is a difference of the prefix sum, and the top nodes hold all points)."""
        h = dr.gather(mi.Bool, mi.Bool(halves_np), seg)
        left = dr.select(h, local < half_size, coord_axis < centre_seg)
        pre = dr.prefix_sum(mi.UInt32(left))
        dr.eval(left, pre)
        end = dr.gather(mi.UInt32, pre, seg_last) + mi.UInt32(dr.gather(mi.Bool, left, seg_last))
        nleft = end - dr.gather(mi.UInt32, pre, seg_start_dr)
        return left, pre, nleft.numpy().astype(np.int64)

    left, pre, nleft = left_flags(halves)
    bad = (nleft == 0) | (nleft == sizes_sp)
    if bad.any():  # the centre cut left one side empty (float rounding): split those by halves
        left, pre, nleft = left_flags(halves | bad)
    # Stable partition of every node's range: left points first, in their current order.
    rank_left = pre - dr.gather(mi.UInt32, pre, dr.gather(mi.UInt32, seg_start_dr, seg))
    nleft_seg = dr.gather(mi.UInt32, mi.UInt32(nleft.astype(np.uint32)), seg)
    new_local = dr.select(left, rank_left, nleft_seg + local - rank_left)
    new_pos = dr.gather(mi.UInt32, mi.UInt32(starts[sp].astype(np.uint32)), seg) + new_local
    dr.eval(new_pos)
    dr.scatter(perm, pid, new_pos)
    for d in range(6):
        dr.scatter(Xv[d], coords[d], new_pos)
    dr.eval(perm, Xv)
    # Children replace their parent in place, so nodes stay sorted by start.
    reps = np.where(split, 2, 1)
    new_starts = np.repeat(starts, reps)
    new_counts = np.repeat(counts, reps)
    first = np.cumsum(reps) - reps  # index of each parent's first child
    fl, fr = first[sp], first[sp] + 1
    new_counts[fl] = nleft
    new_starts[fr] = starts[sp] + nleft
    new_counts[fr] = counts[sp] - nleft
    return new_starts, new_counts


def neighbors(centers: np.ndarray, k: int, chunk: int = 512) -> np.ndarray:
    """The k nearest *other* slices of every slice by 6D distance between slice centres.

    Brute force over r x r distances in row chunks (fine up to r ~ 10^4). Ties are broken by the
    smaller slice index. If r - 1 < k, every slice gets all r - 1 others (the result has r - 1 columns).

    Returns:
        (r, min(k, r-1)) int64 array, row i sorted by increasing distance from slice i.
    """
    c = np.asarray(centers, dtype=np.float64)
    if c.ndim != 2:
        raise LightsliceError(f"neighbors: centers must be (r, d), got shape {c.shape}")
    if int(k) < 0:
        raise LightsliceError(f"neighbors: k must be >= 0, got {k!r}")
    r = c.shape[0]
    kk = min(int(k), max(r - 1, 0))
    out = np.zeros((r, kk), np.int64)
    if kk == 0:
        return out
    for a in range(0, r, chunk):
        b = min(r, a + chunk)
        d2 = ((c[a:b, None, :] - c[None, :, :]) ** 2).sum(-1)
        d2[np.arange(b - a), np.arange(a, b)] = np.inf  # never its own neighbour
        if kk < r - 1:
            part = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
            kth = np.take_along_axis(d2, part, 1).max(1, keepdims=True)
            # A tie at the k-th distance makes argpartition's choice arbitrary: redo those rows stably.
            amb = (d2 <= kth).sum(1) > kk
            if amb.any():
                part[amb] = np.argsort(d2[amb], axis=1, kind="stable")[:, :kk]
        else:
            part = np.argsort(d2, axis=1, kind="stable")[:, :kk]
        pd = np.take_along_axis(d2, part, 1)
        o = np.lexsort((part, pd), axis=-1)  # by distance, then by index
        out[a:b] = np.take_along_axis(part, o, 1)
    return out


def sample_representatives(slices: Slices, seed: int) -> mi.UInt32:
    """Slice Sampling: one uniformly random member gather point per slice (deterministic per seed).

    Returns:
        (r,) gather-point indices; row i of R is row ``reps[i]`` of A.
    """
    r = slices.count
    if r == 0:
        return mi.UInt32()
    rng = numpy_rng(seed, Stream.SLICE_ROWS)
    sizes = np.asarray(slices.sizes, np.int64)
    local = np.minimum((rng.random(r) * sizes).astype(np.int64), sizes - 1)
    pos = (np.asarray(slices.offsets[:-1], np.int64) + local).astype(np.uint32)
    return dr.gather(mi.UInt32, slices.order, mi.UInt32(pos))


def _hash32(x: mi.UInt32) -> mi.UInt32:
    """A 32-bit integer mix (lowbias32 by C. Wellons) for visualization colours."""
    x = mi.UInt32(x)
    x ^= x >> 16
    x *= 0x7FEB352D
    x ^= x >> 15
    x *= 0x846CA68B
    x ^= x >> 16
    return x


def slice_map_colors(slice_id: mi.UInt32) -> mi.Color3f:
    """A random colour per slice (hash of the id) for rendering a slice map; black for invalid points."""
    sid = mi.UInt32(slice_id)
    h = _hash32(sid)
    chans = [mi.Float((h >> (8 * c)) & 0xFF) * (1.0 / 255.0) * 0.8 + 0.2 for c in range(3)]
    ok = sid != INVALID_SLICE
    return mi.Color3f(*[dr.select(ok, ch, 0.0) for ch in chans])
