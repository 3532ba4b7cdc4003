"""What importance-driven VPL selection buys and costs (issue 11): a sweep of its two settings.

    python -m benchmarks.selection [--quick] [--vpls 20000] [--seeds 10] [--scenes NAME ...]

Per scene and setting (``vpl_candidates`` c with ``vpl_pilot_rows`` P; c = 1 is plain instant
radiosity), at max_depth 8:

- **VPL noise**: the brute-force ``vpl`` image at 48x27, 4 spp, render seed 0 (fixed gather points) and
  ``vpl_seed`` 0 .. seeds-1; the coefficient of variation of the image mean over the VPL seeds, with a
  90 % interval (chi-square, Wilson-Hilferty), and that mean relative to plain instant radiosity's
  (the selection is unbiased: the ratio should be 1 within the seeds' noise);
- **cost**: the selection's seconds, its pilot rays per second against raw ``scene.ray_test`` on the
  same number of rows (:func:`benchmarks.throughput.raw_ray_test`), and the render's peak resident memory
  (VmHWM, reset before each render);
- **what it does to the approximations**: LightSlice at its defaults against ``vpl`` with the same VPLs
  (average relative error) at 128x72, 2 spp, render seeds 0-2.

Writes ``results/selection.md`` / ``.json``.
"""

from __future__ import annotations

import argparse
import math
import time

import lightslice_mi  # noqa: F401  (selects libLLVM before mitsuba loads drjit)

# isort: split
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import ROOT, md_table, shared_scenes, write_results  # noqa: E402
from benchmarks.throughput import raw_ray_test  # noqa: E402
from lightslice_mi.core.kernel import TransportMatrix  # noqa: E402
from lightslice_mi.io import metrics  # noqa: E402
from lightslice_mi.progress import set_quiet  # noqa: E402

#: (vpl_candidates, vpl_pilot_rows); the first is plain instant radiosity, the third the default.
SETTINGS = [(1, 256), (2, 256), (4, 256), (8, 256), (4, 1024)]
Z90 = 1.6448536269514722


def scenes() -> dict[str, str]:
    shared = shared_scenes()
    return {
        "veach-ajar": str(shared / "veach-ajar/scene.xml"),
        "sponza/envmap": str(shared / "sponza/envmap.xml"),
        "window_room/envmap": str(ROOT / "scenes/window_room/envmap.xml"),
        "cbox": str(shared / "cbox/cbox.xml"),
    }


def chi2_quantile(p: float, k: int) -> float:
    """Wilson-Hilferty approximation of the chi-square quantile (p = 0.05 or 0.95 only)."""
    z = Z90 if p > 0.5 else -Z90
    return k * (1.0 - 2.0 / (9 * k) + z * math.sqrt(2.0 / (9 * k))) ** 3


def cv_interval(values: list[float]) -> tuple[float, float, float]:
    """Sample coefficient of variation and its 90 % interval (normal values)."""
    x = np.asarray(values)
    k = len(x) - 1
    cv = float(x.std(ddof=1) / x.mean())
    return cv, cv * math.sqrt(k / chi2_quantile(0.95, k)), cv * math.sqrt(k / chi2_quantile(0.05, k))


def reset_peak() -> None:
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def peak_gib() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 2**20
    return float("nan")


def props(num_vpls: int, cand: int, pilot: int, **extra) -> dict:
    return {"type": "vpl", "num_vpls": num_vpls, "max_depth": 8, "vpl_candidates": cand,
            "vpl_pilot_rows": pilot, **extra}


def noise(scene: mi.Scene, num_vpls: int, cand: int, pilot: int, seeds: int) -> dict:
    means, secs, sel_secs, peaks, pilot_rate, useful = [], [], [], [], [], []
    raw_rate = float("nan")
    for seed in range(seeds):
        integ = mi.load_dict(props(num_vpls, cand, pilot, vpl_seed=seed))
        reset_peak()
        t0 = time.perf_counter()
        img = np.asarray(integ.render(scene, seed=0, spp=4))
        secs.append(time.perf_counter() - t0)
        peaks.append(peak_gib())
        st = integ.last_stats
        means.append(float(img.mean()))
        useful.append(st.get("vpl_useful_share", float("nan")))
        sel_secs.append(st.times.get("vpl_importance", 0.0))
        if "vpl_importance" in st.kernel:
            rays, s = st.kernel["vpl_importance"]
            pilot_rate.append(rays / s)
        if seed == 0 and cand > 1:
            A = TransportMatrix(scene, integ.last_gather, integ.last_vpls, 0.005, 8)
            valid = np.flatnonzero(np.asarray(integ.last_gather.valid, dtype=bool))
            rows = valid[np.linspace(0, len(valid) - 1, min(pilot, len(valid))).astype(int)]
            raw_ray_test(A, rows[:8])  # compile
            rays, s = raw_ray_test(A, rows)
            raw_rate = rays / s
    cv, lo, hi = cv_interval(means)
    return {"means": means, "cv": cv, "cv_lo": lo, "cv_hi": hi, "mean": float(np.mean(means)),
            "seconds": float(np.mean(secs)), "selection_seconds": float(np.mean(sel_secs)),
            "pilot_rays_per_s": float(np.mean(pilot_rate)) if pilot_rate else float("nan"),
            "raw_rays_per_s": raw_rate, "peak_gib": float(np.max(peaks)),
            "useful_share": float(np.mean(useful))}


