"""Is the VPL estimator right, and stable between seeds? ``vpl`` against a converged ``path`` (issue 11).

    python -m benchmarks.placement [--quick] [--defaults-only] [--seeds 5] [--scenes NAME ...]

Per scene, at max_depth 8: Mitsuba's ``path`` at ``--path-spp`` samples per pixel (its own noise: the
standard error of the image mean from four independent quarters), then the brute-force ``vpl`` image at
20k and 100k VPLs at the defaults (infinite-emitter particles aimed at the camera region,
``aim_share = 0.9``; importance-driven selection among 4x candidates, ``vpl_candidates = 4``) and, at
20k, with plain instant radiosity (``vpl_candidates = 1``) and without aiming (``aim_share = 0``; left
out where the scene is too small to aim at all). Each row renders five seeds k twice: with render seed
k (pixels and VPLs vary: the mean over them gives the ratio to ``path``), and with render seed 0 and
``vpl_seed`` k (the same gather points: the coefficient of variation of the image mean then measures the
VPL set's noise alone, without the 48x27 pixel sampling's). ``staircase2 (no glass)`` is staircase2 with
its one dielectric mesh removed (light refracted onto diffuse surfaces is a path VPLs cannot carry).
Also reported: the VPL-usefulness share (:mod:`lightslice_mi.core.usefulness`). Writes
``results/placement.md`` / ``.json`` and ``placement.png``.
"""

from __future__ import annotations

import argparse
import time

import lightslice_mi  # noqa: F401  (selects libLLVM before mitsuba loads drjit)

# isort: split
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import RESULTS, ROOT, md_table, shared_scenes, write_results  # noqa: E402
from benchmarks.selection import cv_interval  # noqa: E402
from lightslice_mi.core.vpl import MIN_AIM_RATIO  # noqa: E402
from lightslice_mi.progress import set_quiet  # noqa: E402


def scenes() -> dict[str, str]:
    shared = shared_scenes()
    return {
        "window_room/sunsky": str(ROOT / "scenes/window_room/sunsky.xml"),
        "window_room/envmap": str(ROOT / "scenes/window_room/envmap.xml"),
        "window_room/envmap_glazed": str(ROOT / "scenes/window_room/envmap_glazed.xml"),
        "dark_hall": str(ROOT / "scenes/dark_hall/scene.xml"),
        "default": str(ROOT / "scenes/default.xml"),
        "cbox": str(shared / "cbox/cbox.xml"),
        "veach-ajar": str(shared / "veach-ajar/scene.xml"),
        "staircase2": str(shared / "staircase2/scene.xml"),
        "staircase2 (no glass)": str(shared / "staircase2/scene.xml"),
        "sponza/sunsky": str(shared / "sponza/sunsky.xml"),
        "sponza/sunsky_ground": str(shared / "sponza/sunsky_ground.xml"),
        "sponza/envmap": str(shared / "sponza/envmap.xml"),
    }


