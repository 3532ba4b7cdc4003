"""The exact reference on a subset of pixels: how far a render is from sum_j A(i, j), without the brute force.

The brute-force ``vpl`` image costs m x n shadow rays, hours at HD. Its pixels are, however,
independent: the exact value of one pixel needs only the row sums I(i) = sum_j A(i, j) of the gather
points i its reconstruction filter sees. So:

1. **Subset.** K tiles of t x t pixels, one at a random position in each of K cells of a partition
   of the film (stratified, so the subset covers the frame evenly; RNG stream ``REFERENCE_PIXELS``).
   A filter wider than a pixel (tent, gaussian) needs the gather points of a border of
   (radius - 1/2) pixels around each pixel; around a tile of t = ``TILE_RADII`` x radius pixels that
   border costs at most 1.9 times the tile's own rows (tent 1.56). Box-filtered pixels need only
   their own samples: their tiles are single pixels, the most independent subset.
2. **Exact sums.** For the gather points of the render being checked (the same seed, hence the same
   gather points and VPLs: :func:`subset_reference` reads them from the integrator's last render) whose
   film position lies in a tile's footprint (the tile grown by the filter radius), I(i) from the full
   rows of A, splatted through the scene's own film and filter. Every pixel of a tile then receives
   all of its samples: its value is the brute-force image's, to float rounding.
3. **Estimates.** The average relative error (per pixel, the luminance floor taken from the subset's
   reference mean) and the L2 error (sum over the frame, scaled from the subset) with a bootstrap
   interval over tiles (pixels of a tile are correlated; resampling the tiles as if independent
   ignores the stratification, which makes the interval, if anything, wider than the estimator's
   spread).

With every pixel in the subset, the estimates are the full-image metrics of :mod:`lightslice_mi.io.metrics`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields

import drjit as dr
import mitsuba as mi
import numpy as np

from lightslice_mi.core.gather import GatherPoints, splat
from lightslice_mi.core.kernel import TransportMatrix
from lightslice_mi.core.rng import Stream, numpy_rng
from lightslice_mi.errors import LightsliceError
from lightslice_mi.io.metrics import FLOOR_FRACTION, REC709, as_rgb

#: Tile side of the pixel subset, in filter radii (box filter: single pixels).
TILE_RADII = 4
#: Bootstrap resamples of the tiles.
BOOTSTRAP = 2000
#: Two-sided coverage of the bootstrap interval.
COVERAGE = 0.95
#: Kernel stage name of the exact sums.
STAGE = "reference_subset"


@dataclass(frozen=True)
class PixelSubset:
    """K tiles of ``tile`` x ``tile`` pixels (the last row / column of tiles may be cut by the film)."""

    width: int
    height: int
    tile: int
    origins: np.ndarray  # (K, 2) tile origins (x0, y0), film pixels

    @property
    def mask(self) -> np.ndarray:
        """(height, width) bool: the subset's pixels."""
        m = np.zeros((self.height, self.width), bool)
        for x0, y0 in self.origins:
            m[y0:y0 + self.tile, x0:x0 + self.tile] = True
        return m

    def tile_ids(self) -> np.ndarray:
        """(height, width) int: the tile of every pixel, -1 outside the subset."""
        t = np.full((self.height, self.width), -1, np.int64)
        for k, (x0, y0) in enumerate(self.origins):
            t[y0:y0 + self.tile, x0:x0 + self.tile] = k
        return t

    @property
    def pixels(self) -> int:
        return int(self.mask.sum())


def tile_size(rfilter: mi.ReconstructionFilter) -> int:
    """Tile side for a film's filter: 1 for the box filter, else ``TILE_RADII`` x its radius."""
    if rfilter.is_box_filter():
        return 1
    return max(1, int(math.ceil(TILE_RADII * float(rfilter.radius()))))


