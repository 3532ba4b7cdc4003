"""``lightslice`` command line: ``render`` a scene with any integrator, ``compare`` two images.

    lightslice render [SCENE.xml] --integrator lightslice --spp 4 --resolution 320x180 \\
        --set num_vpls=100000 --set columns=300 -o out.exr [--slices slices.png] [--matrix R.png]
    lightslice render scene.xml -r 1280x720 --reference-pixels 4096    # + error against exact sums
    lightslice compare out.exr reference.exr

``render`` writes the EXR, a tonemapped PNG beside it and a JSON of statistics (time per stage,
VPL count, shadow rays, rays per pixel, and for LightSlice the paper's Table 2 fields). Without a
scene it renders the project's default scene. Errors are one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from .errors import LightsliceError


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--resolution must look like 320x180, got {text!r}") from None
    if w < 1 or h < 1 or w > 16384 or h > 16384:
        raise argparse.ArgumentTypeError(f"--resolution out of range: {text!r}")
    return w, h


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    from lightslice_mi.io.compare import add_compare_arguments

    parser = argparse.ArgumentParser(prog="lightslice", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a scene (default: the project's default scene)")
    r.add_argument("scene", nargs="*", default=None,
                   help="Mitsuba 3 scene XML (several: one frame each, see --frames)")
    r.add_argument("--integrator", "-i", default="lightslice",
                   help="lightslice, mrcs, lightcuts, vpl, or Mitsuba's path, direct (default: lightslice)")
    r.add_argument("--spp", type=_positive, default=None, help="samples (gather points) per pixel")
    r.add_argument("--resolution", "-r", type=_resolution, default=None, help="WxH, e.g. 320x180")
    r.add_argument("--set", "-D", action="append", default=[], metavar="KEY=VALUE",
                   help="integrator property (repeatable), e.g. num_vpls=100000")
    r.add_argument("--seed", type=int, default=0, help="render seed (also seeds the VPLs)")
    r.add_argument("--output", "-o", default=None, help="output EXR (default: <scene>_<integrator>.exr)")
    r.add_argument("--slices", default=None, help="LightSlice: write the slice map PNG here")
    r.add_argument("--matrix", default=None, help="LightSlice/MRCS: write a picture of R here")
    r.add_argument("--reference-pixels", type=_positive, default=None, metavar="N",
                   help="also compute the exact VPL sums on ~N pixels (tiles; same gather points and VPLs) "
                        "and report the render's error against them with a 95 %% bootstrap interval")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress display")
    d = r.add_mutually_exclusive_group()
    d.add_argument("--cluster", default=None, metavar="ADDRESS",
                   help="render on the Dask scheduler at ADDRESS, e.g. tcp://host:8786 (needs the "
                        "[distributed] extra; every worker must see the scene files)")
    d.add_argument("--workers", type=_positive, default=None, metavar="N",
                   help="render on a local Dask cluster of N single-thread worker processes")
    r.add_argument("--frames", default=None, metavar="sensors|KEY=V1,V2,..|KEY=A:B",
                   help="many frames, one task each: every sensor of the scene, or one frame per value "
                        "of the scene parameter KEY (A:B = A..B-1); several scene files are frames too")
    add_compare_arguments(sub.add_parser("compare", help="error metrics of IMAGE against REF"))
    return parser


def _props(pairs: list[str]) -> dict[str, Any]:
    from .scene import parse_value

    props: dict[str, Any] = {}
    for pair in pairs:
        if "=" not in pair:
            raise LightsliceError(f"--set expects KEY=VALUE, got {pair!r}")
        key, value = pair.split("=", 1)
        props[key.strip()] = parse_value(value)
    return props


def render_command(args: argparse.Namespace) -> int:
    if args.cluster or args.workers or args.frames or len(args.scene or []) > 1:
        from lightslice_mi.distributed.cli import distributed_command

        return distributed_command(args, _props(args.set))
    args.scene = args.scene[0] if args.scene else None
    return _render_one(args)


def _render_one(args: argparse.Namespace) -> int:
    import mitsuba as mi
    import numpy as np

    from lightslice_mi.io.exr import tonemap_srgb, write_exr, write_png

    from .progress import set_quiet
    from .scene import DEFAULT_SCENE, load_scene, make_integrator

    set_quiet(args.quiet)
    if args.quiet:
        mi.set_log_level(mi.LogLevel.Warn)
    props = _props(args.set)
    scene_path = Path(args.scene) if args.scene else DEFAULT_SCENE
    integrator = make_integrator(args.integrator, props)
    t0 = time.perf_counter()
    scene = load_scene(scene_path, resolution=args.resolution, spp=args.spp,
                       params={"max_depth": props.get("max_depth", 8), "integrator": "path"})
    load_seconds = time.perf_counter() - t0
    sensor = scene.sensors()[0]
    spp = args.spp or sensor.sampler().sample_count()

    t0 = time.perf_counter()
    if hasattr(integrator, "last_stats"):
        # Our integrators: call render() directly so errors are not masked by mi.render's dr.custom.
        image = integrator.render(scene, sensor=0, seed=args.seed, spp=spp)
    else:
        image = mi.render(scene, integrator=integrator, seed=args.seed, spp=spp)
    img = np.array(image)[..., :3]
    seconds = time.perf_counter() - t0

    out = Path(args.output) if args.output else Path(f"{scene_path.stem}_{args.integrator}.exr")
    if out.suffix.lower() != ".exr":
        out = out.with_suffix(".exr")
    write_exr(out, img)
    write_png(out.with_suffix(".png"), tonemap_srgb(img))
    size = sensor.film().crop_size()
    stats: dict[str, Any] = dict(getattr(integrator, "last_stats", {}) or {})
    stats.update(scene=str(scene_path), integrator=args.integrator, properties=props, seed=args.seed,
                 resolution=[int(size[0]), int(size[1])], spp=int(spp), render_seconds=seconds,
                 load_seconds=load_seconds, output=str(out))
    if not np.all(np.isfinite(img)):
        raise LightsliceError(f"render produced non-finite pixels ({int((~np.isfinite(img)).sum())} values)")
    if args.reference_pixels:
        _reference_errors(integrator, scene, img, args, out, stats)
    if args.slices:
        _write_picture(integrator, "slice_map", args.slices)
    if args.matrix:
        _write_picture(integrator, "matrix_picture", args.matrix)
    with open(out.with_suffix(".json"), "w") as fh:
        json.dump(stats, fh, indent=2, default=_jsonable)
    if not args.quiet:
        png, js = out.with_suffix(".png").name, out.with_suffix(".json").name
        print(f"wrote {out} ({seconds:.2f} s) + {png}, {js}")
    return 0


def _reference_errors(integrator: Any, scene: Any, img: Any, args: argparse.Namespace, out: Path,
                      stats: dict[str, Any]) -> None:
    """``--reference-pixels``: exact sums on a pixel subset, errors into the JSON and on stdout."""
    import numpy as np

    from lightslice_mi.core.reference import check_render
    from lightslice_mi.io.exr import write_exr

    if not hasattr(integrator, "last_gather"):
        raise LightsliceError(f"--reference-pixels needs one of this package's integrators "
                              f"(lightslice, mrcs, lightcuts, vpl), not {args.integrator!r}")
    errors, ref = check_render(integrator, scene, img, args.reference_pixels, args.seed)
    ref_path = out.with_name(out.stem + "_reference_subset.exr")
    write_exr(ref_path, np.nan_to_num(ref.image, nan=0.0))
    stats["reference_subset"] = {**errors.summary(), "gather_points": ref.gather_points,
                                 "shadow_rays": ref.shadow_rays, "seconds": ref.seconds,
                                 "image": str(ref_path)}
    lo, hi = errors.avg_rel_error_ci
    print(f"error against the exact sums on {errors.pixels} pixels ({errors.tiles} tiles, "
          f"{ref.seconds:.1f} s): avg. relative {100 * errors.avg_rel_error:.2f} % "
          f"(95 % interval {100 * lo:.2f}-{100 * hi:.2f} %), L2 {errors.l2_error:.4g} "
          f"({errors.l2_error_ci[0]:.4g}-{errors.l2_error_ci[1]:.4g})")


def _write_picture(integrator: Any, method: str, path: str) -> None:
    from lightslice_mi.io.exr import write_png

    fn = getattr(integrator, method, None)
    if fn is None:
        raise LightsliceError(f"integrator {getattr(integrator, 'plugin_name', '?')} has no {method} picture")
    write_png(Path(path), fn())


def _jsonable(value: Any) -> Any:
    try:
        import numpy as np

        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
    except ImportError:
        pass
    return str(value)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "render":
            return render_command(args)
        from lightslice_mi.io.compare import main_compare

        return main_compare(args)
    except LightsliceError as exc:
        print(f"lightslice: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lightslice: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
