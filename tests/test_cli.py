"""CLI and bad-input handling (issue 2): one clear line, non-zero exit, no traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import CBOX, ROOT, SCENES, load, render

from lightslice_mi import LightsliceError
from lightslice_mi.io.exr import read_exr


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lightslice_mi", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=600, env={**os.environ, "PYTHONWARNINGS": "ignore"})


def assert_clean_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr
    assert "LLVM ERROR" not in proc.stderr
    for needle in needles:
        assert needle in proc.stderr, proc.stderr


def test_render_writes_exr_png_json(tmp_path):
    out = tmp_path / "cb.exr"
    proc = run_cli("render", str(SCENES / "cbox" / "cbox-rgb.xml"), "--integrator", "vpl", "--spp", "2",
                   "--resolution", "40x30", "--set", "num_vpls=300", "--set", "max_depth=3", "-o", str(out),
                   "--quiet")
    assert proc.returncode == 0, proc.stderr
    img = read_exr(out)
    assert img.shape == (30, 40, 3)  # cbox-rgb.xml hard-codes 256x256: --resolution wins
    assert img.mean() > 0.01 and np.isfinite(img).all()
    assert (tmp_path / "cb.png").is_file()
    stats = json.loads((tmp_path / "cb.json").read_text())
    assert stats["vpls"] == 300 and stats["resolution"] == [40, 30]
    assert stats["rays_per_pixel"] == pytest.approx(2 * 300)
    assert "gather" in stats["times"] and "vpls" in stats["times"]


def test_render_with_mitsuba_integrator(tmp_path):
    out = tmp_path / "p.exr"
    proc = run_cli("render", str(CBOX), "--integrator", "path", "--spp", "4", "-r", "16x16", "-o", str(out),
                   "-q")
    assert proc.returncode == 0, proc.stderr
    assert read_exr(out).mean() > 0.01


def test_compare_command(tmp_path):
    a = tmp_path / "a.exr"
    proc = run_cli("render", str(CBOX), "-i", "vpl", "--spp", "1", "-r", "16x16", "--set", "num_vpls=200",
                   "--set", "max_depth=2", "-o", str(a), "-q")
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("compare", str(a), str(a))
    assert proc.returncode == 0, proc.stderr
    assert "avg_relative_error" in proc.stdout


@pytest.mark.parametrize("args, needles", [
    (("render", "/nonexistent/scene.xml", "-i", "vpl"), ("scene file not found", "/nonexistent/scene.xml")),
    (("render", str(CBOX), "-i", "nosuch"), ("unknown integrator", "nosuch")),
    (("render", str(CBOX), "-i", "vpl", "--set", "num_vpls=0"), ("num_vpls", "0", "out of range")),
    (("render", str(CBOX), "-i", "vpl", "--set", "clamp=-1"), ("clamp", "-1", "out of range")),
    (("render", str(CBOX), "-i", "vpl", "--set", "bogus=3"), ("bogus",)),
    (("render", str(CBOX), "-r", "0x10"), ("resolution",)),
])
def test_bad_input_one_line_error(args, needles):
    assert_clean_error(run_cli(*args), *needles)


def test_malformed_xml(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene version='3.0.0'><shape type='sphere'></scene>")
    assert_clean_error(run_cli("render", str(bad), "-i", "vpl"), "malformed scene file", "bad.xml")


def test_unsupported_variant():
    code = ("import mitsuba as mi; mi.set_variant('scalar_rgb')\n"
            "import lightslice_mi\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "unsupported Mitsuba variant 'scalar_rgb'" in proc.stderr


def test_bad_property_from_python():
    import mitsuba as mi

    with pytest.raises(Exception, match="num_vpls"):
        mi.load_dict({"type": "vpl", "num_vpls": -5})
    from lightslice_mi.scene import make_integrator

    with pytest.raises(LightsliceError, match="max_depth"):
        make_integrator("vpl", {"max_depth": 0})


def test_xml_integrator_element_loads(tmp_path):
    import mitsuba as mi

    xml = (CBOX.read_text()
           .replace('<integrator type="$integrator">',
                    '<integrator type="vpl"><integer name="num_vpls" value="500"/>'))
    mi.file_resolver().prepend(str(CBOX.parent))
    scene = mi.load_string(xml, resx="16", resy="16", spp="2", max_depth="3")
    assert type(scene.integrator()).__name__ == "VPLIntegrator"
    img = np.array(mi.render(scene))
    assert img.shape[:2] == (16, 16) and img.mean() > 0.01


def test_scene_without_emitters_is_black(tmp_path):
    xml = tmp_path / "dark.xml"
    xml.write_text("""<scene version="3.0.0">
      <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="8"/>
      <integer name="height" value="8"/></film></sensor>
      <shape type="sphere"/></scene>""")
    scene = load(xml, 8, 8, 1)
    img, _ = render(scene, {"type": "vpl", "num_vpls": 100})
    assert np.all(img == 0)


def test_no_emitters_cli_warns(tmp_path):
    xml = tmp_path / "dark.xml"
    xml.write_text("""<scene version="3.0.0">
      <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="8"/>
      <integer name="height" value="8"/></film></sensor>
      <shape type="sphere"/></scene>""")
    proc = run_cli("render", str(xml), "-i", "vpl", "-o", str(tmp_path / "d.exr"))
    assert proc.returncode == 0, proc.stderr
    assert "no emitters" in proc.stdout + proc.stderr
    assert np.all(read_exr(tmp_path / "d.exr") == 0)


def test_default_scene_exists():
    assert (ROOT / "scenes" / "default.xml").is_file()
