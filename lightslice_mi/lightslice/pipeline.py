"""LightSlice's stages as typed steps (the paper's Figure 2), composed by the ``lightslice`` plugin.

    slices   = slice_gather_points(A, max_slice_size)          # 1. matrix slicing: S_i
    reduced  = sample_slices(A, slices, seed, neighbors)       # 2. slice sampling: R (r x n)
    lobes    = split_lobes(A, slices, reduced)                 #    near-specular cones (not in the paper)
    initial  = cluster_columns(reduced.R, n_initial, seed)     # 3. initial clustering: C_k^R
    clusters = refine_slices(reduced.R, slices, initial, ...)  # 4. per-slice refinement: C_k^{L_i}
    estimate = reconstruct(A, slices, clusters, lobes, ...)    # 5. per-slice reconstruction
                                                               #    (+ glossy rows resampled: 5b)

Each step takes and returns small records; :class:`LightSliceResult` keeps what pictures and benchmarks
need from a render (slices, R, the clusters).
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.backend.jit import release_memory
from lightslice_mi.core.kernel import LeaveFor, Row, RowPairs, ShadowRay, TransportMatrix, coherent_order
from lightslice_mi.core.stats import timed
from lightslice_mi.lightslice.clustering import column_norms, initial_clusters
from lightslice_mi.lightslice.cone_sampling import LOBE_SAMPLES, VPL_LOBE_SAMPLES
from lightslice_mi.lightslice.lobes import (
    LOBE_THIN,
    LobeCones,
    cone_candidates,
    cone_groups,
    glossy_without_cone,
    grouped_cone_sums,
    grouped_vpl_cone_sums,
    in_vpl_cone,
    inside_vpl_cone,
    lobe_cones,
    mask_rows,
    only_vpl_cone,
    point_groups,
    vpl_cone_candidates,
    vpl_lobe_cones,
)
from lightslice_mi.lightslice.near_field import NEAR_FIELD, NearField, mask_near, near_field, near_sums
from lightslice_mi.lightslice.planning import use_luminance
from lightslice_mi.lightslice.refinement import PerSliceClusters, SliceSubset, refine_clusters, refine_subset
from lightslice_mi.lightslice.representatives import DefensiveDraws
from lightslice_mi.lightslice.resampling import (
    COMPACT,
    DEFENSIVE,
    ClusterSpread,
    Resampling,
    candidates_for,
    cluster_spreads,
    gp_lobe,
    resample,
    shares_compact,
)
from lightslice_mi.lightslice.slicing import (
    INVALID_SLICE,
    Slices,
    build_slices,
    embed_6d,
    neighbors,
    sample_representatives,
)

#: Normals enter the 6D slicing metric scaled by the scene's mean bounding-box extent / this.
NORMAL_SCALE_DIVISOR = 8.0
#: Automatic slice size: m / TARGET_SLICES gather points (the authors' rule), at least MIN_SLICE_SIZE.
TARGET_SLICES = 300
MIN_SLICE_SIZE = 64


@dataclass
class Reduced:
    """The reduced matrix R: row i is the full row of A at ``reps[i]``, slice i's sampled gather point."""

    R: mi.TensorXf
    reps: mi.UInt32


@dataclass
class GlobalClusters:
    """Initial clusters C_k^R of the columns of R: ``assign[j]`` in 0 .. count - 1."""

    assign: mi.UInt32
    count: int


#: Progress shares of the stages that run only where the frame has glossy gather points or VPLs
#: (:class:`~lightslice_mi.progress.Progress`; reconstruction: 8).
GLOSSY_STAGES = {"lobes": 4.0, "vpl_lobes": 1.0, "glossy_resampling": 4.0}
#: Progress weight of the near-field sums (stage 4c), where ``near_field`` > 0.
NEAR_STAGES = {"near_field": 1.0}


