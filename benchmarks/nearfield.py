"""Where LightSlice's error sits, and what an exact near field would remove: an offline estimate.

    python -m benchmarks.nearfield [--scene staircase2/scene.xml] [--resolution 1280x720] [--spp 4]
                                   [--vpls 300000] [--pixels 2048] [--radii 1 2 3 4]

One LightSlice render at the defaults without the near field (``near_field = 0``), its error
against the exact sums on a pixel subset, and:

1. the error's tail: the share of the average relative error carried by the worst 1 / 10 / 20 / 100
   pixels of the subset;
2. the worst pixels' single largest term: for every gather point of the worst pixels that takes the
   shared reconstruction (stage 5), its largest cluster term w_k A(i, j_k) of the representative j_k,
   against the gather point's exact row sum, and the distance |x_i - y_j| in units of the clamp
   distance d_min;
3. the near-field split, estimated: for each radius rho = k d_min (``--radii``), every such gather
   point's sum over the VPLs within rho computed exactly, its clusters' representatives within rho
   dropped, and the error of the corrected image on the subset. This is the split
   I(i) = sum_{|x_i - y_j| < rho} A(i, j) + sum_{rest} A(i, j) with the rest estimated by the
   unchanged clusters: R is not masked (the clustering does not change) and the resampled (glossy)
   gather points are left as they are, so it estimates what a near-field stage would remove, it is
   not one. Its shadow rays per gather point are the pairs within rho.

Results: ``benchmarks/results/<--name>.md`` / ``.json`` / ``.png`` (error against rho).

With ``--study`` it renders instead, for every scene of ``--scenes`` and seed of ``--seeds``, LightSlice
with ``near_field`` = each of ``--radii`` (0: none), and reports each render's error on the subset
(its own gather points and VPLs: the seed changes both) and time.
"""

from __future__ import annotations

import argparse
import time

import mitsuba as mi
import numpy as np

import lightslice_mi  # noqa: F401  (libLLVM and variant)
from benchmarks.common import RESULTS, md_table, shared_scenes, write_results
from lightslice_mi.core.gather import splat
from lightslice_mi.core.reference import (
    _footprint_rows,
    choose_pixels,
    gather_rows,
    subset_errors,
    subset_reference,
    tile_size,
)
from lightslice_mi.core.vpl import VPLKind
from lightslice_mi.io.metrics import FLOOR_FRACTION, REC709
from lightslice_mi.lightslice import pipeline

#: Worst pixels whose largest cluster terms are listed.
WORST = 12


def capture_pairs() -> dict:
    """Keep stage 5's (gather point, slot) map of the next LightSlice render."""
    cap: dict = {}
    orig = pipeline.reconstruction_pairs

    def wrapped(A, slices, clusters, glossy, *rest):
        out = orig(A, slices, clusters, glossy, *rest)
        cap.update(A=A, clusters=clusters, glossy=glossy, pairs=out[0])
        pipeline.reconstruction_pairs = orig
        return out

    pipeline.reconstruction_pairs = wrapped
    return cap


def near_pairs(x: np.ndarray, rows: np.ndarray, y: np.ndarray, positional: np.ndarray,
               radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, distance) of the gather points ``rows`` (positions ``x``) and the positional VPLs
    (positions ``y``) closer than ``radius``, by a window of the VPLs sorted along x."""
    order = np.argsort(y[:, 0])
    ys = y[order, 0]
    pi, pj, pd = [], [], []
    for a, p in enumerate(x):
        lo, hi = np.searchsorted(ys, [p[0] - radius, p[0] + radius])
        cand = order[lo:hi]
        cand = cand[positional[cand]]
        d = np.linalg.norm(y[cand] - p, axis=1)
        keep = d < radius
        pi.append(np.full(int(keep.sum()), rows[a]))
        pj.append(cand[keep])
        pd.append(d[keep])
    return np.concatenate(pi), np.concatenate(pj), np.concatenate(pd)


def subset_pixels(img: np.ndarray, ref) -> tuple[np.ndarray, ...]:
    """The subset's pixels (x, y), their luminance in ``img`` and in the reference, and their relative
    error as :func:`~lightslice_mi.core.reference.subset_errors` averages it."""
    ys, xs = np.nonzero(ref.subset.tile_ids() >= 0)
    ya, yb = img[ys, xs] @ REC709, ref.image[ys, xs] @ REC709
    return xs, ys, ya, yb, np.abs(ya - yb) / np.maximum(yb, FLOOR_FRACTION * yb.mean())


def tail_shares(img: np.ndarray, ref) -> dict[str, float]:
    """Share of the subset's average relative error carried by its worst pixels."""
    rel = subset_pixels(img, ref)[-1]
    cum = np.cumsum(np.sort(rel)[::-1]) / rel.sum()
    return {f"worst {k}": float(cum[k - 1]) for k in (1, 10, 20, 100) if k <= len(cum)} | {
        "median": float(np.median(rel)), "mean": float(rel.mean())}


