"""Ground truth on crops (lightslice_mi/io/crops.py): a crop's pixels are the full frame's pixels, its
noise is stated, and the film is restored afterwards."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest
from conftest import load

from lightslice_mi.errors import LightsliceError
from lightslice_mi.io import crops, metrics


def test_crop_lines_up_with_the_full_frame():
    scene = load("cbox/cbox.xml", 48, 48, 4)
    full = np.array(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": 8}), spp=256,
                              seed=7), dtype=np.float64)[..., :3]
    crop = crops.Crop(10, 6, 20, 24)
    ref = crops.ground_truth(scene, crop, spp=512)
    assert ref.image.shape == (24, 20, 3) and 0 < ref.noise < 0.1
    at = crops.crop_error(full, ref)
    # shifted by one pixel the same comparison is clearly worse: the crop is where it says it is
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        shifted = crops.Crop(crop.x + dx, crop.y + dy, crop.w, crop.h)
        assert metrics.avg_relative_error(shifted.of(full), ref.image) > 1.5 * at
    # the film is the full frame again
    size = scene.sensors()[0].film().crop_size()
    assert (int(size[0]), int(size[1])) == (48, 48)


def test_default_crops_fit_and_bad_crops_are_refused():
    cs = crops.default_crops(320, 180)
    assert len(cs) == 4 and all(c.x + c.w <= 320 and c.y + c.h <= 180 for c in cs)
    scene = load("cbox/cbox.xml", 32, 32, 1)
    with pytest.raises(LightsliceError, match="does not fit"):
        crops.render_crop(scene, crops.Crop(20, 20, 16, 16), mi.load_dict({"type": "path"}), 4)


def test_a_crop_window_keeps_the_frames_vpls():
    """The VPLs, the camera region and the clamp distance follow the camera's survey over the whole
    film: a crop window, another resolution or another spp gets the frame's VPLs, and the crop's pixels
    the frame's estimator (a corner crop's own region would shrink the clamp distance many times)."""
    scene = load("staircase2/scene.xml", 64, 36, 16)
    vpl = mi.load_dict({"type": "vpl", "num_vpls": 2000, "vpl_candidates": 2})
    full = np.array(vpl.render(scene, seed=3), dtype=np.float64)[..., :3]
    ref_vpls, ref_clamp = np.array(vpl.last_vpls.intensity), vpl.last_stats.extra["clamp_distance"]
    crop = crops.Crop(48, 20, 16, 16)
    image = crops.render_crop(scene, crop, vpl, 16, seed=3)
    assert np.array_equal(np.array(vpl.last_vpls.intensity), ref_vpls)
    assert vpl.last_stats.extra["clamp_distance"] == pytest.approx(ref_clamp, rel=1e-6)
    # the crop and the frame sample other pixel positions: their means differ by noise alone, whose
    # scale a second crop at another seed gives (pixel differences of two independent renders)
    other = crops.render_crop(scene, crop, vpl, 16, seed=4)
    sd_mean = float(np.std(image - other)) / np.sqrt(image[..., 0].size)
    assert abs(image.mean() - crop.of(full).mean()) <= 4.0 * sd_mean
    small = load("staircase2/scene.xml", 32, 18, 2)
    vpl.render(small, seed=3)
    assert np.array_equal(np.array(vpl.last_vpls.intensity), ref_vpls)
