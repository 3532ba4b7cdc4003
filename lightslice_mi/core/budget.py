"""Memory budget of a render: estimated before anything is allocated, refused in one line if it cannot fit.

The estimate adds the buffers whose size follows from the render's settings (m gather points, n VPLs,
c candidates per VPL) and the integrator's own (R, refinement, light tree, ...), at the bytes per item
measured on this package's data layout (``docs/design.md``, "Memory"). A render has two phases that do
not overlap: the VPL selection holds the c n candidates; the solve holds the n kept VPLs and the
integrator's buffers (the candidates are freed in between), so the estimate is what every phase holds
(base, gather points) plus the larger of the two. What is left out (Dr.Jit's kernel cache, Python) is
the fixed ``BASE_BYTES``. The render stops with a :class:`LightsliceError`
naming the settings to lower when the estimate exceeds ``USABLE_SHARE`` of the memory available to the
process (the smaller of ``MemAvailable`` and the cgroup limit), instead of being killed mid-render.
"""

from __future__ import annotations

import os
from pathlib import Path

from lightslice_mi.errors import LightsliceError

GIB = 2**30
#: Resident bytes per gather point (its surface interaction, BSDF, throughput, emission, film position).
GATHER_POINT_BYTES = 300
#: Resident bytes per VPL, candidates included (surface interaction, BSDF, intensity, kind).
VPL_BYTES = 1024
#: Bytes per channel of an element of a row-of-A tensor (float32).
CHANNEL_BYTES = 4
#: Bytes per RGB element of a row-of-A tensor (R in RGB, MRCS's sampled rows).
ELEMENT_BYTES = 3 * CHANNEL_BYTES
#: Bytes per light-tree node (boxes, cones, emission bounds per lobe level, on the host and the device).
LIGHT_TREE_NODE_BYTES = 400
#: Dr.Jit, LLVM kernels, the scene and Python: present in every render.
BASE_BYTES = 1 * GIB
#: Share of the available memory a render may plan to use.
USABLE_SHARE = 0.85
#: Environment variable overriding the available memory, in GiB (tests, shared machines).
ENV_AVAILABLE = "LIGHTSLICE_MEMORY_GIB"


def available_bytes() -> int:
    """Memory this process can still use: ``MemAvailable``, capped by a cgroup limit if any."""
    if os.environ.get(ENV_AVAILABLE):
        try:
            return int(float(os.environ[ENV_AVAILABLE]) * GIB)
        except ValueError:
            raise LightsliceError(f"{ENV_AVAILABLE} must be a number of GiB, got "
                                  f"{os.environ[ENV_AVAILABLE]!r}") from None
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
    except OSError:
        pass
    if avail is None:
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    for limit_file in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(limit_file).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 2**60:
            avail = min(avail, int(text))
    return int(avail)


Parts = dict[str, float]


def common_parts(m: int, n: int, candidates: int) -> tuple[Parts, Parts, Parts]:
    """Buffers every integrator has: (both phases, selection phase, solve phase)."""
    selection = {"VPL candidates": n * candidates * VPL_BYTES} if candidates > 1 else {}
    return ({"base": BASE_BYTES, "gather points": m * GATHER_POINT_BYTES}, selection,
            {"VPLs": n * VPL_BYTES})


def peak(always: Parts, phases: list[Parts]) -> Parts:
    """The parts held at the estimate's peak: ``always`` and the largest of ``phases``."""
    return {**always, **max(phases, key=lambda ph: sum(ph.values()), default={})}


def check(plugin: str, parts: Parts, m: int, n: int, candidates: int,
          available: int | None = None) -> float:
    """Raise if the parts held at the peak (bytes, see :func:`peak`) cannot fit; returns the estimate."""
    total = float(sum(parts.values()))
    avail = available_bytes() if available is None else available
    if total > USABLE_SHARE * avail:
        big = sorted(((v, k) for k, v in parts.items() if k != "base"), reverse=True)[:3]
        detail = ", ".join(f"{k} {v / GIB:.1f}" for v, k in big)
        raise LightsliceError(
            f"{plugin}: this render needs about {total / GIB:.1f} GiB ({detail} GiB) but "
            f"{avail / GIB:.1f} GiB are available: lower the resolution or spp ({m} gather points), "
            f"num_vpls ({n}) or vpl_candidates ({candidates})")
    return total