@dataclass
class LobeSplit:
    """Near-specular cones of gather points (``cones``) and of VPLs (``vpl_cones``), with the candidate
    lists per slice; the pairs inside them are summed apart (gather-point cones from draws where
    ``samples`` > 0), and masked out of R and of the reconstruction."""

    cones: LobeCones | None
    vpl_cones: LobeCones | None
    slice_ids: np.ndarray
    c_start: np.ndarray | None = None
    cand: np.ndarray | None = None
    group_id: np.ndarray | None = None  # per gather point: its group of cone gather points
    group_slice: np.ndarray | None = None
    v_start: np.ndarray | None = None
    v_cand: np.ndarray | None = None
    v_group_id: np.ndarray | None = None  # per gather point: its group for the VPL cones' lists
    v_group_slice: np.ndarray | None = None
    masked: int = 0
    #: most candidates a gather point tests per list, beyond which it tests a stratified subset
    #: (:func:`~lightslice_mi.lightslice.lobes.cone_strata`; 0 = all: the exact sums)
    budget: int = 0
    #: keep probability of the pairs in the outer ring of a gather point's cone (1: all)
    ring: float = 1.0
    #: pairs evaluated per gather-point cone, drawn by their estimated value
    #: (:mod:`~lightslice_mi.lightslice.cone_sampling`; 0 = all: the exact sums)
    samples: int = 0
    #: the same per gather point for the pairs inside VPL cones
    vpl_samples: int = 0
    #: the sampled cone sums' thinning outside the inner cones
    #: (:class:`~lightslice_mi.lightslice.lobes.Thinning`; 1: none)
    thin: int = 1

    def in_vpl_cone(self, A: TransportMatrix):
        vc = self.vpl_cones
        return None if vc is None else (lambda i, j, active=True: in_vpl_cone(A, vc, i, j, active))

    def leave_for(self) -> LeaveFor | None:
        """The pairs the lobe stages sum, as a test on an element's own VPL gathers: VPL j in K_i
        (:func:`~lightslice_mi.lightslice.lobes.in_cone`) or gather point i in VPL j's cone
        (:func:`~lightslice_mi.lightslice.lobes.in_vpl_cone`), with i's cone gathered once per row."""
        cones, vc = self.cones, self.vpl_cones
        if cones is None and vc is None:
            return None

        def leave_for(i: mi.UInt32, row: Row):
            if cones is not None:
                axis = dr.gather(mi.Vector3f, cones.axis, i, row.active)
                cos_c = dr.gather(mi.Float, cones.cos, i, row.active)

            def leave(j: mi.UInt32, ray: ShadowRay) -> mi.Bool:
                out = mi.Bool(False)
                if cones is not None:
                    out |= dr.dot(ray.w, axis) >= cos_c
                if vc is not None:
                    out |= inside_vpl_cone(row.it.p - ray.p, dr.gather(mi.Vector3f, vc.axis, j, ray.active),
                                           dr.gather(mi.Float, vc.cos, j, ray.active))
                return out

            return leave

        return leave_for


@dataclass
class LightSliceResult:
    """What one LightSlice render produced besides the image."""

    slices: Slices
    reduced: Reduced
    initial: GlobalClusters
    clusters: PerSliceClusters | None  # None where stages 4-5 ran on other machines
    lobes: LobeSplit | None
    glossy: np.ndarray  # gather points that resample (stage 5b) when ``resampling.active``
    resampling: Resampling


