"""LightSlice at the resolutions users render (issue 13): time per stage, peak memory, rays, error.

    python -m benchmarks.scale [--sizes everyday paper large] [--scenes sponza/sunsky.xml ...]
                               [--reference-pixels 4096] [--crop-spp 4096] [--name NAME]

Sizes: everyday = 1280x720, 4 spp, 300k VPLs; paper = 1280x720, 9 spp, 500k VPLs; large = 1920x1080,
4 spp, 1M VPLs (max_depth 8, seed 0, LightSlice at its defaults). Every render runs in a process of
its own (``lightslice render ... --reference-pixels N``), so its peak resident memory is its own (from
``wait4``). Reported per render: wall time and the time of each stage, peak RSS, shadow rays and rays
per pixel, slices and gather points per slice, the ray-tracing share (the stages' kernel time over the
total, and the raw estimate: shadow rays at the raw ``scene.ray_test`` rate, measured on the same scene
and VPL count with :func:`benchmarks.throughput.raw_ray_test`, over the total), the error against the
exact VPL sums on ~N pixels with its 95 % interval (:mod:`lightslice_mi.core.reference`), and the
brute-force ``vpl`` time extrapolated from the rate of those exact sums, and the error against four
64x64 crops of Mitsuba's ``path`` at ``--crop-spp`` (:mod:`lightslice_mi.io.crops`). Writes
``results/scale.md`` / ``.json`` / ``.png`` (``scale_<sizes>.*`` for sizes other than everyday).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import lightslice_mi  # noqa: F401  (selects libLLVM before mitsuba loads drjit)

# isort: split
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import RESULTS, ROOT, md_table, shared_scenes, stage_rates, write_results  # noqa: E402
from benchmarks.throughput import raw_ray_test  # noqa: E402
from lightslice_mi.core.gather import sample_gather_points  # noqa: E402
from lightslice_mi.core.kernel import TransportMatrix  # noqa: E402
from lightslice_mi.progress import set_quiet  # noqa: E402

SIZES = {
    "everyday": {"resolution": (1280, 720), "spp": 4, "vpls": 300_000},
    "paper": {"resolution": (1280, 720), "spp": 9, "vpls": 500_000},
    "large": {"resolution": (1920, 1080), "spp": 4, "vpls": 1_000_000},
}
#: Scaling series on SERIES_SCENE: gather points at 4 spp and 300k VPLs; VPLs at 1280x720, 4 spp.
SERIES = {
    "gather_points": [{"resolution": r, "spp": 4, "vpls": 300_000}
                      for r in ((320, 180), (640, 360), (1280, 720), (1920, 1080))],
    "vpls": [{"resolution": (1280, 720), "spp": 4, "vpls": v} for v in (30_000, 100_000, 300_000, 1_000_000)],
}
SERIES_SCENE = "sponza/sunsky.xml"
SCENES = ["sponza/sunsky.xml", "veach-ajar/scene.xml", "staircase2/scene.xml", "sponza/envmap.xml"]
RAW_ROWS = 512
#: Ground truth: ``path`` on default_crops (four 64x64) at this many samples per pixel.
CROP_SPP = 4096


def render(scene: str, size: dict, pixels: int, out: Path) -> dict:
    """One CLI render in its own process; its JSON record plus wall time and peak RSS."""
    w, h = size["resolution"]
    cmd = [sys.executable, "-m", "lightslice_mi", "render", str(shared_scenes() / scene), "-r", f"{w}x{h}",
           "--spp", str(size["spp"]), "-D", f"num_vpls={size['vpls']}", "-q", "-o", str(out)]
    if pixels > 0:
        cmd += ["--reference-pixels", str(pixels)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    stdout, stderr = proc.stdout.read(), proc.stderr.read()
    if os.waitstatus_to_exitcode(status) != 0:
        return {"failed": (stderr.strip().splitlines() or ["?"])[-1], "wall_seconds": wall}
    rec = json.loads(out.with_suffix(".json").read_text())
    rec.update(wall_seconds=wall, peak_rss_gib=usage.ru_maxrss / 2**20, stdout=stdout.strip())
    return rec


def raw_rate(scene: str, num_vpls: int) -> float:
    """Raw ``ray_test`` rays per second on the scene (160x90 gather points, ``num_vpls`` VPLs)."""
    sc = mi.load_file(str(shared_scenes() / scene), resx=160, resy=90, spp=1, integrator="path", max_depth=8)
    integ = mi.load_dict({"type": "vpl", "num_vpls": num_vpls, "vpl_candidates": 1})
    sensor = sc.sensors()[0]
    sampler, _ = integ.prepare(sensor=sensor, seed=0, spp=1, aovs=[])
    gp = sample_gather_points(integ, sc, sensor, sampler, 8)
    from lightslice_mi.core.region import camera_region
    from lightslice_mi.core.vpl import generate_vpls

    vpls = generate_vpls(sc, num_vpls, 8, 0, camera_region(sc, gp), integ.aim_share)
    A = TransportMatrix(sc, gp, vpls, integ.clamp, 8)
    valid = np.flatnonzero(np.asarray(gp.valid, dtype=bool))
    rows = valid[np.linspace(0, len(valid) - 1, min(RAW_ROWS, len(valid))).astype(int)]
    raw_ray_test(A, rows[:4])  # compile
    rays, secs = raw_ray_test(A, rows)
    return rays / secs


def crop_errors(scene: str, size: dict, image_path: Path, spp: int) -> dict:
    """The render against converged ``path`` crops: per crop the average relative error, the ratio of
    the means (the bias, far less noisy than per-pixel errors) and the crop's own noise."""
    from lightslice_mi.io import crops
    from lightslice_mi.io.exr import read_exr
    from lightslice_mi.scene import load_scene

    w, h = size["resolution"]
    image = read_exr(image_path)[..., :3]
    sc = load_scene(shared_scenes() / scene, resolution=(w, h), spp=size["spp"],
                    params={"max_depth": 8, "integrator": "path"})
    out, t0 = [], time.perf_counter()
    for crop in crops.default_crops(w, h):
        ref = crops.ground_truth(sc, crop, spp)
        out.append({"crop": [crop.x, crop.y, crop.w, crop.h], "error": crops.crop_error(image, ref),
                    "mean_ratio": float(crop.of(image).mean() / max(ref.image.mean(), 1e-30)),
                    "noise": ref.noise})
    return {"crops": out, "spp": spp, "seconds": time.perf_counter() - t0}


