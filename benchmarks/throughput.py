"""Raw ``scene.ray_test`` throughput against the ``vpl`` integrator's matrix-element throughput.

    python -m benchmarks.throughput [--quick]
    python -m benchmarks.throughput --stages [--resolution 640x360] [--spp 4] [--vpls 300000]
                                    [--every 1] [--orders coherent image] [--name throughput_stages]

For each scene the same gather points and VPLs are used twice: once tracing only the shadow ray of
every (gather point, VPL) pair (``ray_test``, the physical limit), once evaluating the full matrix
element A(i, j) (gathers, both BSDFs, emission, clamped geometry, shadow ray) through the ``vpl``
integrator's chunked kernel. The ratio is the share of raw ray throughput the integrator achieves.

``--stages`` does the same for LightSlice's own shadow-ray stages after a render at its defaults: the
reconstruction's pairs (each gather point and its slice's representatives) through the element kernel
and as bare shadow rays (``accumulate(..., raw=True)``; in a scene with glass also as bare rays with
their queries through the glass, ``raw="glass"``), once in the coherent row order the integrator
uses and once in image order; and slice sampling's full rows (``rows_tensor``) against bare rays on the
same rows, and those rows' elements without their shadow rays (what an element costs beyond its
ray). ``--every N`` keeps the reconstruction's pairs of every N-th slice (HD frames: both rates
on a sample of the slices). Writes ``results/<name>.md`` / ``.json``.
"""

from __future__ import annotations

import argparse
import time

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np

import lightslice_mi  # noqa: F401  (libLLVM, variant)
from benchmarks.common import md_table, shared_scenes, write_results  # noqa: E402
from lightslice_mi.core.gather import sample_gather_points  # noqa: E402
from lightslice_mi.core.kernel import TransportMatrix  # noqa: E402
from lightslice_mi.core.vpl import generate_vpls  # noqa: E402
from lightslice_mi.scene import load_scene  # noqa: E402

SCENES = ["staircase2/scene.xml", "sponza/sunsky.xml"]


def raw_ray_test(A: TransportMatrix, rows: int | np.ndarray) -> tuple[int, float]:
    """Trace only the shadow ray of every (row, VPL) pair; no shading. Returns (rays, seconds).

    ``rows``: the first ``rows`` rows, or an explicit array of row indices (e.g. only valid gather
    points, so that sky pixels do not make the rate look better than it is). Row-major lanes: a row's
    VPLs side by side, as in a full row of A (:meth:`TransportMatrix.shadow_ray_only`).
    """
    row_idx = np.arange(rows) if isinstance(rows, (int, np.integer)) else np.asarray(rows)
    n = A.n

    def pairs(i, k):
        return k, mi.Float(1.0), k < n

    dr.sync_thread()
    t0 = time.perf_counter()
    A.accumulate(n, pairs, stage="raw_ray_test", order=mi.UInt32(row_idx.astype(np.uint32)), raw=True,
                 slot_major=False)
    return len(row_idx) * n, time.perf_counter() - t0


def kernel_elements(A: TransportMatrix, rows: int) -> tuple[int, float]:
    """Full matrix elements of the first ``rows`` rows through the vpl integrator's kernel."""
    n = A.n
    before = A.stats.seconds

    def pairs(i, k):
        return k, mi.Float(1.0), k < n

    A.accumulate_rows(n, pairs, dr.arange(mi.UInt32, rows), stage="bench")
    return rows * n, A.stats.seconds - before


