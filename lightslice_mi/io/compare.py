"""``lightslice compare IMAGE REF``: error metrics of a render against a reference, plus a heatmap PNG.

The CLI wires it as::

    p = subparsers.add_parser("compare", help=...)
    add_compare_arguments(p)
    p.set_defaults(func=main_compare)   # main_compare(args) -> exit status
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from lightslice_mi.errors import LightsliceError
from lightslice_mi.io.exr import read_image, write_png
from lightslice_mi.io.metrics import HEATMAP_VMAX, all_metrics, error_heatmap, relative_error_map

__all__ = ["add_compare_arguments", "compare", "default_heatmap_path", "main_compare"]


def default_heatmap_path(image_path: str | os.PathLike) -> Path:
    """``renders/foo.exr`` -> ``renders/foo_relerr.png``."""
    p = Path(image_path)
    return p.with_name(p.stem + "_relerr.png")


def compare(
    image_path: str | os.PathLike,
    ref_path: str | os.PathLike,
    out_heatmap: str | os.PathLike | None = None,
    vmax: float = HEATMAP_VMAX,
) -> dict[str, float]:
    """Metrics of the image at ``image_path`` against ``ref_path`` (see :func:`~.metrics.all_metrics`).

    If ``out_heatmap`` is given, the per-pixel relative error map (colour scale 0 .. ``vmax``) is written
    there as PNG.
    """
    img = read_image(image_path)
    ref = read_image(ref_path)
    if img.shape != ref.shape:
        raise LightsliceError(
            f"{image_path} is {img.shape[1]}x{img.shape[0]} but reference {ref_path} is "
            f"{ref.shape[1]}x{ref.shape[0]}"
        )
    metrics = all_metrics(img, ref)
    if out_heatmap is not None:
        write_png(out_heatmap, error_heatmap(relative_error_map(img, ref), vmax=vmax))
    return metrics


def add_compare_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``compare`` subcommand's arguments to ``parser``."""
    parser.add_argument("image", help="rendered image (.exr, .png or .npy)")
    parser.add_argument("ref", help="reference image of the same size")
    parser.add_argument(
        "-o",
        "--heatmap",
        metavar="PNG",
        default=None,
        help="relative-error heatmap to write (default: IMAGE stem + '_relerr.png')",
    )
    parser.add_argument("--no-heatmap", action="store_true", help="do not write the heatmap")
    parser.add_argument(
        "--vmax",
        type=float,
        default=HEATMAP_VMAX,
        help=f"relative error shown as the top of the colour scale (default {HEATMAP_VMAX})",
    )
    parser.add_argument("--json", metavar="FILE", default=None, help="also write the metrics as JSON")
    return parser


def main_compare(args: argparse.Namespace) -> int:
    """Run ``compare`` for parsed CLI arguments: print metrics one per line, write heatmap/JSON; return 0."""
    heatmap = None
    if not getattr(args, "no_heatmap", False):
        heatmap = Path(args.heatmap) if args.heatmap else default_heatmap_path(args.image)
    vmax = getattr(args, "vmax", HEATMAP_VMAX)
    if not vmax > 0.0:
        raise LightsliceError(f"--vmax must be > 0, got {vmax}")
    metrics = compare(args.image, args.ref, out_heatmap=heatmap, vmax=vmax)
    for key, value in metrics.items():
        print(f"{key}: {value:.6g}")
    if heatmap is not None:
        print(f"heatmap: {heatmap} (relative error 0 .. {vmax:g})")
    if getattr(args, "json", None):
        out = Path(args.json)
        # strict JSON has no NaN/inf: write null for them
        finite = {k: (v if math.isfinite(v) else None) for k, v in metrics.items()}
        record = {"image": str(args.image), "reference": str(args.ref), **finite}
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(record, indent=2) + "\n")
        except OSError as exc:
            raise LightsliceError(f"cannot write JSON file {out}: {exc.strerror or exc}") from exc
    return 0


def _main(argv: list[str] | None = None) -> int:
    """``python -m lightslice_mi.io.compare IMAGE REF`` (same as ``lightslice compare``)."""
    parser = add_compare_arguments(argparse.ArgumentParser(prog="lightslice compare"))
    args = parser.parse_args(argv)
    try:
        return main_compare(args)
    except LightsliceError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(_main())
