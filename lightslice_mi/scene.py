"""Loading scenes and integrators with clear errors, for the CLI, tests and benchmarks.

Mitsuba reports a bad scene as a multi-line C++ exception; these helpers turn the usual mistakes
(missing file, malformed XML, unknown plugin or property) into one-line :class:`LightsliceError`s
naming the file and the value, before any rendering starts.
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import mitsuba as mi

from .errors import LightsliceError

#: The project's default scene.
DEFAULT_SCENE = Path(__file__).resolve().parent.parent / "scenes" / "default.xml"

#: Mitsuba's own integrators accepted by ``--integrator`` besides this package's.
MITSUBA_INTEGRATORS = ("path", "direct", "volpath", "aov", "depth", "ptracer")


def declared_parameters(path: str | os.PathLike) -> dict[str, str]:
    """The ``<default name=... value=...>`` parameters of a scene file (and check it is well-formed XML)."""
    path = Path(path)
    if not path.is_file():
        raise LightsliceError(f"scene file not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise LightsliceError(f"malformed scene file {path}: {exc}") from None
    if root.tag != "scene":
        raise LightsliceError(f"{path} is not a Mitsuba scene (root element <{root.tag}>, expected <scene>)")
    return {d.get("name"): d.get("value") for d in root.iter("default") if d.get("name")}


def _one_line(exc: Exception) -> str:
    text = str(exc).strip()
    # Mitsuba prefixes "[file.cpp:123] "; keep the informative last lines on one line.
    text = re.sub(r"\[[\w./-]+:\d+\]\s*", "", text)
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


def load_scene(path: str | os.PathLike | None = None, resolution: tuple[int, int] | None = None,
               spp: int | None = None, params: dict[str, Any] | None = None) -> mi.Scene:
    """Load a scene file, optionally overriding its resolution and sample count.

    Parameters the file declares (``resx``, ``resy``, ``spp``, ...) are passed as XML parameters;
    ``resolution`` is then forced on the film whatever the file hard-codes.
    """
    path = Path(path) if path is not None else DEFAULT_SCENE
    declared = declared_parameters(path)
    kwargs: dict[str, Any] = {}
    for key, value in (params or {}).items():
        if key in declared:
            kwargs[key] = str(value)
    if resolution is not None:
        for key, value in (("resx", resolution[0]), ("resy", resolution[1])):
            if key in declared:
                kwargs[key] = str(value)
    if spp is not None and "spp" in declared:
        kwargs["spp"] = str(spp)
    try:
        scene = mi.load_file(str(path), **kwargs)
    except Exception as exc:  # Mitsuba raises RuntimeError for every parse/plugin problem
        raise LightsliceError(f"cannot load scene {path}: {_one_line(exc)}") from None
    if not scene.sensors():
        raise LightsliceError(f"scene {path} has no sensor")
    if resolution is not None:
        set_resolution(scene, resolution)
    return scene


def set_resolution(scene: mi.Scene, resolution: tuple[int, int], sensor: int = 0) -> None:
    """Force the film of the scene's sensor ``sensor`` (default: the first) to ``resolution`` (full
    frame, no crop)."""
    w, h = int(resolution[0]), int(resolution[1])
    if w < 1 or h < 1:
        raise LightsliceError(f"resolution must be positive, got {w}x{h}")
    params = mi.traverse(scene.sensors()[sensor])
    size_keys = [k for k in params.keys() if k.endswith("film.size")]
    if not size_keys:
        raise LightsliceError("cannot change the film resolution of this sensor")
    prefix = size_keys[0][: -len("size")]
    params[prefix + "size"] = mi.ScalarVector2u(w, h)
    params[prefix + "crop_size"] = mi.ScalarVector2u(w, h)
    params[prefix + "crop_offset"] = mi.ScalarPoint2u(0, 0)
    params.update()


def parse_value(text: str) -> Any:
    """``--set`` value: int, float, bool or string."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def make_integrator(name: str, props: dict[str, Any] | None = None) -> mi.Integrator:
    """Instantiate an integrator by XML name with properties, with one-line errors."""
    from . import INTEGRATORS

    if name not in INTEGRATORS and name not in MITSUBA_INTEGRATORS:
        known = ", ".join(sorted(INTEGRATORS)) + ", " + ", ".join(MITSUBA_INTEGRATORS)
        raise LightsliceError(f"unknown integrator {name!r} (known: {known})")
    try:
        return mi.load_dict({"type": name, **(props or {})})
    except LightsliceError:
        raise
    except Exception as exc:
        msg = _one_line(exc)
        # Our own validation errors arrive wrapped by the plugin loader: show only their text.
        inner = re.search(r"(lightslice|mrcs|lightcuts|vpl): property .*", msg)
        raise LightsliceError(inner.group(0) if inner else f"integrator {name!r}: {msg}") from None