def measure(rel: str, res: tuple[int, int], spp: int, num_vpls: int, repeats: int) -> dict:
    scene = load_scene(shared_scenes() / rel, resolution=res, spp=spp,
                       params={"integrator": "path", "max_depth": 8})
    integ = mi.load_dict({"type": "vpl", "num_vpls": num_vpls, "max_depth": 8})
    sensor = scene.sensors()[0]
    sampler, _ = integ.prepare(sensor, 0, spp, [])
    gp = sample_gather_points(integ, scene, sensor, sampler, 8)
    vpls = generate_vpls(scene, num_vpls, 8, 0)
    A = TransportMatrix(scene, gp, vpls, integ.clamp, 8)
    rows = gp.m
    raw_rate, kern_rate = [], []
    raw_ray_test(A, min(rows, 64))  # compile
    kernel_elements(A, min(rows, 64))
    for _ in range(repeats):
        n_raw, s_raw = raw_ray_test(A, rows)
        n_k, s_k = kernel_elements(A, rows)
        raw_rate.append(n_raw / s_raw)
        kern_rate.append(n_k / s_k)
    raw, kern = max(raw_rate), max(kern_rate)
    return {"scene": rel, "resolution": f"{res[0]}x{res[1]}", "spp": spp, "vpls": vpls.count,
            "pairs": rows * vpls.count, "raw_Mrays_s": raw / 1e6, "vpl_Melements_s": kern / 1e6,
            "ratio": kern / raw}


def _timed(fn) -> float:
    dr.sync_thread()
    t0 = time.perf_counter()
    fn()
    dr.sync_thread()
    return time.perf_counter() - t0


def stage_rates(rel: str, res: tuple[int, int], spp: int, num_vpls: int, every: int = 1,
                orders: tuple[str, ...] = ("coherent", "image")) -> list[dict]:
    """Element and raw shadow-ray rates of LightSlice's reconstruction and slice sampling (see above),
    the reconstruction's on the gather points of every ``every``-th slice."""
    from lightslice_mi.lightslice.pipeline import reconstruction_pairs

    scene = load_scene(shared_scenes() / rel, resolution=res, spp=spp, params={"max_depth": 8})
    integ = mi.load_dict({"type": "lightslice", "num_vpls": num_vpls, "max_depth": 8})
    integ.render(scene, seed=0, spp=spp)
    last, gp = integ.last_result, integ.last_gather
    A = TransportMatrix(scene, gp, integ.last_vpls, integ.clamp, integ.max_depth)
    pairs_for, leave_for, order = reconstruction_pairs(A, last.slices, last.clusters, last.glossy,
                                                       last.resampling, last.lobes)

    def pairs(i: mi.UInt32, k: mi.UInt32):
        # the flat (row, slot) map for the bare rays (the lobes' and near field's pairs included)
        return pairs_for(i, A.row(i))(k)

    c_max = last.clusters.c_max
    base = {"scene": rel, "resolution": f"{res[0]}x{res[1]}", "spp": spp, "vpls": A.n}
    out = []
    if every > 1:  # the rows of every every-th slice, still in the coherent order
        sid = np.asarray(last.slices.slice_id)[np.asarray(order)]
        order = mi.UInt32(np.asarray(order)[sid % every == 0])
    runs = {"coherent": ("coherent (slice, sample) order", order),
            "image": ("image order", mi.UInt32(np.sort(np.asarray(order))))}
    for name, rows in (runs[o] for o in orders):
        secs = {}
        few = min(1024, dr.width(order))
        head = dr.gather(mi.UInt32, rows, dr.arange(mi.UInt32, few))

        def run(raw: bool | str, rows: mi.UInt32) -> None:
            # the element kernel as the reconstruction runs it; bare rays through the tiled driver
            if raw:
                A.accumulate(c_max, pairs, order=rows, raw=raw)
            else:
                A.accumulate_rows(c_max, pairs_for, rows, leave_for=leave_for)

        kinds = (False, True, "glass") if A.glass else (False, True)
        for raw in kinds:  # compile first, on a few rows
            run(raw, head)
        for raw in kinds:
            A.stats = type(A.stats)()
            secs[raw] = _timed(lambda raw=raw, rows=rows: run(raw, rows))
        n = A.stats.elements
        glass = {"glass_M_s": n / secs["glass"] / 1e6, "ratio_glass": secs["glass"] / secs[False]} \
            if A.glass else {}
        out.append({**base, "stage": "reconstruction", "order": name, "pairs": n,
                    "element_M_s": n / secs[False] / 1e6, "raw_M_s": n / secs[True] / 1e6,
                    "ratio": secs[True] / secs[False], **glass})
    reps = last.reduced.reps
    n_el = dr.width(reps) * A.n
    few = dr.gather(mi.UInt32, reps, dr.arange(mi.UInt32, 2))
    A.rows_tensor(few)
    raw_ray_test(A, np.asarray(reps)[:2])
    shading_only(A, few)
    t_el = _timed(lambda: A.rows_tensor(reps))
    _, t_raw = raw_ray_test(A, np.asarray(reps))
    t_shade = _timed(lambda: shading_only(A, reps))
    out.append({**base, "stage": "slice sampling", "order": "row by row, VPLs on a Morton curve",
                "pairs": n_el, "element_M_s": n_el / t_el / 1e6, "raw_M_s": n_el / t_raw / 1e6,
                "ratio": t_raw / t_el, "shading_M_s": n_el / t_shade / 1e6,
                "sum_share": (t_raw + t_shade) / t_el})
    return out