def choose_pixels(width: int, height: int, pixels: int, seed: int = 0, tile: int = 1) -> PixelSubset:
    """About ``pixels`` pixels as whole tiles, stratified over a (width x height) film.

    ``pixels`` >= width x height gives every pixel. Deterministic per seed.
    """
    if width < 1 or height < 1:
        raise LightsliceError(f"reference pixels: film size {width}x{height} is empty")
    if int(pixels) < 1:
        raise LightsliceError(f"reference pixels: the subset needs >= 1 pixel, got {pixels!r}")
    if int(tile) < 1:
        raise LightsliceError(f"reference pixels: tile must be >= 1, got {tile!r}")
    tx, ty = -(-width // tile), -(-height // tile)
    xs, ys = np.meshgrid(np.arange(tx), np.arange(ty))
    grid = np.stack([xs.reshape(-1), ys.reshape(-1)], axis=1)  # tile coordinates
    if int(pixels) >= width * height:
        return PixelSubset(width, height, tile, grid * tile)
    area = np.minimum(tile, width - grid[:, 0] * tile) * np.minimum(tile, height - grid[:, 1] * tile)
    k = int(min(len(grid), max(1, round(int(pixels) / float(area.mean())))))
    # Stratified: one tile in each of k cells of a gx x gy partition of the tile grid (a random subset
    # of the cells when gx gy > k), so the subset covers the frame evenly.
    rng = numpy_rng(seed, Stream.REFERENCE_PIXELS)
    gx = max(1, min(tx, int(round(math.sqrt(k * tx / ty)))))
    gy = max(1, min(ty, -(-k // gx)))
    while gx * gy < k:
        gx, gy = min(tx, gx + 1), min(ty, gy + (gx == tx))
    cells = np.sort(rng.choice(gx * gy, size=k, replace=False))
    cx, cy = cells % gx, cells // gx
    x0, x1 = (cx * tx) // gx, ((cx + 1) * tx) // gx
    y0, y1 = (cy * ty) // gy, ((cy + 1) * ty) // gy
    px = x0 + (rng.random(k) * (x1 - x0)).astype(np.int64)
    py = y0 + (rng.random(k) * (y1 - y0)).astype(np.int64)
    return PixelSubset(width, height, tile, np.stack([px, py], axis=1) * tile)


@dataclass(frozen=True)
class SubsetReference:
    """The brute-force image on the subset's pixels (NaN elsewhere) and what it cost."""

    subset: PixelSubset
    image: np.ndarray  # (height, width, 3)
    gather_points: int  # rows whose sums were computed (the tiles' footprints)
    shadow_rays: int
    seconds: float


def subset_reference(integrator, scene: mi.Scene, subset: PixelSubset, sensor: int = 0) -> SubsetReference:
    """Exact row sums for the subset, with the gather points and VPLs of ``integrator``'s last render.

    ``integrator`` is one of this package's (it keeps ``last_gather``, ``last_vpls``); call this right
    after rendering ``scene`` with it.
    """
    gp: GatherPoints | None = getattr(integrator, "last_gather", None)
    vpls = getattr(integrator, "last_vpls", None)
    if gp is None:
        raise LightsliceError("subset reference: render the scene with the integrator first "
                              "(it has no gather points)")
    t0 = time.perf_counter()
    film = scene.sensors()[sensor].film()
    size = film.crop_size()
    if (int(size[0]), int(size[1])) != (subset.width, subset.height):
        raise LightsliceError(f"subset reference: subset is {subset.width}x{subset.height}, the film "
                              f"{int(size[0])}x{int(size[1])}")
    rows = _footprint_rows(gp, film, subset)
    sub = gather_rows(gp, rows)
    value = sub.emission
    rays = 0
    if vpls is not None and vpls.count and len(rows):
        A = TransportMatrix(scene, sub, vpls, integrator.clamp, integrator.max_depth)
        value = value + A.row_sums(STAGE)
        rays = A.stats.by_stage[STAGE][0]
    film.prepare([])
    image = np.array(splat(film, sub, value), dtype=np.float64)[..., :3]
    image[~subset.mask] = np.nan
    return SubsetReference(subset, image, len(rows), rays, time.perf_counter() - t0)


def _footprint_rows(gp: GatherPoints, film: mi.Film, subset: PixelSubset) -> np.ndarray:
    """Gather points whose film position a subset pixel's filter reaches (sorted indices)."""
    rfilter = film.rfilter()
    radius = float(rfilter.radius())
    offset = np.asarray(film.crop_offset(), dtype=np.float64)
    pos = np.stack([np.asarray(gp.pos.x, np.float64), np.asarray(gp.pos.y, np.float64)], axis=1) - offset
    tiles = subset.tile_ids()
    base = np.floor(pos).astype(np.int64)
    if rfilter.is_box_filter():
        # Mitsuba splats box-filtered samples at their pixel's corner: they reach that pixel only.
        reach, near_radius = 0, None
    else:
        # A sample at p reaches pixel x (centre x + 0.5) when |p - x - 0.5| < radius.
        reach, near_radius = int(math.ceil(radius)), radius + 1e-6
    hit = np.zeros(len(pos), bool)
    for dy in range(-reach, reach + 1):
        for dx in range(-reach, reach + 1):
            x, y = base[:, 0] + dx, base[:, 1] + dy
            ok = (x >= 0) & (x < subset.width) & (y >= 0) & (y < subset.height)
            if near_radius is not None:
                ok &= np.abs(pos[:, 0] - x - 0.5) < near_radius
                ok &= np.abs(pos[:, 1] - y - 0.5) < near_radius
            hit[ok] |= tiles[y[ok], x[ok]] >= 0
    return np.flatnonzero(hit)


def gather_rows(gp: GatherPoints, rows: np.ndarray) -> GatherPoints:
    """The gather points ``rows`` as a GatherPoints of their own (camera region kept: same clamp)."""
    idx = mi.UInt32(rows.astype(np.uint32))
    data = {}
    for f in fields(GatherPoints):
        x = getattr(gp, f.name)
        if f.name in ("spp", "grid", "region"):
            data[f.name] = x
        elif f.name == "wavelengths" and (x is None or dr.width(x) == 0):
            data[f.name] = x
        else:
            data[f.name] = dr.gather(type(x), x, idx)
    return GatherPoints(**data)


@dataclass(frozen=True)
class SubsetErrors:
    """Error estimates of an image from the subset, each with its bootstrap interval."""

    avg_rel_error: float
    avg_rel_error_ci: tuple[float, float]
    l2_error: float
    l2_error_ci: tuple[float, float]
    pixels: int
    tiles: int

    def summary(self) -> dict:
        return {"avg_rel_error": self.avg_rel_error, "avg_rel_error_ci": list(self.avg_rel_error_ci),
                "l2_error": self.l2_error, "l2_error_ci": list(self.l2_error_ci),
                "pixels": self.pixels, "tiles": self.tiles}


def subset_errors(image, ref: SubsetReference, seed: int = 0, resamples: int = BOOTSTRAP,
                  coverage: float = COVERAGE, mask: np.ndarray | None = None) -> SubsetErrors:
    """Average relative error and L2 error of ``image`` (the full frame) estimated on the subset, or
    on its pixels where ``mask`` (height x width, bool) is set: e.g. the glossy pixels alone (the
    L2 error is then scaled to the frame as if every pixel were like those)."""
    img = as_rgb(image, name="image", dtype=np.float64)
    if img.shape != ref.image.shape:
        raise LightsliceError(f"subset errors: image shape {img.shape} does not match the reference's "
                              f"{ref.image.shape}")
    tiles = ref.subset.tile_ids()
    sel = tiles >= 0
    # the luminance floor of the whole subset, so that a masked part's errors compare with the rest's
    fixed_mean = float(np.mean(ref.image[sel] @ REC709)) if mask is not None else None
    if mask is not None:
        if np.shape(mask) != sel.shape:
            raise LightsliceError(f"subset errors: mask shape {np.shape(mask)} does not match the film's "
                                  f"{sel.shape}")
        sel &= np.asarray(mask, bool)
        if not sel.any():
            raise LightsliceError("subset errors: the mask leaves no pixel of the subset")
    a, b, t = img[sel], ref.image[sel], tiles[sel]
    ya, yb = a @ REC709, b @ REC709
    k = len(ref.subset.origins)
    # per tile: pixel count, sum of Y_ref, sum of |dY|-terms need the floor, so keep per-pixel arrays
    count = np.bincount(t, minlength=k).astype(np.float64)
    y_ref = np.bincount(t, weights=yb, minlength=k)
    sq = np.bincount(t, weights=((a - b) ** 2).sum(1), minlength=k)
    frame = ref.subset.width * ref.subset.height

    def estimate(w: np.ndarray) -> tuple[float, float]:
        """Both metrics for tile multiplicities w (ones: the subset itself)."""
        pix = max(float(w @ count), 1.0)
        mean_y = float(w @ y_ref) / pix if fixed_mean is None else fixed_mean
        floor = FLOOR_FRACTION * mean_y if mean_y > 0 else 1.0
        rel = np.bincount(t, weights=np.abs(ya - yb) / np.maximum(yb, floor), minlength=k)
        return float(w @ rel) / pix, math.sqrt(frame * float(w @ sq) / pix)

    rel, l2 = estimate(np.ones(k))
    rng = numpy_rng(seed, Stream.REFERENCE_BOOTSTRAP)
    boot = np.array([estimate(np.bincount(rng.integers(0, k, k), minlength=k).astype(np.float64))
                     for _ in range(resamples)]) if k > 1 else np.array([[rel, l2]])
    lo, hi = 100 * (1 - coverage) / 2, 100 * (1 + coverage) / 2
    rel_ci = tuple(float(v) for v in np.percentile(boot[:, 0], [lo, hi]))
    l2_ci = tuple(float(v) for v in np.percentile(boot[:, 1], [lo, hi]))
    return SubsetErrors(rel, rel_ci, l2, l2_ci, int(sel.sum()), k)


def check_render(integrator, scene: mi.Scene, image, pixels: int, seed: int = 0,
                 sensor: int = 0) -> tuple[SubsetErrors, SubsetReference]:
    """Errors of ``image``, just rendered by ``integrator``, against the exact sums on ~``pixels`` pixels.

    .. code-block:: python

        img = integrator.render(scene, seed=0)
        errors, ref = check_render(integrator, scene, img, pixels=4096)
        print(errors.avg_rel_error, errors.avg_rel_error_ci)
    """
    film = scene.sensors()[sensor].film()
    size = film.crop_size()
    subset = choose_pixels(int(size[0]), int(size[1]), pixels, seed, tile_size(film.rfilter()))
    ref = subset_reference(integrator, scene, subset, sensor)
    return subset_errors(image, ref, seed), ref
