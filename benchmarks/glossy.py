"""Glossy rows at HD: LightSlice's glossy gather points resampling inside clusters, against averaging
K shared representatives and the paper's single shared one, split into glossy and diffuse pixels.

    python -m benchmarks.glossy [--scenes veach-ajar/scene.xml staircase2/scene.xml]
                                [--resolution 1280x720] [--spp 4] [--vpls 300000] [--pixels 2048]

Per scene and setting: time per stage, the glossy stages' share, shadow rays and seconds per glossy
gather point, the error against the exact sums on a pixel subset (all its pixels, the glossy ones and
the diffuse ones), and on 16x16 crops of the most glossy regions the ratio of the crop's mean to a
``vpl`` render of the same crop at ``--crop-spp``; the process's peak RSS after the render (the first
setting's is its own render's; later ones include the pixel-subset reference), the raw ``ray_test``
rate on the scene (:func:`benchmarks.scale.raw_rate`), the shadow rays' share of the time at that rate,
and the rates of the glossy stages' rays. Results: ``benchmarks/results/glossy.md`` / ``.json``.

With ``--tail N`` it measures instead, per setting, how LightSlice's estimate of single rows of A is
spread on N random resampling (glossy) gather points: the ratio of the row estimate to the exact row
sum sum_j A(x, j) (the same gather points and VPLs in every setting), its percentiles and the
relative RMS error; the plot is the ratio's complementary distribution. The heavy tail of that ratio
is what makes patches of the image too bright.
Each (scene, setting) record is kept in ``benchmarks/results/.glossy_cache.json``, keyed by the
package's sources, so an interrupted run resumes where it stopped and a changed one renders again.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import drjit as dr
import mitsuba as mi
import numpy as np

import lightslice_mi  # noqa: F401  (libLLVM and variant)
from benchmarks.common import RESULTS, md_table, shared_scenes, stage_rates, write_results
from benchmarks.scale import raw_rate
from lightslice_mi.backend.jit import release_memory
from lightslice_mi.core.color import luminance
from lightslice_mi.core.gather import splat
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.core.reference import (
    choose_pixels,
    gather_rows,
    subset_errors,
    subset_reference,
    tile_size,
)
from lightslice_mi.core.rng import Stream, numpy_rng
from lightslice_mi.distributed.spec import source_hash
from lightslice_mi.io import crops
from lightslice_mi.progress import set_quiet

#: Settings compared: name -> LightSlice properties.
SETTINGS = {
    "resample (default)": {},
    "resample every cluster": {"glossy_compact": 0.0},
    **{f"compact {c}": {"glossy_compact": c} for c in (0.2, 0.3, 0.5)},
    "shared candidates": {"glossy_defensive": 0.0},
    **{f"lobe thin {q}": {"lobe_thin": q} for q in (1, 2, 4, 8)},
    "defensive 0.25": {"glossy_defensive": 0.25},
    "no near field": {"near_field": 0.0},
    "near field 2": {"near_field": 2.0},
    "near field 3": {"near_field": 3.0},
    "near field 4": {"near_field": 4.0},
    "average K=4": {"glossy_samples": 4, "glossy_candidates": 1},
    "shared (paper)": {"glossy_samples": 1, "glossy_candidates": 1},
    "resample M=4": {"glossy_candidates": 4},
    "resample M=16": {"glossy_candidates": 16},
    "resample M=4, lobe thin 8": {"glossy_candidates": 4, "lobe_thin": 8},
    "resample K=2 M=8": {"glossy_samples": 2},
    "no cones, resample": {"lobes": False},
    "no cones, resample M=32": {"lobes": False, "glossy_candidates": 32},
    "no cones, shared": {"lobes": False, "glossy_samples": 1, "glossy_candidates": 1},
    "exact cones": {"lobe_samples": 0, "vpl_lobe_samples": 0},
    "exact VPL cones": {"vpl_lobe_samples": 0},
    **{f"vpl cone samples {k}": {"vpl_lobe_samples": k} for k in (8, 16, 32, 64, 128)},
    "cone subset 4096": {"lobe_samples": 0, "vpl_lobe_samples": 0, "lobe_candidates": 4096},
    "cone subset 2048": {"lobe_samples": 0, "vpl_lobe_samples": 0, "lobe_candidates": 2048},
    "cone subset 1024": {"lobe_samples": 0, "vpl_lobe_samples": 0, "lobe_candidates": 1024},
    "cone subset 512": {"lobe_samples": 0, "vpl_lobe_samples": 0, "lobe_candidates": 512},
    "cone ring 0.5": {"lobe_samples": 0, "vpl_lobe_samples": 0, "lobe_ring": 0.5},
    "cone ring 0.25": {"lobe_samples": 0, "vpl_lobe_samples": 0, "lobe_ring": 0.25},
    "cone ring 0.125": {"lobe_samples": 0, "vpl_lobe_samples": 0, "lobe_ring": 0.125},
    **{f"cone samples {k}": {"lobe_samples": k} for k in (32, 64, 128, 256, 512)},
}
#: Settings run when --settings is not given.
DEFAULT_SETTINGS = ("resample (default)", "average K=4", "shared (paper)")
#: The stages that exist for glossy gather points only.
GLOSSY_STAGES = ("lobe_setup", "lobes", "vpl_lobes", "glossy_resampling")
CROP = 16


def glossy_pixels(film: mi.Film, gp) -> np.ndarray:
    """Pixels whose filter weight comes mostly from non-Lambertian gather points."""
    film.prepare([])
    g = np.array(splat(film, gp, mi.Spectrum(dr.select(gp.valid & ~gp.lambert, 1.0, 0.0))))[..., 0]
    film.prepare([])
    d = np.array(splat(film, gp, mi.Spectrum(dr.select(gp.valid, 1.0, 0.0))))[..., 0]
    return g > 0.5 * np.maximum(d, 1e-9)


def glossy_crops(mask: np.ndarray, count: int) -> list[crops.Crop]:
    """The ``count`` 16x16 windows (on a grid) with the largest glossy share, not adjacent."""
    h, w = mask.shape
    cells = [(mask[y:y + CROP, x:x + CROP].mean(), x, y)
             for y in range(0, h - CROP + 1, CROP) for x in range(0, w - CROP + 1, CROP)]
    cells.sort(reverse=True)
    out: list[crops.Crop] = []
    for _, x, y in cells:
        if all(abs(x - c.x) > 4 * CROP or abs(y - c.y) > 4 * CROP for c in out):
            out.append(crops.Crop(x, y, CROP, CROP))
        if len(out) == count:
            break
    return out


def run_scene(rel: str, args, cache: dict) -> list[dict]:
    w, h = args.resolution
    scene = mi.load_file(str(shared_scenes() / rel), resx=w, resy=h, spp=args.spp, max_depth=8)
    film = scene.sensors()[0].film()
    ref = mask = None
    rows = []
    settings = {k: SETTINGS[k] for k in args.settings}
    sources = source_hash()  # a record is reused only from the same sources
    small = mi.load_file(str(shared_scenes() / rel), resx=max(w // 8, 16), resy=max(h // 8, 9),
                         spp=args.spp, max_depth=8)
    rate = None
    for name, props in settings.items():
        key = f"{rel}|{w}x{h}|{args.spp}|{args.vpls}|{args.pixels}|{name}|{sources}"
        if key in cache:
            rows.append(cache[key])
            print(f"{rel} {name}: cached", flush=True)
            continue
        integ = mi.load_dict({"type": "lightslice", "num_vpls": args.vpls, **props})
        integ.render(small, seed=0)  # untimed, at 1/8 of the size: compiles the setting's kernels
        t0 = time.perf_counter()
        img = np.array(integ.render(scene, seed=0))[..., :3]
        total = time.perf_counter() - t0
        # the process's peak so far: the first setting's is its render's (and the set-up's)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        st, gp = integ.last_stats, integ.last_gather
        tm = st["times"]
        if ref is None:
            subset = choose_pixels(w, h, args.pixels, 0, tile_size(film.rfilter()))
            ref = subset_reference(integ, scene, subset)
            mask = glossy_pixels(film, gp)
        e_all = subset_errors(img, ref)
        e_g, e_d = subset_errors(img, ref, mask=mask), subset_errors(img, ref, mask=~mask)
        n_gl = int(np.sum(np.asarray(gp.valid & ~gp.lambert)))
        glossy_s = sum(tm.get(k, 0.0) for k in GLOSSY_STAGES)
        res_gps = st.get("glossy_gather_points", 0)
        row = {
            "scene": rel, "setting": name, "props": props, "seconds": total,
            "times": dict(tm), "glossy_seconds": glossy_s,
            "glossy_share": glossy_s / total, "glossy_gather_points": n_gl,
            "resampled_gather_points": res_gps, "cone_gather_points": st.get("lobe_gather_points", 0),
            "lobe_pairs": st.get("lobe_elements", 0),
            "resampling_rays": st.get("glossy_resampling_rays", 0),
            "rays_per_resampled_gp": st.get("glossy_resampling_rays", 0) / max(res_gps, 1),
            "us_per_resampled_gp": 1e6 * tm.get("glossy_resampling", 0.0) / max(res_gps, 1),
            "shadow_rays": st["shadow_rays"], "glossy_pixel_share": float(mask.mean()),
            "stage_rays": {k[:-5]: v for k, v in dict(st).items()
                           if k.endswith("_rays") and k != "shadow_rays"},
            "error": e_all.avg_rel_error, "error_ci": list(e_all.avg_rel_error_ci),
            "error_glossy": e_g.avg_rel_error, "error_glossy_ci": list(e_g.avg_rel_error_ci),
            "error_diffuse": e_d.avg_rel_error, "error_diffuse_ci": list(e_d.avg_rel_error_ci),
            "image_crops": {f"{c.x},{c.y}": float(c.of(img).mean()) for c in glossy_crops(mask, args.crops)},
        }
        row["glossy_over_diffuse"] = row["error_glossy"] / max(row["error_diffuse"], 1e-12)
        if rate is None:
            rate = raw_rate(rel, args.vpls)
        row.update(peak_rss_gib=peak, raw_rate=rate, raw_share=st["shadow_rays"] / rate / total,
                   stage_rates=stage_rates(dict(st), tm))
        row["raw_rate_m"] = rate / 1e6
        row["stage_raw_ratio"] = {k: v / rate for k, v in row["stage_rates"].items()}
        row["resampling_rate_m"] = row["stage_rates"].get("glossy_resampling", 0.0) / 1e6
        row["lobes_rate_m"] = row["stage_rates"].get("lobes", 0.0) / 1e6
        print(f"{rel} {name}: {total:.0f} s, error {100 * row['error']:.2f} % (glossy "
              f"{100 * row['error_glossy']:.2f}, diffuse {100 * row['error_diffuse']:.2f}), glossy stages "
              f"{100 * row['glossy_share']:.0f} %", flush=True)
        cache[key] = row
        (RESULTS / ".glossy_cache.json").write_text(json.dumps(cache, default=str))
        rows.append(row)
        del integ, img
        release_memory()
    # crops: vpl at crop_spp on the glossy windows, against each setting's full-frame crop means
    ckey = f"{rel}|{w}x{h}|{args.vpls}|crops|{args.crop_spp}|{sources}"
    if args.crop_spp > 0 and rows:
        if ckey not in cache:
            out = {}
            vpl = mi.load_dict({"type": "vpl", "num_vpls": args.vpls})
            for spec in rows[0]["image_crops"]:
                x, y = map(int, spec.split(","))
                t0 = time.perf_counter()
                img = crops.render_crop(scene, crops.Crop(x, y, CROP, CROP), vpl, args.crop_spp)
                out[spec] = {"mean": float(img.mean()), "seconds": time.perf_counter() - t0}
                print(f"{rel} vpl crop {spec}: {out[spec]['seconds']:.0f} s", flush=True)
            cache[ckey] = out
            (RESULTS / ".glossy_cache.json").write_text(json.dumps(cache, default=str))
        ref_crops = cache[ckey]
        for row in rows:
            row["crop_ratios"] = {k: v / max(ref_crops[k]["mean"], 1e-30)
                                  for k, v in row["image_crops"].items()}
            row["worst_crop_off"] = max(abs(r - 1) for r in row["crop_ratios"].values())
    return rows


def run_tail(rel: str, args) -> list[dict]:
    """Row estimates against exact row sums on ``args.tail`` random resampling gather points and as
    many others."""
    w, h = args.resolution
    scene = mi.load_file(str(shared_scenes() / rel), resx=w, resy=h, spp=args.spp, max_depth=8)
    small = mi.load_file(str(shared_scenes() / rel), resx=max(w // 8, 16), resy=max(h // 8, 9),
                         spp=args.spp, max_depth=8)
    rows, pick, exact, ref_glossy = [], None, None, None
    for name in args.settings:
        integ = mi.load_dict({"type": "lightslice", "num_vpls": args.vpls, **SETTINGS[name]})
        integ.render(small, seed=0)  # untimed: compiles the setting's kernels
        kept = {}

        def keep(A, seed, stats, solve=integ.solve, kept=kept):
            est = solve(A, seed, stats)
            kept["row"] = np.asarray(luminance(est), np.float64)
            return est

        integ.solve = keep
        t0 = time.perf_counter()
        integ.render(scene, seed=0)
        total = time.perf_counter() - t0
        glossy = np.asarray(integ.last_result.glossy)
        if pick is None:
            # the same gather points and VPLs in every setting (same seed): one set of exact sums on
            # N resampling gather points and N others
            rng = numpy_rng(0, Stream.REFERENCE_PIXELS)
            valid = np.flatnonzero(np.asarray(integ.last_gather.valid))
            groups = {"resampled": glossy, "other": np.setdiff1d(valid, glossy)}
            pick = {k: np.sort(rng.choice(g, min(args.tail, len(g)), replace=False))
                    for k, g in groups.items()}
            t1 = time.perf_counter()
            allp = np.concatenate(list(pick.values()))
            A = TransportMatrix(scene, gather_rows(integ.last_gather, allp), integ.last_vpls, integ.clamp,
                                integ.max_depth)
            sums = np.asarray(luminance(A.row_sums("tail_reference")), np.float64)
            exact = dict(zip(pick, np.split(sums, [len(pick["resampled"])]), strict=True))
            print(f"{rel}: exact sums on {len(allp)} gather points in {time.perf_counter() - t1:.0f} s",
                  flush=True)
            ref_glossy = glossy
        elif not np.array_equal(glossy, ref_glossy):
            raise SystemExit(f"{name}: other resampling gather points than the first setting's")
        tm = integ.last_stats["times"]
        for group, ids in pick.items():
            est, ex = kept["row"][ids], exact[group]
            ok = ex > 0
            ratio = est[ok] / ex[ok]
            row = {"scene": rel, "setting": name, "props": SETTINGS[name], "rows": group, "seconds": total,
                   "glossy_resampling_seconds": tm.get("glossy_resampling", 0.0),
                   "gather_points": int(len(ids)),
                   "mean_ratio": float(est.mean() / ex.mean()),
                   "rms_rel": float(np.sqrt(np.mean((est - ex) ** 2)) / ex.mean()),
                   "mean_abs_rel": float(np.mean(np.abs(ratio - 1))),
                   "median_abs_rel": float(np.median(np.abs(ratio - 1))),
                   **{f"p{q}": float(np.percentile(ratio, q)) for q in (50, 90, 99, 99.9)},
                   "max": float(ratio.max()),
                   "ccdf": np.sort(ratio)[::-1][:: max(1, len(ratio) // 2000)].tolist()}
            print(f"{rel} {name} {group}: {total:.0f} s, mean ratio {row['mean_ratio']:.3f}, rms "
                  f"{row['rms_rel']:.2f}, p99.9 {row['p99.9']:.2f}, max {row['max']:.1f}", flush=True)
            rows.append(row)
        del integ
        release_memory()
    return rows


def tail_results(args, rows: list[dict], minutes: float) -> None:
    w, h = args.resolution
    md = (f"{w}x{h}, {args.spp} spp, {args.vpls} VPLs, seed 0: on {args.tail} random resampling (glossy) "
          f"gather points and {args.tail} others, the ratio of LightSlice's row estimate to the exact row "
          f"sum sum_j A(x, j); rms = RMS error / mean exact sum. Total {minutes:.1f} min.\n\n")
    md += md_table(rows, [("scene", "scene"), ("setting", "setting"), ("rows", "gather points"),
                          ("seconds", "time (s)"),
                          ("glossy_resampling_seconds", "glossy resampling (s)"),
                          ("mean_ratio", "mean est / mean exact"), ("rms_rel", "rms"),
                          ("mean_abs_rel", "mean abs rel"), ("median_abs_rel", "median abs rel"),
                          ("p99", "p99"), ("p99.9", "p99.9"), ("max", "max")])
    write_results(args.name, {"rows": rows, "args": vars(args)}, md)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for r in rows:
        c = np.asarray(r["ccdf"])
        ax.loglog(c, (np.arange(len(c)) + 1) / len(c), label=f"{r['scene']}: {r['setting']}, {r['rows']}",
                  ls="-" if r["rows"] == "resampled" else "--")
    ax.set_xlabel("row estimate / exact row sum")
    ax.set_ylabel("share of gather points above")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / f"{args.name}.png", dpi=120)
    print(md)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["veach-ajar/scene.xml", "staircase2/scene.xml"])
    ap.add_argument("--resolution", type=lambda s: tuple(int(v) for v in s.split("x")), default=(1280, 720))
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--vpls", type=int, default=300_000)
    ap.add_argument("--pixels", type=int, default=2048)
    ap.add_argument("--crops", type=int, default=2)
    ap.add_argument("--crop-spp", type=int, default=32, help="0: no crops")
    ap.add_argument("--name", default="glossy", help="result files benchmarks/results/<name>.md / .json")
    ap.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--tail", type=int, default=0,
                    help="N > 0: the row estimates' spread on N random resampling gather points instead")
    args = ap.parse_args(argv)
    set_quiet(True)
    if args.tail > 0:
        t0 = time.perf_counter()
        rows = [r for rel in args.scenes for r in run_tail(rel, args)]
        tail_results(args, rows, (time.perf_counter() - t0) / 60)
        return
    RESULTS.mkdir(parents=True, exist_ok=True)
    cache_path = RESULTS / ".glossy_cache.json"
    cache = json.loads(cache_path.read_text()) if cache_path.is_file() else {}
    t0 = time.perf_counter()
    for rel in args.scenes:
        run_scene(rel, args, cache)
    cache_path.write_text(json.dumps(cache, default=str))
    # every record of these scenes at this size from these sources, also those of settings an earlier
    # run measured
    w, h = args.resolution
    tag = f"|{w}x{h}|{args.spp}|{args.vpls}|{args.pixels}|"
    sources = source_hash()
    rows = [v for k, v in cache.items()
            if tag in k and k.endswith(f"|{sources}") and k.split("|")[0] in args.scenes]
    for r in rows:
        r["error %"] = 100 * r["error"]
        r["glossy %"] = 100 * r["error_glossy"]
        r["diffuse %"] = 100 * r["error_diffuse"]
        r["glossy share %"] = 100 * r["glossy_share"]
        r["worst crop %"] = 100 * r.get("worst_crop_off", float("nan"))
    md = (f"{w}x{h}, {args.spp} spp, {args.vpls} VPLs, seed 0; errors against the exact sums on "
          f"{args.pixels} pixels (95 % bootstrap intervals in the JSON); glossy pixels: most of their "
          f"filter weight from non-Lambertian gather points; crops: {args.crops} 16x16 windows with the "
          f"largest glossy share, each crop's mean against `vpl` on the same window at {args.crop_spp} spp. "
          f"Total {(time.perf_counter() - t0) / 60:.1f} min (cached records not re-run).\n\n")
    md += md_table(rows, [("scene", "scene"), ("setting", "setting"), ("seconds", "time (s)"),
                          ("glossy_seconds", "glossy stages (s)"), ("glossy share %", "glossy share %"),
                          ("error %", "error %"), ("glossy %", "glossy px %"), ("diffuse %", "diffuse px %"),
                          ("glossy_over_diffuse", "glossy / diffuse"),
                          ("rays_per_resampled_gp", "rays / resampled gp"),
                          ("us_per_resampled_gp", "us / resampled gp"), ("worst crop %", "worst crop off %"),
                          ("peak_rss_gib", "peak RSS (GiB)"), ("raw_rate_m", "raw M rays/s"),
                          ("raw_share", "raw share"), ("resampling_rate_m", "resampling M rays/s"),
                          ("lobes_rate_m", "cones M rays/s")])
    write_results(args.name, {"rows": rows, "args": vars(args)}, md)
    print(md)


if __name__ == "__main__":
    main()