def run(args: argparse.Namespace) -> dict:
    W, H = args.resolution
    scene = mi.load_file(str(shared_scenes() / args.scene), resx=W, resy=H, spp=args.spp, max_depth=8)
    integ = mi.load_dict({"type": "lightslice", "num_vpls": args.vpls, "near_field": 0.0})
    cap = capture_pairs()
    t0 = time.perf_counter()
    img = np.array(integ.render(scene, seed=0), dtype=np.float64)[..., :3]
    seconds = time.perf_counter() - t0
    film = scene.sensors()[0].film()
    subset = choose_pixels(W, H, args.pixels, 0, tile_size(film.rfilter()))
    ref = subset_reference(integ, scene, subset)
    base = subset_errors(img, ref, 0)
    print(f"render {seconds:.0f} s, error {100 * base.avg_rel_error:.2f} %", flush=True)

    A, cl = cap["A"], cap["clusters"]
    gp, vp = A.gp, A.vpls
    all_rows = _footprint_rows(gp, film, subset)
    resampled = np.zeros(gp.m, bool)
    resampled[cap["glossy"]] = True
    rows = all_rows[~resampled[all_rows]]
    x_all = np.asarray(gp.si.p, np.float64).T
    y = np.asarray(vp.p, np.float64).T
    positional = np.asarray(vp.kind) != VPLKind.DIRECTIONAL

    # every (gather point, cluster) term of stage 5 on these rows
    ii = np.repeat(rows, cl.c_max).astype(np.uint32)
    kk = np.tile(np.arange(cl.c_max), len(rows)).astype(np.uint32)
    j, w, ok = cap["pairs"](mi.UInt32(ii), mi.UInt32(kk))
    term = np.asarray(A.element(mi.UInt32(ii), j, ok) * w) * np.asarray(ok)
    jn = np.asarray(j)
    t_dist = np.linalg.norm(y[jn] - x_all[ii], axis=1)
    t_near = positional[jn]

    pi, pj, pd = near_pairs(x_all[rows], rows, y, positional, max(args.radii) * A.d_min)
    pval = np.asarray(A.element(mi.UInt32(pi.astype(np.uint32)), mi.UInt32(pj.astype(np.uint32))))

    worst = worst_terms(img, ref, gp, rows, ii, term, t_dist, A)
    sub = gather_rows(gp, all_rows)
    series = []
    for k in args.radii:
        rho = k * A.d_min
        delta = np.zeros((3, gp.m))
        inside, drop = pd < rho, t_near & (t_dist < rho)
        for c in range(3):
            delta[c] += np.bincount(pi[inside], pval[c, inside], gp.m)
            delta[c] -= np.bincount(ii[drop], term[c, drop], gp.m)
        film.prepare([])
        dv = mi.Spectrum(*(mi.Float(delta[c][all_rows].astype(np.float32)) for c in range(3)))
        # the splat's weights are those of every gather point reaching a subset pixel: a plain sum
        corrected = img + np.nan_to_num(np.array(splat(film, sub, dv), dtype=np.float64)[..., :3])
        e = subset_errors(corrected, ref, 0)
        series.append({"radius (d_min)": k, "radius": rho, "pairs / gp": float(inside.sum() / len(rows)),
                       "error %": 100 * e.avg_rel_error, "error_ci": [100 * v for v in e.avg_rel_error_ci],
                       **{f"{key} (near)": v for key, v in tail_shares(corrected, ref).items()}})
        print(f"near field {k} d_min: {series[-1]['pairs / gp']:.1f} pairs / gp, error "
              f"{series[-1]['error %']:.2f} %", flush=True)
    return {"scene": args.scene, "resolution": [W, H], "spp": args.spp, "vpls": args.vpls,
            "seconds": seconds, "d_min": A.d_min, "error %": 100 * base.avg_rel_error,
            "error_ci": [100 * v for v in base.avg_rel_error_ci], "tail": tail_shares(img, ref),
            "gather_points": int(len(rows)), "resampled_left": int(len(all_rows) - len(rows)),
            "worst": worst, "near_field": series}


