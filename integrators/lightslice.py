"""``<integrator type="lightslice">``: LightSlice, matrix slice sampling (Ou & Pellacini 2011)."""

from __future__ import annotations

from typing import Any

import mitsuba as mi
import numpy as np
from lightslice_mi.integrators.base import BASE_NAMES, ManyLightsIntegrator
from lightslice_mi.integrators.properties import Prop, parameter_table

from lightslice_mi.core.budget import CHANNEL_BYTES
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.core.stats import timed
from lightslice_mi.errors import LightsliceError
from lightslice_mi.io.pictures import matrix_picture, slice_map_picture
from lightslice_mi.lightslice.cone_sampling import LOBE_SAMPLES, VPL_LOBE_SAMPLES
from lightslice_mi.lightslice.lobes import LOBE_THIN
from lightslice_mi.lightslice.near_field import NEAR_FIELD
from lightslice_mi.lightslice.pipeline import (
    GLOSSY_STAGES,
    NEAR_STAGES,
    LightSliceResult,
    Settings,
    global_stages,
    rows_in_luminance,
    slice_size,
    slice_stages,
)
from lightslice_mi.lightslice.planning import (
    BATCH_BYTES_PER_COLUMN,
    DEFAULT_BATCH_BYTES,
    PREPASS_BYTES_PER_ENTRY,
    keeps_prepass,
)
from lightslice_mi.lightslice.refinement import PerSliceClusters
from lightslice_mi.lightslice.resampling import COMPACT, DEFENSIVE
from lightslice_mi.lightslice.slicing import Slices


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
        Prop("lobe_candidates", int, 0, "With ``lobe_samples = 0``: most candidate VPLs a gather point\n"
             "tests against a lobe cone; a longer list is cut to every q-th candidate, q = length //\n"
             "lobe_candidates, from a random first one, weighted q (see above); 0 = all.", 0, 1 << 30),
        Prop("lobe_ring", float, 1.0, "With ``lobe_samples = 0``: share of a gather point's lobe-cone\n"
             "VPLs outside the inner half of the cone's angle that are summed: each by a coin, weighted\n"
             "1 / lobe_ring (unbiased; see above); 1 = all.", 0.0, 1.0, low_open=True),
        Prop("lobe_samples", int, LOBE_SAMPLES, "Pairs evaluated per gather-point lobe cone, drawn by a\n"
             "cheap estimate of their values (unbiased; see above); 0 = every pair, the exact sums.",
             0, 1 << 15),
        Prop("lobe_thin", int, LOBE_THIN, "With ``lobe_samples`` > 0: a group of lobe cones keeps 1 in\n"
             "this many of its candidate VPLs outside the inner half of its cones' angle, each then\n"
             "weighted by it (unbiased; see above); 1 = all.", 1, 64),
        Prop("vpl_lobe_samples", int, VPL_LOBE_SAMPLES, "Pairs evaluated per gather point among those\n"
             "inside glossy VPLs' emission-lobe cones, drawn the same way (unbiased; see above); 0 =\n"
             "every pair, the exact sums.", 0, 1 << 15),
        Prop("glossy_samples", int, 1, "Shadow rays per cluster of glossy gather points without a lobe\n"
             "cone: independent choices, averaged (see above).", 1, 64),
        Prop("glossy_candidates", int, 8, "Candidates per choice among which a glossy gather point picks\n"
             "by its own unshadowed contribution (resampling, see above); 1 = the slice's shared\n"
             "representative, as in the paper.", 1, 64),
        Prop("glossy_compact", float, COMPACT, "A glossy gather point takes one candidate (its own\n"
             "representative) in clusters whose angular radius, seen from it, is below this fraction of\n"
             "the angle over which its BSDF varies there (see above); 0 = every cluster takes\n"
             "``glossy_candidates``.", 0.0, 1.0),
        Prop("glossy_defensive", float, DEFENSIVE, "Share of a glossy candidate's draw probability that\n"
             "follows the VPLs' power within the cluster instead of the representatives' distribution, so\n"
             "that no candidate in the gather point's lobe has a vanishing probability (see above); 0 =\n"
             "the candidates are the shared representatives.", 0.0, 1.0, high_open=True),
        Prop("near_field", float, NEAR_FIELD, "Radius, in units of the distance clamp d_min, within which\n"
             "every gather point sums its positional VPLs exactly, apart from its clusters (see above);\n"
             "0 = none.", 0.0, 64.0),
    )
    __doc__ = r"""LightSlice: the paper's five stages (Figure 2) on the shared transport matrix A.

    1. **Matrix slicing** (:func:`~lightslice_mi.lightslice.slicing.build_slices`): gather points
       embedded in 6D (position, normal x mean bounding-box extent / 8), split by a kd-tree along the
       widest axis until a slice S_i holds at most ``max_slice_size`` gather points.
    2. **Slice sampling**: one random gather point per slice; its full row of A over all n VPLs is row
       i of the reduced matrix R (r x n). R includes the gather point's BSDF (the authors' code leaves
       it out), so that on glossy materials the norms ||R_j|| follow the actual contributions. R holds
       the luminance of A's elements when the refinement clusters luminance (local matrices of at
       least four rows: every default render), RGB otherwise.
    3. **Initial light clustering** (:func:`~lightslice_mi.lightslice.clustering.initial_clusters`):
       the columns of R clustered with the cost of eqs. (1)-(2),
       d(p, q) = ||R_p|| ||R_q|| ||R̄_p - R̄_q||^2, by Hasan et al.'s multi-set sampling into
       ``initial_fraction`` x ``columns`` clusters C_k^R.
    4. **Per-slice refinement** (:func:`~lightslice_mi.lightslice.refinement.refine_clusters`): per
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
    narrow lobe, the VPLs inside a cone K_i about its mirror direction are summed apart and LightSlice
    estimates the rest of the row (R's rows are masked by their gather point's cone, and a representative
    inside K_i contributes nothing). The same holds transposed for the gather points inside the
    emission-lobe cone of a glossy VPL. A gather point tests its cone against a list of candidate VPLs and
    gives each VPL inside a cheap estimate of its value (intensity, its lobe's profile at the VPL's angle,
    geometry, no ray); ``lobe_samples`` of them are drawn in proportion to it and traced, each weighted by
    the inverse of its probability (unbiased; :mod:`~lightslice_mi.lightslice.cone_sampling`), and a cone
    of at most that many VPLs is summed exactly. The list, shared by a group of neighbouring cones, keeps
    only one in ``lobe_thin`` of its VPLs outside the inner half of the cones' angle, each standing for
    ``lobe_thin``: the lobe is small there and the VPLs are many. ``vpl_lobe_samples`` likewise per gather
    point among the pairs inside VPL cones, by the VPL's lobe instead of the gather point's. With
    ``lobe_samples = 0`` every pair is traced: the exact sums, which ``lobe_candidates`` can thin to a
    stratified subset of each list, every q-th candidate from a random first one, each pair weighted q,
    and ``lobe_ring`` < 1 to the VPLs of the cone's inner half-angle (the lobe's peak) and a coin per VPL
    outside it, weighted by its inverse. Glossy gather points whose lobe is too wide for a cone choose,
    ``glossy_samples`` times per cluster, one VPL among ``glossy_candidates`` drawn from the cluster, by
    their own unshadowed contribution (resampling); the candidates are drawn apart from the shared
    representatives, a share ``glossy_defensive`` of their probability following the VPLs' power (a
    defensive mixture); where a cluster is small, seen from the gather point, against the angle over which
    its BSDF varies there, the gather point takes one candidate, its own representative, instead (with
    ``glossy_samples = 1`` that pair is the reconstruction's, as a diffuse gather point's). Lambertian
    scenes have none of these and render as without.

    Every gather point's near field (``near_field``, :mod:`~lightslice_mi.lightslice.near_field`;
    not in the paper): the positional VPLs within ``near_field`` x d_min of it (d_min the distance
    clamp) are summed exactly and masked out of R, of its clusters' estimate and of its resampling
    candidates' weights. A representative stands for its whole cluster, and seen from within a few
    d_min of it that cluster is far from a point: its term would be a bright blob of the gather
    points around it. The measurements behind each default are in ``docs/design.md``.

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
    STAGES = {"slicing": 0.5, "slice_sampling": 2.0, "lobe_setup": 0.5, "initial_clustering": 0.5,
              "refinement": 2.0, "reconstruction": 8.0, **GLOSSY_STAGES,
              **NEAR_STAGES}

    def __init__(self, props: mi.Properties) -> None:
        super().__init__(props)
        if self.lobe_samples > 0 and (self.lobe_candidates > 0 or self.lobe_ring < 1.0):
            raise LightsliceError(f"{self.plugin_name}: lobe_candidates = {self.lobe_candidates} and "
                                  f"lobe_ring = {self.lobe_ring} thin the exact cone sums; they need "
                                  f"lobe_samples = 0 (got {self.lobe_samples})")
        self.last_result: LightSliceResult | None = None
        #: stages 4-5 (:func:`~lightslice_mi.lightslice.pipeline.slice_stages` when None)
        self.slice_runner = None

    def memory_parts(self, m: int, n: int) -> dict[str, float]:
        # a kd-tree leaf holds between half and all of the slice size: at most 2 m / size slices
        r = min(m, 2 * -(-m // slice_size(m, self.max_slice_size)))
        ch = 1 if rows_in_luminance(r, self.neighbors) else 3
        rows = r * n * ch * CHANNEL_BYTES
        # batch state; per (slice, column): the local matrices' coordinates, the pre-pass's norms and
        # flags (if kept) and a batch's own local norms (4 bytes)
        prepass = PREPASS_BYTES_PER_ENTRY if keeps_prepass(r, n) else 0
        refinement = (min(DEFAULT_BATCH_BYTES, r * n * BATCH_BYTES_PER_COLUMN)
                      + (ch * CHANNEL_BYTES + prepass + 4) * r * n)
        # the lobe-masked copy of R exists only before the refinement starts
        return {"R": rows, "refinement (or R's lobe-masked copy)": max(refinement, rows),
                "slices and estimate": m * 64}

    # ---------------------------------------------------------------------------------------------
    @property
    def settings(self) -> Settings:
        return Settings(self.columns, self.max_slice_size, self.neighbors, self.initial_fraction,
                        self.local_share, self.lobes, self.glossy_samples, self.glossy_candidates,
                        self.lobe_candidates, self.lobe_ring, self.glossy_compact, self.lobe_samples,
                        self.vpl_lobe_samples, self.glossy_defensive, self.near_field, self.lobe_thin)

    def solve(self, A: TransportMatrix, seed: int, stats: dict[str, Any]) -> mi.Spectrum:
        times: dict[str, float] = {}
        stats["times"] = times
        if self.columns >= A.n:
            # A budget of every column: each VPL is its own cluster with weight 1 in every slice,
            # i.e. the exact row sums; no slicing or clustering can do better.
            with timed(times, "reconstruction"):
                estimate = A.row_sums(stage="reconstruction")
            stats.update(slices=0, rows=0, columns=self.columns, exact=True)
            return estimate

        g = global_stages(A, self.settings, seed, times)
        # stages 4-5 here, or by the runner a distributed render installs (lightslice_mi.distributed)
        runner = self.slice_runner or slice_stages
        est = runner(A, g, self.settings, seed, times)
        lobes, res = g.lobes, g.res
        r = g.slices.count
        stats.update(
            slices=r, rows=r, columns=self.columns, global_clusters=g.initial.count,
            avg_clusters_per_slice=float(np.mean(est.num_clusters)) if r else 0.0,
            max_slice_size=g.max_size, neighbors=est.neighbors, initial_fraction=self.initial_fraction,
            lobe_gather_points=lobes.cones.count if lobes is not None and lobes.cones is not None else 0,
            lobe_elements=est.lobe_pairs, lobe_masked=lobes.masked if lobes is not None else 0,
            glossy_gather_points=int(len(g.glossy)) if res.active else 0, glossy_samples=res.K,
            glossy_candidates=res.M, clustering=est.clustering,
        )
        self.last_result = LightSliceResult(g.slices, g.reduced, g.initial, est.clusters, lobes, g.glossy,
                                            res)
        return est.estimate

    # results of the last render, for pictures and notebooks
    @property
    def last_slices(self) -> Slices | None:
        return self.last_result.slices if self.last_result else None

    @property
    def last_R(self) -> mi.TensorXf | None:
        return self.last_result.reduced.R if self.last_result else None

    @property
    def last_assign(self) -> np.ndarray | None:
        return np.asarray(self.last_result.initial.assign) if self.last_result else None

    @property
    def last_clusters(self) -> PerSliceClusters | None:
        return self.last_result.clusters if self.last_result else None

    # -- pictures ---------------------------------------------------------------------------------
    def slice_map(self) -> np.ndarray:
        """The last render's slices, one colour each (paper Fig. 3, last column), as uint8 H x W x 3."""
        if self.last_slices is None or self.last_gather is None:
            raise RuntimeError("slice_map(): render a scene first")
        return slice_map_picture(self.last_slices.slice_id, self.last_gather)

    def matrix_picture(self) -> np.ndarray:
        """The last render's reduced matrix R (rows = slices, columns = VPLs by cluster), uint8; grey
        where R holds luminance (the default)."""
        if self.last_R is None:
            raise RuntimeError("matrix_picture(): render a scene first")
        return matrix_picture(self.last_R.numpy(), self.last_assign)


mi.register_integrator("lightslice", lambda props: LightSliceIntegrator(props))
