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

This module is the command line; the harness is :mod:`benchmarks.table2` (``settings``, ``renders``,
``search``, ``studies``, ``report``; the plots are :mod:`benchmarks.figures`).
"""

from __future__ import annotations

import argparse
import time
import traceback
from dataclasses import asdict
from pathlib import Path
from typing import Any

import lightslice_mi  # noqa: F401  (variant, plugin registration; libLLVM: see benchmarks/__init__.py)
from benchmarks import figures
from benchmarks.common import RESULTS
from benchmarks.table2.renders import Runner, scene_key
from benchmarks.table2.report import scaling_markdown, settings_text, table2_markdown, write_results
from benchmarks.table2.search import SceneBench
from benchmarks.table2.settings import BASELINES, SCENES, full_settings, quick_settings
from benchmarks.table2.studies import figure1, scaling_study
from lightslice_mi.progress import set_quiet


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