def worst_terms(img: np.ndarray, ref, gp, rows: np.ndarray, ii: np.ndarray, term: np.ndarray,
                t_dist: np.ndarray, A) -> list[dict]:
    """For the ``WORST`` pixels of the subset: per gather point of theirs in ``rows``, its largest
    cluster term against its exact row sum, and that representative's distance in d_min."""
    xs, ys, ya, yb, rel = subset_pixels(img, ref)
    px = np.floor(np.asarray(gp.pos.x)).astype(np.int64)
    py = np.floor(np.asarray(gp.pos.y)).astype(np.int64)
    lum_term = term.T @ REC709
    out = []
    for k in np.argsort(-rel)[:WORST]:
        mine = rows[(px[rows] == xs[k]) & (py[rows] == ys[k])]
        if len(mine) == 0:
            out.append({"pixel": f"{xs[k]},{ys[k]}", "rel error": float(rel[k]), "note": "resampled only"})
            continue
        best = None
        for g in mine:
            lanes = np.nonzero(ii == g)[0]
            top = lanes[np.argmax(lum_term[lanes])]
            if best is None or lum_term[top] > best[1]:
                best = (g, float(lum_term[top]), float(t_dist[top] / A.d_min))
        out.append({"pixel": f"{xs[k]},{ys[k]}", "estimate": float(ya[k]), "exact": float(yb[k]),
                    "rel error": float(rel[k]), "largest term": best[1], "its distance (d_min)": best[2]})
    return out


