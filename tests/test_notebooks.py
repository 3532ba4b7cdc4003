"""The notebooks run top to bottom at tiny sizes and show their pictures (nbclient, kernel ``python3``).

The kernel is ipykernel's own ``python3`` spec, which launches ``sys.executable``: the test's interpreter
and venv, whatever kernel specs the user has installed elsewhere. The notebooks read their sizes from
``LIGHTSLICE_NB_*`` environment variables, which the kernel inherits.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

from jupyter_client.kernelspec import KernelSpecManager  # noqa: E402
from jupyter_client.manager import KernelManager  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
CELL_TIMEOUT = 300  # seconds per cell
MAX_BYTES = 1_500_000  # saved notebooks (with outputs) stay readable on GitHub

#: Tiny parameters per notebook: each runs in ~10-20 s on 2 cores.
TINY = {
    "quickstart.ipynb": {"LIGHTSLICE_NB_RES": "48x27", "LIGHTSLICE_NB_SPP": "1",
                         "LIGHTSLICE_NB_VPLS": "2000", "LIGHTSLICE_NB_CACHE": "0"},
    "transport_matrix.ipynb": {"LIGHTSLICE_NB_RES": "16x12", "LIGHTSLICE_NB_SPP": "1",
                               "LIGHTSLICE_NB_VPLS": "1500"},
}


def execute(name: str) -> tuple[nbformat.NotebookNode, float]:
    """Run notebook ``name`` in memory (the file is not modified); fail with the cell's error."""
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    # kernel_dirs=[]: only ipykernel's native spec is found, and it launches sys.executable.
    km = KernelManager(kernel_name="python3", kernel_spec_manager=KernelSpecManager(kernel_dirs=[]))
    client = nbclient.NotebookClient(nb, km=km, kernel_name="python3", timeout=CELL_TIMEOUT,
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    t0 = time.perf_counter()
    try:
        client.execute()
    except nbclient.exceptions.CellExecutionError as exc:
        pytest.fail(f"{name}: a cell raised:\n{exc}")
    return nb, time.perf_counter() - t0


def outputs(nb: nbformat.NotebookNode) -> tuple[str, int]:
    """All stdout/stderr text of the executed notebook, and the number of PNG pictures it displayed."""
    text, images = [], 0
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            if out.output_type == "stream":
                text.append(out.text)
            elif out.output_type in ("display_data", "execute_result") and "image/png" in out.data:
                images += 1
            elif out.output_type == "error":
                text.append(f"{out.ename}: {out.evalue}")
    return "".join(text), images


@pytest.fixture
def tiny_env(monkeypatch, request):
    for key, value in TINY[request.param].items():
        monkeypatch.setenv(key, value)
    return request.param


@pytest.mark.parametrize("tiny_env", ["quickstart.ipynb"], indirect=True)
def test_quickstart_runs(tiny_env):
    nb, seconds = execute(tiny_env)
    text, images = outputs(nb)
    assert "Traceback" not in text, text
    assert "48x27, 1 spp, 2000 VPLs" in text, "the parameters did not come from LIGHTSLICE_NB_*"
    assert "LightSliceIntegrator[" in text  # the scene's integrator is LightSlice
    for key in ("avg_relative_error", "l2_error", "mean_radiance_ratio"):  # metrics.all_metrics
        assert re.search(rf"{key}: [-0-9.]+", text), f"metric {key} not printed"
    for key in ("slices / rows of R", "shadow rays", "time per stage"):  # last_stats (Table 2)
        assert key in text, f"{key!r} not printed"
    assert images >= 4, f"expected renders, reference, error heatmap and slice map; got {images} pictures"
    assert seconds < 240, f"quickstart took {seconds:.0f} s at the tiny size"


@pytest.mark.parametrize("tiny_env", ["transport_matrix.ipynb"], indirect=True)
def test_transport_matrix_runs(tiny_env):
    nb, seconds = execute(tiny_env)
    text, images = outputs(nb)
    assert "Traceback" not in text, text
    assert "crop 16x12, 1 spp, 1500 VPLs" in text, "the parameters did not come from LIGHTSLICE_NB_*"
    assert "A: m = 192 gather points x n = 1500 VPLs" in text
    assert "equal to the rows of A: True" in text
    # The stages run by hand reproduce the integrator's solve() (same seed, same calls).
    match = re.search(r"by hand vs integ\.solve\(\): max difference / max I = ([0-9.e+-]+)", text)
    assert match, "comparison with integ.solve() not printed"
    assert float(match.group(1)) < 1e-4, f"hand-run stages differ from LightSliceIntegrator.solve: {match[0]}"
    assert re.search(r"avg_relative_error: [0-9.]+", text)
    # crop, A twice, slice map + A by slice, reps + R, global clusters, 1-3 slices, reconstruction, bars
    assert images >= 10, f"expected the matrix pictures; got {images}"
    assert seconds < 240, f"transport_matrix took {seconds:.0f} s at the tiny size"


@pytest.mark.parametrize("name", sorted(TINY))
def test_saved_notebook_is_valid_and_small(name):
    path = NOTEBOOKS / name
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert path.stat().st_size < MAX_BYTES, f"{path} is {path.stat().st_size} bytes (limit {MAX_BYTES})"
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3"
    _, images = outputs(nb)
    assert images > 0, f"{path} has no pictures: save it with its outputs"