def summarise(scene: str, size_name: str, size: dict, rec: dict, rate: float) -> dict:
    row = {"scene": scene, "size": size_name, "resolution": "x".join(map(str, size["resolution"])),
           "spp": size["spp"], "vpls": size["vpls"]}
    if "failed" in rec:
        return {**row, "failed": rec["failed"], "seconds": rec["wall_seconds"]}
    t = rec["times"]
    ref = rec.get("reference_subset", {})
    m = rec["gather_points"]
    vpl_rate = ref.get("shadow_rays", 0) / ref["seconds"] if ref.get("seconds") else float("nan")
    own = rec["shadow_rays"]
    rates = stage_rates(rec, t)
    return {**row, "seconds": t["total"], "wall_seconds": rec["wall_seconds"],
            "peak_rss_gib": rec["peak_rss_gib"],
            "memory_estimate_gib": rec.get("memory_estimate_gib"), "gather_points": m,
            "slices": rec.get("slices"), "gp_per_slice": m / max(rec.get("slices") or 1, 1),
            "shadow_rays": own, "rays_per_pixel": rec["rays_per_pixel"],
            "tracing_share": rec["tracing_share"], "raw_rate": rate,
            "raw_share": own / rate / t["total"] if rate > 0 else float("nan"),
            "reconstruction_rate": rec.get("reconstruction_rays", 0) / t["reconstruction"]
            if t.get("reconstruction") else float("nan"),
            "error": ref.get("avg_rel_error"), "error_ci": ref.get("avg_rel_error_ci"),
            "l2": ref.get("l2_error"), "reference_pixels": ref.get("pixels"),
            "reference_seconds": ref.get("seconds"), "vpl_seconds_est": m * size["vpls"] / vpl_rate,
            "times": t, "ground_truth": rec.get("ground_truth"),
            "stage_rays": {k: v["elements"] for k, v in rec.get("kernel_by_stage", {}).items()},
            "stage_rates": rates,
            "stage_raw_ratio": {k: v / rate for k, v in rates.items()} if rate > 0 else {}}


