"""Shared fixtures: scene locations, small renders, image metrics."""

from __future__ import annotations

import os
from pathlib import Path

import mitsuba as mi  # noqa: E402
import numpy as np
import pytest

import lightslice_mi  # noqa: F401  (selects libLLVM and the variant before mitsuba is used)

ROOT = Path(__file__).resolve().parents[1]


def _shared() -> Path:
    for cand in (os.environ.get("LIGHTSLICE_SHARED"), ROOT.parent / "shared", Path("/work/shared")):
        if cand and (Path(cand) / "scenes").is_dir():
            return Path(cand)
    return ROOT.parent / "shared"


SHARED = _shared()
SCENES = SHARED / "scenes"
CBOX = SCENES / "cbox" / "cbox.xml"
#: Loaded scenes kept for reuse by :func:`load`: one, since a virtual call's kernel takes in the
#: BSDFs of every scene alive, and more scenes kept would make every such kernel larger.
SCENES_KEPT = 1


def scene_path(rel: str) -> Path:
    path = SCENES / rel
    if not path.is_file():
        pytest.skip(f"third-party scene {path} not available")
    return path


def load(rel_or_path, w: int, h: int, spp: int, fresh: bool = False) -> mi.Scene:
    """The scene file at ``w`` x ``h`` with ``spp`` samples per pixel.

    The last :data:`SCENES_KEPT` files loaded are kept and resized in place for the next request
    (``set_resolution``, the sampler's sample count): a new load gives Dr.Jit's calls of the scene's
    BSDFs and emitters new data offsets, so every kernel that makes them would compile again, while
    a resize recompiles only the few kernels whose sizes are literals. A scene returned here is
    therefore valid until the next ``load`` of the same file; tests must leave it as they found it
    otherwise (crop windows are restored by ``crop_window``). ``fresh`` loads the file again: a
    resized camera's rays differ from a freshly loaded one's in their last bits, and so do the
    images of a seed (the golden images are of fresh loads). The scene's own integrator is never
    used by the tests, which pass theirs to ``render`` and ``render_mitsuba``."""
    from lightslice_mi.scene import load_scene, set_resolution

    path = Path(rel_or_path)
    if not path.is_absolute():
        path = scene_path(str(rel_or_path))
    key = str(path)
    scene = None if fresh else _KEPT.pop(key, None)
    if scene is None:
        _LOADS["loaded"] += 1
        scene = load_scene(path, resolution=(w, h), spp=spp, params={"integrator": "path"})
    else:
        _LOADS["resized"] += 1
        set_resolution(scene, (w, h))
        scene.sensors()[0].sampler().set_sample_count(spp)
    _KEPT[key] = scene
    while len(_KEPT) > SCENES_KEPT:
        _KEPT.pop(next(iter(_KEPT)))
    return scene


#: file -> scene, the most recently used last (:func:`load`)
_KEPT: dict[str, mi.Scene] = {}
_LOADS = {"loaded": 0, "resized": 0}


def pytest_terminal_summary(terminalreporter) -> None:
    terminalreporter.write_line(f"scene files loaded: {_LOADS['loaded']}, reused: {_LOADS['resized']}")


def render(scene: mi.Scene, props: dict, seed: int = 0, spp: int = 0):
    """Render with one of our integrators (direct call: real tracebacks); returns (image, integrator)."""
    integ = mi.load_dict(props)
    img = np.array(integ.render(scene, seed=seed, spp=spp))[..., :3]
    return img, integ


def render_mitsuba(scene: mi.Scene, name: str, spp: int, max_depth: int | None = None, seed: int = 0):
    props = {"type": name}
    if max_depth is not None:
        props["max_depth"] = max_depth
    return np.array(mi.render(scene, integrator=mi.load_dict(props), spp=spp, seed=seed))[..., :3]


@pytest.fixture(scope="session")
def cbox_path() -> Path:
    if not CBOX.is_file():
        pytest.skip("Cornell box scene not available")
    return CBOX
