"""Shared fixtures: scene locations, small renders, image metrics."""

from __future__ import annotations

import functools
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


def load(rel_or_path, w: int, h: int, spp: int, max_depth: int = 8) -> mi.Scene:
    """The scene at this size, reused while tests ask for it: a new load gives Dr.Jit's calls of
    the scene's BSDFs and emitters new data offsets, so every kernel that makes them would compile
    again. Tests must leave the scene as they found it (crop windows are restored by
    ``crop_window``)."""
    path = Path(rel_or_path)
    if not path.is_absolute():
        path = scene_path(str(rel_or_path))
    return _load(str(path), w, h, spp, max_depth)


@functools.lru_cache(maxsize=SCENES_KEPT)
def _load(path: str, w: int, h: int, spp: int, max_depth: int) -> mi.Scene:
    from lightslice_mi.scene import load_scene

    return load_scene(Path(path), resolution=(w, h), spp=spp,
                      params={"integrator": "path", "max_depth": max_depth})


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
