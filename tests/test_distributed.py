"""Dask distributed: one frame by slices and many frames on a local cluster of 2 worker processes
equal the single-process renders; a killed worker changes nothing; bad input fails in one line."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest
from conftest import CBOX, ROOT, scene_path

import lightslice_mi
from lightslice_mi.errors import LightsliceError
from lightslice_mi.scene import load_scene

distributed = pytest.importorskip("distributed")
from lightslice_mi import distributed as ls_dist  # noqa: E402
from lightslice_mi.distributed import client as ls_client  # noqa: E402

TWO_SENSORS = ROOT / "tests" / "data" / "scenes" / "two_sensors.xml"
#: Images equal to the single-process render: float32 sums in another order are ulps apart.
TOL = 1e-6


@pytest.fixture(scope="module")
def client():
    with ls_dist.session(workers=2) as c:
        yield c


def local_render(path: Path, res, spp: int, props: dict, sensor: int = 0, params=None) -> np.ndarray:
    params = {"max_depth": props.get("max_depth", 8), "integrator": "path", **(params or {})}
    scene = load_scene(path, resolution=res, spp=spp, params=params)
    if res is not None and sensor:
        from lightslice_mi.scene import set_resolution

        set_resolution(scene, res, sensor)
    integ = mi.load_dict({"type": "lightslice", **props})
    return np.array(integ.render(scene, sensor=sensor, seed=0, spp=spp))


def assert_same(img: np.ndarray, ref: np.ndarray) -> None:
    assert img.shape == ref.shape
    assert np.all(np.isfinite(img)) and ref.max() > 0
    assert np.abs(img - ref).max() <= TOL * ref.max()
    assert abs(img.mean() / ref.mean() - 1) <= TOL


@pytest.mark.parametrize("rel, res, vpls", [(None, (64, 64), 20_000),
                                            ("staircase2/scene.xml", (64, 36), 10_000)])
def test_slices_on_workers_equal_single_process(client, rel, res, vpls):
    path = CBOX if rel is None else scene_path(rel)
    props = {"num_vpls": vpls}
    fr = ls_dist.render(str(path), client, spp=2, seed=0, resolution=res, props=props)
    d = fr.stats["distributed"]
    assert d["tasks"] >= 2 and len(d["by_worker"]) == 2  # both workers took part
    assert d["bytes_to_workers"] > 0 and d["bytes_from_workers"] > 0
    assert_same(fr.image, local_render(path, res, 2, props))


def test_frames_over_sensors_and_parameters(client):
    props = {"num_vpls": 2_000, "max_depth": 4}
    spec = ls_dist.FrameSpec.create(TWO_SENSORS, "lightslice", props, spp=2)
    sensors = ls_dist.sensor_frames(spec, client)
    assert [s.sensor for s in sensors] == [0, 1]
    specs = sensors[1:] + ls_dist.parameter_frames(spec, "light_x", [0.5])
    frames = {(f.spec.sensor, f.spec.params): f.image for f in ls_dist.render_frames(specs, client)}
    assert len(frames) == 2
    first = local_render(TWO_SENSORS, None, 2, props)
    assert_same(frames[(1, ())], local_render(TWO_SENSORS, None, 2, props, sensor=1))
    moved = local_render(TWO_SENSORS, None, 2, props, params={"light_x": 0.5})
    assert_same(frames[(0, (("light_x", 0.5),))], moved)
    for other in (first, frames[(1, ())]):  # the sensor and the parameter reached the scene
        assert np.abs(moved - other).max() > 0.01 * moved.max()


def test_killed_worker_gives_the_same_image(client):
    props = {"num_vpls": 20_000}
    res = (64, 64)
    out: dict = {}

    def run():
        try:
            out["frame"] = ls_dist.render(str(CBOX), client, spp=2, seed=0, resolution=res, props=props,
                                          tasks_per_thread=8)
        except BaseException as exc:  # reported by the assertion below
            out["error"] = exc

    pids = client.run(os.getpid)
    thread = threading.Thread(target=run)
    thread.start()
    victim = None
    deadline = time.monotonic() + 300
    while victim is None and thread.is_alive() and time.monotonic() < deadline:
        for addr, keys in client.processing().items():
            if any(str(k).startswith("run_slices") for k in keys):
                victim = addr
                break
        time.sleep(0.05)
    assert victim is not None, "no slice task ran"
    os.kill(pids[victim], signal.SIGKILL)
    thread.join(600)
    assert "error" not in out, out.get("error")
    fr = out["frame"]
    d = fr.stats["distributed"]
    assert d["tasks"] == sum(w["tasks"] for w in d["by_worker"].values())  # every task's result, once
    assert_same(fr.image, local_render(CBOX, res, 2, props))
    client.wait_for_workers(2, timeout=120)  # the nanny restarts the killed worker


# -- bad input: one clear line each -------------------------------------------------------------
def test_unreachable_scheduler(monkeypatch):
    monkeypatch.setattr(ls_client, "CONNECT_TIMEOUT", 2.0)
    with pytest.raises(LightsliceError, match=r"cannot reach the Dask scheduler at tcp://127\.0\.0\.1:9"):
        with ls_dist.session("tcp://127.0.0.1:9"):
            pass


def test_scene_a_worker_cannot_read(client, tmp_path):
    missing = tmp_path / "elsewhere" / "scene.xml"
    spec = ls_dist.FrameSpec.create(missing, local=False)
    with pytest.raises(LightsliceError, match=r"cannot read scene file .*scene\.xml on worker tcp://"):
        next(ls_dist.render_frames([spec], client))
    with pytest.raises(LightsliceError, match="cannot read scene file"):
        ls_dist.sensor_frames(spec, client)


def test_scene_file_that_differs_on_a_worker(client):
    spec = ls_dist.FrameSpec.create(TWO_SENSORS).with_(scene_hash="0" * 64)
    with pytest.raises(LightsliceError, match="differs from the client's copy"):
        next(ls_dist.render_frames([spec], client))


def test_version_mismatch(client):
    client.run(lambda: setattr(lightslice_mi, "__version__", "0.0.0-other"))
    try:
        with pytest.raises(LightsliceError, match=r"worker tcp://\S+ runs lightslice-mi 0\.0\.0-other"):
            ls_dist.check_workers(client)
    finally:
        version = lightslice_mi.__version__
        client.run(lambda: setattr(lightslice_mi, "__version__", version))
    ls_dist.check_workers(client)


def test_worker_that_rebuilds_another_matrix(client):
    from lightslice_mi.distributed import worker

    def patch():
        worker._PREPARED = None
        worker._real_hash = getattr(worker, "_real_hash", worker.matrix_hash)
        worker.matrix_hash = lambda gp, vpls: "f" * 64

    def unpatch():
        worker.matrix_hash = worker._real_hash
        worker._PREPARED = None

    client.run(patch)
    try:
        with pytest.raises(LightsliceError, match="rebuilt different gather points or VPLs"):
            ls_dist.render(str(CBOX), client, spp=1, resolution=(32, 32), props={"num_vpls": 2000})
    finally:
        client.run(unpatch)


def test_cli_failures_write_nothing(tmp_path, monkeypatch, capsys):
    from lightslice_mi.cli import main

    monkeypatch.setattr(ls_client, "CONNECT_TIMEOUT", 2.0)
    out = tmp_path / "out.exr"
    base = ["render", str(TWO_SENSORS), "-D", "num_vpls=2000", "-o", str(out), "-q"]
    assert main(base + ["--cluster", "tcp://127.0.0.1:9"]) == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err
    assert main(base + ["--frames", "no_such_parameter=1,2"]) == 2
    assert "declares no parameter 'no_such_parameter'" in capsys.readouterr().err
    assert main(base + ["--workers", "2", "--reference-pixels", "100"]) == 2
    assert "single-process option" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_cli_frames_locally(tmp_path):
    from lightslice_mi.cli import main

    out = tmp_path / "f.exr"
    assert main(["render", str(TWO_SENSORS), "-D", "num_vpls=1000", "-r", "24x16", "-o", str(out), "-q",
                 "--frames", "sensors"]) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["f_sensor0.exr", "f_sensor0.json", "f_sensor0.png", "f_sensor1.exr", "f_sensor1.json",
                     "f_sensor1.png"]
