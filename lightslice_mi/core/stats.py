"""One record per render: what ran, how long each stage took, and the shadow rays it traced.

Stages have one name each (snake_case), used both for wall times (``times``) and for the kernel's
element counts (``kernel``: (row, column) pairs requested, i.e. shadow rays, and the seconds spent in
those launches), so a stage's rays and time always line up. ``shadow_rays`` is the sum over the
integrator's own stages; the VPL set-up stages (importance selection, usefulness diagnostic) are
counted apart. The record reads like a dict (``stats["shadow_rays"]``, ``dict(stats)`` for JSON) with
the integrator's own fields (slices, rows, clusters, cut sizes, ...) alongside.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

#: Kernel stages that set up or diagnose the VPLs rather than estimate the image.
SETUP_STAGES = frozenset({"vpl_allocation", "vpl_importance", "vpl_usefulness"})


@dataclass
class RenderStats(Mapping):
    """Per-render statistics (module docstring); ``extra`` holds the integrator's own fields."""

    integrator: str
    pixels: int = 0
    spp: int = 0
    gather_points: int = 0
    vpls: int = 0
    vpls_direct: int = 0
    vpls_indirect: int = 0
    light_paths: int = 0
    memory_estimate: float = 0.0  # bytes, from lightslice_mi.core.budget
    times: dict[str, float] = field(default_factory=dict)
    kernel: dict[str, tuple[int, float]] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def add_kernel(self, by_stage: dict[str, tuple[int, float]]) -> None:
        for stage, (elements, seconds) in by_stage.items():
            e, s = self.kernel.get(stage, (0, 0.0))
            self.kernel[stage] = (e + int(elements), s + float(seconds))

    @property
    def shadow_rays(self) -> int:
        """Shadow rays of the integrator's own stages (VPL set-up left out)."""
        return sum(e for stage, (e, _) in self.kernel.items() if stage not in SETUP_STAGES)

    @property
    def tracing_seconds(self) -> float:
        """Seconds spent in the kernel launches of the integrator's own stages."""
        return sum(s for stage, (_, s) in self.kernel.items() if stage not in SETUP_STAGES)

    @property
    def tracing_share(self) -> float:
        """Share of the render's wall time spent in its own stages' kernel launches."""
        total = self.times.get("total", 0.0)
        return self.tracing_seconds / total if total > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "integrator": self.integrator, "pixels": self.pixels, "spp": self.spp,
            "gather_points": self.gather_points, "vpls": self.vpls, "vpls_direct": self.vpls_direct,
            "vpls_indirect": self.vpls_indirect, "light_paths": self.light_paths,
            "memory_estimate_gib": self.memory_estimate / 2**30,
        }
        out.update(self.extra)
        for stage, (elements, _) in self.kernel.items():
            out[f"{stage}_rays"] = elements
        out.update(
            shadow_rays=self.shadow_rays,
            rays_per_pixel=self.shadow_rays / self.pixels if self.pixels else 0.0,
            kernel_seconds=sum(s for _, s in self.kernel.values()),
            kernel_by_stage={k: {"elements": e, "seconds": s} for k, (e, s) in self.kernel.items()},
            tracing_seconds=self.tracing_seconds, tracing_share=self.tracing_share,
            times=dict(self.times),
        )
        return out

    def __getitem__(self, key: str) -> Any:
        return self.to_dict()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.to_dict())

    def __len__(self) -> int:
        return len(self.to_dict())


@contextmanager
def timed(times: dict[str, float], stage: str, progress=None):
    """Add the wall time of the ``with`` block to ``times[stage]``; report its start and end to
    ``progress(stage, fraction)`` if given (stages without finer progress of their own)."""
    t0 = time.perf_counter()
    if progress is not None:
        progress(stage, 0.0)
    try:
        yield
    finally:
        times[stage] = times.get(stage, 0.0) + time.perf_counter() - t0
        if progress is not None:
            progress(stage, 1.0)
