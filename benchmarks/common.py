"""Shared benchmark plumbing: scene paths, machine description, result files."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


#: Sources that a ``vpl`` (or ``path``) render runs: scene loading, gather points, VPLs, the
#: matrix-element kernel and the integrator base. Changing anything else keeps cached references valid.
REFERENCE_SOURCES = ("lightslice_mi/*.py", "lightslice_mi/core/*.py", "lightslice_mi/backend/*.py",
                     "integrators/base.py", "integrators/properties.py", "integrators/vpl.py")
NOT_IN_REFERENCE = {"cli.py"}


def reference_version() -> str:
    """Hash of every source file a ``vpl`` (or ``path``) render runs (``REFERENCE_SOURCES``)."""
    h = hashlib.sha1()
    for pattern in REFERENCE_SOURCES:
        for path in sorted(ROOT.glob(pattern)):
            if path.name not in NOT_IN_REFERENCE:
                h.update(str(path.relative_to(ROOT)).encode())
                h.update(path.read_bytes())
    return h.hexdigest()[:12]


def read_cached(path: Path) -> tuple[Any, dict[str, Any]] | None:
    """A cached render: (image, meta) from ``path`` (an .npz of the image and a JSON meta), or None."""
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        return np.array(z["image"]), json.loads(str(z["meta"]))


def write_cached(path: Path, image: Any, meta: dict[str, Any]) -> None:
    """Store a render for :func:`read_cached`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, image=image, meta=json.dumps(meta))


def shared_scenes() -> Path:
    for cand in (os.environ.get("LIGHTSLICE_SHARED"), ROOT.parent / "shared", Path("/work/shared")):
        if cand and (Path(cand) / "scenes").is_dir():
            return Path(cand) / "scenes"
    raise SystemExit("benchmarks: ../shared/scenes not found (set LIGHTSLICE_SHARED)")


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    import drjit as dr
    import mitsuba as mi

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem = float("nan")
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {
        "cpu": cpu, "cores": os.cpu_count(), "memory_gib": round(mem, 1), "python": sys.version.split()[0],
        "mitsuba": mi.__version__, "drjit": dr.__version__, "variant": mi.variant(),
        "libllvm": os.environ.get("DRJIT_LIBLLVM_PATH", ""), "commit": commit,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def write_results(name: str, data: dict[str, Any], markdown: str) -> tuple[Path, Path]:
    """Write ``results/<name>.json`` and ``results/<name>.md`` (the markdown gets command + machine)."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    info = machine()
    command = "python -m " + shlex.join([f"benchmarks.{name.split('_')[0]}"] + sys.argv[1:])
    data = {"command": command, "machine": info, **data}
    js = RESULTS / f"{name}.json"
    js.write_text(json.dumps(data, indent=2, default=str))
    header = (f"Command: `{command}`  \n"
              f"Machine: {info['cpu']}, {info['cores']} cores, {info['memory_gib']} GiB; "
              f"mitsuba {info['mitsuba']}, "
              f"drjit {info['drjit']}, {info['variant']}; commit {info['commit']}; {info['date']}\n\n")
    md = RESULTS / f"{name}.md"
    md.write_text(header + markdown)
    return js, md


def stage_rates(stats: dict[str, Any], times: dict[str, float]) -> dict[str, float]:
    """Shadow rays per second of each stage that traces them: its rays (``kernel_by_stage`` of a
    render's stats record) over the stage's wall time in ``times`` (everything the stage does, not
    only its ray kernels), for comparison with the raw ``ray_test`` rate on the same scene."""
    out = {}
    for stage, k in stats.get("kernel_by_stage", {}).items():
        secs = times.get(stage, 0.0)
        if secs > 0 and k["elements"] > 0:
            out[stage] = k["elements"] / secs
    return out


def md_table(rows: list[dict[str, Any]], columns: list[tuple[str, str]]) -> str:
    """A markdown table from dict rows; columns = [(key, header)]; floats get 3 significant digits."""
    def fmt(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"
        return str(v)

    out = ["| " + " | ".join(h for _, h in columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        out.append("| " + " | ".join(fmt(row.get(k, "")) for k, _ in columns) + " |")
    return "\n".join(out) + "\n"
