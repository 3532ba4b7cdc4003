"""The paper's comparison (Table 2, Figs. 1, 3, 4, 5) and a LightSlice scaling study, as one command.

    python -m benchmarks.run [--quick] [--scenes a,b] [--out DIR] [--spp N] [--resume] [--no-scaling]

Per scene (paper analogue: ``sponza/sunsky.xml`` Sanmiguel, ``veach-ajar/scene.xml`` Museum,
``staircase2/scene.xml`` Condo, ``sponza/envmap.xml`` Lobby), all renders share seed 0, hence the same
gather points (rows of A) and VPLs (columns of A):

1. the brute-force ``vpl`` reference (exact row sums of A) and a converged Mitsuba ``path`` image;
2. LightSlice at its defaults (after one untimed warm-up render at full size, so that Dr.Jit's kernel
   compilation is not charged to it) and at a few other ``columns`` budgets (Fig. 4);
3. sweeps of MRCS (rows x columns) and lightcuts (error x max_cut), each after a warm-up render at its
   cheapest setting;
4. equal quality: the fastest setting whose average relative error is <= LightSlice's (a bisection
   between the sweep points refines it; if no setting reaches it, the sweep is extended and the best
   one is reported as a lower bound ">= x"); speedup = its time / LightSlice's time;
5. equal time: the budget (MRCS columns at the equal-quality rows, lightcuts max_cut at error 0.01,
   ``path`` spp) interpolated on log(time) and re-rendered until its time is within 10 % of
   LightSlice's (at most 3 tries); its error is reported;
6. the share of LightSlice's time spent tracing rays: its shadow rays / raw ``scene.ray_test``
   throughput on the same gather points and VPLs / its total time.

Settings: full = 320x180 pixels, 2 spp (gather points per pixel; 4 was planned, see the note in
:func:`full_settings`), 100k VPLs, max_depth 8, four scenes, 61 min measured on an idle 2-core
machine (the vpl references are 22 of them); ``--quick`` = 48x27, 1 spp, 3k VPLs, two scenes, two
sweep points per baseline, well under a minute with warm kernel caches (a few minutes cold, as in CI).

Outputs in ``--out`` (default ``benchmarks/results/``, ``benchmarks/results/quick`` with ``--quick``):
``table2.md`` / ``table2.json``, ``fig1.png``, ``fig3_<scene>.png``, ``fig4_<scene>.png``,
``fig5_<scene>.png``, ``scaling.md`` / ``scaling.json`` / ``scaling.png``, the key images as EXR under
``images/<scene>/`` and a render cache under ``cache/`` (``--resume`` reuses it after an interruption).
Times are wall clock (``time.perf_counter``) around ``integrator.render`` (the integrators synchronise
Dr.Jit inside); they include gather points and VPL generation, which every method pays alike.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
import traceback
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import mitsuba as mi
import numpy as np

import lightslice_mi  # noqa: F401  (variant, plugin registration; libLLVM: see benchmarks/__init__.py)
from benchmarks import figures
from benchmarks.common import RESULTS, machine, read_cached, reference_version, shared_scenes, write_cached
from benchmarks.common import md_table as _md_table
from benchmarks.throughput import raw_ray_test
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.io import metrics
from lightslice_mi.io.exr import write_exr, write_png
from lightslice_mi.io.pictures import matrix_picture, slice_map_picture
from lightslice_mi.progress import set_quiet
from lightslice_mi.scene import load_scene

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


# -------------------------------------------------------------------------------------------------
# Renders
# -------------------------------------------------------------------------------------------------
@dataclass
class Render:
    """One timed render and its errors (``image`` is never written to JSON)."""

    method: str
    params: dict[str, Any]
    role: str
    seconds: float | None = None
    cpu_seconds: float | None = None  # process CPU time: ~2 x seconds on an idle 2-core machine
    stats: dict[str, Any] = field(default_factory=dict)
    image: np.ndarray | None = None
    failed: str | None = None
    rel_error: float | None = None
    l2_error: float | None = None
    rel_error_path: float | None = None
    l2_error_path: float | None = None
    block_error_path: float | None = None  # avg. relative error of BLOCK x BLOCK pixel means vs path
    ratio_path: float | None = None  # mean radiance / the converged path's (1 = no energy bias)
    ciede2000: float | None = None
    cached: bool = False

    @property
    def ok(self) -> bool:
        return self.failed is None and self.seconds is not None

    def setting(self) -> str:
        if self.method == "lightslice" and "columns" not in self.params:
            return f"columns={(self.stats or {}).get('columns', '?')} (default)"
        keys = {"lightslice": ["max_slice_size", "columns"], "mrcs": ["rows", "columns"],
                "lightcuts": ["error", "max_cut"], "path": ["spp"], "vpl": []}
        keys = keys.get(self.method, sorted(self.params))
        return " ".join(f"{k}={self.params[k]}" for k in keys if k in self.params) or "-"

    def summary(self) -> dict[str, Any]:
        d = {k: v for k, v in asdict(self).items() if k not in ("image", "stats")}
        d["setting"] = self.setting()
        d["stats"] = _jsonable(self.stats)
        return d


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):  # dicts and the render's stats record
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist()) if x.size <= 64 else f"array{list(x.shape)}"
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    return str(x)


def code_version() -> str:
    """Hash of the renderer's sources: ``--resume`` reuses a cached render only from identical code."""
    root = Path(lightslice_mi.__file__).resolve().parent
    h = hashlib.sha1()
    files = list(root.glob("*.py")) + list((root / "integrators").glob("*.py"))
    if (root.parent / "integrators").is_dir():  # editable checkout: plugins live next to the package
        files += list((root.parent / "integrators").glob("*.py"))
    for path in sorted(files):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


def scene_key(rel: str) -> str:
    """File-name key of a scene: ``sponza/sunsky.xml`` -> ``sponza-sunsky``, ``staircase2/scene.xml`` ->
    ``staircase2``."""
    p = Path(rel)
    parts = [p.parent.name] if p.stem == "scene" else [p.parent.name, p.stem]
    return "-".join(x for x in parts if x)


#: Block size of :func:`block_means`: averaging BLOCK x BLOCK pixels removes most of the converged path
#: image's remaining noise and the pixel anti-aliasing difference (a few gather points per pixel
#: against hundreds of path samples), leaving the low-frequency bias of the VPL method itself.
BLOCK = 8