def slice_size(m: int, max_slice_size: int = 0) -> int:
    """The largest slice: ``max_slice_size``, or the automatic m / ``TARGET_SLICES`` rule."""
    return max_slice_size or max(MIN_SLICE_SIZE, -(-m // TARGET_SLICES))


def slice_gather_points(A: TransportMatrix, max_slice_size: int = 0) -> tuple[Slices, int]:
    """Step 1: slices S_i of at most ``max_slice_size`` gather points (0 = the automatic rule)."""
    gp = A.gp
    bbox = A.scene.bbox()
    scale = float(dr.mean(bbox.extents())) / NORMAL_SCALE_DIVISOR if bbox.valid() else 1.0
    x6 = embed_6d(gp.si.p, gp.si.sh_frame.n, gp.valid, scale)
    size = slice_size(gp.m, max_slice_size)
    return build_slices(x6, gp.valid, size), size


def neighbor_count(r: int, num_neighbors: int) -> int:
    """k: the neighbouring slices in every local matrix L_i (at most the r - 1 other slices)."""
    return min(num_neighbors, max(r - 1, 0))


def rows_in_luminance(r: int, num_neighbors: int) -> bool:
    """Whether R holds luminance: when the refinement clusters luminance (L_i of k + 1 rows)."""
    return use_luminance(None, neighbor_count(r, num_neighbors) + 1)


def sample_slices(A: TransportMatrix, slices: Slices, seed: int, num_neighbors: int) -> Reduced:
    """Step 2: one random gather point per slice; its row of A over all n VPLs is a row of R.

    R holds the rows' luminance (C = 1) when the refinement clusters luminance (local matrices of
    ``num_neighbors`` + 1 >= ``LUMINANCE_MIN_ROWS`` rows), RGB otherwise: a third of the memory, and
    the initial clustering then compares the same coordinates the refinement splits.
    """
    reps = sample_representatives(slices, seed)
    mono = rows_in_luminance(slices.count, num_neighbors)
    return Reduced(A.rows_tensor(reps, stage="slice_sampling", mono=mono), reps)


def lobe_lists(A: TransportMatrix, slices: Slices, budget: int = 0, ring: float = 1.0,
               samples: int = 0, vpl_samples: int = 0, thin: int = 1) -> LobeSplit | None:
    """Near-specular cones (:mod:`lightslice_mi.lightslice.lobes`) of gather points and of VPLs, with
    each slice's candidate VPLs (a slice's lists depend on its own gather points only); None where the
    scene has no such lobes."""
    cones, vc = lobe_cones(A.gp), vpl_lobe_cones(A)
    cones = cones if cones is not None and cones.count > 0 else None
    vc = vc if vc is not None and vc.count > 0 else None
    if cones is None and vc is None:
        return None
    r = slices.count
    split = LobeSplit(cones, vc, np.asarray(slices.slice_id).astype(np.int64), budget=budget, ring=ring,
                      samples=samples, vpl_samples=vpl_samples, thin=thin)
    if cones is not None:
        split.c_start, split.cand = cone_candidates(A, cones, split.slice_ids, r)
        split.group_id, split.group_slice = cone_groups(cones, split.slice_ids, r)
    if vc is not None:
        split.v_start, split.v_cand = vpl_cone_candidates(A, vc, split.slice_ids, r)
        split.v_group_id, split.v_group_slice = point_groups(split.slice_ids < r, split.slice_ids)
    return split


def split_lobes(A: TransportMatrix, slices: Slices, reduced: Reduced, budget: int = 0, ring: float = 1.0,
                samples: int = 0, vpl_samples: int = 0, thin: int = 1) -> tuple[Reduced, LobeSplit | None]:
    """:func:`lobe_lists`, and R without the VPLs in each row's gather-point cone or whose VPL cone
    holds it."""
    split = lobe_lists(A, slices, budget, ring, samples, vpl_samples, thin)
    if split is None:
        return reduced, None
    reps_np = np.asarray(reduced.reps).astype(np.int64)
    R = reduced.R
    if split.cones is not None:
        R, split.masked = mask_rows(A, split.cones, R, reps_np, split.c_start, split.cand)
    if split.vpl_cones is not None:
        R, masked = mask_rows(A, split.vpl_cones, R, reps_np, split.v_start, split.v_cand,
                              pred=split.in_vpl_cone(A))
        split.masked += masked
    return Reduced(R, reduced.reps), split


def cluster_columns(R: mi.TensorXf, count: int, seed: int) -> GlobalClusters:
    """Step 3: the columns of R in ``count`` clusters by the cost of eqs. (1)-(2)."""
    assign, n = initial_clusters(R, max(1, count), seed)
    return GlobalClusters(assign, int(n))


def slice_neighbors(slices: Slices, num_neighbors: int) -> np.ndarray:
    """(r, k) the k = :func:`neighbor_count` nearest slices of every slice (their rows join L_i)."""
    r = slices.count
    k = neighbor_count(r, num_neighbors)
    return neighbors(slices.centers, k) if k > 0 else np.zeros((r, 0), np.int64)


def refine_slices(R: mi.TensorXf, slices: Slices, initial: GlobalClusters, columns: int, num_neighbors: int,
                  seed: int, num_reps: int, local_share: float,
                  defensive: DefensiveDraws | None = None) -> tuple[PerSliceClusters, int]:
    """Step 4: per slice, split C_k^R on L_i (its rows and its neighbours') up to ``columns`` clusters,
    with ``num_reps`` representatives each (``defensive``: the glossy candidates' slots); returns the
    clusters and the neighbour count used."""
    nb = slice_neighbors(slices, num_neighbors)
    return refine_clusters(R, nb, initial.assign, columns, seed, num_reps=num_reps,
                           local_share=local_share, defensive=defensive), nb.shape[1]


def reconstruction_pairs(A: TransportMatrix, slices: Slices, clusters: PerSliceClusters, glossy: np.ndarray,
                         res: Resampling, lobes: LobeSplit | None,
                         near: NearField | None = None,
                         spread: ClusterSpread | None = None) -> tuple[RowPairs, LeaveFor, mi.UInt32]:
    """Step 5's (gather point, slot) -> (representative, weight, mask) map, the pairs it leaves to
    the lobe cones and the near field, and its row order (:func:`~lightslice_mi.core.kernel.coherent_order`
    by slice and sample), for :meth:`~lightslice_mi.core.kernel.TransportMatrix.accumulate_rows`.

    Gather point i (sample t = i mod s) of slice S uses the t-th representative of each of S's
    clusters; the glossy gather points ``glossy`` are left to step 5b where ``res`` is active,
    except for their compact clusters where step 5b would take the same representative
    (:func:`~lightslice_mi.lightslice.resampling.shares_compact`, ``spread`` its
    :func:`~lightslice_mi.lightslice.resampling.cluster_spreads`)."""
    gp = A.gp
    c_max, s, S = clusters.c_max, gp.spp, clusters.num_reps
    slice_id = slices.slice_id
    rep_col, rep_w = clusters.rep_col, clusters.rep_weight
    own = res.active and len(glossy) > 0
    fused = own and shares_compact(res, spread)
    if own:
        resampled = dr.zeros(mi.Bool, gp.m)
        dr.scatter(resampled, True, mi.UInt32(glossy.astype(np.uint32)))

    def pairs_for(i: mi.UInt32, row: Row):
        sl = dr.gather(mi.UInt32, slice_id, i)
        ok_i = sl != INVALID_SLICE
        if own:
            r = dr.gather(mi.Bool, resampled, i, ok_i)
            if fused:
                x, lobe = row.it.p, gp_lobe(spread, i, ok_i & r)
            else:
                ok_i &= ~r
        base = sl * dr.opaque(mi.UInt32, c_max)
        t = i % dr.opaque(mi.UInt32, s)

        def pairs(kk: mi.UInt32):
            ok = ok_i
            if fused:
                m = candidates_for(spread, x, i, base + kk, res.M, res.compact, ok & r, lobe)
                ok &= ~r | (m == 1)
            slot = (base + kk) * dr.opaque(mi.UInt32, S) + t
            w = dr.gather(mi.Float, rep_w, slot, ok)
            j = dr.gather(mi.UInt32, rep_col, slot, ok)
            return j, w, ok & (w > 0)

        return pairs

    lobe_leave = lobes.leave_for() if lobes is not None else None

    def leave_for(i: mi.UInt32, row: Row):
        # the lobe part sum_{j in K_i} A(i, j) and the VPL cones' pairs are summed (or sampled)
        # below, the near field's pairs by stage 4c
        lobe = lobe_leave(i, row) if lobe_leave is not None else None

        def leave(j: mi.UInt32, ray: ShadowRay) -> mi.Bool:
            out = lobe(j, ray) if lobe is not None else mi.Bool(False)
            if near is not None:
                out |= near.holds_at(row.it.p, ray.p, ray.is_dir)
            return out

        return leave

    sl_np = np.asarray(slice_id)
    keep = sl_np != INVALID_SLICE
    if own and not fused:
        keep[glossy] = False
    return pairs_for, leave_for, coherent_order(s, sl_np, keep)


def reconstruct(A: TransportMatrix, slices: Slices, clusters: PerSliceClusters, glossy: np.ndarray,
                res: Resampling, lobes: LobeSplit | None, seed: int,
                times: dict[str, float], near: NearField | None = None) -> tuple[mi.Spectrum, int]:
    """Step 5: every gather point's sum over its slice's cluster representatives
    (:func:`reconstruction_pairs`); only S's rows of those columns are traced. Then the lobe cones'
    exact sums, the near fields' exact sums (stage 4c, where ``near``), and step 5b: the glossy
    gather points resample each cluster's candidates by their own lobe
    (:mod:`~lightslice_mi.lightslice.resampling`). Returns the estimate and the number of lobe
    pairs."""
    gp = A.gp
    c_max, s = clusters.c_max, gp.spp
    slice_id = slices.slice_id
    rep_col, rep_w = clusters.rep_col, clusters.rep_weight
    cones = lobes.cones if lobes is not None else None
    in_vc = lobes.in_vpl_cone(A) if lobes is not None else None
    spread = None
    if res.active and c_max > 0:
        with timed(times, "glossy_resampling"):
            spread = cluster_spreads(A, glossy, rep_col, rep_w, c_max, s, res)
    pairs_for, leave_for, order = reconstruction_pairs(A, slices, clusters, glossy, res, lobes, near, spread)
    with timed(times, "reconstruction"):
        estimate = A.accumulate_rows(c_max, pairs_for, order, stage="reconstruction",
                                     leave_for=leave_for) if c_max > 0 \
            else dr.zeros(mi.Spectrum, gp.m)
    lobe_pairs = 0
    if cones is not None:
        with timed(times, "lobes", A.progress):
            lobe_pairs = grouped_cone_sums(A, cones, lobes.group_id, lobes.group_slice, lobes.c_start,
                                           lobes.cand, estimate, budget=lobes.budget, seed=seed,
                                           ring=lobes.ring, samples=lobes.samples, thin=lobes.thin)
    if in_vc is not None:
        with timed(times, "vpl_lobes", A.progress):
            lobe_pairs += grouped_vpl_cone_sums(A, lobes.vpl_cones, lobes.v_group_id, lobes.v_group_slice,
                                                lobes.v_start, lobes.v_cand, estimate,
                                                only_vpl_cone(A, lobes.vpl_cones, cones),
                                                budget=lobes.budget, seed=seed, samples=lobes.vpl_samples,
                                                cones=cones)
    if near is not None:
        with timed(times, "near_field", A.progress):
            # its pairs are counted in the stage's stats (near_field_rays), not as lobe pairs; the
            # lobe cones' pairs are summed above
            near_sums(A, near, np.asarray(slice_id), slices.count, estimate,
                      lobes.leave_for() if lobes is not None else None)
    if res.active and c_max > 0:
        # the resampled gather points have no cone of their own (glossy_without_cone); a chosen VPL
        # whose cone holds the gather point is dropped after the choice, the pair being summed above;
        # a candidate in the near field gets no weight (it would win the choice and be dropped)
        with timed(times, "glossy_resampling"):
            resample(A, glossy, slice_id, rep_col, rep_w, c_max, s, res, seed, estimate, INVALID_SLICE,
                     exclude=in_vc, near=near, spread=spread)
    return estimate, lobe_pairs


# -- the whole pipeline, and its per-slice half on some slices ------------------------------------
@dataclass(frozen=True)
class Settings:
    """The ``lightslice`` plugin's properties that the stages read."""

    columns: int
    max_slice_size: int
    neighbors: int
    initial_fraction: float
    local_share: float
    lobes: bool
    glossy_samples: int
    glossy_candidates: int
    lobe_candidates: int = 0
    lobe_ring: float = 1.0
    glossy_compact: float = COMPACT
    lobe_samples: int = LOBE_SAMPLES
    vpl_lobe_samples: int = VPL_LOBE_SAMPLES
    glossy_defensive: float = DEFENSIVE
    near_field: float = NEAR_FIELD
    lobe_thin: int = LOBE_THIN

    def resampling(self, glossy: np.ndarray) -> Resampling:
        """K choices of M candidates per cluster where the frame has glossy gather points (5b)."""
        return (Resampling(self.glossy_samples, self.glossy_candidates, self.glossy_compact,
                           self.glossy_defensive) if len(glossy) else Resampling())


@dataclass
class GlobalStages:
    """Stages 1-3, which need every gather point or every row of R: the slices S_i (largest
    ``max_size``), R (lobe-masked), the lobe lists, the clusters C_k^R, and the glossy gather points
    with how they resample."""

    slices: Slices
    max_size: int
    reduced: Reduced
    lobes: LobeSplit | None
    initial: GlobalClusters
    glossy: np.ndarray
    res: Resampling
    near: NearField | None = None


@dataclass
class SliceEstimate:
    """Stages 4-5 on some slices: the estimate of their gather points' row sums, the clusters with a
    representative per slice, the neighbour count k, the lobe pairs traced, the refinement's
    counters, and the clusters themselves (pictures; None where the slices ran elsewhere)."""

    estimate: mi.Spectrum
    num_clusters: np.ndarray
    neighbors: int
    lobe_pairs: int
    clustering: dict
    clusters: PerSliceClusters | None = None


def global_stages(A: TransportMatrix, settings: Settings, seed: int, times: dict[str, float]) -> GlobalStages:
    """Steps 1-3: slicing, slice sampling (R), the lobe split, the initial clustering."""
    with timed(times, "slicing", A.progress):
        slices, max_size = slice_gather_points(A, settings.max_slice_size)
    with timed(times, "slice_sampling", A.progress):
        reduced = sample_slices(A, slices, seed, settings.neighbors)
    lobes = None
    with timed(times, "lobe_setup", A.progress):
        if settings.lobes:
            reduced, lobes = split_lobes(A, slices, reduced, settings.lobe_candidates, settings.lobe_ring,
                                         settings.lobe_samples, settings.vpl_lobe_samples, settings.lobe_thin)
    near = near_field(A, settings.near_field)
    if near is not None:
        with timed(times, "lobe_setup", A.progress):
            reduced = Reduced(mask_near(A, near, reduced.R, np.asarray(reduced.reps).astype(np.int64))[0],
                              reduced.reps)
    with timed(times, "initial_clustering", A.progress):
        initial = cluster_columns(reduced.R, int(round(settings.initial_fraction * settings.columns)), seed)
    # glossy gather points without a lobe cone resample K choices of M candidates per cluster
    glossy = glossy_without_cone(A.gp, lobes.cones if lobes is not None else None)
    res = settings.resampling(glossy)
    skip = getattr(A.progress, "skip", None)
    if skip is not None:
        runs = {"lobes": lobes is not None and lobes.cones is not None,
                "vpl_lobes": lobes is not None and lobes.vpl_cones is not None,
                "glossy_resampling": res.active, "near_field": near is not None}
        skip([s for s in (*GLOSSY_STAGES, *NEAR_STAGES) if not runs[s]])
    return GlobalStages(slices, max_size, reduced, lobes, initial, glossy, res, near)


def slice_stages(A: TransportMatrix, g: GlobalStages, settings: Settings, seed: int,
                 times: dict[str, float]) -> SliceEstimate:
    """Steps 4-5 on every slice: refinement, then reconstruction (lobe sums and 5b included)."""
    release_memory()  # the refinement's batches and the reconstruction reuse nothing of stages 1-3
    with timed(times, "refinement", A.progress):
        clusters, k = refine_slices(g.reduced.R, g.slices, g.initial, settings.columns, settings.neighbors,
                                    seed, g.res.slots(A.gp.spp), settings.local_share,
                                    g.res.defensive_draws(A))
    release_memory()
    estimate, lobe_pairs = reconstruct(A, g.slices, clusters, g.glossy, g.res, g.lobes, seed, times, g.near)
    return SliceEstimate(estimate, clusters.num_clusters, k, lobe_pairs, clusters.stats, clusters)


@dataclass
class SliceTask:
    """Steps 4-5's input for the slices ``subset.slice_ids`` (consecutive ids) of a frame: their
    gather points slice by slice (``gather_points``, ``sizes`` per slice), the rows of R their local
    matrices use (``rows``, u x n x C, numpy) with each slice's L_i as indices into them
    (``local_rows``, its own row first), and the global clusters C_k^R (``assign``)."""

    subset: SliceSubset
    gather_points: np.ndarray
    sizes: np.ndarray
    rows: np.ndarray
    local_rows: np.ndarray
    assign: np.ndarray

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in (self.gather_points, self.sizes, self.rows, self.local_rows,
                                          self.assign, self.subset.slice_ids, self.subset.column_norms)))


