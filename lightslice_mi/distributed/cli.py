"""``lightslice render ... --cluster ADDRESS | --workers N [--frames ...]``: the CLI's distributed path."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from pathlib import Path
from typing import Any

from lightslice_mi.errors import LightsliceError


def _frame_values(text: str) -> tuple[str, list[Any]]:
    from lightslice_mi.scene import parse_value

    if "=" not in text:
        raise LightsliceError(f"--frames expects 'sensors', KEY=V1,V2,... or KEY=A:B, got {text!r}")
    key, values = (v.strip() for v in text.split("=", 1))
    if ":" in values:
        try:
            a, b = (int(v) for v in values.split(":"))
        except ValueError:
            raise LightsliceError(f"--frames {key}=A:B needs integers, got {values!r}") from None
        out: list[Any] = list(range(a, b))
    else:
        out = [parse_value(v) for v in values.split(",") if v.strip()]
    if not key or not out:
        raise LightsliceError(f"--frames {text!r} gives no frame")
    return key, out


def _write(out: Path, image, stats: dict[str, Any]) -> None:
    """EXR, PNG and JSON, each written to a temporary name and renamed: a failed or interrupted
    render leaves no file that looks like a result."""
    import numpy as np

    from lightslice_mi.cli import _jsonable
    from lightslice_mi.io.exr import tonemap_srgb, write_exr, write_png

    img = np.asarray(image)[..., :3]
    if not np.all(np.isfinite(img)):
        raise LightsliceError(f"render produced non-finite pixels ({int((~np.isfinite(img)).sum())} values)")
    out.parent.mkdir(parents=True, exist_ok=True)
    parts = []
    for path, write in ((out, lambda p: write_exr(p, img)),
                        (out.with_suffix(".png"), lambda p: write_png(p, tonemap_srgb(img)))):
        tmp = path.with_name(f".{path.stem}.part{path.suffix}")
        write(tmp)
        parts.append((tmp, path))
    tmp = out.with_name(f".{out.stem}.part.json")
    with open(tmp, "w") as fh:
        json.dump(stats, fh, indent=2, default=_jsonable)
    parts.append((tmp, out.with_suffix(".json")))
    for tmp, path in parts:
        os.replace(tmp, path)


def distributed_command(args: argparse.Namespace, props: dict[str, Any]) -> int:
    from lightslice_mi.distributed.client import (
        parameter_frames,
        render,
        render_frames,
        sensor_frames,
        session,
    )
    from lightslice_mi.distributed.spec import FrameSpec
    from lightslice_mi.progress import set_quiet
    from lightslice_mi.scene import DEFAULT_SCENE, make_integrator

    set_quiet(args.quiet)
    for flag, value in (("--reference-pixels", args.reference_pixels), ("--slices", args.slices),
                        ("--matrix", args.matrix)):
        if value:
            raise LightsliceError(
                f"{flag} is a single-process option: not with --cluster, --workers or --frames")
    make_integrator(args.integrator, props)  # unknown integrator or property: before any worker starts
    scenes = [Path(s) for s in args.scene] if args.scene else [DEFAULT_SCENE]
    frames = args.frames is not None or len(scenes) > 1
    remote = bool(args.cluster or args.workers)
    if not remote:
        for s in scenes:
            if not s.is_file():
                raise LightsliceError(f"scene file not found: {s}")
    base = Path(args.output).with_suffix("") if args.output else None
    ctx = session(args.cluster, args.workers) if remote else contextlib.nullcontext(None)
    with ctx as client:
        if not frames:
            fr = render(str(scenes[0]), client, args.integrator, args.spp, args.seed, args.resolution, props)
            out = (base or Path(f"{scenes[0].stem}_{args.integrator}")).with_suffix(".exr")
            _write(out, fr.image, _stats(fr, args, props, out))
            if not args.quiet:
                d = fr.stats.get("distributed")
                how = (f"{d['tasks']} slice tasks on {d['workers']} workers" if d
                       else fr.stats.get("worker", ""))
                print(f"wrote {out} ({how})")
            return 0
        specs = []
        for s in scenes:
            spec = FrameSpec.create(s, args.integrator, props, None, args.resolution, args.spp, args.seed,
                                    label=s.stem if len(scenes) > 1 else "", local=s.is_file())
            if args.frames == "sensors":
                specs += sensor_frames(spec, client)
            elif args.frames is not None:
                key, values = _frame_values(args.frames)
                specs += parameter_frames(spec, key, values)
            else:
                specs.append(spec)
        for k, fr in enumerate(render_frames(specs, client)):
            stem = base or Path(f"{Path(fr.spec.scene).stem}_{args.integrator}")
            out = stem.with_name(f"{stem.name}_{_label(fr.spec, len(scenes))}.exr")
            _write(out, fr.image, _stats(fr, args, props, out))
            if not args.quiet:
                print(f"wrote {out} ({k + 1}/{len(specs)}, {fr.stats.get('seconds', 0.0):.2f} s on "
                      f"{fr.stats.get('worker', 'this machine')})")
    return 0


def _label(spec, scenes: int) -> str:
    parts = [Path(spec.scene).stem] if scenes > 1 else []
    if spec.sensor or "sensor" in spec.label:
        parts.append(f"sensor{spec.sensor}")
    parts += [f"{k}{v}" for k, v in spec.params]
    return "_".join(parts) or "frame"


def _stats(fr, args: argparse.Namespace, props: dict[str, Any], out: Path) -> dict[str, Any]:
    stats = dict(fr.stats)
    stats.update(scene=fr.spec.scene, integrator=args.integrator, properties=props, seed=fr.spec.seed,
                 sensor=fr.spec.sensor, params=dict(fr.spec.params), output=str(out),
                 cluster=args.cluster or (f"local, {args.workers} workers" if args.workers else None))
    return stats