def block_means(img: np.ndarray, k: int = BLOCK) -> np.ndarray:
    """Mean of every k x k pixel block (the image cropped to a multiple of k)."""
    h, w = img.shape[0] // k * k, img.shape[1] // k * k
    if h == 0 or w == 0:
        return img
    return img[:h, :w].reshape(h // k, k, w // k, k, -1).mean(axis=(1, 3))


def path_errors(rec: Render, conv: np.ndarray) -> None:
    """Errors of ``rec`` against the converged path image: per pixel, per block, mean radiance."""
    rec.rel_error_path = metrics.avg_relative_error(rec.image, conv)
    rec.l2_error_path = metrics.l2_error(rec.image, conv)
    rec.block_error_path = metrics.avg_relative_error(block_means(rec.image), block_means(conv))
    rec.ratio_path = metrics.mean_radiance_ratio(rec.image, conv)


class Runner:
    """Renders, times, caches and reports (one progress line per finished render)."""

    def __init__(self, settings: Settings, out: Path, resume: bool) -> None:
        self.s = settings
        self.out = out
        self.resume = resume
        self.count = 0
        self.planned = 0
        self.t_start = time.perf_counter()
        self.code = code_version()
        self.code_ref = reference_version()  # what vpl and path renders depend on

    def _cache_path(self, key: str, method: str, props: dict, spp: int, res: tuple[int, int]) -> Path:
        code = self.code_ref if method in ("vpl", "path") else self.code
        ident = json.dumps([key, method, sorted(props.items()), spp, list(res), code], default=str)
        return self.out / "cache" / key / f"{method}_{hashlib.sha1(ident.encode()).hexdigest()[:16]}.npz"

    def render(self, scene: mi.Scene, key: str, method: str, props: dict[str, Any], role: str,
               res: tuple[int, int], spp: int = 0, ref: np.ndarray | None = None,
               conv: np.ndarray | None = None, warmup: bool = False, keep: Any = None) -> Render:
        """Render ``scene`` with integrator ``method``; errors against ``ref`` (vpl) and ``conv`` (path).

        ``keep(integ)`` is called with the integrator after a successful render (slice maps, rays).
        A failing render is recorded (``failed``), never fatal: the benchmark reports what it has.
        """
        props = dict(props)
        rec = Render(method, dict(props, **({"spp": spp} if method == "path" else {})), role)
        cache = self._cache_path(key, method, props, spp, res)
        hit = read_cached(cache) if self.resume and not warmup and keep is None else None
        if hit is not None:
            rec.image, meta = hit
            rec.seconds, rec.stats, rec.cached = meta["seconds"], meta["stats"], True
            rec.cpu_seconds = meta.get("cpu_seconds")
        else:
            try:
                integ = mi.load_dict({"type": method, **props})
                t0, c0 = time.perf_counter(), time.process_time()
                img = integ.render(scene, seed=0, spp=spp)
                rec.image = np.array(img)[..., :3].astype(np.float32)
                rec.seconds = time.perf_counter() - t0
                rec.cpu_seconds = time.process_time() - c0
                rec.stats = _jsonable(getattr(integ, "last_stats", {}) or {})
                if keep is not None:
                    keep(integ)
            except Exception as exc:  # a missing plugin or a crashing baseline must not stop the run
                text = str(exc).strip()
                rec.failed = f"{type(exc).__name__}: {text.splitlines()[-1] if text else ''}"
                rec.image = None
                traceback.print_exc(limit=3, file=sys.stderr)
            if rec.ok and not warmup:
                write_cached(cache, rec.image, {"seconds": rec.seconds, "cpu_seconds": rec.cpu_seconds,
                                                "stats": rec.stats})
        if rec.ok:
            if ref is not None:
                rec.rel_error = metrics.avg_relative_error(rec.image, ref)
                rec.l2_error = metrics.l2_error(rec.image, ref)
            if conv is not None:
                path_errors(rec, conv)
        self.report(key, rec, warmup)
        return rec

    def report(self, key: str, rec: Render, warmup: bool) -> None:
        self.count += 1
        self.planned = max(self.planned, self.count)
        what = f"{rec.method} {rec.setting()}" + (" (warm-up)" if warmup else "")
        if not rec.ok:
            line = f"FAILED {rec.failed}"
        else:
            line = f"{rec.seconds:8.2f} s"
            if rec.cpu_seconds is not None:
                line += f" (cpu {rec.cpu_seconds:7.1f} s)"
            if rec.rel_error is not None:
                line += f"  err {100 * rec.rel_error:7.3f} %"
            if rec.rel_error_path is not None:
                line += f"  (vs path {100 * rec.rel_error_path:6.3f} %)"
            if rec.cached:
                line += "  [cached]"
        elapsed = time.perf_counter() - self.t_start
        print(f"[{self.count:3d}/~{self.planned}] {elapsed / 60:5.1f} min  {key:14s} {what:38s} {line}",
              flush=True)


# -------------------------------------------------------------------------------------------------
# Searches
# -------------------------------------------------------------------------------------------------
def budget_for_time(points: list[tuple[float, float]], target: float) -> float:
    """Budget b with time(b) = ``target``, interpolating log t against log b over (b, t) ``points``.

    Inside the measured range: piecewise-linear in log-log between the two bracketing points (in
    budget order). Outside: extrapolated with the slope of the two nearest points, a slope that noise
    made non-positive being replaced by 1 (time proportional to budget).
    """
    pts = sorted({(float(b), float(t)) for b, t in points if b > 0 and t > 0})
    if not pts:
        raise ValueError("budget_for_time: no points")
    if len(pts) == 1:
        b, t = pts[0]
        return b * target / t
    lt = math.log(target)
    for (b0, t0), (b1, t1) in zip(pts, pts[1:], strict=False):
        if min(t0, t1) <= target <= max(t0, t1) and t0 != t1:
            f = (lt - math.log(t0)) / (math.log(t1) - math.log(t0))
            return math.exp(math.log(b0) + f * (math.log(b1) - math.log(b0)))
    (b0, t0), (b1, t1) = (pts[0], pts[1]) if target < min(t for _, t in pts) else (pts[-2], pts[-1])
    slope = (math.log(t1) - math.log(t0)) / (math.log(b1) - math.log(b0))
    if not slope > 0.05:
        slope = 1.0
    b_end, t_end = (b0, t0) if target < min(t0, t1) else (b1, t1)
    return math.exp(math.log(b_end) + (lt - math.log(t_end)) / slope)


def equal_quality(points: list[Render], target: float, t_ls: float) -> dict[str, Any]:
    """The fastest render with avg. relative error <= ``target``; else the best one, as a lower bound."""
    ok = [p for p in points if p.ok and p.rel_error is not None]
    if not ok or not t_ls:
        return {"speedup": None, "lower_bound": None, "setting": None, "seconds": None, "rel_error": None,
                "reached": False}
    passing = [p for p in ok if p.rel_error <= target]
    best = min(passing, key=lambda p: p.seconds) if passing else min(ok, key=lambda p: p.rel_error)
    return {"speedup": best.seconds / t_ls, "lower_bound": not passing, "reached": bool(passing),
            "setting": best.setting(), "params": best.params, "seconds": best.seconds,
            "rel_error": best.rel_error, "l2_error": best.l2_error}


def fmt_speedup(eq: dict[str, Any]) -> str:
    if eq.get("speedup") is None:
        return "n/a"
    return (">= " if eq["lower_bound"] else "") + f"x{eq['speedup']:.2f}"


class SceneBench:
    """All renders of one scene (Table 2 rows, sweeps, Figs. 3-5)."""

    def __init__(self, runner: Runner, rel: str) -> None:
        self.r = runner
        self.s = runner.s
        self.rel = rel
        self.key = scene_key(rel)
        self.name = SCENES.get(rel, rel)
        self.res = self.s.resolution
        self.base = {"num_vpls": self.s.num_vpls, "max_depth": self.s.max_depth}
        self.ref: np.ndarray | None = None
        self.conv: np.ndarray | None = None
        self.sweeps: dict[str, list[Render]] = {"lightslice": [], "mrcs": [], "lightcuts": [], "path": []}
        self.special: dict[str, Render] = {}
        self.warmups: dict[str, float | None] = {}
        self.ls_integ_info: dict[str, Any] = {}
        self.slice_map: np.ndarray | None = None
        self.ray_share: dict[str, Any] = {}
        self.equal_quality: dict[str, Any] = {}
        self.equal_time: dict[str, Any] = {}

    def go(self, method: str, props: dict[str, Any], role: str, spp: int = 0, warmup: bool = False,
           keep: Any = None) -> Render:
        full = dict(self.base, **props) if method != "path" else {"max_depth": self.s.max_depth, **props}
        # Always pass spp: a render with an explicit spp changes the scene sampler's sample count.
        spp = spp or self.s.spp
        return self.r.render(self.scene, self.key, method, full, role, self.res, spp=spp, ref=self.ref,
                             conv=self.conv, warmup=warmup, keep=keep)

    # ---------------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        s = self.s
        w, h = self.res
        self.scene = load_scene(shared_scenes() / self.rel, resolution=(w, h), spp=s.spp,
                                params={"integrator": "path", "max_depth": s.max_depth})
        ref = self.go("vpl", {}, "reference")
        self.special["reference"] = ref
        if not ref.ok:
            raise RuntimeError(f"{self.rel}: the vpl reference failed ({ref.failed}); nothing to compare")
        self.ref = ref.image
        conv = self.go("path", {}, "converged path", spp=s.converged_spp)
        self.special["path_converged"] = conv
        if conv.ok:
            self.conv = conv.image
            path_errors(ref, conv.image)
            path_errors(conv, conv.image)
        ref.rel_error, ref.l2_error = 0.0, 0.0

        # LightSlice: warm-up, default, Fig. 4 budgets.
        warm = self.go("lightslice", {}, "warm-up", warmup=True)
        self.warmups["lightslice"] = warm.seconds
        ls = self.go("lightslice", {}, "lightslice", keep=self._keep_lightslice)
        self.special["lightslice"] = ls
        self.sweeps["lightslice"].append(ls)
        default_columns = (ls.stats or {}).get("columns")
        for c in s.ls_columns:
            if c != default_columns:
                self.sweeps["lightslice"].append(self.go("lightslice", {"columns": c}, "sweep"))
        for extra in s.ls_extra:
            self.sweeps["lightslice"].append(self.go("lightslice", dict(extra), "sweep"))
        t_ls = ls.seconds if ls.ok else None
        target = ls.rel_error if ls.ok else None

        # Baseline sweeps (each after a warm-up at its cheapest setting).
        for method, (dim, bud) in BASELINES.items():
            sweep = s.mrcs_sweep if method == "mrcs" else s.lc_sweep
            d0, b0 = min(sweep, key=lambda x: x[1])
            warm = self.go(method, {dim: d0, bud: b0}, "warm-up", warmup=True)
            self.warmups[method] = warm.seconds
            if warm.failed and not plugin_available(method):
                self.equal_quality[method] = {"speedup": None, "lower_bound": None, "missing": warm.failed}
                continue
            for d, b in sweep:
                self.sweeps[method].append(self.go(method, {dim: d, bud: b}, "sweep"))
            if target is not None:
                self._search_equal_quality(method, target, t_ls)
                self.equal_quality[method] = equal_quality(self.sweeps[method], target, t_ls)
                self._search_equal_time(method, t_ls)
                # The equal-time renders are sweep points too: one of them may be the faster match.
                self.equal_quality[method] = equal_quality(self.sweeps[method], target, t_ls)

        # Mitsuba path at equal time (spp from a 1-spp timing, after a 1-spp warm-up).
        self.go("path", {}, "warm-up", spp=1, warmup=True)
        p1 = self.go("path", {}, "sweep", spp=1)
        self.sweeps["path"].append(p1)
        if t_ls and p1.ok:
            self._search_equal_time_path(t_ls)

        for r in self.key_renders():
            if r is not None and r.ok and self.ref is not None:
                r.ciede2000 = metrics.ciede2000(r.image, self.ref, exposure=figures.auto_exposure(self.ref))
        self.save_images()
        self.figures()
        return self.result()

    def _keep_lightslice(self, integ: Any) -> None:
        self.slice_map = integ.slice_map()
        self.ls_integ_info = {"slices": integ.last_stats.get("slices")}
        try:
            self.ray_share = self._measure_ray_share(integ)
        except Exception as exc:  # the ray-share figure is a diagnostic: never fatal
            self.ray_share = {"failed": f"{type(exc).__name__}: {exc}"}

    def _measure_ray_share(self, integ: Any) -> dict[str, Any]:
        """Raw ``ray_test`` rate on LightSlice's own gather points and VPLs (random valid rows x all n)."""
        gp, vpls = integ.last_gather, integ.last_vpls
        A = TransportMatrix(self.scene, gp, vpls, integ.clamp, integ.max_depth)
        valid = np.flatnonzero(np.asarray(gp.valid))
        n = vpls.count
        target_rays = 20_000_000 if self.s.mode == "full" else 2_000_000
        k = int(min(valid.size, max(1, target_rays // max(n, 1))))
        rows = np.sort(np.random.default_rng(7).choice(valid, size=k, replace=False)).astype(np.uint32)
        raw_ray_test(A, rows[: max(1, min(k, 4))])  # compile
        rays, secs = raw_ray_test(A, rows)
        rate = rays / secs
        shadow = int(integ.last_stats.get("shadow_rays", 0))
        return {"raw_rays": rays, "raw_seconds": secs, "raw_Mrays_per_s": rate / 1e6, "shadow_rays": shadow,
                "tracing_seconds": shadow / rate, "rows_measured": k}

    # ---------------------------------------------------------------------------------------------
    def _group(self, method: str, dim_value: Any) -> list[Render]:
        dim, bud = BASELINES[method]
        return [p for p in self.sweeps[method] if p.ok and p.params.get(dim) == dim_value]

    def _search_equal_quality(self, method: str, target: float, t_ls: float) -> None:
        """Refine (bisection in log budget) or extend (doubling) the sweep around LightSlice's error."""
        dim, bud = BASELINES[method]
        for _ in range(self.s.extend_steps):
            ok = [p for p in self.sweeps[method] if p.ok and p.rel_error is not None]
            if not ok or any(p.rel_error <= target for p in ok):
                break
            best = min(ok, key=lambda p: p.rel_error)
            group = self._group(method, best.params[dim])
            b = 2 * max(p.params[bud] for p in group)
            t_pred = budget_time(group, bud, b)
            if t_pred is not None and t_pred > self.s.max_render_factor * t_ls:
                break
            self.sweeps[method].append(self.go(method, {dim: best.params[dim], bud: b}, "extend"))
        for _ in range(self.s.refine_steps):
            ok = [p for p in self.sweeps[method] if p.ok and p.rel_error is not None]
            passing = [p for p in ok if p.rel_error <= target]
            if not passing:
                break
            best = min(passing, key=lambda p: p.seconds)
            d, b_pass = best.params[dim], best.params[bud]
            failing = [p.params[bud] for p in self._group(method, d)
                       if p.rel_error > target and p.params[bud] < b_pass]
            if not failing:
                break
            b = int(round(math.sqrt(max(failing) * b_pass)))
            if b in (max(failing), b_pass) or any(p.params[bud] == b for p in self._group(method, d)):
                break
            self.sweeps[method].append(self.go(method, {dim: d, bud: b}, "refine"))

    def _search_equal_time(self, method: str, t_ls: float) -> None:
        dim, bud = BASELINES[method]
        if method == "mrcs":
            eq = self.equal_quality.get(method, {})
            d = (eq.get("params") or {}).get(dim, max(r for r, _ in self.s.mrcs_sweep))
        else:
            errors = [e for e, _ in self.s.lc_sweep]
            d = EQUAL_TIME_LC_ERROR if EQUAL_TIME_LC_ERROR in errors else errors[0]
        b_min = 10
        for _ in range(self.s.equal_time_tries):
            group = self._group(method, d)
            if not group or any(abs(p.seconds / t_ls - 1) <= TIME_TOLERANCE for p in group):
                break
            b = int(round(budget_for_time([(p.params[bud], p.seconds) for p in group], t_ls)))
            b = max(b_min, min(b, 100 * max(p.params[bud] for p in group)))
            if any(p.params[bud] == b for p in group):
                break
            self.sweeps[method].append(self.go(method, {dim: d, bud: b}, "equal time"))
        group = self._group(method, d)
        if group:
            self._set_equal_time(method, min(group, key=lambda p: abs(math.log(p.seconds / t_ls))), t_ls)

    def _set_equal_time(self, method: str, best: Render, t_ls: float) -> None:
        self.special[f"{method}_equal_time"] = best
        self.equal_time[method] = {"setting": best.setting(), "params": best.params, "seconds": best.seconds,
                                   "time_ratio": best.seconds / t_ls, "rel_error": best.rel_error,
                                   "l2_error": best.l2_error, "rel_error_path": best.rel_error_path,
                                   "matched": abs(best.seconds / t_ls - 1) <= TIME_TOLERANCE,
                                   "from": best.role}

    def _search_equal_time_path(self, t_ls: float) -> None:
        for _ in range(self.s.equal_time_tries):
            pts = [p for p in self.sweeps["path"] if p.ok]
            if any(abs(p.seconds / t_ls - 1) <= TIME_TOLERANCE for p in pts):
                break
            spp = max(1, int(round(budget_for_time([(p.params["spp"], p.seconds) for p in pts], t_ls))))
            if any(p.params["spp"] == spp for p in pts):
                break
            self.sweeps["path"].append(self.go("path", {}, "equal time", spp=spp))
        pts = [p for p in self.sweeps["path"] if p.ok]
        self._set_equal_time("path", min(pts, key=lambda p: abs(math.log(p.seconds / t_ls))), t_ls)

    # ---------------------------------------------------------------------------------------------
    def eq_quality_render(self, method: str) -> Render | None:
        eq = self.equal_quality.get(method) or {}
        if eq.get("params") is None:
            return None
        return next((p for p in self.sweeps[method] if p.ok and p.params == eq["params"]), None)

    def key_renders(self) -> list[Render | None]:
        sp = self.special
        return [sp.get("lightslice"), self.eq_quality_render("mrcs"), sp.get("mrcs_equal_time"),
                self.eq_quality_render("lightcuts"), sp.get("lightcuts_equal_time"),
                sp.get("path_equal_time"), sp.get("reference"), sp.get("path_converged")]

    def table_rows(self) -> list[dict[str, Any]]:
        """The scene's Table 2 rows (one per method / comparison)."""
        sp = self.special
        ls = sp.get("lightslice")
        t_ls = ls.seconds if ls is not None and ls.ok else None
        rows = []
        entries = [("LightSlice", ls), ("MRCS equal quality", self.eq_quality_render("mrcs")),
                   ("MRCS equal time", sp.get("mrcs_equal_time")),
                   ("lightcuts equal quality", self.eq_quality_render("lightcuts")),
                   ("lightcuts equal time", sp.get("lightcuts_equal_time")),
                   ("path equal time", sp.get("path_equal_time")), ("vpl reference", sp.get("reference")),
                   ("path converged", sp.get("path_converged"))]
        for label, r in entries:
            row: dict[str, Any] = {"scene": self.name, "method": label}
            if r is None:
                row["setting"] = "n/a"
                rows.append(row)
                continue
            st = r.stats or {}
            times = st.get("times", {}) or {}
            row.update(setting=r.setting(), rays_per_pixel=st.get("rays_per_pixel"), slices=st.get("slices"),
                       rows=st.get("rows"), columns=st.get("columns"), max_cut=st.get("max_cut"),
                       avg_cut=st.get("avg_cut_size"), seconds=r.seconds, cpu_seconds=r.cpu_seconds,
                       rel_error=r.rel_error,
                       l2_error=r.l2_error, rel_error_path=r.rel_error_path, l2_error_path=r.l2_error_path,
                       block_error_path=r.block_error_path, ratio_path=r.ratio_path,
                       ciede2000=r.ciede2000, failed=r.failed)
            if r.method == "path":
                row["spp"] = r.params.get("spp")
            if r.method == "lightslice":
                row.update(t_slice_sampling=times.get("slice_sampling"),
                           t_initial_clustering=times.get("initial_clustering"),
                           t_refinement=times.get("refinement"), t_reconstruction=times.get("reconstruction"))
            other = {k: v for k, v in times.items() if k not in ("total", "splat", "slice_sampling",
                                                                 "initial_clustering", "refinement",
                                                                 "reconstruction")}
            row["other_stages"] = ", ".join(f"{k} {v:.1f}" for k, v in other.items())
            if t_ls and r.seconds and label.endswith("equal quality"):
                eq = self.equal_quality.get("mrcs" if label.startswith("MRCS") else "lightcuts", {})
                row["speedup"] = fmt_speedup(eq)
            elif t_ls and r.seconds and label != "LightSlice":
                row["time_ratio"] = r.seconds / t_ls
            rows.append(row)
        return rows

    def save_images(self) -> None:
        d = self.r.out / "images" / self.key
        for name, r in self.special.items():
            if r is not None and r.ok:
                write_exr(d / f"{name}.exr", r.image)
        if self.slice_map is not None:
            write_png(d / "slice_map.png", self.slice_map)

    def figures(self) -> None:
        out, sp = self.r.out, self.special
        if self.ref is None:
            return
        panels = []
        for label, name in (("LightSlice", "lightslice"), ("MRCS", "mrcs_equal_time"),
                            ("lightcuts", "lightcuts_equal_time"), ("path", "path_equal_time")):
            r = sp.get(name)
            if r is not None and r.ok:
                cap = f"{label} {r.setting()}\n{r.seconds:.1f} s, err {100 * r.rel_error:.2f} %"
                panels.append((cap, r.image, metrics.relative_error_map(r.image, self.ref)))
            else:
                panels.append((f"{label} (not available)", None, None))
        figures.equal_time_sheet(out / f"fig3_{self.key}.png", self.name + f" ({self.rel})",
                                 [(c, i) for c, i, _ in panels], self.ref, self.slice_map)
        figures.error_images(out / f"fig5_{self.key}.png", self.name, [(c, e) for c, _, e in panels])
        series = []
        ls = sp.get("lightslice")
        series.append({"method": "lightslice", "label": "LightSlice (columns)",
                       "points": [(p.seconds, p.rel_error, p.rel_error_path)
                                  for p in self.sweeps["lightslice"] if p.ok],
                       "highlight": [(ls.seconds, ls.rel_error, ls.rel_error_path, "default")]
                       if ls is not None and ls.ok else []})
        for method, (dim, _) in BASELINES.items():
            values = sorted({p.params[dim] for p in self.sweeps[method] if p.ok})
            hl = []
            for tag, r in (("eq. quality", self.eq_quality_render(method)),
                           ("eq. time", sp.get(f"{method}_equal_time"))):
                if r is not None:
                    hl.append((r.seconds, r.rel_error, r.rel_error_path, tag))
            for k, v in enumerate(values):
                series.append({"method": method, "label": f"{method} {dim}={v}",
                               "points": [(p.seconds, p.rel_error, p.rel_error_path)
                                          for p in self._group(method, v)],
                               "highlight": hl if k == 0 else []})
        series.append({"method": "path", "label": "path (spp)",
                       "points": [(p.seconds, p.rel_error, p.rel_error_path)
                                  for p in self.sweeps["path"] if p.ok]})
        figures.error_vs_time(out / f"fig4_{self.key}.png", self.name, series)

    def result(self) -> dict[str, Any]:
        ls = self.special.get("lightslice")
        share = dict(self.ray_share)
        if ls is not None and ls.ok and "tracing_seconds" in share:
            share["share_of_time"] = share["tracing_seconds"] / ls.seconds
        return {
            "scene": self.rel, "paper_analogue": self.name, "resolution": list(self.res), "spp": self.s.spp,
            "num_vpls": self.s.num_vpls, "rows": self.table_rows(),
            "equal_quality": self.equal_quality, "equal_time": self.equal_time, "ray_share": share,
            "warmup_seconds": self.warmups,
            "sweeps": {m: [p.summary() for p in pts] for m, pts in self.sweeps.items()},
            "special": {k: v.summary() for k, v in self.special.items() if v is not None},
        }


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


def budget_time(group: list[Render], bud: str, b: float) -> float | None:
    """Predicted time of budget ``b`` from a sweep group (log-log extrapolation of the last two)."""
    pts = sorted((p.params[bud], p.seconds) for p in group if p.ok)
    if len(pts) < 2:
        return pts[0][1] * b / pts[0][0] if pts else None
    (b0, t0), (b1, t1) = pts[-2], pts[-1]
    slope = math.log(t1 / t0) / math.log(b1 / b0) if b1 != b0 and t1 > 0 and t0 > 0 else 1.0
    return t1 * (b / b1) ** max(slope, 0.0)


# -------------------------------------------------------------------------------------------------
# Fig. 1 and the scaling study
# -------------------------------------------------------------------------------------------------
def figure1(runner: Runner) -> dict[str, Any]:
    """Fig. 1: A for a small crop of the Sanmiguel analogue, rows by slice, columns by global cluster."""
    s = runner.s
    rel = "sponza/sunsky.xml"
    w, h = s.resolution if s.mode == "quick" else (320, 180)
    c = s.fig1_crop
    scene = load_scene(shared_scenes() / rel, resolution=(w, h), spp=1,
                       params={"integrator": "path", "max_depth": s.max_depth})
    # A crop below the image centre: arches and floor, several surfaces, no sky.
    x0, y0 = (w - c) // 2, min(h - c, int(h * 0.6))
    params = mi.traverse(scene.sensors()[0])
    prefix = next(k for k in params.keys() if k.endswith("film.size"))[: -len("size")]
    params[prefix + "crop_size"] = mi.ScalarVector2u(c, c)
    params[prefix + "crop_offset"] = mi.ScalarPoint2u(x0, y0)
    params.update()
    props = {"type": "lightslice", "num_vpls": s.fig1_vpls, "max_depth": s.max_depth,
             "max_slice_size": s.fig1_max_slice_size, "columns": 64}
    integ = mi.load_dict(props)
    t0 = time.perf_counter()
    crop = np.array(integ.render(scene, seed=0, spp=1))[..., :3]
    gp, slices = integ.last_gather, integ.last_slices
    order = np.asarray(slices.order).astype(np.uint32)
    A = TransportMatrix(scene, gp, integ.last_vpls, integ.clamp, integ.max_depth)
    M = A.rows(mi.UInt32(order), stage="figure 1")
    # Columns that are zero on the whole crop (VPLs occluded from all of it) carry no structure: drop them.
    nonzero = np.any(M != 0, axis=(0, 2))
    n_all = M.shape[1]
    M = M[:, nonzero]
    pic = matrix_picture(M, np.asarray(integ.last_assign)[nonzero], max_height=max(900, M.shape[0]))
    fy = max(1, int(np.ceil(M.shape[0] / max(900, M.shape[0]))))
    bounds = [int(o) / fy for o in np.asarray(slices.offsets)[1:-1]]
    caption = (f"A of a {c}x{c} crop at ({x0}, {y0}) of {rel} ({w}x{h}, 1 spp): {M.shape[0]} rows x "
               f"{M.shape[1]} nonzero of {n_all} VPLs; {slices.count} slices (max_slice_size "
               f"{s.fig1_max_slice_size}), "
               f"{int(np.max(np.asarray(integ.last_assign))) + 1} global clusters")
    figures.transport_matrix(runner.out / "fig1.png", pic, bounds, crop,
                             slice_map_picture(slices.slice_id, gp), caption)
    secs = time.perf_counter() - t0
    print(f"[fig1] {caption} ({secs:.1f} s)", flush=True)
    return {"caption": caption, "seconds": secs, "rows": int(M.shape[0]), "vpls": n_all,
            "nonzero_vpls": int(M.shape[1]),
            "slices": int(slices.count)}


def scaling_study(runner: Runner, table_scene: SceneBench | None) -> dict[str, Any]:
    """LightSlice time and error against num_vpls (small image) and against the number of pixels."""
    s = runner.s
    rel = s.scaling_scene
    key = scene_key(rel) + "-scaling"
    vpl_rows, pixel_rows = [], []

    def one(res: tuple[int, int], spp: int, nv: int, warm: bool) -> dict[str, Any]:
        scene = load_scene(shared_scenes() / rel, resolution=res, spp=spp,
                           params={"integrator": "path", "max_depth": s.max_depth})
        base = {"num_vpls": nv, "max_depth": s.max_depth}
        ref = runner.render(scene, key, "vpl", base, "scaling reference", res, spp=spp)
        if warm:
            runner.render(scene, key, "lightslice", base, "warm-up", res, spp=spp, warmup=True)
        ls = runner.render(scene, key, "lightslice", base, "scaling", res, spp=spp,
                           ref=ref.image if ref.ok else None)
        st = ls.stats or {}
        return {"resolution": f"{res[0]}x{res[1]}", "pixels": res[0] * res[1], "spp": spp, "num_vpls": nv,
                "seconds": ls.seconds, "rel_error": ls.rel_error, "l2_error": ls.l2_error,
                "rays_per_pixel": st.get("rays_per_pixel"), "slices": st.get("slices"),
                "stage_times": st.get("times"), "vpl_seconds": ref.seconds, "failed": ls.failed or ref.failed}

    for k, nv in enumerate(s.scaling_vpls):
        vpl_rows.append(one(s.scaling_vpls_resolution, s.scaling_vpls_spp, nv, warm=k == 0))
    for k, res in enumerate(s.scaling_resolutions):
        ls = table_scene.special.get("lightslice") if table_scene is not None else None
        ref = table_scene.special.get("reference") if table_scene is not None else None
        if tuple(res) == tuple(s.resolution) and ls is not None and ls.ok:
            st = ls.stats or {}
            pixel_rows.append({"resolution": f"{res[0]}x{res[1]}", "pixels": res[0] * res[1], "spp": s.spp,
                               "num_vpls": s.num_vpls, "seconds": ls.seconds, "rel_error": ls.rel_error,
                               "l2_error": ls.l2_error, "rays_per_pixel": st.get("rays_per_pixel"),
                               "slices": st.get("slices"), "stage_times": st.get("times"),
                               "vpl_seconds": ref.seconds if ref is not None else None,
                               "failed": None, "from": "table2"})
        else:
            pixel_rows.append(one(tuple(res), s.spp, s.num_vpls, warm=k == 0))
    return {"scene": rel, "vpls": vpl_rows, "pixels": pixel_rows,
            "vpl_caption": f"{rel}, {s.scaling_vpls_resolution[0]}x{s.scaling_vpls_resolution[1]}, "
                           f"{s.scaling_vpls_spp} spp (small image: every point needs a vpl reference)",
            "pixel_caption": f"{rel}, {s.spp} spp, {s.num_vpls} VPLs"}


# -------------------------------------------------------------------------------------------------
# Output
# -------------------------------------------------------------------------------------------------
def write_results(out: Path, name: str, data: dict[str, Any], markdown: str) -> None:
    """``<out>/<name>.json`` and ``.md`` with the header of :func:`benchmarks.common.write_results`."""
    out.mkdir(parents=True, exist_ok=True)
    info = machine()
    command = "python -m benchmarks.run " + " ".join(sys.argv[1:])
    data = {"command": command.strip(), "machine": info, **data}
    (out / f"{name}.json").write_text(json.dumps(_jsonable(data), indent=2, default=str))
    header = (f"Command: `{command.strip()}`  \n"
              f"Machine: {info['cpu']}, {info['cores']} cores, {info['memory_gib']} GiB; mitsuba "
              f"{info['mitsuba']}, drjit {info['drjit']}, {info['variant']}; commit {info['commit']}; "
              f"{info['date']}\n\n")
    (out / f"{name}.md").write_text(header + markdown)


def settings_text(s: Settings) -> str:
    w, h = s.resolution
    lines = [
        f"Settings ({s.mode}): {w}x{h} pixels, {s.spp} spp (gather points per pixel), {s.num_vpls} VPLs "
        f"(half direct, half indirect), max_depth {s.max_depth}, seed 0 for every render (same gather points "
        f"and VPLs for all methods). LightSlice at its defaults ({lightslice_defaults()}); for Fig. 4 also "
        f"columns {s.ls_columns}" + (f" and {s.ls_extra}" if s.ls_extra else "") + ".",
        f"Sweeps: MRCS (rows, columns) {s.mrcs_sweep}; lightcuts (error, max_cut) {s.lc_sweep}; equal "
        f"quality refined by up to {s.refine_steps} bisection render(s) and "
        f"extended by up to {s.extend_steps} doubled budget(s) per baseline; equal time within "
        f"{int(TIME_TOLERANCE * 100)} % of LightSlice's time in at most {s.equal_time_tries} tries (MRCS "
        f"columns at the equal-quality rows, lightcuts max_cut at error {EQUAL_TIME_LC_ERROR}, path spp).",
        f"Converged path: Mitsuba `path`, {s.converged_spp} spp, same max_depth ('vs path' columns). Errors: "
        "avg. relative error (mean over pixels of |Y - Y_ref| / max(Y_ref, 1 % of mean Y_ref)) and L2 "
        "(sqrt of the sum of squared RGB differences) against the vpl reference unless 'vs path'; "
        f"'{BLOCK}x{BLOCK}-block' compares {BLOCK}x{BLOCK}-pixel means (removes path noise and "
        "anti-aliasing: the VPL method's own bias remains) and 'mean radiance / path' the total energy.",
        "Timing: wall clock around `integrator.render` (gather points and VPL generation included). One "
        "untimed warm-up render per integrator and scene (LightSlice at its defaults, each baseline at its "
        "cheapest sweep setting, path at 1 spp) keeps Dr.Jit's kernel compilation out of the timings.",
    ]
    lines += s.notes
    return "\n\n".join(lines) + "\n"


SUMMARY_COLS = [("scene", "scene"), ("file", "file"), ("ls_time", "LightSlice time (s)"),
                ("ls_error", "LightSlice rel. error"), ("mrcs_eq", "MRCS equal quality"),
                ("lc_eq", "lightcuts equal quality"), ("mrcs_et", "MRCS equal-time error"),
                ("lc_et", "lightcuts equal-time error"), ("path_et", "path equal-time error"),
                ("ray_share", "LightSlice time tracing rays"), ("paper", "paper (LS err; MRCS, LC speedup)")]

ROW_COLS = [("method", "method"), ("setting", "setting"), ("rays_per_pixel", "rays/pixel"),
            ("slices", "slices"), ("rows", "rows"), ("columns", "columns"), ("max_cut", "max cut"),
            ("avg_cut", "avg cut"), ("spp", "spp"),
            ("t_slice_sampling", "slice sampling (s)"), ("t_initial_clustering", "init. clustering (s)"),
            ("t_refinement", "refinement (s)"), ("t_reconstruction", "reconstruction (s)"),
            ("other_stages", "other stages (s)"), ("seconds", "total (s)"), ("cpu_seconds", "cpu (s)"),
            ("rel_error", "rel. error"),
            ("l2_error", "L2"), ("rel_error_path", "rel. error vs path"), ("l2_error_path", "L2 vs path"),
            ("block_error_path", f"{BLOCK}x{BLOCK}-block rel. error vs path"),
            ("ratio_path", "mean radiance / path"),
            ("ciede2000", "CIEDE2000"), ("speedup", "LightSlice speedup"),
            ("time_ratio", "time / LightSlice")]

SWEEP_COLS = [("method", "method"), ("role", "role"), ("setting", "setting"), ("seconds", "time (s)"),
              ("cpu_seconds", "cpu (s)"),
              ("rays_per_pixel", "rays/pixel"), ("rel_error", "rel. error"), ("l2_error", "L2"),
              ("rel_error_path", "rel. error vs path"), ("block_error_path", "block error vs path"),
              ("failed", "failed")]


def md_table(rows: list[dict[str, Any]], columns: list[tuple[str, str]]) -> str:
    """:func:`benchmarks.common.md_table` with empty cells instead of "None"."""
    return _md_table([{k: ("" if v is None else v) for k, v in row.items()} for row in rows], columns)


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.2f} %"


def table2_markdown(s: Settings, results: dict[str, dict[str, Any]], extra: dict[str, Any]) -> str:
    md = ["# Table 2: LightSlice vs MRCS vs lightcuts (and Mitsuba path)\n", settings_text(s)]
    summary = []
    for rel, r in results.items():
        rows = {row["method"]: row for row in r["rows"]}
        ls = rows.get("LightSlice", {})
        eq, et = r["equal_quality"], r["equal_time"]

        def eqs(m: str, eq: dict = eq) -> str:
            e = eq.get(m) or {}
            if e.get("speedup") is None:
                return "n/a" + (f" ({e['missing']})" if e.get("missing") else "")
            return f"{e['seconds']:.1f} s ({fmt_speedup(e)}; {e['setting']}; {_pct(e['rel_error'])})"

        def ets(m: str, et: dict = et) -> str:
            e = et.get(m) or {}
            if e.get("seconds") is None:
                return "n/a"
            return f"{_pct(e['rel_error'])} ({e['setting']}, {e['seconds']:.1f} s)"

        p = PAPER.get(r["paper_analogue"], {})
        share = r["ray_share"].get("share_of_time")
        summary.append({
            "scene": r["paper_analogue"], "file": rel, "ls_time": ls.get("seconds"),
            "ls_error": _pct(ls.get("rel_error")), "mrcs_eq": eqs("mrcs"), "lc_eq": eqs("lightcuts"),
            "mrcs_et": ets("mrcs"), "lc_et": ets("lightcuts"), "path_et": ets("path"),
            "ray_share": "n/a" if share is None else f"{100 * share:.0f} %",
            "paper": (f"{_pct(p.get('ls_error'))}; x{p.get('mrcs_speedup')}, x{p.get('lc_speedup')}"
                      if p else ""),
        })
    md.append("## Summary\n")
    md.append(md_table(summary, SUMMARY_COLS))
    md.append("Speedup = the baseline's equal-quality time / LightSlice's time ('>=' : no setting reached "
              "LightSlice's error; the lowest-error one is shown, so the true speedup is larger).\n")
    for rel, r in results.items():
        md.append(f"\n## {r['paper_analogue']}: `{rel}`\n")
        md.append(md_table(r["rows"], ROW_COLS))
        share = r["ray_share"]
        if "share_of_time" in share:
            md.append(f"\nRay tracing share of LightSlice: {share['shadow_rays']} shadow rays at the raw "
                      f"`ray_test` rate of {share['raw_Mrays_per_s']:.1f} M rays/s (measured on "
                      f"{share['rows_measured']} random valid gather points x all VPLs of this render) = "
                      f"{share['tracing_seconds']:.1f} s, {100 * share['share_of_time']:.0f} % of its "
                      "time.\n")
        elif share:
            md.append(f"\nRay tracing share: not measured ({share.get('failed', 'n/a')}).\n")
        w = r["warmup_seconds"]
        md.append("\nWarm-up renders (untimed, s): " + ", ".join(
            f"{k} {v:.1f}" if v is not None else f"{k} failed" for k, v in w.items()) + "\n")
        sweep_rows = []
        for m, pts in r["sweeps"].items():
            for p in pts:
                sweep_rows.append({"method": m, "role": p["role"], "setting": p["setting"],
                                   "seconds": p["seconds"], "cpu_seconds": p["cpu_seconds"],
                                   "rays_per_pixel": (p["stats"] or {}).get("rays_per_pixel"),
                                   "rel_error": p["rel_error"], "l2_error": p["l2_error"],
                                   "rel_error_path": p["rel_error_path"],
                                   "block_error_path": p["block_error_path"], "failed": p["failed"] or ""})
        md.append("\n<details><summary>All renders of the sweeps</summary>\n\n")
        md.append(md_table(sweep_rows, SWEEP_COLS))
        md.append("\n</details>\n")
    if extra.get("fig1"):
        md.append(f"\nFig. 1: {extra['fig1'].get('caption', extra['fig1'])}\n")
    if extra.get("failures"):
        md.append("\n## Failures\n\n" + "\n".join(f"- {f}" for f in extra["failures"]) + "\n")
    md.append(f"\nTotal benchmark time: {extra.get('total_minutes', float('nan')):.1f} min.\n")
    return "\n".join(md)


def scaling_markdown(sc: dict[str, Any]) -> str:
    cols = [("num_vpls", "VPLs"), ("resolution", "resolution"), ("spp", "spp"), ("slices", "slices"),
            ("rays_per_pixel", "rays/pixel"), ("seconds", "LightSlice time (s)"), ("rel_error", "rel. error"),
            ("l2_error", "L2"), ("vpl_seconds", "vpl reference time (s)")]
    return ("# LightSlice scaling\n\n"
            f"## Against the number of VPLs ({sc['vpl_caption']})\n\n" + md_table(sc["vpls"], cols) +
            f"\n## Against the number of pixels ({sc['pixel_caption']})\n\n" + md_table(sc["pixels"], cols))


def select_scenes(arg: str | None, default: list[str]) -> list[str]:
    """``--scenes``: comma-separated scene files, directory names or paper names (``Museum``)."""
    if not arg:
        return default
    chosen = []
    for token in (t.strip() for t in arg.split(",") if t.strip()):
        hits = [rel for rel, name in SCENES.items()
                if token.lower() in (rel.lower(), name.lower(), scene_key(rel).lower())]
        if not hits:
            hits = [rel for rel in SCENES if rel.startswith(token)]
        if not hits:
            raise SystemExit(f"benchmarks.run: unknown scene {token!r} (known: {', '.join(SCENES)}, "
                             f"{', '.join(SCENES.values())})")
        chosen += [h for h in hits if h not in chosen]
    return chosen


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, 2 scenes (CI smoke run, a few minutes)")
    ap.add_argument("--scenes", help="comma-separated subset: scene files, directories or paper names")
    ap.add_argument("--out", type=Path, help="output directory (default benchmarks/results[/quick])")
    ap.add_argument("--spp", type=int, help="override the samples (gather points) per pixel")
    ap.add_argument("--resume", action="store_true", help="reuse cached renders of an interrupted run")
    ap.add_argument("--no-scaling", action="store_true", help="skip the scaling study and Fig. 1")
    args = ap.parse_args(argv)
    s = quick_settings() if args.quick else full_settings()
    s.scenes = select_scenes(args.scenes, s.scenes)
    if args.spp:
        if args.spp < 1:
            raise SystemExit(f"benchmarks.run: --spp must be >= 1, got {args.spp}")
        s.notes.append(f"spp set to {args.spp} on the command line (default {s.spp}).")
        s.spp = args.spp
    out = args.out or (RESULTS / "quick" if args.quick else RESULTS)
    out.mkdir(parents=True, exist_ok=True)
    set_quiet(True)  # one line per render instead of progress bars
    runner = Runner(s, out, args.resume)
    per_scene = 4 + len(s.ls_columns) + len(s.ls_extra) + 3 + len(s.mrcs_sweep) + len(s.lc_sweep) \
        + 2 * (s.refine_steps + s.equal_time_tries) + 2
    runner.planned = per_scene * len(s.scenes) + (0 if args.no_scaling else
                                                  3 * len(s.scaling_vpls) + 3 * len(s.scaling_resolutions))
    print(settings_text(s), flush=True)
    results: dict[str, dict[str, Any]] = {}
    benches: dict[str, SceneBench] = {}
    extra: dict[str, Any] = {"failures": []}

    def dump() -> None:
        extra["total_minutes"] = (time.perf_counter() - runner.t_start) / 60
        speed = {rel: {m: r["equal_quality"].get(m, {"speedup": None, "lower_bound": None})
                       for m in BASELINES} for rel, r in results.items()}
        data = {"settings": asdict(s), "speedup": speed, "scenes": results, "fig1": extra.get("fig1"),
                "failures": extra["failures"], "total_minutes": extra["total_minutes"]}
        write_results(out, "table2", data, table2_markdown(s, results, extra))

    for rel in s.scenes:
        bench = SceneBench(runner, rel)
        try:
            results[rel] = bench.run()
            benches[rel] = bench
        except Exception as exc:
            traceback.print_exc()
            extra["failures"].append(f"{rel}: {type(exc).__name__}: {exc}")
        for method in ("lightslice", "mrcs", "lightcuts", "path"):
            for p in bench.sweeps.get(method, []):
                if p.failed:
                    extra["failures"].append(f"{rel}: {p.method} {p.setting()}: {p.failed}")
        dump()
    if not args.no_scaling:
        try:
            extra["fig1"] = figure1(runner)
        except Exception as exc:
            traceback.print_exc()
            extra["failures"].append(f"fig1: {type(exc).__name__}: {exc}")
        try:
            sc = scaling_study(runner, benches.get(s.scaling_scene))
            figures.scaling(out / "scaling.png", sc["vpls"], sc["pixels"], sc["vpl_caption"],
                            sc["pixel_caption"])
            write_results(out, "scaling", sc, scaling_markdown(sc))
            print(scaling_markdown(sc), flush=True)
        except Exception as exc:
            traceback.print_exc()
            extra["failures"].append(f"scaling: {type(exc).__name__}: {exc}")
    dump()
    print((out / "table2.md").read_text(), flush=True)
    print(f"benchmarks.run: results in {out} ({extra['total_minutes']:.1f} min)", flush=True)


if __name__ == "__main__":
    main()