def make_tasks(g: GlobalStages, settings: Settings, count: int) -> list[SliceTask]:
    """The slices in at most ``count`` tasks of consecutive slice ids (the kd-tree's order, so a task's
    slices are neighbours and share rows of L_i) with about equal numbers of gather points."""
    slices = g.slices
    r = slices.count
    nb = slice_neighbors(slices, settings.neighbors)
    L = np.concatenate([np.arange(r)[:, None], nb.astype(np.int64)], axis=1)
    R = g.reduced.R.numpy()
    norms = np.asarray(column_norms(g.reduced.R), np.float32)
    assign = np.asarray(g.initial.assign, np.uint32)
    order = np.asarray(slices.order, np.uint32)
    offsets = np.asarray(slices.offsets, np.int64)
    sizes = np.asarray(slices.sizes, np.int64)
    ends = np.searchsorted(np.cumsum(sizes), np.linspace(0, sizes.sum(), max(1, count) + 1)[1:-1])
    bounds = np.unique(np.concatenate([[0], ends + 1, [r]]).clip(0, r))
    tasks = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        used = np.unique(L[a:b])
        tasks.append(SliceTask(SliceSubset(np.arange(a, b), r, norms), order[offsets[a]:offsets[b]],
                               sizes[a:b].astype(np.uint32), R[used], np.searchsorted(used, L[a:b]), assign))
    return tasks


