"""Golden images: every integrator on the shared scenes at small settings, from a fixed commit.

    python tests/golden.py            # (re)write tests/data/golden/*.exr from the current code

The redesign (issue 12) must not change what the plugins compute: ``tests/test_golden.py`` renders the
same settings and compares with these files.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
DATA = HERE / "data" / "golden"
#: (name, scene path relative to the shared scenes)
SCENES = [("cbox", "cbox/cbox.xml"), ("sponza-sunsky", "sponza/sunsky.xml"),
          ("veach-ajar", "veach-ajar/scene.xml"), ("staircase2", "staircase2/scene.xml"),
          ("sponza-envmap", "sponza/envmap.xml")]
INTEGRATORS = ["vpl", "lightslice", "mrcs", "lightcuts"]
RESOLUTION, SPP, NUM_VPLS, SEED = (64, 36), 2, 5000, 0


def render(scene, plugin: str):
    import mitsuba as mi
    import numpy as np

    integ = mi.load_dict({"type": plugin, "num_vpls": NUM_VPLS})
    return np.array(integ.render(scene, seed=SEED, spp=SPP))[..., :3]


def main() -> None:
    sys.path.insert(0, str(HERE))
    from conftest import load

    from lightslice_mi.io.exr import write_exr
    from lightslice_mi.progress import set_quiet

    set_quiet(True)
    DATA.mkdir(parents=True, exist_ok=True)
    for name, rel in SCENES:
        scene = load(rel, *RESOLUTION, SPP)
        for plugin in INTEGRATORS:
            write_exr(DATA / f"{name}_{plugin}.exr", render(scene, plugin))
            print(name, plugin, flush=True)


if __name__ == "__main__":
    main()
