"""Shared render plumbing of the many-lights integrators.

Every integrator of this package renders the same way (paper, section 3): gather points (rows of A),
VPLs (columns of A), then an integrator-specific estimate of the row sums I(i) = sum_j A(i, j), splatted
to the film with its reconstruction filter. Subclasses implement only :meth:`ManyLightsIntegrator.solve`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np
from lightslice_mi.integrators.properties import Prop, describe, parameter_table, read_props
from mitsuba.ad.integrators.common import ADIntegrator

from lightslice_mi import check_variant
from lightslice_mi.backend.jit import release_memory
from lightslice_mi.core.allocation import allocate_split
from lightslice_mi.core.budget import check as check_budget
from lightslice_mi.core.budget import common_parts
from lightslice_mi.core.budget import peak as peak_parts
from lightslice_mi.core.color import channel_luminance
from lightslice_mi.core.gather import GatherPoints, sample_gather_points, sample_survey, splat
from lightslice_mi.core.importance import PILOT_ROWS, pilot_rows, select_vpls
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.core.region import REGION_SAMPLES, CameraRegion, camera_region
from lightslice_mi.core.stats import RenderStats
from lightslice_mi.core.usefulness import LOW_USEFULNESS, Usefulness, vpl_usefulness
from lightslice_mi.core.vpl import VPLs, generate_vpls
from lightslice_mi.errors import LightsliceError
from lightslice_mi.progress import Progress, warn

#: Properties of every many-lights integrator.
BASE_PROPERTIES = (
    Prop("num_vpls", int, 100_000, "Total number of VPLs n (direct + indirect, see\n"
         ":mod:`lightslice_mi.core.vpl`).", 1, 50_000_000),
    Prop("max_depth", int, 8, "Longest path length, as in Mitsuba's ``path``: 1 = visible emitters,\n"
         "2 = direct lighting. -1 is not allowed (VPL paths need a bound).", 1, 64),
    Prop("clamp", float, 0.005, "Distance clamp: d^2 >= (clamp x D)^2 in the geometry term, D the\n"
         "diagonal of the box that the camera's view fills over the whole film (what the camera sees,\n"
         ":mod:`lightslice_mi.core.region`), so a large ground plane or sky dome around the visible\n"
         "part does not change it, nor does a crop window. 0 disables it.", 0.0, 1.0),
    Prop("aim_share", float, 0.9, "Share of the particles from infinite emitters (env map, sun/sky,\n"
         "constant, directional) that start on nested disks about the region the camera sees (density\n"
         "falling off as 1/distance^2); the rest start on the whole scene's disk, as in Mitsuba's\n"
         "``sample_ray``; all are weighted by the mixture density (unbiased). 0 emits over the whole\n"
         "scene only.", 0.0, 1.0),
    Prop("vpl_candidates", int, 4, "Candidate VPLs per kept VPL: ``vpl_candidates`` x ``num_vpls`` VPLs\n"
         "are generated and ``num_vpls`` kept by their contribution to a few hundred pilot gather\n"
         "points, re-weighted so the estimate stays unbiased (Georgiev & Slusallek 2010,\n"
         ":mod:`lightslice_mi.core.importance`). 1 keeps every generated VPL (plain instant radiosity).",
         1, 64),
    Prop("vpl_direct_share", float, -1.0, "Share of ``num_vpls`` that are direct VPLs (on the emitters);\n"
         "the rest are indirect (particle-path vertices). -1 chooses it per frame from a pilot VPL set:\n"
         "in proportion to each part's spread on the pilot gather points (Neyman allocation,\n"
         ":mod:`lightslice_mi.core.allocation`), so a part that carries little light gets few VPLs.\n"
         "Ignored at ``max_depth <= 2`` (all direct).", 0.0, 1.0, low_open=True, high_open=True, auto=-1.0),
    Prop("vpl_pilot_rows", int, PILOT_ROWS, "Pilot gather points that measure each candidate's importance\n"
         "(uniform among the camera's survey over the whole film, :func:`lightslice_mi.core.gather.\n"
         "sample_survey`; each costs one shadow ray per candidate).", 1, 65536),
    Prop("vpl_seed", int, -1, "Seed of the VPLs (generation and selection) alone; -1 uses the render's\n"
         "seed. Fixing the render seed and varying this one shows the noise of the VPL set without the\n"
         "pixel sampling's.", -1, 2**31 - 1),
)
#: Names of the base properties, for the subclasses' parameter tables.
BASE_NAMES = ", ".join(p.name for p in BASE_PROPERTIES)


@dataclass
class FrameMatrix:
    """One frame's transport matrix A (None when the scene has no emitters) with its gather points and
    VPLs, the region the camera sees, the VPLs' usefulness where the selection measured it, and the
    samples per pixel."""

    gp: GatherPoints
    vpls: VPLs | None
    A: TransportMatrix | None
    region: CameraRegion | None
    usefulness: Usefulness | None
    spp: int


class ManyLightsIntegrator(ADIntegrator):
    __doc__ = """Base class: gather points, VPLs and the transport matrix A, shared by all integrators.

    A subclass implements :meth:`solve` (estimate the row sums of A) and lists its own properties in
    ``PROPERTIES``; the base reads and validates them with its own (:mod:`.properties`).