def approximation_error(scene: mi.Scene, num_vpls: int, cand: int, pilot: int, seeds: int) -> list[float]:
    errors = []
    for seed in range(seeds):
        ref = np.asarray(mi.load_dict(props(num_vpls, cand, pilot)).render(scene, seed=seed, spp=2))
        ls = mi.load_dict({**props(num_vpls, cand, pilot), "type": "lightslice"})
        errors.append(metrics.avg_relative_error(np.asarray(ls.render(scene, seed=seed, spp=2)), ref))
    return errors


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vpls", type=int, default=20_000)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--error-seeds", type=int, default=3)
    ap.add_argument("--scenes", nargs="*", default=None)
    ap.add_argument("--quick", action="store_true", help="2 scenes, 4 seeds, 1 error seed")
    args = ap.parse_args(argv)
    set_quiet(True)
    all_scenes = scenes()
    names = args.scenes or (list(all_scenes)[:2] if args.quick else list(all_scenes))
    seeds, error_seeds = (4, 1) if args.quick else (args.seeds, args.error_seeds)
    rows, data = [], {"vpls": args.vpls, "seeds": seeds, "error_seeds": error_seeds, "scenes": {}}
    t_start = time.perf_counter()
    for name in names:
        small = mi.load_file(all_scenes[name], resx=48, resy=27, spp=4, integrator="path", max_depth=8)
        large = mi.load_file(all_scenes[name], resx=128, resy=72, spp=2, integrator="path", max_depth=8)
        entry, plain_mean = {}, None
        for cand, pilot in SETTINGS:
            key = f"c{cand}_p{pilot}"
            res = noise(small, args.vpls, cand, pilot, seeds)
            plain_mean = res["mean"] if plain_mean is None else plain_mean
            res["errors"] = approximation_error(large, args.vpls, cand, pilot, error_seeds)
            entry[key] = res
            row = {"scene": name, "candidates": cand, "pilot": pilot if cand > 1 else "-",
                   "cv": 100 * res["cv"], "cv_ci": f"{100 * res['cv_lo']:.2f}-{100 * res['cv_hi']:.2f}",
                   "ratio": res["mean"] / plain_mean, "useful": res["useful_share"],
                   "sel_s": res["selection_seconds"], "render_s": res["seconds"],
                   "pilot_rate": res["pilot_rays_per_s"] / 1e6, "raw_rate": res["raw_rays_per_s"] / 1e6,
                   "peak": res["peak_gib"], "ls_err": 100 * float(np.mean(res["errors"])),
                   "ls_errs": " / ".join(f"{100 * e:.2f}" for e in res["errors"])}
            rows.append(row)
            print(f"{name:20s} c{cand} p{pilot:5d}  CV {row['cv']:5.2f} % [{row['cv_ci']}]  "
                  f"ratio {row['ratio']:.4f}  useful {row['useful']:.3f}  sel {row['sel_s']:.2f} s  "
                  f"LS {row['ls_errs']} %  ({time.perf_counter() - t_start:.0f} s)", flush=True)
        data["scenes"][name] = entry
    data["seconds"] = time.perf_counter() - t_start
    md = (f"{args.vpls} VPLs, max_depth 8. CV: coefficient of variation of the `vpl` image mean over "
          f"{seeds} VPL seeds (48x27, 4 spp, gather points fixed) with its 90 % interval; ratio: that "
          "mean over plain instant radiosity's (c = 1); useful: VPL-usefulness share; sel: seconds of "
          "the selection; pilot / raw: M rays/s of the pilot rows and of raw `ray_test`; peak: GiB "
          f"resident; LS error: LightSlice vs `vpl` with the same VPLs, 128x72, 2 spp, seeds "
          f"0-{error_seeds - 1} (mean; each).\n\n")
    md += md_table(rows, [("scene", "scene"), ("candidates", "c"), ("pilot", "P"), ("cv", "CV %"),
                          ("cv_ci", "90 % interval"), ("ratio", "mean / c=1"), ("useful", "useful"),
                          ("sel_s", "sel s"), ("render_s", "render s"), ("pilot_rate", "pilot M/s"),
                          ("raw_rate", "raw M/s"), ("peak", "peak GiB"), ("ls_err", "LS error %"),
                          ("ls_errs", "LS error per seed %")])
    md += f"\nTotal {data['seconds'] / 60:.1f} min.\n"
    js, path = write_results("selection", data, md)
    print(md)
    print(f"wrote {js} and {path}")


if __name__ == "__main__":
    main()
