"""Table 2 harness: what sizes the run (scenes, budgets, sweeps), the paper's figures, the defaults read
from the plugins."""

from __future__ import annotations

from dataclasses import dataclass, field

import mitsuba as mi

import lightslice_mi  # noqa: F401  (variant, plugin registration; libLLVM: see benchmarks/__init__.py)

#: The four scenes, in the paper's order: scene file under the shared scenes -> paper analogue.
SCENES: dict[str, str] = {
    "sponza/sunsky.xml": "Sanmiguel",
    "veach-ajar/scene.xml": "Museum",
    "staircase2/scene.xml": "Condo",
    "sponza/envmap.xml": "Lobby",
}

#: The paper's Table 2 (32 Xeon cores, ~1 Mpixel x 9 gather points, 150k-550k VPLs) for comparison.
PAPER = {
    "Sanmiguel": {"ls_time": 775.1, "ls_error": 0.0675, "mrcs_speedup": 5.46, "lc_speedup": 4.66},
    "Museum": {"ls_time": 425.9, "ls_error": 0.0277, "mrcs_speedup": 4.87, "lc_speedup": 6.61},
    "Condo": {"ls_time": 351.9, "ls_error": 0.0212, "mrcs_speedup": 4.60, "lc_speedup": 5.60},
    "Lobby": {"ls_time": 866.5, "ls_error": 0.0114, "mrcs_speedup": 2.93, "lc_speedup": 3.16},
}

#: Baselines: XML name -> (fixed sweep dimension, budget dimension).
BASELINES = {"mrcs": ("rows", "columns"), "lightcuts": ("error", "max_cut")}
#: Equal time: accepted relative deviation from LightSlice's time, and the fixed lightcuts error.
TIME_TOLERANCE = 0.10
EQUAL_TIME_LC_ERROR = 0.01


@dataclass
class Settings:
    """Everything that sizes the benchmark (stored in the outputs)."""

    mode: str
    resolution: tuple[int, int]
    spp: int
    num_vpls: int
    max_depth: int
    scenes: list[str]
    ls_columns: list[int]  # LightSlice budgets for Fig. 4 (besides its default, always rendered)
    mrcs_sweep: list[tuple[int, int]]  # (rows, columns)
    lc_sweep: list[tuple[float, int]]  # (error, max_cut)
    converged_spp: int
    equal_time_tries: int = 3
    refine_steps: int = 2  # bisection renders per baseline for equal quality
    extend_steps: int = 2  # extra (doubled) budgets when no sweep point reaches LightSlice's error
    max_render_factor: float = 25.0  # an extension render may take at most this x LightSlice's time
    scaling_vpls: list[int] = field(default_factory=list)
    scaling_vpls_resolution: tuple[int, int] = (160, 90)
    scaling_vpls_spp: int = 1
    scaling_resolutions: list[tuple[int, int]] = field(default_factory=list)
    scaling_scene: str = "sponza/sunsky.xml"
    fig1_crop: int = 16
    fig1_vpls: int = 5000
    fig1_max_slice_size: int = 32
    notes: list[str] = field(default_factory=list)
    #: further LightSlice settings for Fig. 4 (e.g. fewer, larger slices), rendered like the budgets
    ls_extra: list[dict] = field(default_factory=list)


def full_settings() -> Settings:
    return Settings(
        mode="full", resolution=(320, 180), spp=2, num_vpls=100_000, max_depth=8, scenes=list(SCENES),
        ls_columns=[100, 1000],
        mrcs_sweep=[(r, c) for r in (300, 600) for c in (300, 1000, 3000)],
        # error 0.002 at max_cut 300 is the same cut as 0.01 (the cap binds): not rendered twice.
        lc_sweep=[(0.01, 300), (0.01, 1000), (0.01, 3000), (0.002, 1000), (0.002, 3000)],
        converged_spp=256, extend_steps=1, max_render_factor=10.0,
        notes=["2 spp instead of the planned 4: the brute-force vpl reference (m x n = 115200 x 100000 "
               "shadow rays at 2 spp) measured 17-38 M rays/s on an idle 2-core machine, i.e. 5-11 min "
               "per scene at 2 spp and 10-23 min at 4 spp; with the sweeps the run would take far more "
               "than an hour at 4 spp (61 min measured at 2 spp on an idle machine; `--spp 4` for the "
               "planned setting)."],
        scaling_vpls=[10_000, 30_000, 100_000, 300_000], scaling_vpls_resolution=(160, 90),
        scaling_vpls_spp=1,
        scaling_resolutions=[(80, 45), (160, 90), (320, 180)],
        # measured on sponza/sunsky at these settings before the run (idle machine): 220 slices of
        # <= 1024 points with 600 columns matched the default's error (3.80 % vs 3.82 %) in half its time
        ls_extra=[{"max_slice_size": 1024, "columns": 600}],
    )


def quick_settings() -> Settings:
    return Settings(
        mode="quick", resolution=(48, 27), spp=1, num_vpls=3000, max_depth=8,
        scenes=["sponza/sunsky.xml", "staircase2/scene.xml"],
        ls_columns=[100], mrcs_sweep=[(300, 100), (300, 300)], lc_sweep=[(0.01, 100), (0.01, 300)],
        converged_spp=64,
        equal_time_tries=1, refine_steps=1, extend_steps=1,
        scaling_vpls=[1000, 3000], scaling_vpls_resolution=(32, 18), scaling_vpls_spp=1,
        scaling_resolutions=[(16, 9), (48, 27)], fig1_crop=8, fig1_vpls=1000, fig1_max_slice_size=16,
    )


def lightslice_defaults() -> str:
    """The LightSlice integrator's default parameters, read from the plugin (they may change)."""
    try:
        integ = mi.load_dict({"type": "lightslice"})
    except Exception as exc:
        return f"not available: {exc}"
    names = ("columns", "max_slice_size", "neighbors", "initial_fraction")
    return ", ".join(f"{k} {getattr(integ, k)}" for k in names if hasattr(integ, k))


def plugin_available(method: str) -> bool:
    """Whether an integrator plugin is registered (lightcuts may not exist yet in a checkout)."""
    try:
        mi.load_dict({"type": method, "num_vpls": 1})
    except Exception as exc:
        return "not found" not in str(exc).lower() and "unknown" not in str(exc).lower()
    return True
