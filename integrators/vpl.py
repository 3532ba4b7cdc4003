"""``<integrator type="vpl">``: the brute-force many-lights reference."""

from __future__ import annotations

from typing import Any

import mitsuba as mi
from lightslice_mi.integrators.base import BASE_NAMES, ManyLightsIntegrator
from lightslice_mi.integrators.properties import parameter_table

from lightslice_mi.core.kernel import TransportMatrix


class VPLIntegrator(ManyLightsIntegrator):
    __doc__ = """Brute-force VPL rendering: the exact row sums I(i) = sum_j A(i, j) of the transport matrix.

    Every gather point is connected to every VPL by a shadow ray (m x n elements, in bounded
    chunks). This is the reference that the LightSlice, MRCS and lightcuts images are measured against:
    they estimate exactly this image. The render seed seeds the VPLs.

""" + parameter_table((), BASE_NAMES)

    plugin_name = "vpl"
    STAGES = {"brute_force": 20.0}

    def solve(self, A: TransportMatrix, seed: int, stats: dict[str, Any]) -> mi.Spectrum:
        return A.row_sums(stage="brute_force")


mi.register_integrator("vpl", lambda props: VPLIntegrator(props))