""" + parameter_table(BASE_PROPERTIES)

    #: XML name, used in messages.
    plugin_name = "many-lights"

    #: The subclass's own properties (read before the base's).
    PROPERTIES: tuple[Prop, ...] = ()

    def __init__(self, props: mi.Properties) -> None:
        self.properties = read_props(props, self.plugin_name, type(self).PROPERTIES + BASE_PROPERTIES)
        for key, value in self.properties.items():
            setattr(self, key, value)
        # ADIntegrator reads max_depth itself: hand it the validated value.
        props["max_depth"] = self.max_depth
        super().__init__(props)
        self.max_depth = self.properties["max_depth"]
        self.last_stats: RenderStats | dict[str, Any] = {}
        self.last_vpls = None
        self.last_gather = None

    def memory_parts(self, m: int, n: int) -> dict[str, float]:
        """Bytes of the subclass's own buffers for m gather points and n VPLs (:mod:`..core.budget`)."""
        return {}

    def check_memory(self, film: mi.Film, spp: int) -> float:
        """Refuse a render that cannot fit in memory before allocating it; returns the estimate."""
        size = film.crop_size()
        if film.sample_border():
            size += 2 * film.rfilter().border_size()
        m = int(size[0]) * int(size[1]) * int(spp)
        return check_budget(self.plugin_name, self.memory_peak(m), m, self.num_vpls, self.vpl_candidates)

    def memory_peak(self, m: int) -> dict[str, float]:
        """The buffers held at the estimated peak of a render of m gather points (bytes by name)."""
        always, selection, solve = common_parts(m, self.num_vpls, self.vpl_candidates)
        return peak_parts(always, [selection, {**solve, **self.memory_parts(m, self.num_vpls)}])

    #: The subclass's own progress stages (names as reported) with rough shares of a render's time.
    STAGES: dict[str, float] = {}

    def progress_stages(self) -> dict[str, float]:
        """Stages of a render in order, with rough shares of its time (for the progress display)."""
        stages = {"gather points": 0.5, "VPLs": 0.5}
        if self.vpl_candidates > 1:
            stages["VPL importance"] = 1.0
        return {**stages, **self.STAGES}

    # -- to be implemented by subclasses ---------------------------------------------------------
    def solve(self, A: TransportMatrix, seed: int, stats: dict[str, Any]) -> mi.Spectrum:
        """Estimate I(i) = sum_j A(i, j) for every gather point i (m values); fill ``stats``."""
        raise NotImplementedError

    def to_string(self) -> str:
        return f"{type(self).__name__}[{describe(self.properties)}]"

    def aov_names(self) -> list[str]:
        return []

    def render_forward(self, *args, **kwargs):
        raise LightsliceError(f"{self.plugin_name}: the many-lights integrators are not differentiable "
                              "(render_forward is not supported); use Mitsuba's prb for derivatives")

    def render_backward(self, *args, **kwargs):
        raise LightsliceError(f"{self.plugin_name}: the many-lights integrators are not differentiable "
                              "(render_backward is not supported); use Mitsuba's prb for derivatives")

    def build_matrix(self, scene: mi.Scene, sensor: mi.Sensor, seed: int, spp: int,
                     progress: Progress | None = None, record: RenderStats | None = None,
                     stats: dict[str, Any] | None = None) -> FrameMatrix:
        """Gather points (rows of A) and VPLs (columns of A) of one frame: every step of :meth:`render`
        before :meth:`solve`, a function of the scene, the sensor, ``seed`` and ``spp`` only (a
        distributed worker rebuilds the same A from them)."""
        progress = progress or Progress(self.plugin_name, self.progress_stages())
        record = record or RenderStats(self.plugin_name)
        stats = {} if stats is None else stats
        times = record.times
        film = sensor.film()
        t0 = time.perf_counter()
        # The VPLs follow the survey, not the render's rows: a crop window or another spp of the same
        # camera gets the full frame's region, clamp distance and VPLs. Traced before the film is
        # prepared, as they open its crop window.
        survey = sample_survey(scene, sensor, max(REGION_SAMPLES, self.vpl_pilot_rows), self.max_depth)
        region = camera_region(scene, survey)
        times["survey"] = time.perf_counter() - t0
        sampler, spp = self.prepare(sensor=sensor, seed=seed, spp=spp, aovs=self.aov_names())
        record.memory_estimate = self.check_memory(film, spp)
        progress.update("gather points", 0.0)
        t0 = time.perf_counter()
        gp = sample_gather_points(self, scene, sensor, sampler, self.max_depth)
        gp.region = region
        dr.sync_thread()
        times["gather"] = time.perf_counter() - t0
        if len(scene.emitters()) == 0:
            warn(f"{self.plugin_name}: the scene has no emitters: the image is black")
            return FrameMatrix(gp, None, None, None, None, spp)
        progress.update("VPLs", 0.0)
        t0 = time.perf_counter()
        vpl_seed = seed if self.vpl_seed < 0 else self.vpl_seed
        pick = pilot_rows(survey, self.vpl_pilot_rows, vpl_seed)  # the split's and the selection's rows
        share = self.vpl_direct_share
        if share < 0.0:
            split = allocate_split(scene, survey, region, self.max_depth, vpl_seed, self.aim_share,
                                   self.clamp, pick)
            share = split.direct_share
            stats.update(split.summary())
            record.add_kernel(split.kernel)
            times["vpl_allocation"] = split.seconds
        vpls = generate_vpls(scene, self.num_vpls * self.vpl_candidates, self.max_depth,
                             vpl_seed, region, self.aim_share, share)
        dr.sync_thread()
        times["vpls"] = time.perf_counter() - t0
        useful = None
        if self.vpl_candidates > 1:
            progress.update("VPL importance", 0.0)
            pool = TransportMatrix(scene, survey, vpls, self.clamp, self.max_depth)
            vpls, selection = select_vpls(pool, self.num_vpls, vpl_seed, pick)
            useful = selection.usefulness
            stats.update(selection.summary())
            record.add_kernel(pool.stats.by_stage)
            del pool, survey  # the candidates: num_vpls x vpl_candidates VPLs
            release_memory()
            times["vpl_importance"] = selection.seconds
        A = TransportMatrix(scene, gp, vpls, self.clamp, self.max_depth)
        A.progress = progress
        return FrameMatrix(gp, vpls, A, region, useful, spp)

    def render(self, scene: mi.Scene, sensor: int | mi.Sensor = 0, seed: int = 0, spp: int = 0,
               develop: bool = True, evaluate: bool = True) -> mi.TensorXf:
        check_variant()
        if not develop:
            raise LightsliceError(f"{self.plugin_name}: develop=False is not supported")
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        seed = int(seed[0] if hasattr(seed, "__len__") else seed)
        film = sensor.film()
        progress = Progress(self.plugin_name, self.progress_stages())
        record = RenderStats(self.plugin_name)
        stats: dict[str, Any] = {}  # the integrator's own fields (RenderStats.extra)
        times = record.times
        t_start = time.perf_counter()

        with dr.suspend_grad():
            frame = self.build_matrix(scene, sensor, seed, spp, progress, record, stats)
            gp, vpls, A, spp = frame.gp, frame.vpls, frame.A, frame.spp
            if A is None:
                value = gp.emission
            else:
                region, useful = frame.region, frame.usefulness
                estimate = self.solve(A, seed, stats)
                value = gp.emission + estimate
                record.vpls, record.vpls_direct = vpls.count, vpls.n_direct
                record.vpls_indirect, record.light_paths = vpls.n_indirect, vpls.light_paths
                stats.update(region=region.summary(), clamp_distance=A.d_min,
                             mean_estimate=float(np.mean(channel_luminance(estimate))))
                if useful is None:
                    t0 = time.perf_counter()
                    useful = vpl_usefulness(A)
                    times["vpl_usefulness"] = time.perf_counter() - t0
                record.add_kernel(A.stats.by_stage)
                stats.update(useful.summary())
                if useful.rows and useful.share < LOW_USEFULNESS:
                    warn(f"{self.plugin_name}: only {100 * useful.share:.1f} % of the VPLs reach any of "
                         f"{useful.rows} sampled gather points: most light paths end where the camera "
                         "does not look (the image is noisier than its VPL count suggests)")
                for key, secs in stats.pop("times", {}).items():
                    times[key] = secs

            t0 = time.perf_counter()
            image = splat(film, gp, value)
            dr.sync_thread()
            times["splat"] = time.perf_counter() - t0

        progress.done()
        size = film.crop_size()
        pixels = int(size[0]) * int(size[1])
        times["total"] = time.perf_counter() - t_start
        record.pixels, record.spp, record.gather_points = pixels, spp, gp.m
        record.extra = stats
        self.last_stats = record
        self.last_vpls = vpls
        self.last_gather = gp
        return image
