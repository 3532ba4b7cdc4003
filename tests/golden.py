"""Golden images: every integrator on the shared scenes at small settings, from a fixed commit.

    python tests/golden.py            # (re)write tests/data/golden/<isa>/*.exr from the current code
    python tests/golden.py lightslice # only one integrator's images

A refactoring must not change what the plugins compute: ``tests/test_golden.py`` renders the same
settings and compares with these files. Images are bit-reproducible per seed only on one CPU
instruction set: Embree and Dr.Jit's LLVM backend compile for the host (AVX2 or AVX-512), their ray
hits differ in the last bits, and a particle path that grazes an edge then takes another branch. So
there is one set per instruction set (:func:`isa`), each written on a machine of that kind.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
GOLDEN = HERE / "data" / "golden"
#: (name, scene path relative to the shared scenes)
SCENES = [("cbox", "cbox/cbox.xml"), ("sponza-sunsky", "sponza/sunsky.xml"),
          ("veach-ajar", "veach-ajar/scene.xml"), ("staircase2", "staircase2/scene.xml"),
          ("sponza-envmap", "sponza/envmap.xml")]
INTEGRATORS = ["vpl", "lightslice", "mrcs", "lightcuts"]
RESOLUTION, SPP, NUM_VPLS, SEED = (64, 36), 2, 5000, 0


def isa() -> str:
    """The widest x86 vector instruction set of this CPU that Embree and LLVM target."""
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    return "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else "generic"


DATA = GOLDEN / isa()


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

    plugins = sys.argv[1:] or INTEGRATORS
    unknown = sorted(set(plugins) - set(INTEGRATORS))
    if unknown:
        raise SystemExit(f"golden.py: unknown integrator(s) {unknown}; known: {INTEGRATORS}")
    set_quiet(True)
    DATA.mkdir(parents=True, exist_ok=True)
    for name, rel in SCENES:
        scene = load(rel, *RESOLUTION, SPP, fresh=True)
        for plugin in plugins:
            write_exr(DATA / f"{name}_{plugin}.exr", render(scene, plugin))
            print(name, plugin, flush=True)


if __name__ == "__main__":
    main()
