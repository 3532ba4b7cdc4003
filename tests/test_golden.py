"""What the plugins compute does not change under refactoring: renders against committed EXRs.

The EXRs in ``tests/data/golden/<isa>`` come from ``python tests/golden.py`` at the commit that added
them, on a CPU of that instruction set (see :mod:`golden`); a change that legitimately alters an image
must regenerate every set it can and say why.
"""

from __future__ import annotations

import golden
import numpy as np
import pytest
from conftest import load

from lightslice_mi.io.exr import read_exr

#: Run-to-run differences (float sums in a different order on several threads) are ~2e-7 of the peak.
TOLERANCE = 1e-6


@pytest.fixture(scope="module", params=golden.SCENES, ids=[s[0] for s in golden.SCENES])
def golden_scene(request):
    name, rel = request.param
    return name, load(rel, *golden.RESOLUTION, golden.SPP, fresh=True)


@pytest.mark.parametrize("plugin", golden.INTEGRATORS)
def test_render_matches_golden(golden_scene, plugin):
    name, scene = golden_scene
    path = golden.DATA / f"{name}_{plugin}.exr"
    if not path.exists():
        pytest.skip(f"no golden images for this CPU's instruction set ({golden.isa()}): "
                    "write them with python tests/golden.py")
    ref = read_exr(path)[..., :3]
    img = golden.render(scene, plugin)
    assert img.shape == ref.shape
    diff = float(np.abs(img - ref).max()) / max(float(np.abs(ref).max()), 1e-12)
    assert diff <= TOLERANCE, f"{name}/{plugin}: max |img - golden| = {diff:.2e} of the peak"
