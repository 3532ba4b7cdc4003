"""MRCS's clustering (Hasan, Pellacini & Bala 2007) from LightSlice's kernels: one global partition.

MRCS clusters the columns of R once for the whole image: sampling clustering (the same kernel as
LightSlice's initial clustering), then top-down splitting of the highest-cost cluster, which is the
per-slice refinement applied to a single "slice" whose local matrix is all of R (randomly projected,
as in the authors' code). Representatives are drawn as in LightSlice
(:mod:`lightslice_mi.lightslice.representatives`).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.rng import Stream, numpy_rng
from lightslice_mi.errors import LightsliceError
from lightslice_mi.lightslice.arrays import check_reduced
from lightslice_mi.lightslice.clustering import column_norms, count_sketch
from lightslice_mi.lightslice.planning import DEFAULT_MIN_LOCAL_SHARE
from lightslice_mi.lightslice.refinement import (
    DEFAULT_CUT_SAMPLE,
    PerSliceClusters,
    check_num_reps,
    run_batches,
)
from lightslice_mi.lightslice.split_kernels import DEFAULT_BINS


def select_representatives_global(R: mi.TensorXf, assign: mi.UInt32, num_reps: int, seed: int,
                                  stratified: bool = True) -> PerSliceClusters:
    """MRCS reconstruction: one cluster set for the whole image, ``num_reps`` representatives per cluster.

    Same probability and weights as :func:`refine_clusters` (probability ||R_j||, weight
    sum_{p in C} ||R_p|| / ||R_j||), returned as a :class:`PerSliceClusters` with a single "slice"
    (r = 1): index ``k*s + t``. With ``stratified`` (the default) the s draws of a cluster are
    systematic (:func:`~lightslice_mi.lightslice.representatives.draw_representatives`): the s samples
    of a pixel, which use representatives t = 0..s-1, then cover each of the image's few large
    clusters evenly instead of drawing its columns independently.
    """
    r, n = check_reduced(R)
    num_reps = check_num_reps(num_reps, seed)
    rows = np.zeros((1, 1), np.int64)  # local rows are irrelevant without refinement
    return run_batches(R, rows, assign, budget=0, seed=seed, num_reps=num_reps, batch_slices=1,
                       stratified=bool(stratified))


def projected_matrix(R: mi.TensorXf, proj_dim: int, seed: int) -> mi.TensorXf:
    """(ceil(D/3), n, 3) tensor whose column p is ||R_p|| * (count-sketch projection of R̄_p to D dims):
    the reduced columns in D dimensions with exact norms, as MRCS clusters them."""
    r, n = check_reduced(R)
    w = column_norms(R)
    rng = numpy_rng(seed, Stream.MRCS_SPLIT)
    P, D = count_sketch(R, w, int(proj_dim), rng)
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
    r, n = check_reduced(R)
    if int(target_count) < 1:
        raise LightsliceError(f"split_clusters_global: target_count must be >= 1, got {target_count!r}")
    if proj_dim is not None and int(proj_dim) < 1:
        raise LightsliceError(f"split_clusters_global: proj_dim must be >= 1 or None, got {proj_dim!r}")
    if proj_dim is not None and 3 * r > int(proj_dim):
        R = projected_matrix(R, int(proj_dim), seed)
        r = R.shape[0]
    rows = np.arange(r, dtype=np.int64)[None, :]
    res = run_batches(R, rows, assign, budget=int(target_count), seed=seed, num_reps=1, batch_slices=1,
                      nbins=int(nbins), want_assign=True, min_share=float(min_local_share),
                      sample=int(cut_sample))
    a = res.assignment[0]
    return mi.UInt32(a), int(a.max()) + 1