def path_reference(scene: mi.Scene, spp: int) -> tuple[float, float]:
    """Mean of a ``path`` image at ``spp`` and its standard error (from four independent quarters)."""
    path = mi.load_dict({"type": "path", "max_depth": 8})
    quarters = [float(np.mean(np.asarray(mi.render(scene, integrator=path, spp=spp // 4, seed=100 + k))))
                for k in range(4)]
    return float(np.mean(quarters)), float(np.std(quarters, ddof=1) / 2.0)


def vpl_runs(scene: mi.Scene, num_vpls: int, aim_share: float, candidates: int, seeds: int,
             spp: int, pixel_seeds: bool = True) -> dict:
    """``seeds`` renders with seed k (pixels and VPLs vary; left out if not ``pixel_seeds``), then
    ``seeds`` with render seed 0 and ``vpl_seed`` k (the same gather points, only the VPLs vary)."""
    means, estimates, vpl_means, useful, secs = [], [], [], [], []
    props = {"type": "vpl", "num_vpls": num_vpls, "max_depth": 8, "aim_share": aim_share,
             "vpl_candidates": candidates}
    for seed in range(seeds if pixel_seeds else 0):
        integ = mi.load_dict(props)
        t0 = time.perf_counter()
        img = np.asarray(integ.render(scene, seed=seed, spp=spp))
        secs.append(time.perf_counter() - t0)
        means.append(float(img.mean()))
        estimates.append(integ.last_stats["mean_estimate"])
        useful.append(integ.last_stats.get("vpl_useful_share", float("nan")))
    for seed in range(seeds):
        integ = mi.load_dict({**props, "vpl_seed": seed})
        t0 = time.perf_counter()
        vpl_means.append(float(np.asarray(integ.render(scene, seed=0, spp=spp)).mean()))
        if not pixel_seeds:
            secs.append(time.perf_counter() - t0)
            means.append(vpl_means[-1])
            estimates.append(integ.last_stats["mean_estimate"])
            useful.append(integ.last_stats.get("vpl_useful_share", float("nan")))
    region = integ.last_stats["region"]
    return {"means": means, "estimates": estimates, "vpl_seed_means": vpl_means,
            "useful_share": float(np.mean(useful)), "seconds": float(np.mean(secs)),
            "aims": region["scene_radius"] >= MIN_AIM_RATIO * region["aim_radius"]}


def _without_glass(xml: str) -> str:
    """A temporary copy of staircase2 with its one dielectric shape removed (the glass mesh)."""
    import re
    import tempfile
    from pathlib import Path

    src = Path(xml).read_text()
    out = re.sub(r'<shape type="obj">(?:(?!</shape>).)*?<ref id="Glass" />\s*</shape>', "", src,
                 flags=re.S)
    if out == src:
        raise SystemExit(f"{xml}: no shape referencing the Glass BSDF")
    mi.file_resolver().append(str(Path(xml).parent))
    tmp = tempfile.NamedTemporaryFile("w", suffix=".xml", delete=False)
    tmp.write(out)
    tmp.close()
    return tmp.name


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--resolution", default="48x27")
    ap.add_argument("--spp", type=int, default=4, help="gather points per pixel of the vpl renders")
    ap.add_argument("--path-spp", type=int, default=4096)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--scenes", nargs="*", default=None)
    ap.add_argument("--quick", action="store_true", help="two scenes, 3 seeds, 20k VPLs only")
    ap.add_argument("--no-100k", action="store_true", help="leave out the 100k-VPL rows")
    ap.add_argument("--only-100k", action="store_true", help="leave out the 20k-VPL rows")
    ap.add_argument("--full-100k", action="store_true",
                    help="the 100k rows vary the render seed too (their ratio then averages the pixel noise)")
    ap.add_argument("--defaults-only", action="store_true",
                    help="only the default settings (no rows with every VPL kept or without aiming)")
    ap.add_argument("--out", default=None, help="result name (default placement or placement_quick)")
    args = ap.parse_args(argv)
    set_quiet(True)
    w, h = (int(v) for v in args.resolution.split("x"))
    table = scenes()
    names = args.scenes or (["window_room/sunsky", "dark_hall"] if args.quick else list(table))
    seeds = 3 if args.quick else args.seeds
    # (VPLs, aim_share, vpl_candidates): the defaults, then plain instant radiosity, then no aiming.
    settings = [(20_000, 0.9, 4)] + ([] if args.defaults_only else [(20_000, 0.9, 1), (20_000, 0.0, 4)]) + \
        ([] if args.quick or args.no_100k else [(100_000, 0.9, 4)])
    if args.only_100k:
        settings = [s for s in settings if s[0] == 100_000]
    out = args.out or ("placement_quick" if args.quick else "placement")
    rows, data = [], {"resolution": [w, h], "spp": args.spp, "path_spp": args.path_spp, "seeds": seeds,
                      "scenes": {}}
    t_all = time.perf_counter()
    for name in names:
        xml = _without_glass(table[name]) if name.endswith("(no glass)") else table[name]
        scene = mi.load_file(xml, resx=w, resy=h, spp=args.spp, integrator="path", max_depth=8)
        ref, ref_se = path_reference(scene, args.path_spp)
        entry = {"path_mean": ref, "path_stderr": ref_se, "runs": {}}
        aims = True
        for num_vpls, share, cands in settings:
            if share == 0.0 and not aims:
                continue  # aiming does not apply to this scene: the row would repeat the aimed one
            # 100k renders cost 5x: by default only the VPL seeds vary there (the ratio then rests on one
            # set of gather points, whose pixel noise the 20k rows' "cv over seeds" shows)
            pixel_seeds = num_vpls < 100_000 or args.full_100k
            run = vpl_runs(scene, num_vpls, share, cands, seeds, args.spp, pixel_seeds)
            aims = run["aims"]
            ratio = np.asarray(run["means"]) / ref
            est = np.asarray(run["estimates"])
            vm = np.asarray(run["vpl_seed_means"])
            run.update(ratio_mean=float(ratio.mean()),
                       cv=float(ratio.std(ddof=1) / ratio.mean()) if pixel_seeds else float("nan"),
                       cv_vpl=float(vm.std(ddof=1) / vm.mean()) if vm.mean() > 0 else float("nan"),
                       cv_estimate=float(est.std(ddof=1) / est.mean()) if est.mean() > 0 else float("nan"))
            entry["runs"][f"{num_vpls}/{share}/{cands}"] = run
            lo, hi = cv_interval(list(vm))[1:]
            run.update(cv_vpl_interval=[lo, hi])
            rows.append({"scene": name, "vpls": num_vpls, "aim_share": share, "candidates": cands,
                         "ratio": run["ratio_mean"], "cv": 100 * run["cv"],
                         "cv_vpl": 100 * run["cv_vpl"], "cv_vpl_90": f"{100 * lo:.2f}-{100 * hi:.2f}",
                         "path_noise": 100 * ref_se / ref, "useful": 100 * run["useful_share"],
                         "seconds": run["seconds"]})
            print(f"{name:22s} {num_vpls:>7d} aim {share:.1f} cand {cands}: "
                  f"vpl/path {run['ratio_mean']:.4f}, "
                  f"cv {100 * run['cv']:.2f} % (VPL seeds {100 * run['cv_vpl']:.2f} %), "
                  f"useful {100 * run['useful_share']:.0f} % "
                  f"({time.perf_counter() - t_all:.0f} s)", flush=True)
        data["scenes"][name] = entry
        _write(out, data, rows, args, w, h, seeds, time.perf_counter() - t_all)  # after every scene


def _write(out: str, data: dict, rows: list[dict], args, w: int, h: int, seeds: int, seconds: float) -> None:
    data["seconds"] = seconds
    rows_100k = "100k rows too" if args.full_100k else \
        "100k rows render only the VPL seeds, and their ratio comes from those"
    md = (f"`vpl` (max_depth 8) against Mitsuba's `path` at {args.path_spp} spp, {w}x{h}, {args.spp} gather "
          f"points per pixel, {seeds} seeds per row. ratio = mean over seeds of image mean / path mean; "
          "cv = coefficient of variation of the image mean over seeds (pixels and VPLs vary; the "
          f"{rows_100k}); "
          "cv VPL seeds = the same with the render seed fixed and `vpl_seed` varied (the same "
          "gather points, only the VPLs vary; 90 % interval: chi-square, Wilson-Hilferty); "
          "candidates = `vpl_candidates` (1: every generated VPL kept, "
          "4: importance-driven selection); "
          "path noise = standard error of the "
          "path mean (four quarters); useful = share of VPLs reaching at least one of 128 sampled gather "
          f"points. Run time {seconds / 60:.0f} min.\n\n")
    md += md_table(rows, [("scene", "scene"), ("vpls", "VPLs"), ("aim_share", "aim_share"),
                          ("candidates", "candidates"),
                          ("ratio", "vpl / path"), ("cv", "cv over seeds (%)"),
                          ("cv_vpl", "cv over VPL seeds (%)"), ("cv_vpl_90", "its 90 % interval"),
                          ("path_noise", "path noise (%)"), ("useful", "useful VPLs (%)"),
                          ("seconds", "s per render")])
    write_results(out, data, md)
    _plot(rows, RESULTS / f"{out}.png")


def _plot(rows: list[dict], out) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["scene"] for r in rows))
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(names)), 3.6))
    for k, (label, key) in enumerate([("20k", (20_000, 0.9, 4)), ("20k, all VPLs kept", (20_000, 0.9, 1)),
                                      ("20k, scene disk", (20_000, 0.0, 4)),
                                      ("100k", (100_000, 0.9, 4))]):
        sel = [next((r for r in rows if r["scene"] == n
                     and (r["vpls"], r["aim_share"], r["candidates"]) == key), None) for n in names]
        x = [i + 0.2 * (k - 1.5) for i, r in enumerate(sel) if r]
        y = [r["ratio"] for r in sel if r]
        e = [r["ratio"] * r["cv_vpl"] / 100 for r in sel if r]
        if x:
            ax.errorbar(x, y, yerr=e, fmt="o", capsize=3, label=label)
    ax.axhspan(0.97, 1.03, color="0.9", zorder=0)
    ax.axhline(1.0, color="0.5", lw=0.8)
    ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("vpl mean / path mean")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)


if __name__ == "__main__":
    main()
