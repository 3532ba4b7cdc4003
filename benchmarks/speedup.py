"""LightSlice against the brute-force ``vpl`` reference: time, error and where the time goes (issue 3).

    python -m benchmarks.speedup [--quick] [--resolution 320x180] [--spp 4] [--vpls 100000]

Per scene: the ``vpl`` reference and LightSlice at its defaults render the same gather points and VPLs
(same seed). The reference is cached under ``results/cache/speedup/`` keyed by scene, settings and a hash of
the sources it runs (everything but the LightSlice-only stages), so LightSlice can be re-measured
without re-rendering the reference; ``--refs-only`` renders just the references. Reported: both times,
the speedup, LightSlice's average relative error, its stage times, and the share of its time spent in
ray tracing, estimated two ways: the render record's ``tracing_share`` (the seconds of the kernel
launches of every ray-tracing stage, :class:`lightslice_mi.core.stats.RenderStats`, over the total), and
its shadow-ray count divided by the raw
``scene.ray_test`` throughput measured on the same gather points and VPLs.
"""

from __future__ import annotations

import argparse
import hashlib
import time

import lightslice_mi  # noqa: F401  (selects libLLVM before mitsuba loads drjit)

# isort: split
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import (  # noqa: E402
    RESULTS,
    md_table,
    read_cached,
    reference_version,
    shared_scenes,
    write_cached,
    write_results,
)
from benchmarks.throughput import raw_ray_test  # noqa: E402
from lightslice_mi.core.kernel import TransportMatrix  # noqa: E402
from lightslice_mi.io import metrics  # noqa: E402
from lightslice_mi.progress import set_quiet  # noqa: E402
from lightslice_mi.scene import load_scene  # noqa: E402

SCENES = ["staircase2/scene.xml", "veach-ajar/scene.xml", "sponza/sunsky.xml"]


def reference(scene: mi.Scene, rel: str, res: tuple[int, int], spp: int,
              nv: int) -> tuple[np.ndarray, float, bool]:
    """The ``vpl`` image and its render time (seed 0), from the cache when the same sources rendered it."""
    ident = f"{rel}|{res[0]}x{res[1]}|{spp}|{nv}|{reference_version()}"
    cache = RESULTS / "cache" / "speedup" / f"vpl_{hashlib.sha1(ident.encode()).hexdigest()[:16]}.npz"
    hit = read_cached(cache)
    if hit is not None:
        return hit[0], float(hit[1]["seconds"]), True
    ref_int = mi.load_dict({"type": "vpl", "num_vpls": nv})
    t0 = time.perf_counter()
    ref = np.array(ref_int.render(scene, seed=0))[..., :3]
    secs = time.perf_counter() - t0
    write_cached(cache, ref, {"seconds": secs, "ident": ident})
    return ref, secs, False


def load(rel: str, res: tuple[int, int], spp: int) -> mi.Scene:
    return load_scene(shared_scenes() / rel, resolution=res, spp=spp,
                      params={"integrator": "path", "max_depth": 8})


def run_scene(rel: str, res: tuple[int, int], spp: int, nv: int) -> dict:
    scene = load(rel, res, spp)
    ls = mi.load_dict({"type": "lightslice", "num_vpls": nv})
    ls.render(scene, seed=1)  # warm-up: Dr.Jit compiles (and caches) the kernels once
    t0 = time.perf_counter()
    img = np.array(ls.render(scene, seed=0))[..., :3]
    t_ls = time.perf_counter() - t0
    ref, t_ref, cached = reference(scene, rel, res, spp, nv)
    st = ls.last_stats
    tm = st["times"]
    A = TransportMatrix(scene, ls.last_gather, ls.last_vpls, ls.clamp, ls.max_depth)
    rows = min(A.m, max(1, (1 << 25) // A.n))
    rays, secs = raw_ray_test(A, rows)
    raw_rate = rays / secs
    row = {
        "scene": rel, "resolution": f"{res[0]}x{res[1]}", "spp": spp, "vpls": st["vpls"],
        "slices": st["slices"], "columns": st["columns"], "rays_per_pixel": st["rays_per_pixel"],
        "vpl_s": t_ref, "vpl_cached": cached, "lightslice_s": t_ls, "speedup": t_ref / t_ls,
        "avg_rel_error": metrics.avg_relative_error(img, ref), "l2_error": metrics.l2_error(img, ref),
        "gather_vpls_s": tm["gather"] + tm["vpls"], "slicing_s": tm["slicing"],
        "slice_sampling_s": tm["slice_sampling"], "initial_clustering_s": tm["initial_clustering"],
        "refinement_s": tm["refinement"], "reconstruction_s": tm["reconstruction"],
        "lobes_s": tm.get("lobes", 0.0), "lobe_setup_s": tm.get("lobe_setup", 0.0),
        "lobe_gather_points": st.get("lobe_gather_points", 0),
        "lobe_elements": st.get("lobe_elements", 0), "glossy_resampling_s": tm.get("glossy_resampling", 0.0),
        "glossy_resampling_rays": st.get("glossy_resampling_rays", 0),
        "tracing_share_stages": st["tracing_share"],
        "raw_Mrays_s": raw_rate / 1e6, "tracing_share_raw": st["shadow_rays"] / raw_rate / t_ls,
    }
    print(row, flush=True)
    return row


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--resolution", default="320x180")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--vpls", type=int, default=100_000)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--refs-only", action="store_true", help="only render (and cache) the vpl references")
    args = ap.parse_args(argv)
    set_quiet(True)
    if args.quick:
        res, spp, nv, scenes = (48, 27), 1, 2000, SCENES[:1]
    else:
        w, h = (int(v) for v in args.resolution.split("x"))
        res, spp, nv, scenes = (w, h), args.spp, args.vpls, args.scenes.split(",")
    if args.refs_only:
        for rel in scenes:
            _, secs, cached = reference(load(rel, res, spp), rel, res, spp, nv)
            print(f"{rel}: vpl {secs:.1f} s{' [cached]' if cached else ''}", flush=True)
        return
    rows = [run_scene(rel, res, spp, nv) for rel in scenes]
    cols = [("scene", "scene"), ("resolution", "res"), ("spp", "spp"), ("vpls", "VPLs"), ("slices", "slices"),
            ("columns", "columns"), ("rays_per_pixel", "rays/pixel"), ("vpl_s", "vpl (s)"),
            ("vpl_cached", "vpl from cache"), ("lightslice_s", "LightSlice (s)"),
            ("speedup", "speedup"), ("avg_rel_error", "avg rel. error"),
            ("l2_error", "L2"), ("gather_vpls_s", "gather+VPLs (s)"),
            ("slice_sampling_s", "slice sampling (s)"),
            ("initial_clustering_s", "init. clustering (s)"), ("refinement_s", "refinement (s)"),
            ("reconstruction_s", "reconstruction (s)"), ("lobe_setup_s", "lobe setup (s)"),
            ("lobes_s", "lobe sums (s)"), ("lobe_gather_points", "lobe gather points"),
            ("lobe_elements", "lobe elements"), ("glossy_resampling_s", "glossy resampling (s)"),
            ("glossy_resampling_rays", "glossy resampling rays"),
            ("tracing_share_stages", "ray-tracing share (stages)"),
            ("tracing_share_raw", "ray-tracing share (raw ray_test)")]
    table = md_table(rows, cols)
    print(table)
    write_results("speedup_quick" if args.quick else "speedup", {"rows": rows},
                  "# LightSlice vs brute-force VPL reference\n\n" + table)


if __name__ == "__main__":
    main()
