"""What client and workers must agree on: a frame's inputs, the matrix they rebuild, the versions.

Mitsuba scenes do not pickle, so a worker receives a :class:`FrameSpec` (paths, parameters, seeds)
and rebuilds the scene, the integrator and the transport matrix A itself; :func:`matrix_hash`
checks that its gather points and VPLs are the client's.
"""

from __future__ import annotations

import hashlib
import os
import platform
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from lightslice_mi.errors import LightsliceError


def file_hash(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class FrameSpec:
    """One frame to render: everything a worker needs to rebuild it (picklable, hashable).

    ``scene`` is an absolute path that every worker must be able to read; ``scene_hash`` the sha256 of
    the client's copy ("" when the client has no copy: the workers' own is used). ``params`` are the
    scene's XML parameters (e.g. an animation's ``frame``), ``props`` the integrator's properties.
    """

    scene: str
    scene_hash: str = ""
    integrator: str = "lightslice"
    props: tuple[tuple[str, Any], ...] = ()
    params: tuple[tuple[str, Any], ...] = ()
    resolution: tuple[int, int] | None = None
    spp: int | None = None
    seed: int = 0
    sensor: int = 0
    variant: str = ""
    label: str = field(default="", compare=False)

    @staticmethod
    def create(scene: str | os.PathLike, integrator: str = "lightslice", props: dict[str, Any] | None = None,
               params: dict[str, Any] | None = None, resolution: tuple[int, int] | None = None,
               spp: int | None = None, seed: int = 0, sensor: int = 0, label: str = "",
               local: bool = True) -> FrameSpec:
        """A spec for ``scene``; with ``local`` the client must have the file (checked, hashed here)."""
        import mitsuba as mi

        path = Path(scene).expanduser().resolve()
        digest = ""
        if local:
            if not path.is_file():
                raise LightsliceError(f"scene file not found: {path}")
            digest = file_hash(path)
        if resolution is not None:
            resolution = (int(resolution[0]), int(resolution[1]))
        return FrameSpec(str(path), digest, integrator, tuple(sorted((props or {}).items())),
                         tuple(sorted((params or {}).items())), resolution,
                         None if spp is None else int(spp), int(seed), int(sensor),
                         mi.variant() or "", label)

    def with_(self, **changes: Any) -> FrameSpec:
        return replace(self, **changes)

    @property
    def scene_key(self) -> tuple:
        """What the loaded scene depends on (frames that differ only in sensor, seed or integrator
        properties other than ``max_depth`` share one load)."""
        return (self.scene, self.scene_hash, self.params, self.resolution, self.spp, self.variant,
                dict(self.props).get("max_depth", 8))

    def load(self, cached=None):
        """(scene, integrator) as the spec describes them; one-line errors for what a user can fix.
        ``cached``: a scene loaded for a spec with the same :attr:`scene_key`, used instead of a load."""
        import mitsuba as mi

        from lightslice_mi.scene import declared_parameters, load_scene, make_integrator, set_resolution

        if self.variant and mi.variant() != self.variant:
            mi.set_variant(self.variant)
        path = Path(self.scene)
        scene = cached
        if scene is None:
            if not path.is_file():
                raise LightsliceError(f"cannot read scene file {path} on {host_name()}")
            if self.scene_hash and file_hash(path) != self.scene_hash:
                raise LightsliceError(f"scene file {path} on {host_name()} differs from the client's copy "
                                      "(sha256 mismatch): give every machine the same files")
            declared = declared_parameters(path)
            for key in dict(self.params):
                if key not in declared:
                    raise LightsliceError(f"scene {path} declares no parameter {key!r} "
                                          f"(it declares: {', '.join(sorted(declared)) or 'none'})")
            params = {"max_depth": dict(self.props).get("max_depth", 8), "integrator": "path",
                      **dict(self.params)}
            scene = load_scene(path, resolution=self.resolution, spp=self.spp, params=params)
        if not 0 <= self.sensor < len(scene.sensors()):
            raise LightsliceError(
                f"scene {path} has {len(scene.sensors())} sensor(s), no sensor {self.sensor}")
        if self.resolution is not None and self.sensor != 0:
            set_resolution(scene, self.resolution, self.sensor)
        return scene, make_integrator(self.integrator, dict(self.props))

    def spp_of(self, scene) -> int:
        return int(self.spp or scene.sensors()[self.sensor].sampler().sample_count())


def matrix_hash(gp, vpls) -> str:
    """sha256 of the gather points (positions, throughput) and VPLs (kind, position, normal,
    intensity): equal on two machines exactly when they built the same A."""
    h = hashlib.sha256()
    arrays = [gp.si.p, gp.throughput]
    if vpls is not None:
        arrays += [vpls.kind, vpls.p, vpls.n, vpls.intensity]
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a)).tobytes())
    return h.hexdigest()


def host_name() -> str:
    try:
        from distributed import get_worker

        return f"worker {get_worker().address}"
    except (ImportError, ValueError):
        return platform.node() or "this machine"


def source_hash() -> str:
    """sha256 over the package's Python sources: two checkouts at different commits differ."""
    import lightslice_mi
    import lightslice_mi.integrators as integ

    h = hashlib.sha256()
    for root in (Path(lightslice_mi.__file__).parent, Path(integ.__file__).parent):
        for f in sorted(root.rglob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def versions() -> dict[str, str]:
    """What must match between client and workers."""
    import drjit as dr
    import mitsuba as mi

    import lightslice_mi

    return {"lightslice-mi": lightslice_mi.__version__, "sources": source_hash(),
            "mitsuba": mi.__version__, "drjit": dr.__version__,
            "python": platform.python_version()}
