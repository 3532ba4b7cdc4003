"""The tasks a Dask worker runs: rebuild a frame's A, run stages 4-5 on some slices, render a frame.

A worker process keeps the last frame it rebuilt (scene, integrator, gather points, VPLs: one frame
at a time bounds its memory), so the many slice tasks of a frame rebuild it once per worker. It runs
one task at a time, with all its threads in Dr.Jit's pool: Dask's task threads would otherwise
oversubscribe the cores that Dr.Jit already uses.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from lightslice_mi.distributed.spec import FrameSpec, host_name, matrix_hash
from lightslice_mi.errors import LightsliceError

_LOCK = threading.Lock()
_THREADS: int | None = None


@dataclass
class Prepared:
    """A frame rebuilt on this worker."""

    spec: FrameSpec
    scene: Any
    integrator: Any
    frame: Any  # integrators.base.FrameMatrix
    digest: str
    seconds: float


_PREPARED: Prepared | None = None
#: The last scene this worker loaded, by :attr:`FrameSpec.scene_key` (frames of one scene share it).
_SCENE: tuple[tuple, Any] | None = None


def _load(spec: FrameSpec):
    """(scene, integrator) of ``spec``, the scene loaded once for all frames that share it."""
    global _SCENE
    try:
        key = (spec.scene_key, os.stat(spec.scene).st_mtime_ns)  # an edited file is loaded again
    except OSError:
        key = None
    cached = _SCENE[1] if _SCENE is not None and key is not None and _SCENE[0] == key else None
    if cached is None:
        _SCENE = None
    scene, integrator = spec.load(cached)
    _SCENE = (key, scene)
    return scene, integrator


def _setup() -> None:
    """Per process: the package (libLLVM, plugins), quiet progress, Dr.Jit threads = the worker's."""
    global _THREADS
    import drjit as dr
    import mitsuba as mi

    import lightslice_mi
    from lightslice_mi.progress import set_quiet

    set_quiet(True)
    mi.set_log_level(mi.LogLevel.Warn)
    lightslice_mi.register()
    try:
        from distributed import get_worker

        threads = int(get_worker().state.nthreads)
    except (ImportError, ValueError):
        threads = 0
    if threads > 0 and threads != _THREADS:
        dr.set_thread_count(threads)
        _THREADS = threads


def _prepared(spec: FrameSpec) -> Prepared:
    """This frame's A on this worker (rebuilt unless it is the one kept)."""
    global _PREPARED
    import drjit as dr

    from lightslice_mi.backend.jit import release_memory

    if _PREPARED is not None and _PREPARED.spec == spec:
        return _PREPARED
    _PREPARED = None
    release_memory()
    t0 = time.perf_counter()
    scene, integrator = _load(spec)
    sensor = scene.sensors()[spec.sensor]
    with dr.suspend_grad():
        frame = integrator.build_matrix(scene, sensor, spec.seed, spec.spp_of(scene))
    _PREPARED = Prepared(spec, scene, integrator, frame, matrix_hash(frame.gp, frame.vpls),
                         time.perf_counter() - t0)
    return _PREPARED


def prepare(spec: FrameSpec) -> dict[str, Any]:
    """Rebuild the frame ahead of its slice tasks (the tasks check its hash); returns the time taken."""
    with _LOCK:
        _setup()
        p = _prepared(spec)
        return {"worker": host_name(), "seconds": p.seconds}


def run_slices(spec: FrameSpec, digest: str, task, assign: np.ndarray, norms: np.ndarray,
               number: int) -> tuple[np.ndarray, dict[str, Any]]:
    """Stages 4-5 of LightSlice for one :class:`~lightslice_mi.lightslice.pipeline.SliceTask` (its
    shared arrays ``assign`` and ``norms`` arrive separately, scattered once to every worker)."""
    import drjit as dr

    from lightslice_mi.lightslice.pipeline import task_stages

    with _LOCK:
        _setup()
        t0 = time.perf_counter()
        p = _prepared(spec)
        if p.digest != digest:
            raise LightsliceError(
                f"{host_name()} rebuilt different gather points or VPLs than the client for {spec.scene} "
                f"(hash {p.digest[:12]} against {digest[:12]}): client and workers must run the same "
                "versions on the same scene files")
        A = p.frame.A
        before = dict(A.stats.by_stage)
        task = replace(task, assign=assign, subset=replace(task.subset, column_norms=norms))
        times: dict[str, float] = {}
        with dr.suspend_grad():
            values, est = task_stages(A, task, p.integrator.settings, spec.seed, times)
        kernel = {k: (e - before.get(k, (0, 0.0))[0], s - before.get(k, (0, 0.0))[1])
                  for k, (e, s) in A.stats.by_stage.items() if (e, s) != before.get(k)}
        info = {"task": number, "worker": host_name(), "times": times, "kernel": kernel,
                "num_clusters": np.asarray(est.num_clusters), "lobe_pairs": est.lobe_pairs,
                "clustering": est.clustering, "neighbors": est.neighbors,
                "seconds": time.perf_counter() - t0, "bytes_out": int(values.nbytes)}
        return values, info


def run_frame(spec: FrameSpec) -> tuple[np.ndarray, dict[str, Any]]:
    """A whole frame rendered on this worker (frames mode): the image (H x W x C) and its stats."""
    global _PREPARED
    import drjit as dr

    from lightslice_mi.backend.jit import release_memory

    with _LOCK:
        _setup()
        _PREPARED = None  # a whole frame needs the memory more than a kept A
        release_memory()
        t0 = time.perf_counter()
        scene, integrator = _load(spec)
        spp = spec.spp_of(scene)
        if hasattr(integrator, "last_stats"):
            image = integrator.render(scene, sensor=spec.sensor, seed=spec.seed, spp=spp)
        else:
            import mitsuba as mi

            image = mi.render(scene, integrator=integrator, sensor=spec.sensor, seed=spec.seed, spp=spp)
        img = np.array(image)
        dr.sync_thread()
        stats = dict(getattr(integrator, "last_stats", {}) or {})
        stats.update(worker=host_name(), seconds=time.perf_counter() - t0, spp=spp)
        del image, integrator, scene
        release_memory()
        return img, _plain(stats)


def count_sensors(spec: FrameSpec) -> int:
    """How many sensors the worker's copy of the scene has (frames over sensors, scene not local)."""
    with _LOCK:
        _setup()
        scene, _ = _load(spec)
        return len(scene.sensors())


def versions() -> dict[str, str]:
    from lightslice_mi.distributed.spec import versions as v

    return v()


def _plain(value: Any) -> Any:
    """Stats as plain Python (what pickles across versions and serialises to JSON)."""
    if isinstance(value, dict) or hasattr(value, "items"):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)
