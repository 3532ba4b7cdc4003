"""One frame on Dask distributed against one process: time per stage, bytes moved, overhead.

    python -m benchmarks.distributed [--scene sponza/sunsky.xml] [--resolution 1280x720] [--spp 4]
        [--vpls 300000] [--workers 2]

Mode "one process": this machine's ``lightslice`` render with Dr.Jit's threads on all cores. Mode
"distributed": a local Dask cluster of ``--workers`` single-thread worker processes; the client runs
the global stages (1-3), the workers the per-slice stages (4-5). Both after an untimed warm-up at 1/8
of the size. From the serial and parallel parts measured here, the Amdahl projection for N machines
like this one: T(N) = serial + overhead + parallel(one machine) / N.

Writes ``benchmarks/results/distributed.md``/``.json`` and ``distributed.png``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mitsuba as mi
import numpy as np

import lightslice_mi  # noqa: F401
from benchmarks.common import RESULTS, md_table, shared_scenes, write_results
from lightslice_mi import distributed as ls_dist
from lightslice_mi.progress import set_quiet
from lightslice_mi.scene import load_scene

#: Stages 1-3 and the plumbing around them: what the client runs alone.
GLOBAL = ("gather", "vpls", "vpl_importance", "slicing", "slice_sampling", "lobe_setup",
          "initial_clustering", "vpl_usefulness", "splat")
#: Stages 4-5: what the workers run.
PER_SLICE = ("refinement", "reconstruction", "lobes", "vpl_lobes", "glossy_resampling")
MACHINES = (1, 4, 16, 64)


def _rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def one_process(path, res, spp, props) -> tuple[np.ndarray, dict]:
    scene = load_scene(path, resolution=res, spp=spp, params={"max_depth": 8, "integrator": "path"})
    integ = mi.load_dict({"type": "lightslice", **props})
    t0 = time.perf_counter()
    img = np.array(integ.render(scene, seed=0, spp=spp))
    wall = time.perf_counter() - t0
    return img, {"wall": wall, "times": dict(integ.last_stats.times), "rss_gib": _rss_gib()}


def on_cluster(client, path, res, spp, props) -> tuple[np.ndarray, dict]:
    t0 = time.perf_counter()
    fr = ls_dist.render(str(path), client, spp=spp, seed=0, resolution=res, props=props)
    wall = time.perf_counter() - t0
    rss = client.run(_rss_gib)
    return fr.image, {"wall": wall, "times": dict(fr.stats["times"]), "traffic": fr.stats["distributed"],
                      "rss_gib": _rss_gib(), "worker_rss_gib": rss}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="sponza/sunsky.xml")
    ap.add_argument("--resolution", default="1280x720")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--vpls", type=int, default=300_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--one-process-to", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    set_quiet(True)
    path = shared_scenes() / args.scene
    w, h = (int(v) for v in args.resolution.split("x"))
    props = {"num_vpls": args.vpls}
    small = (max(16, w // 8), max(16, h // 8))
    if args.one_process_to:  # the one-process mode, in its own process so its peak RSS is its own
        one_process(path, small, args.spp, props)
        img, single = one_process(path, (w, h), args.spp, props)
        np.save(args.one_process_to + ".npy", img)
        Path(args.one_process_to + ".json").write_text(json.dumps(single))
        return
    print(f"{args.scene} {w}x{h} {args.spp} spp {args.vpls} VPLs; warm-up at {small[0]}x{small[1]}")
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "one")
        subprocess.run([sys.executable, "-m", "benchmarks.distributed", *sys.argv[1:],
                        "--one-process-to", out], check=True)
        img1, single = np.load(out + ".npy"), json.loads(Path(out + ".json").read_text())
    print(f"one process: {single['wall']:.1f} s")
    with ls_dist.session(workers=args.workers) as client:
        on_cluster(client, path, small, args.spp, props)
        img2, dist = on_cluster(client, path, (w, h), args.spp, props)
    print(f"distributed: {dist['wall']:.1f} s")
    diff = float(np.abs(img2 - img1).max() / img1.max())

    st, dt, tr = single["times"], dist["times"], dist["traffic"]
    serial = sum(st.get(k, 0.0) for k in GLOBAL)
    parallel = sum(st.get(k, 0.0) for k in PER_SLICE)
    busiest = max(v["seconds"] for v in tr["by_worker"].values())
    overhead = tr["wall_seconds"] - busiest
    rows = []
    for k in GLOBAL + PER_SLICE:
        if k in st or k in dt or k in tr["stage_seconds"]:
            rows.append({"stage": k, "part": "global (client)" if k in GLOBAL else "per slice (workers)",
                         "one": st.get(k, 0.0),
                         "dist": dt.get(k, 0.0) if k in GLOBAL else tr["stage_seconds"].get(k, 0.0)})
    rows.append({"stage": "stages 4-5 on the workers (wall)", "part": "", "one": parallel,
                 "dist": tr["wall_seconds"]})
    rows.append({"stage": "total", "part": "", "one": single["wall"], "dist": dist["wall"]})
    proj = [{"machines": n, "seconds": serial + (overhead if n > 1 else 0.0) + parallel / n,
             "speedup": single["wall"] / (serial + (overhead if n > 1 else 0.0) + parallel / n)}
            for n in MACHINES]
    data = {"scene": args.scene, "resolution": [w, h], "spp": args.spp, "vpls": args.vpls,
            "workers": args.workers, "one_process": single, "distributed": dist,
            "max_abs_difference_over_peak": diff, "serial_seconds": serial, "parallel_seconds": parallel,
            "overhead_seconds": overhead, "projection": proj}
    md = [f"# One frame on Dask distributed: {args.scene}, {w}x{h}, {args.spp} spp, {args.vpls} VPLs\n",
          f"One process (Dr.Jit on all cores) against a local cluster of {args.workers} single-thread "
          f"workers on the same machine. Images equal: max |difference| / peak = {diff:.2g}.\n",
          "Seconds per stage (distributed: per-slice stages summed over the workers' tasks, so they "
          "count worker-seconds):\n",
          md_table(rows, [("stage", "stage"), ("part", "runs on"), ("one", "one process (s)"),
                          ("dist", "distributed (s)")]),
          f"\nTraffic: {tr['tasks']} slice tasks; {tr['bytes_to_workers'] / 2**20:.1f} MiB to the workers "
          f"(rows of R inside the tasks, the clusters and norms scattered once to each), "
          f"{tr['bytes_from_workers'] / 2**20:.1f} MiB back (one RGB float per gather point); the workers "
          f"rebuilt the frame in {', '.join(f'{s:.1f}' for s in tr['prepare_seconds'])} s while the "
          "client ran stages 1-3.\n",
          f"Peak RSS: one process {single['rss_gib']:.2f} GiB; distributed client {dist['rss_gib']:.2f} GiB, "
          f"workers {', '.join(f'{v:.2f}' for v in dist['worker_rss_gib'].values())} GiB.\n",
          f"Overhead of distribution: {overhead:.1f} s (the workers' stage wall time minus the busiest "
          "worker's task time: submitting, moving rows and results, assembling the estimate).\n",
          "## Amdahl projection for N machines like this one\n",
          f"serial (stages 1-3 on the client, measured in one process) {serial:.1f} s + overhead "
          f"{overhead:.1f} s + per-slice stages {parallel:.1f} s / N:\n",
          md_table(proj, [("machines", "machines"), ("seconds", "expected time (s)"),
                          ("speedup", "speedup")])]
    write_results("distributed", data, "\n".join(md) + "\n")
    _plot(rows[:-2], RESULTS / "distributed.png")
    print("\n".join(md))


def _plot(rows, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    y = np.arange(len(rows))
    ax.barh(y - 0.2, [r["one"] for r in rows], 0.4, label="one process")
    ax.barh(y + 0.2, [r["dist"] for r in rows], 0.4, label="distributed (worker-seconds)")
    ax.set_yticks(y, [r["stage"] for r in rows])
    ax.invert_yaxis()
    ax.set_xlabel("seconds")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
