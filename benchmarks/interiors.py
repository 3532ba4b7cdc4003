"""LightSlice, MRCS and lightcuts at their defaults against the ``vpl`` reference on the window scenes.

    python -m benchmarks.interiors [--resolution 160x90] [--spp 4] [--scenes window_room/sunsky ...]

Every integrator renders the same gather points and VPLs (same seed, 100k VPLs, max_depth 8); errors
are average relative errors against the brute-force ``vpl`` image. Writes ``results/interiors_WxH[_Sspp].md``
/ ``.json``.
"""

from __future__ import annotations

import argparse
import time

import lightslice_mi  # noqa: F401  (selects libLLVM before mitsuba loads drjit)

# isort: split
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import ROOT, md_table, write_results  # noqa: E402
from lightslice_mi.io import metrics  # noqa: E402
from lightslice_mi.progress import set_quiet  # noqa: E402

SCENES = {
    "window_room/sunsky": ROOT / "scenes/window_room/sunsky.xml",
    "window_room/envmap": ROOT / "scenes/window_room/envmap.xml",
    "window_room/envmap_glazed": ROOT / "scenes/window_room/envmap_glazed.xml",
    "dark_hall": ROOT / "scenes/dark_hall/scene.xml",
}
INTEGRATORS = ["lightslice", "mrcs", "lightcuts"]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--resolution", default="160x90")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--vpls", type=int, default=100_000)
    ap.add_argument("--scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--out", default=None, help="result name (default interiors_<resolution>[_<spp>spp])")
    args = ap.parse_args(argv)
    set_quiet(True)
    w, h = (int(v) for v in args.resolution.split("x"))
    rows, data = [], {"resolution": [w, h], "spp": args.spp, "vpls": args.vpls, "scenes": {}}
    for name in args.scenes:
        scene = mi.load_file(str(SCENES[name]), resx=w, resy=h, spp=args.spp, integrator="path", max_depth=8)
        renders = {}
        for integ_name in ["vpl", *INTEGRATORS]:
            integ = mi.load_dict({"type": integ_name, "num_vpls": args.vpls, "max_depth": 8})
            t0 = time.perf_counter()
            img = np.asarray(integ.render(scene, seed=0, spp=args.spp))
            renders[integ_name] = (img, time.perf_counter() - t0, integ.last_stats)
        ref, t_ref, st_ref = renders["vpl"]
        entry = {"vpl_seconds": t_ref, "vpl_useful_share": st_ref.get("vpl_useful_share")}
        for integ_name in INTEGRATORS:
            img, secs, _ = renders[integ_name]
            err = metrics.avg_relative_error(img, ref)
            entry[integ_name] = {"seconds": secs, "avg_rel_error": err,
                                 "mean_ratio": metrics.mean_radiance_ratio(img, ref)}
            rows.append({"scene": name, "integrator": integ_name, "error": 100 * err, "seconds": secs,
                         "ratio": entry[integ_name]["mean_ratio"], "vpl_seconds": t_ref})
            print(f"{name:20s} {integ_name:10s} {100 * err:6.2f} % in {secs:6.1f} s (vpl {t_ref:.0f} s)",
                  flush=True)
        data["scenes"][name] = entry
    md = (f"{w}x{h}, {args.spp} spp, {args.vpls} VPLs, max_depth 8, seed 0, every integrator at its "
          "defaults; "
          "error = average relative error against the `vpl` image of the same gather points and VPLs.\n\n")
    md += md_table(rows, [("scene", "scene"), ("integrator", "integrator"), ("error", "avg rel. error (%)"),
                          ("ratio", "mean / vpl mean"), ("seconds", "time (s)"), ("vpl_seconds", "vpl (s)")])
    write_results(args.out or f"interiors_{w}x{h}" + ("" if args.spp == 4 else f"_{args.spp}spp"), data, md)


if __name__ == "__main__":
    main()
