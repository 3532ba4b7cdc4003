"""Memory budget (lightslice_mi/core/budget.py): a render that cannot fit stops before allocating, in one
line naming what to lower; the estimate is on the safe side of what a render holds."""

from __future__ import annotations

import subprocess
import sys

import mitsuba as mi
import pytest
from conftest import ROOT, load

from lightslice_mi.core import budget
from lightslice_mi.errors import LightsliceError


def test_render_that_cannot_fit_is_refused_before_allocating(monkeypatch):
    scene = load("cbox/cbox.xml", 32, 32, 1)
    monkeypatch.setenv(budget.ENV_AVAILABLE, "0.5")
    for name in ("lightslice", "mrcs", "lightcuts", "vpl"):
        integ = mi.load_dict({"type": name, "num_vpls": 1000})
        message = rf"{name}: this render needs about [0-9.]+ GiB .* but 0.5 GiB are available: lower the"
        with pytest.raises(LightsliceError, match=message):
            integ.render(scene, seed=0, spp=1)
        assert integ.last_gather is None  # nothing was sampled


def test_estimate_grows_with_the_render_and_covers_the_matrix():
    small = sum(mi.load_dict({"type": "lightslice", "num_vpls": 1000}).memory_peak(10_000).values())
    big = mi.load_dict({"type": "lightslice", "num_vpls": 300_000}).memory_peak(3_686_400)
    assert sum(big.values()) > small
    assert big["R"] >= 300 * 300_000 * budget.CHANNEL_BYTES  # at least one luminance row of A per slice
    # the candidates are freed before the solve: the peak holds one phase's buffers, not both
    assert "VPL candidates" not in big and big["VPLs"] == 300_000 * budget.VPL_BYTES
    few = mi.load_dict({"type": "lightslice", "num_vpls": 300_000, "vpl_candidates": 64}).memory_peak(10_000)
    assert few["VPL candidates"] == 64 * 300_000 * budget.VPL_BYTES and "R" not in few


def test_cli_exit_status_and_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "lightslice_mi", "render", "-r", "1920x1080", "--spp", "4",
                           "-D", "num_vpls=1000000", "-o", str(tmp_path / "x.exr")],
                          cwd=ROOT, capture_output=True, text=True, env={**__import__("os").environ,
                                                                          budget.ENV_AVAILABLE: "4"})
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if "error" in ln]
    assert len(lines) == 1 and "GiB are available" in lines[0] and "num_vpls (1000000)" in lines[0]
    assert not (tmp_path / "x.exr").exists()


def test_bad_override_is_named(monkeypatch):
    monkeypatch.setenv(budget.ENV_AVAILABLE, "lots")
    with pytest.raises(LightsliceError, match=budget.ENV_AVAILABLE):
        budget.available_bytes()