def shading_only(A: TransportMatrix, row_idx: mi.UInt32) -> None:
    """The elements of :meth:`TransportMatrix.rows_tensor` over the same tiles without their shadow
    rays (V = 1): what an element costs beyond its ray."""
    for _, i, j, _ in A._full_row_tiles(row_idx):
        value = A.element(i, j, True, visibility=False)
        dr.eval(value)
        del value


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (CI smoke run)")
    ap.add_argument("--stages", action="store_true", help="LightSlice's stages (see the docstring)")
    ap.add_argument("--resolution", default="640x360")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--vpls", type=int, default=300_000)
    ap.add_argument("--scenes", nargs="*", default=["sponza/sunsky.xml", "veach-ajar/scene.xml"])
    ap.add_argument("--every", type=int, default=1,
                    help="--stages: the reconstruction's pairs of every N-th slice only")
    ap.add_argument("--orders", nargs="+", default=["coherent", "image"], choices=["coherent", "image"])
    ap.add_argument("--name", default="throughput_stages", help="--stages: results/<name>.md / .json")
    args = ap.parse_args(argv)
    if args.stages:
        from lightslice_mi.progress import set_quiet

        set_quiet(True)
        res = tuple(int(v) for v in args.resolution.split("x"))
        rows = [r for rel in args.scenes
                for r in stage_rates(rel, res, args.spp, args.vpls, args.every, tuple(args.orders))]
        cols = [("scene", "scene"), ("resolution", "resolution"), ("spp", "spp"), ("vpls", "VPLs"),
                ("stage", "stage"), ("order", "row order"), ("pairs", "pairs"),
                ("element_M_s", "element kernel (M/s)"), ("raw_M_s", "bare shadow rays (M/s)"),
                ("ratio", "element / raw rate"), ("glass_M_s", "bare rays through glass (M/s)"),
                ("ratio_glass", "element / through-glass rate"),
                ("shading_M_s", "elements without their rays (M/s)"),
                ("sum_share", "(bare rays + elements without rays) / element time")]
        for r in rows:  # slice sampling, scenes without glass
            for key in ("glass_M_s", "ratio_glass", "shading_M_s", "sum_share"):
                r.setdefault(key, None)
        table = md_table(rows, cols)
        print(table)
        write_results(args.name, {"rows": rows, "every": args.every},
                      "# LightSlice's shadow-ray stages: element kernel vs bare rays on the same pairs\n\n"
                      + table)
        return
    res, spp, nv, reps = ((32, 18), 1, 2000, 1) if args.quick else ((128, 72), 2, 20000, 3)
    rows = [measure(rel, res, spp, nv, reps) for rel in SCENES]
    cols = [("scene", "scene"), ("resolution", "resolution"), ("spp", "spp"), ("vpls", "VPLs"),
            ("pairs", "pairs"), ("raw_Mrays_s", "raw ray_test (M rays/s)"),
            ("vpl_Melements_s", "vpl kernel (M elements/s)"), ("ratio", "ratio")]
    table = md_table(rows, cols)
    print(table)
    name = "throughput_quick" if args.quick else "throughput"
    write_results(name, {"rows": rows}, "# Shadow-ray throughput: raw vs vpl integrator\n\n" + table)


if __name__ == "__main__":
    main()
