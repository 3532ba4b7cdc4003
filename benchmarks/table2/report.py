"""Table 2 harness: markdown and JSON of the results."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import lightslice_mi  # noqa: F401  (variant, plugin registration; libLLVM: see benchmarks/__init__.py)
from benchmarks.common import machine
from benchmarks.common import md_table as _md_table
from benchmarks.table2.renders import BLOCK, jsonable
from benchmarks.table2.search import fmt_speedup
from benchmarks.table2.settings import (
    EQUAL_TIME_LC_ERROR,
    PAPER,
    TIME_TOLERANCE,
    Settings,
    lightslice_defaults,
)


def write_results(out: Path, name: str, data: dict[str, Any], markdown: str) -> None:
    """``<out>/<name>.json`` and ``.md`` with the header of :func:`benchmarks.common.write_results`."""
    out.mkdir(parents=True, exist_ok=True)
    info = machine()
    command = "python -m benchmarks.run " + " ".join(sys.argv[1:])
    data = {"command": command.strip(), "machine": info, **data}
    (out / f"{name}.json").write_text(json.dumps(jsonable(data), indent=2, default=str))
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
