"""The client side: connect to Dask, split a frame's slices into tasks, or frames into tasks.

One frame (:func:`render`): the client runs the global stages (gather points, VPLs, slicing, slice
sampling R, lobe lists, initial clustering); the slices, in groups of consecutive kd-tree leaves
sized by gather points, go to the workers with the rows of R their local matrices use; every worker
rebuilds the same A from the :class:`~lightslice_mi.distributed.spec.FrameSpec` (checked by hash)
and returns its gather points' estimates, which the client splats. Many frames
(:func:`render_frames`): one task per frame, images as they finish.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from lightslice_mi.distributed import worker
from lightslice_mi.distributed.spec import FrameSpec, matrix_hash, versions
from lightslice_mi.errors import LightsliceError

#: Slice tasks per worker thread: enough that a slow or lost worker's share is rebalanced, few enough
#: that the rows of R a task's neighbours add (shared with the next task) stay a small part.
TASKS_PER_THREAD = 3
#: Seconds to wait for a scheduler, and for its first worker.
CONNECT_TIMEOUT = 10.0


def _distributed():
    try:
        import distributed
    except ImportError:
        raise LightsliceError("distributed rendering needs Dask: pip install 'lightslice-mi[distributed]'") \
            from None
    return distributed


@contextmanager
def session(address: str | None = None, workers: int | None = None, threads_per_worker: int = 1):
    """A checked Dask client: on the scheduler at ``address``, or on a local cluster of ``workers``
    processes with ``threads_per_worker`` threads each. Closed (with the local cluster) on exit."""
    dist = _distributed()
    cluster = None
    if (address is None) == (workers is None):
        raise LightsliceError("give either a scheduler address (--cluster) or a worker count (--workers)")
    try:
        if address is not None:
            client = dist.Client(address, timeout=CONNECT_TIMEOUT)
        else:
            if int(workers) < 1:
                raise LightsliceError(f"--workers must be >= 1, got {workers}")
            cluster = dist.LocalCluster(n_workers=int(workers), threads_per_worker=int(threads_per_worker),
                                        processes=True, dashboard_address=":0",
                                        silence_logs=logging.ERROR)
            client = dist.Client(cluster)
    except LightsliceError:
        raise
    except (OSError, TimeoutError) as exc:
        raise LightsliceError(f"cannot reach the Dask scheduler at {address}: {_one_line(exc)}") from None
    try:
        check_workers(client)
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def check_workers(client) -> dict[str, dict[str, str]]:
    """Wait for a worker; refuse workers whose package, sources, Mitsuba, Dr.Jit or Python differ."""
    try:
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError):
        raise LightsliceError(f"no Dask worker joined the scheduler {client.scheduler.address} within "
                              f"{CONNECT_TIMEOUT:.0f} s") from None
    try:
        client.get_versions(check=True)
    except ValueError as exc:
        raise LightsliceError(f"Dask versions differ between client and workers: {_one_line(exc)}") from None
    mine = versions()
    theirs = client.run(worker.versions)
    for addr, v in theirs.items():
        for key, value in mine.items():
            if v.get(key) != value:
                raise LightsliceError(f"worker {addr} runs {key} {v.get(key)}, the client {value}: install "
                                      "the same lightslice-mi, Mitsuba and Dr.Jit on every machine")
    return theirs


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _result(future, what: str):
    """A task's result; its failure as one line (a LightsliceError from the worker as it is)."""
    try:
        return future.result()
    except LightsliceError:
        raise
    except Exception as exc:
        raise LightsliceError(f"{what} failed: {type(exc).__name__}: {_one_line(exc)}") from None


#: Times a cancelled slice task is sent again, per task on average, before the render fails.
MAX_RESUBMITS = 2


@dataclass
class Traffic:
    """What a distributed render moved and where its time went (per task, summed over tasks)."""

    workers: int = 0
    tasks: int = 0
    bytes_to_workers: int = 0
    bytes_from_workers: int = 0
    scatter_seconds: float = 0.0
    wall_seconds: float = 0.0
    task_seconds: float = 0.0
    prepare_seconds: list = field(default_factory=list)
    stage_seconds: dict = field(default_factory=dict)
    by_worker: dict = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        return asdict(self)


