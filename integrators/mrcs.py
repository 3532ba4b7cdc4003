"""``<integrator type="mrcs">``: Matrix Row-Column Sampling (Hasan, Pellacini & Bala 2007)."""

from __future__ import annotations

import time
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np
from lightslice_mi.integrators.base import BASE_NAMES, ManyLightsIntegrator
from lightslice_mi.integrators.properties import Prop, parameter_table

from lightslice_mi.core.budget import ELEMENT_BYTES
from lightslice_mi.core.kernel import TransportMatrix, coherent_order
from lightslice_mi.io.pictures import matrix_picture
from lightslice_mi.lightslice.clustering import initial_clusters
from lightslice_mi.mrcs.clustering import select_representatives_global, split_clusters_global
from lightslice_mi.mrcs.rows import stratified_rows


class MRCSIntegrator(ManyLightsIntegrator):
    PROPERTIES = (
        Prop("rows", int, 300, "Sampled rows (the authors' default is 300).", 1, 1_000_000),
        Prop("columns", int, 900, "Number of clusters, i.e. representative columns (authors: 900).",
             1, 10_000_000),
    )
    __doc__ = r"""Matrix Row-Column Sampling: one global light clustering, full columns rendered.

    1. ``rows`` rows of A sampled stratified over the image (a jittered grid of pixels), each a full row
       over all n VPLs (shadow rays): the reduced matrix R.
    2. The columns of R clustered into ``columns`` clusters as Hasan et al. do: about 2/3 of the budget
       by sampling clustering with the cost of eq. (2) (the same kernel as LightSlice's initial
       clustering), the rest by top-down splitting of the highest-cost cluster (LightSlice's split
       kernel applied to the whole of R).
    3. s = spp representatives per cluster, each drawn proportional to ||R_j|| with weight
       (sum_{p in C} ||R_p||) / ||R_j||; sample t of every pixel uses representative t, and every
       representative is rendered as a full column (all pixels). The s draws of a cluster are
       stratified (one uniform u, sample t takes u + t/s mod 1), so a pixel's s samples cover
       each cluster evenly; each draw alone keeps its probability, so the estimate stays unbiased.

""" + parameter_table(PROPERTIES, BASE_NAMES)

    plugin_name = "mrcs"
    STAGES = {"row_sampling": 2.0, "columns": 8.0}

    def __init__(self, props: mi.Properties) -> None:
        super().__init__(props)
        self.last_R: mi.TensorXf | None = None
        self.last_assign: np.ndarray | None = None

    def memory_parts(self, m: int, n: int) -> dict[str, float]:
        rows = min(self.rows, m)
        # R, its 48-dimensional projection for the split, and the split's state (a few words per entry)
        return {"R": rows * n * ELEMENT_BYTES, "global split": 16 * n * ELEMENT_BYTES + 64 * n,
                "estimate": m * 16}

    def solve(self, A: TransportMatrix, seed: int, stats: dict[str, Any]) -> mi.Spectrum:
        gp = A.gp
        times: dict[str, float] = {}
        if self.columns >= A.n:
            # Every column its own cluster (weight 1): MRCS renders all columns, the exact row sums.
            t0 = time.perf_counter()
            estimate = A.row_sums(stage="columns")
            times["columns"] = time.perf_counter() - t0
            stats.update(rows=0, columns=self.columns, exact=True, times=times)
            return estimate

        t0 = time.perf_counter()
        rows = stratified_rows(gp.grid, gp.spp, min(self.rows, gp.m), seed)
        R = A.rows_tensor(mi.UInt32(rows), stage="row_sampling")
        times["row_sampling"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        n_sampled = max(1, min(self.columns, int(round(self.columns * 2 / 3))))
        assign, count = initial_clusters(R, n_sampled, seed)
        if count < self.columns:
            assign, count = split_clusters_global(R, assign, self.columns, seed)
        clusters = select_representatives_global(R, assign, gp.spp, seed)
        times["clustering"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        c_max, s = clusters.c_max, clusters.num_reps
        rep_col, rep_w = clusters.rep_col, clusters.rep_weight

        def pairs_for(i: mi.UInt32, row):
            t = i % dr.opaque(mi.UInt32, s)

            def pairs(k: mi.UInt32):
                slot = k * dr.opaque(mi.UInt32, s) + t
                w = dr.gather(mi.Float, rep_w, slot)
                return dr.gather(mi.UInt32, rep_col, slot), w, w > 0

            return pairs

        order = coherent_order(s, None, np.asarray(gp.valid))
        estimate = A.accumulate_rows(c_max, pairs_for, order, stage="columns") if c_max > 0 \
            else dr.zeros(mi.Spectrum, gp.m)
        times["columns"] = time.perf_counter() - t0

        used = int(clusters.num_clusters[0]) if len(clusters.num_clusters) else 0
        stats.update(rows=len(rows), columns=self.columns, clusters=int(count), represented_clusters=used,
                     clustering=clusters.stats, times=times)
        self.last_R = R
        self.last_assign = np.asarray(assign)
        return estimate

    def matrix_picture(self) -> np.ndarray:
        """The last render's reduced matrix R (rows = sampled pixels, columns = VPLs by cluster)."""
        if self.last_R is None:
            raise RuntimeError("matrix_picture(): render a scene first")
        return matrix_picture(self.last_R.numpy(), self.last_assign)


mi.register_integrator("mrcs", lambda props: MRCSIntegrator(props))
