"""Table 2 harness: Fig. 1 (the transport matrix of a crop) and the scaling study."""

from __future__ import annotations

import time
from typing import Any

import mitsuba as mi
import numpy as np

import lightslice_mi  # noqa: F401  (variant, plugin registration; libLLVM: see benchmarks/__init__.py)
from benchmarks import figures
from benchmarks.common import shared_scenes
from benchmarks.table2.renders import Runner, scene_key
from benchmarks.table2.search import SceneBench
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.io.pictures import matrix_picture, slice_map_picture
from lightslice_mi.scene import load_scene


def figure1(runner: Runner) -> dict[str, Any]:
    """Fig. 1: A for a small crop of the Sanmiguel analogue, rows by slice, columns by global cluster."""
    s = runner.s
    rel = "sponza/sunsky.xml"
    w, h = s.resolution if s.mode == "quick" else (320, 180)
    c = s.fig1_crop
    scene = load_scene(shared_scenes() / rel, resolution=(w, h), spp=1,
                       params={"integrator": "path", "max_depth": s.max_depth})
    # A crop below the image centre: arches and floor, several surfaces, no sky.
    x0, y0 = (w - c) // 2, min(h - c, int(h * 0.6))
    params = mi.traverse(scene.sensors()[0])
    prefix = next(k for k in params.keys() if k.endswith("film.size"))[: -len("size")]
    params[prefix + "crop_size"] = mi.ScalarVector2u(c, c)
    params[prefix + "crop_offset"] = mi.ScalarPoint2u(x0, y0)
    params.update()
    props = {"type": "lightslice", "num_vpls": s.fig1_vpls, "max_depth": s.max_depth,
             "max_slice_size": s.fig1_max_slice_size, "columns": 64}
    integ = mi.load_dict(props)
    t0 = time.perf_counter()
    crop = np.array(integ.render(scene, seed=0, spp=1))[..., :3]
    gp, slices = integ.last_gather, integ.last_slices
    order = np.asarray(slices.order).astype(np.uint32)
    A = TransportMatrix(scene, gp, integ.last_vpls, integ.clamp, integ.max_depth)
    M = A.rows(mi.UInt32(order), stage="figure 1")
    # Columns that are zero on the whole crop (VPLs occluded from all of it) carry no structure: drop them.
    nonzero = np.any(M != 0, axis=(0, 2))
    n_all = M.shape[1]
    M = M[:, nonzero]
    pic = matrix_picture(M, np.asarray(integ.last_assign)[nonzero], max_height=max(900, M.shape[0]))
    fy = max(1, int(np.ceil(M.shape[0] / max(900, M.shape[0]))))
    bounds = [int(o) / fy for o in np.asarray(slices.offsets)[1:-1]]
    caption = (f"A of a {c}x{c} crop at ({x0}, {y0}) of {rel} ({w}x{h}, 1 spp): {M.shape[0]} rows x "
               f"{M.shape[1]} nonzero of {n_all} VPLs; {slices.count} slices (max_slice_size "
               f"{s.fig1_max_slice_size}), "
               f"{int(np.max(np.asarray(integ.last_assign))) + 1} global clusters")
    figures.transport_matrix(runner.out / "fig1.png", pic, bounds, crop,
                             slice_map_picture(slices.slice_id, gp), caption)
    secs = time.perf_counter() - t0
    print(f"[fig1] {caption} ({secs:.1f} s)", flush=True)
    return {"caption": caption, "seconds": secs, "rows": int(M.shape[0]), "vpls": n_all,
            "nonzero_vpls": int(M.shape[1]),
            "slices": int(slices.count)}


def scaling_study(runner: Runner, table_scene: SceneBench | None) -> dict[str, Any]:
    """LightSlice time and error against num_vpls (small image) and against the number of pixels."""
    s = runner.s
    rel = s.scaling_scene
    key = scene_key(rel) + "-scaling"
    vpl_rows, pixel_rows = [], []

    def one(res: tuple[int, int], spp: int, nv: int, warm: bool) -> dict[str, Any]:
        scene = load_scene(shared_scenes() / rel, resolution=res, spp=spp,
                           params={"integrator": "path", "max_depth": s.max_depth})
        base = {"num_vpls": nv, "max_depth": s.max_depth}
        ref = runner.render(scene, key, "vpl", base, "scaling reference", res, spp=spp)
        if warm:
            runner.render(scene, key, "lightslice", base, "warm-up", res, spp=spp, warmup=True)
        ls = runner.render(scene, key, "lightslice", base, "scaling", res, spp=spp,
                           ref=ref.image if ref.ok else None)
        st = ls.stats or {}
        return {"resolution": f"{res[0]}x{res[1]}", "pixels": res[0] * res[1], "spp": spp, "num_vpls": nv,
                "seconds": ls.seconds, "rel_error": ls.rel_error, "l2_error": ls.l2_error,
                "rays_per_pixel": st.get("rays_per_pixel"), "slices": st.get("slices"),
                "stage_times": st.get("times"), "vpl_seconds": ref.seconds, "failed": ls.failed or ref.failed}

    for k, nv in enumerate(s.scaling_vpls):
        vpl_rows.append(one(s.scaling_vpls_resolution, s.scaling_vpls_spp, nv, warm=k == 0))
    for k, res in enumerate(s.scaling_resolutions):
        ls = table_scene.special.get("lightslice") if table_scene is not None else None
        ref = table_scene.special.get("reference") if table_scene is not None else None
        if tuple(res) == tuple(s.resolution) and ls is not None and ls.ok:
            st = ls.stats or {}
            pixel_rows.append({"resolution": f"{res[0]}x{res[1]}", "pixels": res[0] * res[1], "spp": s.spp,
                               "num_vpls": s.num_vpls, "seconds": ls.seconds, "rel_error": ls.rel_error,
                               "l2_error": ls.l2_error, "rays_per_pixel": st.get("rays_per_pixel"),
                               "slices": st.get("slices"), "stage_times": st.get("times"),
                               "vpl_seconds": ref.seconds if ref is not None else None,
                               "failed": None, "from": "table2"})
        else:
            pixel_rows.append(one(tuple(res), s.spp, s.num_vpls, warm=k == 0))
    return {"scene": rel, "vpls": vpl_rows, "pixels": pixel_rows,
            "vpl_caption": f"{rel}, {s.scaling_vpls_resolution[0]}x{s.scaling_vpls_resolution[1]}, "
                           f"{s.scaling_vpls_spp} spp (small image: every point needs a vpl reference)",
            "pixel_caption": f"{rel}, {s.spp} spp, {s.num_vpls} VPLs"}