def study(args: argparse.Namespace) -> None:
    """Errors and times of LightSlice at each near-field radius, per scene and seed."""
    W, H = args.resolution
    rows = []
    for rel in args.scenes:
        for seed in args.seeds:
            for k in args.radii:
                scene = mi.load_file(str(shared_scenes() / rel), resx=W, resy=H, spp=args.spp, max_depth=8)
                integ = mi.load_dict({"type": "lightslice", "num_vpls": args.vpls, "near_field": float(k)})
                t0 = time.perf_counter()
                img = np.array(integ.render(scene, seed=seed), dtype=np.float64)[..., :3]
                seconds = time.perf_counter() - t0
                film = scene.sensors()[0].film()
                subset = choose_pixels(W, H, args.pixels, seed, tile_size(film.rfilter()))
                e = subset_errors(img, subset_reference(integ, scene, subset), seed)
                st = integ.last_stats
                rows.append({"scene": rel, "seed": seed, "near_field": k, "seconds": seconds,
                             "near seconds": st["times"].get("near_field", 0.0),
                             "error %": 100 * e.avg_rel_error,
                             "ci": f"{100 * e.avg_rel_error_ci[0]:.2f}-{100 * e.avg_rel_error_ci[1]:.2f}"})
                print(rows[-1], flush=True)
    summary = []
    for rel in args.scenes:
        for k in args.radii:
            mine = [r for r in rows if r["scene"] == rel and r["near_field"] == k]
            summary.append({"scene": rel, "near_field": k,
                            "mean error %": float(np.mean([r["error %"] for r in mine])),
                            "worst error %": float(np.max([r["error %"] for r in mine])),
                            "mean time (s)": float(np.mean([r["seconds"] for r in mine]))})
    md = [f"{W}x{H}, {args.spp} spp, {args.vpls} VPLs, seeds {args.seeds}; errors against the exact sums on "
          f"{args.pixels} pixels of each render's own gather points and VPLs.\n",
          md_table(summary, [("scene", "scene"), ("near_field", "near_field (d_min)"),
                             ("mean error %", "mean error %"), ("worst error %", "worst error %"),
                             ("mean time (s)", "mean time (s)")]),
          "\nEvery render:\n",
          md_table(rows, [("scene", "scene"), ("seed", "seed"), ("near_field", "near_field"),
                          ("error %", "error %"), ("ci", "95 % interval"), ("seconds", "time (s)"),
                          ("near seconds", "near-field stage (s)")])]
    write_results(args.name, {"rows": rows, "summary": summary}, "\n".join(md))
    print("\n".join(md))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.nearfield", description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="staircase2/scene.xml")
    ap.add_argument("--resolution", type=lambda s: tuple(int(v) for v in s.split("x")), default=(1280, 720))
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--vpls", type=int, default=300_000)
    ap.add_argument("--pixels", type=int, default=2048)
    ap.add_argument("--radii", type=float, nargs="+", default=[1.0, 2.0, 3.0, 4.0])
    ap.add_argument("--name", default="nearfield", help="result files benchmarks/results/<name>.*")
    ap.add_argument("--study", action="store_true", help="errors per scene, seed and radius (above)")
    ap.add_argument("--scenes", nargs="+", default=["staircase2/scene.xml"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args(argv)
    if not args.name.startswith("nearfield"):
        ap.error(f"--name {args.name!r}: must start with 'nearfield' (the command line is rebuilt from it)")
    if args.study:
        study(args)
        return
    t0 = time.perf_counter()
    rec = run(args)
    md = [f"{args.scene} at {rec['resolution'][0]}x{rec['resolution'][1]}, {args.spp} spp, {args.vpls} VPLs, "
          f"seed 0; errors against the exact sums on {args.pixels} pixels; d_min = {rec['d_min']:.4g}. "
          f"Render {rec['seconds']:.0f} s, run {(time.perf_counter() - t0) / 60:.1f} min.\n",
          f"Error {rec['error %']:.2f} % ({rec['error_ci'][0]:.2f}-{rec['error_ci'][1]:.2f}); median pixel "
          f"{100 * rec['tail']['median']:.2f} %; share of the error in the worst 1 / 10 / 20 / 100 pixels: "
          + " / ".join(f"{100 * rec['tail'][f'worst {k}']:.0f} %" for k in (1, 10, 20, 100)) + ".\n",
          "Worst pixels: the largest cluster term w_k A(i, j_k) among their gather points of stage 5, "
          "and its representative's distance to the gather point:\n",
          md_table(rec["worst"], [("pixel", "pixel"), ("estimate", "estimate"), ("exact", "exact"),
                                  ("rel error", "rel. error"), ("largest term", "largest term"),
                                  ("its distance (d_min)", "its distance / d_min")]),
          f"\nNear field summed exactly (estimated offline on the {rec['gather_points']} gather points of "
          f"stage 5 that reach the subset; {rec['resampled_left']} resampled ones left as they are):\n",
          md_table(rec["near_field"], [("radius (d_min)", "radius / d_min"), ("pairs / gp", "pairs / gp"),
                                       ("error %", "error %"), ("worst 20 (near)", "worst-20 share")])]
    write_results(args.name, {"record": rec}, "\n".join(md))
    plot(rec, args.name)
    print("\n".join(md))


def plot(rec: dict, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = [0.0] + [s["radius (d_min)"] for s in rec["near_field"]]
    err = [rec["error %"]] + [s["error %"] for s in rec["near_field"]]
    lo = [rec["error_ci"][0]] + [s["error_ci"][0] for s in rec["near_field"]]
    hi = [rec["error_ci"][1]] + [s["error_ci"][1] for s in rec["near_field"]]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.fill_between(ks, lo, hi, alpha=0.25)
    ax.plot(ks, err, "o-")
    ax.set_xlabel("near-field radius / d_min (0: LightSlice as rendered)")
    ax.set_ylabel("avg. relative error % (95 % interval)")
    ax.set_title(f"{rec['scene']} {rec['resolution'][0]}x{rec['resolution'][1]}", fontsize=9)
    fig.tight_layout()
    fig.savefig(RESULTS / f"{name}.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
