"""The exact reference on a pixel subset (lightslice_mi/core/reference.py): its pixels are the brute-force
image's, its estimates are the full-image metrics when the subset is every pixel, and its bootstrap
interval covers the full-image error."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT, load, render

from lightslice_mi.core import reference as R
from lightslice_mi.errors import LightsliceError
from lightslice_mi.io import metrics

# one scene per reconstruction filter: box, tent, gaussian
FILTER_SCENES = ["sponza/sunsky.xml", "veach-ajar/scene.xml", "cbox/cbox.xml"]


@pytest.mark.parametrize("rel", FILTER_SCENES)
def test_subset_pixels_are_the_brute_force_image(rel):
    scene = load(rel, 48, 27, 2)
    full, _ = render(scene, {"type": "vpl", "num_vpls": 2000}, seed=5)
    img, ls = render(scene, {"type": "lightslice", "num_vpls": 2000}, seed=5)
    sub = R.choose_pixels(48, 27, 300, seed=2, tile=R.tile_size(scene.sensors()[0].film().rfilter()))
    ref = R.subset_reference(ls, scene, sub)
    m = sub.mask
    assert 200 <= sub.pixels <= 400 and m.sum() == sub.pixels
    assert ref.gather_points < 2 * 48 * 27  # only the tiles' footprints were summed
    np.testing.assert_allclose(ref.image[m], full[m], rtol=0, atol=1e-5 * full.max())
    assert np.isnan(ref.image[~m]).all()


def test_every_pixel_gives_the_full_image_metrics():
    scene = load("cbox/cbox.xml", 40, 40, 2)
    full, _ = render(scene, {"type": "vpl", "num_vpls": 2000}, seed=1)
    img, ls = render(scene, {"type": "lightslice", "num_vpls": 2000}, seed=1)
    errors, ref = R.check_render(ls, scene, img, pixels=10**9)
    assert errors.pixels == img.shape[0] * img.shape[1]
    assert errors.avg_rel_error == pytest.approx(metrics.avg_relative_error(img, full), rel=1e-5)
    assert errors.l2_error == pytest.approx(metrics.l2_error(img, full), rel=1e-5)


def test_interval_covers_the_full_image_error_at_320x180():
    scene = load("sponza/sunsky.xml", 320, 180, 1)
    full, _ = render(scene, {"type": "vpl", "num_vpls": 5000}, seed=0)
    img, ls = render(scene, {"type": "lightslice", "num_vpls": 5000}, seed=0)
    rel, l2 = metrics.avg_relative_error(img, full), metrics.l2_error(img, full)
    # the width a normal 95 % interval of a 4096-pixel mean would have, from the full image's spread
    normal_width = 2 * 1.96 * float(metrics.relative_error_map(img, full).std()) / 64
    for seed in range(3):  # three subsets
        errors, ref = R.check_render(ls, scene, img, pixels=4096, seed=seed)
        assert errors.pixels == errors.tiles == 4096  # box filter: single pixels
        lo, hi = errors.avg_rel_error_ci
        assert lo <= rel <= hi and lo < errors.avg_rel_error < hi
        # as wide as the pixel errors' spread says: not a trivial interval (the errors have a heavy
        # tail, so a subset that holds a few of its pixels gets a wider one)
        assert 0.5 * normal_width < hi - lo < 2 * normal_width, (hi - lo, normal_width)
        assert ref.gather_points == 4096  # 1 spp, box filter: the subset's own rows only
        assert errors.l2_error_ci[0] <= errors.l2_error <= errors.l2_error_ci[1]
    # The full L2 is not asserted to lie in the interval: here a handful of pixels hold most of the
    # squared error, and a 4096-pixel subset contains them or not (docs/design.md, "Exact sums").
    assert l2 > 0


def test_subset_is_deterministic_and_checked():
    a, b = R.choose_pixels(320, 180, 1000, seed=4), R.choose_pixels(320, 180, 1000, seed=4)
    np.testing.assert_array_equal(a.origins, b.origins)
    assert not np.array_equal(a.origins, R.choose_pixels(320, 180, 1000, seed=5).origins)
    for bad in ({"pixels": 0}, {"tile": 0}):
        with pytest.raises(LightsliceError, match="reference pixels"):
            R.choose_pixels(320, 180, **{"pixels": 10, **bad})


def test_cli_reference_pixels(tmp_path):
    import json
    import subprocess
    import sys

    out = tmp_path / "r.exr"
    cmd = [sys.executable, "-m", "lightslice_mi", "render", "-r", "48x27", "--spp", "1",
           "-D", "num_vpls=2000", "--reference-pixels", "200", "-q", "-o", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "error against the exact sums on" in proc.stdout
    rec = json.loads(out.with_suffix(".json").read_text())["reference_subset"]
    assert rec["pixels"] >= 200 and rec["avg_rel_error_ci"][0] <= rec["avg_rel_error"]
    assert (tmp_path / "r_reference_subset.exr").exists()
    proc = subprocess.run(cmd[:8] + ["-i", "path", "--reference-pixels", "200", "-o", str(out)], cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "--reference-pixels needs one of this package's integrators" in proc.stderr
