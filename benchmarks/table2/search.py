"""Table 2 harness: equal-quality and equal-time searches of the baselines against LightSlice, per scene."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

import lightslice_mi  # noqa: F401  (variant, plugin registration; libLLVM: see benchmarks/__init__.py)
from benchmarks import figures
from benchmarks.common import shared_scenes
from benchmarks.table2.renders import Render, Runner, path_errors, scene_key
from benchmarks.table2.settings import (
    BASELINES,
    EQUAL_TIME_LC_ERROR,
    SCENES,
    TIME_TOLERANCE,
    plugin_available,
)
from benchmarks.throughput import raw_ray_test
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.io import metrics
from lightslice_mi.io.exr import write_exr, write_png
from lightslice_mi.scene import load_scene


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


def budget_time(group: list[Render], bud: str, b: float) -> float | None:
    """Predicted time of budget ``b`` from a sweep group (log-log extrapolation of the last two)."""
    pts = sorted((p.params[bud], p.seconds) for p in group if p.ok)
    if len(pts) < 2:
        return pts[0][1] * b / pts[0][0] if pts else None
    (b0, t0), (b1, t1) = pts[-2], pts[-1]
    slope = math.log(t1 / t0) / math.log(b1 / b0) if b1 != b0 and t1 > 0 and t0 > 0 else 1.0
    return t1 * (b / b1) ** max(slope, 0.0)
