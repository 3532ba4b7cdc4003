"""Ground truth on crops: Mitsuba's ``path`` rendered to convergence on a few film windows.

The exact VPL sums (:mod:`lightslice_mi.core.reference`) say how far an approximation is from the
VPL estimator; a converged path-traced crop says how far any image is from the real one, the VPL
method's own bias (clamping, paths VPLs cannot carry) included. A crop is rendered through the film's
crop window, so its pixels are the full frame's pixels (same camera, same filter), with gather points
of their own: its noise is stated from two independent halves of its samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import mitsuba as mi
import numpy as np

from lightslice_mi.core.gather import crop_window
from lightslice_mi.errors import LightsliceError
from lightslice_mi.io import metrics


@dataclass(frozen=True)
class Crop:
    """A film window: origin (x, y) and size (w, h) in pixels of the full frame."""

    x: int
    y: int
    w: int
    h: int

    def of(self, image: np.ndarray) -> np.ndarray:
        """The crop's pixels of a full-frame image."""
        return np.asarray(image)[self.y:self.y + self.h, self.x:self.x + self.w]


def default_crops(width: int, height: int, size: int = 64, count: int = 4) -> list[Crop]:
    """``count`` square crops of ``size`` pixels, centred on the cells of a 2 x 2 (or 1 x count) grid."""
    s = min(size, width, height)
    cols = 2 if count == 4 else count
    rows = -(-count // cols)
    out = []
    for k in range(count):
        cx = (2 * (k % cols) + 1) * width // (2 * cols)
        cy = (2 * (k // cols) + 1) * height // (2 * rows)
        out.append(Crop(min(max(cx - s // 2, 0), width - s), min(max(cy - s // 2, 0), height - s), s, s))
    return out


def render_crop(scene: mi.Scene, crop: Crop, integrator: mi.Integrator, spp: int,
                seed: int = 0) -> np.ndarray:
    """Render only ``crop`` of the scene's film (then restore the full frame); RGB float64 (h, w, 3)."""
    sensor = scene.sensors()[0]
    film = sensor.film()
    full = (int(film.size()[0]), int(film.size()[1]))
    if crop.x < 0 or crop.y < 0 or crop.x + crop.w > full[0] or crop.y + crop.h > full[1]:
        raise LightsliceError(f"crop {crop} does not fit the {full[0]}x{full[1]} film")
    with crop_window(sensor, (crop.x, crop.y), (crop.w, crop.h)):
        img = integrator.render(scene, seed=seed, spp=spp)
        return np.array(img, dtype=np.float64)[..., :3]


@dataclass(frozen=True)
class CropReference:
    """A converged crop: the mean of two independent halves, and their difference as its noise."""

    crop: Crop
    image: np.ndarray
    spp: int
    noise: float  # its own average relative error, estimated from the two halves


def ground_truth(scene: mi.Scene, crop: Crop, spp: int, max_depth: int = 8, seed: int = 0) -> CropReference:
    """``path`` at ``spp`` samples per pixel on ``crop``, as two halves of spp / 2 with seeds ``seed`` and
    ``seed + 1``. ``noise`` is the average relative error between the halves divided by 2, the error of
    their mean if the halves' errors are independent and of similar size (1 / sqrt(2) x sqrt(2) / 2)."""
    if spp < 2:
        raise LightsliceError(f"ground truth: spp must be >= 2 (two halves), got {spp}")
    path = mi.load_dict({"type": "path", "max_depth": max_depth})
    a = render_crop(scene, crop, path, spp // 2, seed)
    b = render_crop(scene, crop, path, spp - spp // 2, seed + 1)
    mean = 0.5 * (a + b)
    return CropReference(crop, mean, spp, metrics.avg_relative_error(a, b) / 2.0)


def crop_error(image: np.ndarray, ref: CropReference) -> float:
    """Average relative error of a full-frame image on the crop, against its ground truth."""
    return metrics.avg_relative_error(ref.crop.of(image), ref.image)
