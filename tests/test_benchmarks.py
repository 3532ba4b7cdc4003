"""Smoke test of the benchmark command: ``python -m benchmarks.run --quick`` writes every output.

One scene (chosen by its paper name, Sanmiguel): the harness is the same for every scene, and each
further scene compiles its own kernels (about a minute with an empty kernel cache)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import SCENES

ROOT = Path(__file__).resolve().parents[1]
QUICK_SCENES = ["sponza/sunsky.xml"]  # --scenes Sanmiguel


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    for rel in QUICK_SCENES:
        if not (SCENES / rel).is_file():
            pytest.skip(f"third-party scene {SCENES / rel} not available")
    out = tmp_path_factory.mktemp("bench")
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-m", "benchmarks.run", "--quick", "--scenes", "Sanmiguel",
                           "--out", str(out)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=900)
    return out, proc


def test_quick_run_succeeds(quick_run) -> None:
    out, proc = quick_run
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # One progress line per render, with an overall counter.
    assert "[  1/~" in proc.stdout


def test_table2_outputs(quick_run) -> None:
    out, _ = quick_run
    md = out / "table2.md"
    assert md.is_file() and md.stat().st_size > 0
    text = md.read_text()
    assert text.startswith("Command: `python -m benchmarks.run --quick")
    assert "Machine:" in text and "Settings (quick): 48x27 pixels, 1 spp" in text
    data = json.loads((out / "table2.json").read_text())
    assert data["settings"]["mode"] == "quick"
    assert set(data["speedup"]) == set(QUICK_SCENES)
    for rel in QUICK_SCENES:
        for baseline in ("mrcs", "lightcuts"):
            entry = data["speedup"][rel][baseline]
            assert "speedup" in entry and "lower_bound" in entry
        assert data["speedup"][rel]["mrcs"]["speedup"] is not None
        rows = {row["method"]: row for row in data["scenes"][rel]["rows"]}
        ls = rows["LightSlice"]
        assert ls["seconds"] > 0 and ls["rel_error"] is not None and ls["slices"] >= 1
        assert ls["t_slice_sampling"] is not None and ls["t_refinement"] is not None
        assert rows["vpl reference"]["rel_error"] == 0.0
        assert rows["path converged"]["spp"] == 64
        assert "share_of_time" in data["scenes"][rel]["ray_share"]


def test_figures_exist(quick_run) -> None:
    out, _ = quick_run
    names = ["fig1.png", "scaling.png", "scaling.md", "scaling.json"]
    for key in ("sponza-sunsky",):  # benchmarks.run.scene_key of QUICK_SCENES
        names += [f"fig3_{key}.png", f"fig4_{key}.png", f"fig5_{key}.png"]
    for name in names:
        path = out / name
        assert path.is_file() and path.stat().st_size > 0, name
    scaling = json.loads((out / "scaling.json").read_text())
    assert len(scaling["vpls"]) == 2 and len(scaling["pixels"]) == 2
