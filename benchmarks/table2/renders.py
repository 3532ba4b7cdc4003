"""Table 2 harness: one timed, cached render (``Render``) and the runner that makes them, with errors
against the ``vpl`` reference and the converged ``path`` image."""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
import traceback
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import mitsuba as mi
import numpy as np

import lightslice_mi  # noqa: F401  (variant, plugin registration; libLLVM: see benchmarks/__init__.py)
from benchmarks.common import read_cached, reference_version, write_cached
from benchmarks.table2.settings import Settings
from lightslice_mi.io import metrics


@dataclass
class Render:
    """One timed render and its errors (``image`` is never written to JSON)."""

    method: str
    params: dict[str, Any]
    role: str
    seconds: float | None = None
    cpu_seconds: float | None = None  # process CPU time: ~2 x seconds on an idle 2-core machine
    stats: dict[str, Any] = field(default_factory=dict)
    image: np.ndarray | None = None
    failed: str | None = None
    rel_error: float | None = None
    l2_error: float | None = None
    rel_error_path: float | None = None
    l2_error_path: float | None = None
    block_error_path: float | None = None  # avg. relative error of BLOCK x BLOCK pixel means vs path
    ratio_path: float | None = None  # mean radiance / the converged path's (1 = no energy bias)
    ciede2000: float | None = None
    cached: bool = False

    @property
    def ok(self) -> bool:
        return self.failed is None and self.seconds is not None

    def setting(self) -> str:
        if self.method == "lightslice" and "columns" not in self.params:
            return f"columns={(self.stats or {}).get('columns', '?')} (default)"
        keys = {"lightslice": ["max_slice_size", "columns"], "mrcs": ["rows", "columns"],
                "lightcuts": ["error", "max_cut"], "path": ["spp"], "vpl": []}
        keys = keys.get(self.method, sorted(self.params))
        return " ".join(f"{k}={self.params[k]}" for k in keys if k in self.params) or "-"

    def summary(self) -> dict[str, Any]:
        d = {k: v for k, v in asdict(self).items() if k not in ("image", "stats")}
        d["setting"] = self.setting()
        d["stats"] = jsonable(self.stats)
        return d


def jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):  # dicts and the render's stats record
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist()) if x.size <= 64 else f"array{list(x.shape)}"
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    return str(x)


def code_version() -> str:
    """Hash of the renderer's sources: ``--resume`` reuses a cached render only from identical code."""
    root = Path(lightslice_mi.__file__).resolve().parent
    h = hashlib.sha1()
    files = list(root.rglob("*.py"))
    if (root.parent / "integrators").is_dir():  # editable checkout: plugins live next to the package
        files += list((root.parent / "integrators").glob("*.py"))
    for path in sorted(set(p.resolve() for p in files)):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


def scene_key(rel: str) -> str:
    """File-name key of a scene: ``sponza/sunsky.xml`` -> ``sponza-sunsky``, ``staircase2/scene.xml`` ->
    ``staircase2``."""
    p = Path(rel)
    parts = [p.parent.name] if p.stem == "scene" else [p.parent.name, p.stem]
    return "-".join(x for x in parts if x)


#: Block size of :func:`block_means`: averaging BLOCK x BLOCK pixels removes most of the converged path
#: image's remaining noise and the pixel anti-aliasing difference (a few gather points per pixel
#: against hundreds of path samples), leaving the low-frequency bias of the VPL method itself.
BLOCK = 8