def crop_columns(gt: dict | None) -> dict:
    if not gt:
        return {}
    c = gt["crops"]
    return {"crop_err": " / ".join(f"{100 * x['error']:.1f}" for x in c),
            "crop_ratio": " / ".join(f"{x['mean_ratio']:.3f}" for x in c),
            "crop_noise": " / ".join(f"{100 * x['noise']:.1f}" for x in c)}


SERIES_COLUMNS = [("series", "series"), ("resolution", "pixels"), ("spp", "spp"), ("vpls", "VPLs"),
                  ("gather_points", "gather points"), ("slices", "slices"), ("seconds", "time (s)"),
                  ("us_per_gp", "us per gather point"), ("refinement", "refinement (s)"),
                  ("reconstruction", "reconstruction (s)"), ("rays_per_pixel", "rays/pixel"),
                  ("peak_rss_gib", "peak RSS (GiB)"), ("failed", "failed")]


def series() -> None:
    """Time, peak memory and time per gather point along the two scaling series."""
    rows, done, t_start = [], {}, time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for name, sizes in SERIES.items():
            for size in sizes:
                key = (size["resolution"], size["spp"], size["vpls"])
                if key not in done:  # the series share their 1280x720, 300k render
                    done[key] = render(SERIES_SCENE, size, 0, Path(tmp) / "out.exr")
                rec = done[key]
                row = {"series": name, "resolution": "x".join(map(str, size["resolution"])),
                       "spp": size["spp"], "vpls": size["vpls"]}
                if "failed" in rec:
                    row["failed"] = rec["failed"]
                else:
                    t = rec["times"]
                    row.update(seconds=t["total"], peak_rss_gib=rec["peak_rss_gib"],
                               gather_points=rec["gather_points"], slices=rec.get("slices"),
                               us_per_gp=1e6 * t["total"] / rec["gather_points"],
                               reconstruction=t.get("reconstruction"), refinement=t.get("refinement"),
                               rays_per_pixel=rec["rays_per_pixel"], times=t)
                rows.append(row)
                print(name, row["resolution"], row["vpls"], row.get("failed") or f"{row['seconds']:.0f} s",
                      flush=True)
                md = (f"LightSlice at its defaults on `{SERIES_SCENE}`, max_depth 8, seed 0, each render "
                      "in its own process (no reference).\n\n" + md_table(rows, SERIES_COLUMNS)
                      + f"\nTotal {(time.perf_counter() - t_start) / 60:.1f} min.\n")
                write_results("scale_series", {"rows": rows}, md)
    print(md)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if "failed" not in r]
    if not ok:
        return
    stages = ["gather", "vpls", "vpl_importance", "slicing", "slice_sampling", "initial_clustering",
              "refinement", "reconstruction"]
    fig, ax = plt.subplots(figsize=(9, 0.5 * len(ok) + 1.5))
    left = np.zeros(len(ok))
    for st in stages:
        v = np.array([r["times"].get(st, 0.0) for r in ok])
        ax.barh(range(len(ok)), v, left=left, label=st)
        left += v
    ax.set_yticks(range(len(ok)), [f"{r['scene']} {r['size']}" for r in ok])
    ax.set_xlabel("seconds")
    ax.legend(fontsize=7, ncol=4, loc="lower right")
    ax.set_title("LightSlice time per stage")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", nargs="*", default=["everyday"], choices=list(SIZES))
    ap.add_argument("--scenes", nargs="*", default=SCENES)
    ap.add_argument("--reference-pixels", type=int, default=4096)
    ap.add_argument("--crop-spp", type=int, default=CROP_SPP,
                    help="path spp of the ground-truth crops (0: none)")
    ap.add_argument("--name", default="", help="result files results/<name>.* (default: scale or "
                    "scale_<sizes>)")
    ap.add_argument("--series", action="store_true",
                    help=f"the two scaling series on {SERIES_SCENE} (no references), results/scale_series.*")
    args = ap.parse_args(argv)
    set_quiet(True)
    if args.series:
        return series()
    rows, rates = [], {}
    name = args.name or ("scale" if args.sizes == ["everyday"] else "scale_" + "_".join(args.sizes))
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for size_name in args.sizes:
            size = SIZES[size_name]
            for scene in args.scenes:
                key = (scene, size["vpls"])
                if key not in rates:
                    rates[key] = raw_rate(scene, size["vpls"])
                rec = render(scene, size, args.reference_pixels, Path(tmp) / "out.exr")
                if "failed" not in rec and args.crop_spp > 0:
                    rec["ground_truth"] = crop_errors(scene, size, Path(tmp) / "out.exr", args.crop_spp)
                row = summarise(scene, size_name, size, rec, rates[key])
                rows.append(row)
                msg = row.get("failed") or (f"{row['seconds']:.0f} s, peak {row['peak_rss_gib']:.1f} GiB, "
                                            f"error {100 * row['error']:.2f} %")
                print(f"{scene:22s} {size_name:9s} {msg}  ({(time.perf_counter() - t_start) / 60:.1f} min)",
                      flush=True)
                data = {"sizes": {k: SIZES[k] for k in args.sizes}, "rows": rows,
                        "minutes": (time.perf_counter() - t_start) / 60}
                table = [{**r, "error_pct": 100 * r["error"] if r.get("error") is not None else None,
                          "ci": "{:.2f}-{:.2f}".format(*(100 * np.array(r["error_ci"]))) if r.get("error_ci")
                          else "", "raw_rate_m": r.get("raw_rate", 0) / 1e6,
                          "rec_rate_m": r.get("reconstruction_rate", 0) / 1e6,
                          **crop_columns(r.get("ground_truth")),
                          "raw_ratios": " / ".join(f"{r.get('stage_raw_ratio', {}).get(s, 0):.2f}" for s in
                                                   ("reconstruction", "near_field", "lobes")),
                          "stage_times": " / ".join(f"{r['times'].get(s, 0):.0f}" for s in
                                                    ("vpl_importance", "slice_sampling", "refinement",
                                                     "reconstruction")) if "times" in r else ""}
                         for r in rows]
                crop_text = (f"Crops: four 64x64 windows against Mitsuba's `path` at {args.crop_spp} spp "
                             "(average relative error per crop, the ratio of the crop means, and the path "
                             "crop's own noise from two halves; the render's own 4-spp pixel noise is part "
                             "of the error). " if args.crop_spp > 0 else "")
                md = ("LightSlice at its defaults, max_depth 8, seed 0; each render in its own process. "
                      + crop_text +
                      "Error: average relative error against the exact VPL sums on the reference pixels "
                      "(95 % bootstrap interval). Stages: VPL importance / slice sampling / refinement / "
                      "reconstruction seconds. Tracing: the stages' kernel share of the time; raw: shadow "
                      "rays at the raw `ray_test` rate over the time; of raw: the shadow rays per second of "
                      "the reconstruction / near field / lobe cones (their rays over the stage's time) over "
                      "the raw rate. vpl est.: the brute force's time at "
                      "the rate of the exact sums.\n\n")
                md += md_table(table, [("scene", "scene"), ("size", "size"), ("resolution", "pixels"),
                                       ("spp", "spp"), ("vpls", "VPLs"), ("seconds", "time (s)"),
                                       ("stage_times", "stages (s)"), ("peak_rss_gib", "peak RSS (GiB)"),
                                       ("memory_estimate_gib", "estimate (GiB)"), ("slices", "slices"),
                                       ("gp_per_slice", "gp/slice"), ("rays_per_pixel", "rays/pixel"),
                                       ("tracing_share", "tracing"), ("raw_share", "raw"),
                                       ("rec_rate_m", "recon. M el/s"), ("raw_rate_m", "raw M rays/s"),
                                       ("raw_ratios", "of raw"),
                                       ("error_pct", "error %"), ("ci", "95 % interval"),
                                       ("reference_pixels", "ref. pixels"),
                                       ("vpl_seconds_est", "vpl est. (s)"),
                                       ("crop_err", "crops: error %"), ("crop_ratio", "crops: mean ratio"),
                                       ("crop_noise", "crops: own noise %"),
                                       ("failed", "failed")])
                md += f"\nTotal {data['minutes']:.1f} min.\n"
                write_results(name, data, md)
    plot(rows, RESULTS / f"{name}.png")
    print(md)


if __name__ == "__main__":
    main()
