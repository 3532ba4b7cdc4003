"""``<integrator type="lightslice">``: LightSlice, matrix slice sampling (Ou & Pellacini 2011)."""

from __future__ import annotations

import time
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.integrators.base import BASE_NAMES, ManyLightsIntegrator
from lightslice_mi.integrators.properties import Prop, parameter_table
from lightslice_mi.io.pictures import matrix_picture, slice_map_picture
from lightslice_mi.lightslice.clustering import PerSliceClusters, initial_clusters, refine_clusters
from lightslice_mi.lightslice.lobes import (
    cone_candidates,
    cone_sums,
    extra_representatives,
    glossy_without_cone,
    in_cone,
    in_vpl_cone,
    lobe_cones,
    mask_rows,
    vpl_cone_candidates,
    vpl_lobe_cones,
)
from lightslice_mi.lightslice.slicing import (
    INVALID_SLICE,
    Slices,
    build_slices,
    embed_6d,
    neighbors,
    sample_representatives,
)


class LightSliceIntegrator(ManyLightsIntegrator):
    PROPERTIES = (
        Prop("columns", int, 500, "Cluster budget per slice (representative columns per slice); the\n"
             "paper uses 400.", 1, 1_000_000),
        Prop("max_slice_size", int, 0, "Largest number of gather points in one slice; 0 = automatic,\n"
             "max(64, m / 300) for m gather points (the authors' rule), i.e. about 300 slices.", 0, 1 << 30),
        Prop("neighbors", int, 8, "Neighbouring slices whose rows join L_i.", 0, 1024),
        Prop("initial_fraction", float, 0.3, "Initial (global) clusters as a fraction of ``columns``.",
             0.0, 1.0, low_open=True),
        Prop("local_share", float, 0.8, "Share of a representative's draw probability that follows its\n"
             "local norm ||L_j^i|| instead of the global ||R_j|| (0 = the paper's global norm; step 5).",
             0.0, 1.0, high_open=True),
        Prop("lobes", bool, True, "Sum the VPLs inside near-specular lobes of gather points, and the\n"
             "gather points inside those of VPLs, exactly (see above); false = the paper's pipeline."),
        Prop("glossy_samples", int, 4, "Representatives per cluster averaged by glossy gather points\n"
             "without a lobe cone (see above); 1 = one, as in the paper.", 1, 64),
    )
    __doc__ = r"""LightSlice: the paper's five stages (Figure 2) on the shared transport matrix A.

    1. **Matrix slicing** (:func:`~lightslice_mi.lightslice.slicing.build_slices`): gather points
       embedded in 6D (position, normal x mean bounding-box extent / 8), split by a kd-tree along the
       widest axis until a slice S_i holds at most ``max_slice_size`` gather points.
    2. **Slice sampling**: one random gather point per slice; its full row of A over all n VPLs is row
       i of the reduced matrix R (r x n). R includes the gather point's BSDF (the authors' code leaves
       it out), so that on glossy materials the norms ||R_j|| follow the actual contributions.
    3. **Initial light clustering** (:func:`~lightslice_mi.lightslice.clustering.initial_clusters`):
       the columns of R clustered with the cost of eqs. (1)-(2),
       d(p, q) = ||R_p|| ||R_q|| ||R̄_p - R̄_q||^2, by Hasan et al.'s multi-set sampling into
       ``initial_fraction`` x ``columns`` clusters C_k^R.
    4. **Per-slice refinement** (:func:`~lightslice_mi.lightslice.clustering.refine_clusters`): per
       slice the local matrix L_i (rows of S_i and of its ``neighbors`` nearest slices); the
       highest-cost cluster is split until the slice has ``columns`` clusters C_k^{L_i}, all slices in
       lock step. With enough rows the columns of L_i are clustered by their luminance (k+1
       coordinates instead of 3(k+1)).
    5. **Per-slice reconstruction**: spp representatives per cluster C_k^{L_i}, drawn with probability
       p_j proportional to (1 - a) ||R_j|| / sum ||R|| + a ||L_j^i|| / sum ||L^i||, a = ``local_share``,
       weight 1 / p_j (the paper: a = 0, weight (sum_{p in C} ||R_p||) / ||R_j||); sample t of a pixel
       uses representative t, and only the slice's own rows of each representative column are traced.
       The local norm follows the rows the slice's gather points resemble, so a VPL that is bright only
       in some other slice's row is not drawn often here; the global part keeps every column with
       ||R_j|| > 0 drawable, so the estimate stays unbiased.

    Near-specular gather points (``lobes``, :mod:`~lightslice_mi.lightslice.lobes`; not in the paper,
    whose section 5 names glossy materials as LightSlice's limit): where a gather point's BSDF has a
    narrow lobe, the VPLs inside a cone K_i about its mirror direction are summed exactly and
    LightSlice estimates the rest of the row (R's rows are masked by their gather point's cone, and a
    representative inside K_i contributes nothing). The same holds transposed for the gather points
    inside the emission-lobe cone of a glossy VPL. Glossy gather points whose lobe is too wide for a
    cone average ``glossy_samples`` independent representatives per cluster instead of one.
    Lambertian scenes have none of these and render as without. The measurements behind each default
    are in ``docs/design.md``.

""" + parameter_table(PROPERTIES, BASE_NAMES) + """
    .. tabs::

        .. code-tab:: python

            import lightslice_mi  # registers the plugins
            import mitsuba as mi

            scene = mi.load_file("scene.xml")
            integrator = mi.load_dict({"type": "lightslice", "num_vpls": 300_000, "columns": 500})
            image = mi.render(scene, integrator=integrator, spp=4)
    """

    plugin_name = "lightslice"

    def __init__(self, props: mi.Properties) -> None:
        super().__init__(props)
        self.last_slices: Slices | None = None
        self.last_R: mi.TensorXf | None = None
        self.last_assign: np.ndarray | None = None
        self.last_clusters: PerSliceClusters | None = None

    # ---------------------------------------------------------------------------------------------
    def solve(self, A: TransportMatrix, seed: int, stats: dict[str, Any]) -> mi.Spectrum:
        gp = A.gp
        times: dict[str, float] = {}
        if self.columns >= A.n:
            # A budget of every column: each VPL is its own cluster with weight 1 in every slice,
            # i.e. the exact row sums; no slicing or clustering can do better.
            t0 = time.perf_counter()
            estimate = A.row_sums(stage="reconstruction")
            times["reconstruction"] = time.perf_counter() - t0
            stats.update(slices=0, rows=0, columns=self.columns, exact=True, times=times)
            return estimate

        # 1. Matrix slicing.
        t0 = time.perf_counter()
        extent = A.scene.bbox().extents()
        scale = float(dr.mean(extent)) / 8.0 if A.scene.bbox().valid() else 1.0
        x6 = embed_6d(gp.si.p, gp.si.sh_frame.n, gp.valid, scale)
        max_size = self.max_slice_size or max(64, -(-gp.m // 300))
        slices = build_slices(x6, gp.valid, max_size)
        r = slices.count
        times["slicing"] = time.perf_counter() - t0

        # 2. Slice sampling: R = rows of A at one random gather point per slice.
        t0 = time.perf_counter()
        reps = sample_representatives(slices, seed)
        R = A.rows_tensor(reps, stage="slice_sampling")
        times["slice_sampling"] = time.perf_counter() - t0

        # 4b. Near-specular lobes: R's rows without the VPLs in their gather point's lobe cone K_i.
        t0 = time.perf_counter()
        cones = lobe_cones(gp) if self.lobes else None
        # ... and of the VPLs: gather points inside a glossy VPL's emission-lobe cone
        vc = vpl_lobe_cones(A) if self.lobes else None
        cones = cones if cones is not None and cones.count > 0 else None
        vc = vc if vc is not None and vc.count > 0 else None
        lobe_pairs = masked = 0
        if cones is not None or vc is not None:
            sid_np = np.asarray(slices.slice_id).astype(np.int64)
            reps_np = np.asarray(reps).astype(np.int64)
        if cones is not None:
            c_start, cand = cone_candidates(A, cones, sid_np, r)
            R, masked = mask_rows(A, cones, R, reps_np, c_start, cand)
        if vc is not None:
            v_start, v_cand = vpl_cone_candidates(A, vc, sid_np, r)

            def in_vc(i, j, active=True):
                return in_vpl_cone(A, vc, i, j, active)

            R, m2 = mask_rows(A, vc, R, reps_np, v_start, v_cand, pred=in_vc)
            masked += m2
        times["lobe_setup"] = time.perf_counter() - t0

        # 3. Initial (global) light clustering of the columns of R.
        t0 = time.perf_counter()
        n_init = max(1, int(round(self.initial_fraction * self.columns)))
        assign, n_global = initial_clusters(R, n_init, seed)
        times["initial_clustering"] = time.perf_counter() - t0

        # 4. Per-slice refinement on L_i, all slices in lock step (+ representatives, step 5a).
        t0 = time.perf_counter()
        k = min(self.neighbors, max(r - 1, 0))
        nb = neighbors(slices.centers, k) if k > 0 else np.zeros((r, 0), np.int64)
        # glossy gather points without a lobe cone average K = glossy_samples representatives per cluster
        glossy = glossy_without_cone(gp, cones)
        K = self.glossy_samples if len(glossy) else 1
        extra = mi.Bool(False)
        if K > 1:
            extra = dr.zeros(mi.Bool, gp.m)
            dr.scatter(extra, True, mi.UInt32(glossy.astype(np.uint32)))
        clusters = refine_clusters(R, nb, assign, self.columns, seed, num_reps=gp.spp * K,
                                   local_share=self.local_share)
        times["refinement"] = time.perf_counter() - t0

        # 5. Per-slice reconstruction: gather point i (sample t = i mod s) of slice S uses the t-th
        # representative of each of S's clusters; only S's rows of those columns are traced.
        t0 = time.perf_counter()
        c_max, s, S = clusters.c_max, gp.spp, clusters.num_reps
        slice_id = slices.slice_id
        rep_col, rep_w = clusters.rep_col, clusters.rep_weight

        def pairs(i: mi.UInt32, kk: mi.UInt32):
            sl = dr.gather(mi.UInt32, slice_id, i)
            ok = sl != INVALID_SLICE
            t = i % dr.opaque(mi.UInt32, s)
            slot = (sl * dr.opaque(mi.UInt32, c_max) + kk) * dr.opaque(mi.UInt32, S) + t
            w = dr.gather(mi.Float, rep_w, slot, ok)
            if K > 1:
                w = dr.select(dr.gather(mi.Bool, extra, i), w * (1.0 / K), w)
            j = dr.gather(mi.UInt32, rep_col, slot, ok)
            if cones is not None:
                # the lobe part sum_{j in K_i} A(i, j) is summed exactly below
                ok &= ~in_cone(A, cones, i, j, ok)
            if vc is not None:
                ok &= ~in_vc(i, j, ok)
            return j, w, ok & (w > 0)

        estimate = A.accumulate(c_max, pairs, stage="reconstruction") if c_max > 0 \
            else dr.zeros(mi.Spectrum, gp.m)
        times["reconstruction"] = time.perf_counter() - t0
        if cones is not None:
            t0 = time.perf_counter()
            lobe_pairs = cone_sums(A, cones, sid_np, c_start, cand, estimate)
            times["lobes"] = time.perf_counter() - t0
        if vc is not None:
            t0 = time.perf_counter()

            def only_vc(i, j):
                hit = in_vc(i, j)
                return hit & ~in_cone(A, cones, i, j, hit) if cones is not None else hit

            all_g = np.nonzero(sid_np < r)[0]
            vpl_pairs = cone_sums(A, vc, sid_np, v_start, v_cand, estimate, stage="vpl_lobes",
                                  pred=only_vc, gids=all_g)
            lobe_pairs += vpl_pairs
            times["vpl_lobes"] = time.perf_counter() - t0
        if K > 1 and c_max > 0:
            t0 = time.perf_counter()
            extra_representatives(
                A, glossy, slice_id, rep_col, rep_w, c_max, s, K, estimate, INVALID_SLICE,
                exclude=in_vc if vc is not None else None)
            times["glossy_samples"] = time.perf_counter() - t0

        stats.update(
            slices=r, rows=r, columns=self.columns, global_clusters=int(n_global),
            avg_clusters_per_slice=float(np.mean(clusters.num_clusters)) if r else 0.0,
            max_slice_size=max_size, neighbors=k, initial_fraction=self.initial_fraction,
            lobe_gather_points=cones.count if cones is not None else 0,
            lobe_elements=lobe_pairs, lobe_masked=masked,
            glossy_gather_points=int(len(glossy)) if K > 1 else 0, glossy_samples=K,
            clustering=clusters.stats, times=times,
        )
        self.last_slices = slices
        self.last_R = R
        self.last_assign = np.asarray(assign)
        self.last_clusters = clusters
        return estimate

    # -- pictures ---------------------------------------------------------------------------------
    def slice_map(self) -> np.ndarray:
        """The last render's slices, one colour each (paper Fig. 3, last column), as uint8 H x W x 3."""
        if self.last_slices is None or self.last_gather is None:
            raise RuntimeError("slice_map(): render a scene first")
        return slice_map_picture(self.last_slices.slice_id, self.last_gather)

    def matrix_picture(self) -> np.ndarray:
        """The last render's reduced matrix R (rows = slices, columns = VPLs by cluster), uint8."""
        if self.last_R is None:
            raise RuntimeError("matrix_picture(): render a scene first")
        return matrix_picture(self.last_R.numpy(), self.last_assign)


mi.register_integrator("lightslice", lambda props: LightSliceIntegrator(props))
