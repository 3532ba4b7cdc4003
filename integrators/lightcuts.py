"""``<integrator type="lightcuts">``: lightcuts (Walter et al. 2005), the tree-based many-lights baseline.

Per gather point, a cut through the light tree over the VPLs (:mod:`lightslice_mi.lightcuts.tree`),
refined by Walter's error bounds (:mod:`lightslice_mi.lightcuts.bounds`) until every cluster's bound is
below ``error`` x the estimate or the cut holds ``max_cut`` clusters
(:mod:`lightslice_mi.lightcuts.cut`).

Per-sample cuts, not multidimensional lightcuts (Walter et al. 2006): MDLC builds a gather tree over the
samples of a pixel and refines (gather node, light node) pairs. Even if all s samples of a pixel could
share the largest of their s per-sample cuts, the ray count would drop by sum_s cut_s / max_s cut_s,
at most s and 1 at 1 spp, before MDLC's looser gather-cluster bounds (material, cosine and distance over
a box of gather points) take part of it back; at the 1-4 spp of this project's renders the gain is
small (docs/design.md). Walter et al. report large gains at 32-256 samples per pixel.
"""

from __future__ import annotations

import time
from typing import Any

import drjit as dr
import mitsuba as mi
from lightslice_mi.integrators.base import BASE_NAMES, ManyLightsIntegrator
from lightslice_mi.integrators.properties import Prop, parameter_table

from lightslice_mi.core.budget import LIGHT_TREE_NODE_BYTES
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.lightcuts.cut import lightcuts
from lightslice_mi.lightcuts.tree import light_tree_from_vpls


class LightcutsIntegrator(ManyLightsIntegrator):
    PROPERTIES = (
        Prop("error", float, 0.01, "Relative error threshold: refine until every cluster's bound is below\n"
             "``error`` x the gather point's estimate (the paper uses 0.02, its tables 0.01).", 0.0,
             low_open=True),
        Prop("max_cut", int, 1000, "Largest cut (clusters per gather point); 0 means unlimited (n VPLs,\n"
             "but at most 8192 clusters awaiting refinement).", 0, 50_000_000),
    )
    __doc__ = """Lightcuts (Walter et al. 2005) over the VPLs of the scene, per gather point (module doc).

""" + parameter_table(PROPERTIES, BASE_NAMES)

    plugin_name = "lightcuts"
    STAGES = {"cuts": 10.0}

    def memory_parts(self, m: int, n: int) -> dict[str, float]:
        return {"light tree": 2 * n * LIGHT_TREE_NODE_BYTES, "cuts": m * 16}

    def solve(self, A: TransportMatrix, seed: int, stats: dict[str, Any]) -> mi.Spectrum:
        t0 = time.perf_counter()
        tree = light_tree_from_vpls(A.vpls, A.diagonal, seed, scene=A.scene)
        T = tree.to_dr()
        dr.sync_thread()
        t_tree = time.perf_counter() - t0
        cuts = lightcuts(A, T, self.error, self.max_cut, A.progress)
        stats["times"] = {"tree": t_tree, "cuts": cuts.seconds}
        stats.update(avg_cut_size=cuts.avg_size, largest_cut=cuts.largest, max_cut=cuts.max_cut,
                     error=self.error, tree_nodes=tree.num_nodes)
        self.last_cut_sizes = cuts.sizes
        return cuts.value


mi.register_integrator("lightcuts", lambda props: LightcutsIntegrator(props))