class SliceRunner:
    """Stages 4-5 of one frame on the workers (installed as the integrator's ``slice_runner``)."""

    def __init__(self, client, spec: FrameSpec, tasks_per_thread: int = TASKS_PER_THREAD) -> None:
        self.client, self.spec = client, spec
        self.tasks_per_thread = int(tasks_per_thread)
        self.traffic = Traffic()
        self._prepare: list = []

    def start(self) -> None:
        """Every worker rebuilds the frame while the client runs the global stages."""
        info = self.client.scheduler_info()["workers"]
        self.traffic.workers = len(info)
        self._prepare = [self.client.submit(worker.prepare, self.spec, workers=[addr],
                                            allow_other_workers=True, pure=False)
                         for addr in info]

    def __call__(self, A, g, settings, seed: int, times: dict[str, float]):
        import drjit as dr
        import mitsuba as mi

        from lightslice_mi.lightslice.pipeline import SliceEstimate, make_tasks

        tr = self.traffic
        t0 = time.perf_counter()
        digest = matrix_hash(A.gp, A.vpls)
        threads = sum(w["nthreads"] for w in self.client.scheduler_info()["workers"].values())
        tasks = make_tasks(g, settings, max(1, threads * self.tasks_per_thread))
        shared = [tasks[0].assign, tasks[0].subset.column_norms]
        t1 = time.perf_counter()
        assign_f, norms_f = self.client.scatter(shared, broadcast=True, hash=False)
        tr.scatter_seconds = time.perf_counter() - t1
        tr.bytes_to_workers += sum(a.nbytes for a in shared) * max(1, tr.workers)
        empty = np.zeros(0, np.float32)
        futures, gps, lights = [], [], []
        with warnings.catch_warnings():
            # a task's rows of R travel inside it, so that a lost worker's task can run again elsewhere
            warnings.filterwarnings("ignore", message=".*[Ll]arge.*")
            for k, task in enumerate(tasks):
                light = replace(task, assign=empty.astype(np.uint32),
                                subset=replace(task.subset, column_norms=empty))
                tr.bytes_to_workers += light.nbytes
                futures.append(self.client.submit(worker.run_slices, self.spec, digest, light, assign_f,
                                                  norms_f, k, pure=False))
                gps.append(task.gather_points)
                lights.append(light)
        tr.tasks = len(tasks)
        del tasks
        dist = _distributed()
        try:
            for f in self._prepare:
                # every slice task checks its worker's matrix hash against ``digest``
                tr.prepare_seconds.append(_result(f, "rebuilding the frame on a worker")["seconds"])
            estimate = dr.zeros(mi.Spectrum, A.gp.m)
            infos: list[dict] = [None] * len(futures)
            task_of = {f.key: k for k, f in enumerate(futures)}
            done, resubmitted = 0, 0
            pending = dist.as_completed(futures)
            for fut in pending:
                if fut.status == "cancelled" and resubmitted < MAX_RESUBMITS * len(futures):
                    # the scheduler dropped the task with a lost worker (e.g. its copy of the shared
                    # arrays): send the shared arrays again and the task under a new key
                    k = task_of[fut.key]
                    assign_f, norms_f = self.client.scatter(shared, broadcast=True, hash=False)
                    futures[k] = self.client.submit(worker.run_slices, self.spec, digest, lights[k],
                                                    assign_f, norms_f, k, pure=False)
                    task_of[futures[k].key] = k
                    pending.add(futures[k])
                    resubmitted += 1
                    continue
                values, info = _result(fut, "a slice task")
                k = info["task"]
                dr.scatter(estimate, mi.Spectrum(values), mi.UInt32(gps[k]))
                infos[k] = info
                tr.bytes_from_workers += info["bytes_out"]
                done += 1
                if A.progress is not None:
                    A.progress("slices on workers", done / len(futures))
        except BaseException:
            self.client.cancel(futures + self._prepare)
            raise
        dr.eval(estimate)
        for info in infos:
            tr.task_seconds += info["seconds"]
            w = tr.by_worker.setdefault(info["worker"], {"tasks": 0, "seconds": 0.0})
            w["tasks"] += 1
            w["seconds"] += info["seconds"]
            for stage, secs in info["times"].items():
                tr.stage_seconds[stage] = tr.stage_seconds.get(stage, 0.0) + secs
            for stage, (e, s) in info["kernel"].items():
                A.stats.add(stage, e, s)
        tr.wall_seconds = time.perf_counter() - t0
        times["slices on workers"] = tr.wall_seconds
        clustering: dict[str, float] = {}
        for info in infos:
            for key, v in info["clustering"].items():
                if isinstance(v, (int, float)):
                    clustering[key] = clustering.get(key, 0) + v
        return SliceEstimate(estimate, np.concatenate([i["num_clusters"] for i in infos]),
                             infos[0]["neighbors"], sum(i["lobe_pairs"] for i in infos), clustering)