def task_stages(A: TransportMatrix, task: SliceTask, settings: Settings, seed: int,
                times: dict[str, float]) -> tuple[np.ndarray, SliceEstimate]:
    """Steps 4-5 for one :class:`SliceTask` on a rebuilt copy of the frame's A (a worker's): returns
    the values (C x len(gather_points), numpy, in the task's order), which are those
    :func:`slice_stages` gives the same gather points, and the task's :class:`SliceEstimate`."""
    gp = A.gp
    b = len(task.subset.slice_ids)
    # the task's slices renumbered 0 .. b - 1; every other gather point is outside the task
    local = np.full(gp.m, INVALID_SLICE, np.uint32)
    local[task.gather_points] = np.repeat(np.arange(b, dtype=np.uint32), task.sizes)
    offsets = np.concatenate([[0], np.cumsum(task.sizes.astype(np.int64))])
    slices = Slices(mi.UInt32(local), b, np.zeros((b, 6)), task.sizes.astype(np.int64),
                    mi.UInt32(task.gather_points), offsets)
    lobes = None
    with timed(times, "lobe_setup"):
        if settings.lobes:
            lobes = lobe_lists(A, slices, settings.lobe_candidates, settings.lobe_ring, settings.lobe_samples,
                               settings.vpl_lobe_samples, settings.lobe_thin)
    glossy = glossy_without_cone(gp, lobes.cones if lobes is not None else None)
    res = settings.resampling(glossy)  # decided on the whole frame's gather points, as stage 3 does
    glossy = glossy[local[glossy] != INVALID_SLICE]
    with timed(times, "refinement"):
        clusters = refine_subset(mi.TensorXf(task.rows), task.local_rows, task.subset, mi.UInt32(task.assign),
                                 settings.columns, seed, res.slots(gp.spp), settings.local_share,
                                 res.defensive_draws(A))
    release_memory()
    estimate, lobe_pairs = reconstruct(A, slices, clusters, glossy, res, lobes, seed, times,
                                       near_field(A, settings.near_field))
    values = np.asarray(dr.gather(type(estimate), estimate, mi.UInt32(task.gather_points)))
    est = SliceEstimate(estimate, clusters.num_clusters, task.local_rows.shape[1] - 1, lobe_pairs,
                        clusters.stats)
    return np.ascontiguousarray(values, np.float32), est