def block_means(img: np.ndarray, k: int = BLOCK) -> np.ndarray:
    """Mean of every k x k pixel block (the image cropped to a multiple of k)."""
    h, w = img.shape[0] // k * k, img.shape[1] // k * k
    if h == 0 or w == 0:
        return img
    return img[:h, :w].reshape(h // k, k, w // k, k, -1).mean(axis=(1, 3))


def path_errors(rec: Render, conv: np.ndarray) -> None:
    """Errors of ``rec`` against the converged path image: per pixel, per block, mean radiance."""
    rec.rel_error_path = metrics.avg_relative_error(rec.image, conv)
    rec.l2_error_path = metrics.l2_error(rec.image, conv)
    rec.block_error_path = metrics.avg_relative_error(block_means(rec.image), block_means(conv))
    rec.ratio_path = metrics.mean_radiance_ratio(rec.image, conv)


class Runner:
    """Renders, times, caches and reports (one progress line per finished render)."""

    def __init__(self, settings: Settings, out: Path, resume: bool) -> None:
        self.s = settings
        self.out = out
        self.resume = resume
        self.count = 0
        self.planned = 0
        self.t_start = time.perf_counter()
        self.code = code_version()
        self.code_ref = reference_version()  # what vpl and path renders depend on

    def _cache_path(self, key: str, method: str, props: dict, spp: int, res: tuple[int, int]) -> Path:
        code = self.code_ref if method in ("vpl", "path") else self.code
        ident = json.dumps([key, method, sorted(props.items()), spp, list(res), code], default=str)
        return self.out / "cache" / key / f"{method}_{hashlib.sha1(ident.encode()).hexdigest()[:16]}.npz"

    def render(self, scene: mi.Scene, key: str, method: str, props: dict[str, Any], role: str,
               res: tuple[int, int], spp: int = 0, ref: np.ndarray | None = None,
               conv: np.ndarray | None = None, warmup: bool = False, keep: Any = None) -> Render:
        """Render ``scene`` with integrator ``method``; errors against ``ref`` (vpl) and ``conv`` (path).

        ``keep(integ)`` is called with the integrator after a successful render (slice maps, rays).
        A failing render is recorded (``failed``), never fatal: the benchmark reports what it has.
        """
        props = dict(props)
        rec = Render(method, dict(props, **({"spp": spp} if method == "path" else {})), role)
        cache = self._cache_path(key, method, props, spp, res)
        hit = read_cached(cache) if self.resume and not warmup and keep is None else None
        if hit is not None:
            rec.image, meta = hit
            rec.seconds, rec.stats, rec.cached = meta["seconds"], meta["stats"], True
            rec.cpu_seconds = meta.get("cpu_seconds")
        else:
            try:
                integ = mi.load_dict({"type": method, **props})
                t0, c0 = time.perf_counter(), time.process_time()
                img = integ.render(scene, seed=0, spp=spp)
                rec.image = np.array(img)[..., :3].astype(np.float32)
                rec.seconds = time.perf_counter() - t0
                rec.cpu_seconds = time.process_time() - c0
                rec.stats = jsonable(getattr(integ, "last_stats", {}) or {})
                if keep is not None:
                    keep(integ)
            except Exception as exc:  # a missing plugin or a crashing baseline must not stop the run
                text = str(exc).strip()
                rec.failed = f"{type(exc).__name__}: {text.splitlines()[-1] if text else ''}"
                rec.image = None
                traceback.print_exc(limit=3, file=sys.stderr)
            if rec.ok and not warmup:
                write_cached(cache, rec.image, {"seconds": rec.seconds, "cpu_seconds": rec.cpu_seconds,
                                                "stats": rec.stats})
        if rec.ok:
            if ref is not None:
                rec.rel_error = metrics.avg_relative_error(rec.image, ref)
                rec.l2_error = metrics.l2_error(rec.image, ref)
            if conv is not None:
                path_errors(rec, conv)
        self.report(key, rec, warmup)
        return rec

    def report(self, key: str, rec: Render, warmup: bool) -> None:
        self.count += 1
        self.planned = max(self.planned, self.count)
        what = f"{rec.method} {rec.setting()}" + (" (warm-up)" if warmup else "")
        if not rec.ok:
            line = f"FAILED {rec.failed}"
        else:
            line = f"{rec.seconds:8.2f} s"
            if rec.cpu_seconds is not None:
                line += f" (cpu {rec.cpu_seconds:7.1f} s)"
            if rec.rel_error is not None:
                line += f"  err {100 * rec.rel_error:7.3f} %"
            if rec.rel_error_path is not None:
                line += f"  (vs path {100 * rec.rel_error_path:6.3f} %)"
            if rec.cached:
                line += "  [cached]"
        elapsed = time.perf_counter() - self.t_start
        print(f"[{self.count:3d}/~{self.planned}] {elapsed / 60:5.1f} min  {key:14s} {what:38s} {line}",
              flush=True)