@dataclass
class Rendered:
    """One finished frame: its spec, the image (H x W x C, numpy), the render's statistics."""

    spec: FrameSpec
    image: np.ndarray
    stats: dict[str, Any]


def render(scene: str, client, integrator: str = "lightslice", spp: int | None = None, seed: int = 0,
           resolution: tuple[int, int] | None = None, props: dict[str, Any] | None = None,
           params: dict[str, Any] | None = None, sensor: int = 0,
           tasks_per_thread: int = TASKS_PER_THREAD) -> Rendered:
    """Render one frame of ``scene`` with the workers of ``client``.

    ``lightslice``: the slices are split among the workers (see the module docstring); the image is
    the single-process render's. Other integrators render the whole frame on one worker.
    """
    import drjit as dr

    spec = FrameSpec.create(scene, integrator, props, params, resolution, spp, seed, sensor)
    if integrator != "lightslice":
        return next(iter(render_frames([spec], client)))
    scene_obj, integ = spec.load()
    runner = SliceRunner(client, spec, tasks_per_thread)
    runner.start()
    integ.slice_runner = runner
    with dr.suspend_grad():
        image = np.array(integ.render(scene_obj, sensor=spec.sensor, seed=spec.seed,
                                      spp=spec.spp_of(scene_obj)))
    stats = dict(integ.last_stats)
    stats["distributed"] = runner.traffic.summary()
    return Rendered(spec, image, stats)


def render_frames(specs: Iterable[FrameSpec], client=None) -> Iterator[Rendered]:
    """One task per frame; yields the frames as they finish (in order of completion). Without a
    client the frames render here, one after the other."""
    specs = list(specs)
    if client is None:
        for spec in specs:
            image, stats = worker.run_frame(spec)
            yield Rendered(spec, image, stats)
        return
    dist = _distributed()
    futures = {client.submit(worker.run_frame, s, pure=False): s for s in specs}
    try:
        for fut in dist.as_completed(list(futures)):
            image, stats = _result(fut, f"frame {futures[fut].label or futures[fut].scene}")
            yield Rendered(futures[fut], image, stats)
    finally:
        client.cancel(list(futures))


def sensor_frames(spec: FrameSpec, client=None) -> list[FrameSpec]:
    """One frame per sensor of the scene (counted by a worker when the client has no copy)."""
    if spec.scene_hash:
        scene, _ = spec.load()
        count = len(scene.sensors())
    elif client is not None:
        count = _result(client.submit(worker.count_sensors, spec, pure=False), f"reading {spec.scene}")
    else:
        raise LightsliceError(f"scene file not found: {spec.scene}")
    return [spec.with_(sensor=k, label=f"sensor{k}") for k in range(count)]


def parameter_frames(spec: FrameSpec, key: str, values: Iterable[Any]) -> list[FrameSpec]:
    """One frame per value of the scene parameter ``key`` (e.g. an animation's ``$frame``)."""
    frames = []
    for v in values:
        params = dict(spec.params)
        params[key] = v
        frames.append(spec.with_(params=tuple(sorted(params.items())), label=f"{key}{v}"))
    return frames
