"""Image metrics, EXR/PNG I/O and the compare command (lightslice_mi.io.metrics / imageio / compare)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from lightslice_mi.errors import LightsliceError
from lightslice_mi.io import compare as cmp
from lightslice_mi.io import exr as imageio
from lightslice_mi.io import metrics


@pytest.fixture
def ref() -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.uniform(0.05, 2.0, size=(24, 32, 3)).astype(np.float32)


def test_identical_images_have_zero_error(ref):
    m = metrics.all_metrics(ref, ref.copy())
    assert m["avg_relative_error"] == 0.0
    assert m["l2_error"] == 0.0 and m["rmse"] == 0.0
    assert m["ciede2000"] == pytest.approx(0.0, abs=1e-9)
    assert m["mean_radiance_ratio"] == 1.0


def test_scaled_image_has_relative_error_0_1(ref):
    img = ref.astype(np.float64) * 1.1
    assert metrics.avg_relative_error(img, ref) == pytest.approx(0.1, rel=1e-12)
    emap = metrics.relative_error_map(img, ref)
    assert emap.shape == ref.shape[:2]
    np.testing.assert_allclose(emap, 0.1, rtol=1e-12)
    assert metrics.mean_radiance_ratio(img, ref) == pytest.approx(1.1, rel=1e-12)


def test_relative_error_is_exposure_invariant_and_floored(ref):
    ref = ref.astype(np.float64)
    ref[:4] = 0.0  # black rows: floor instead of division by zero
    img = ref * 1.1
    img[:4] = 0.01
    e1 = metrics.relative_error_map(img, ref)
    e2 = metrics.relative_error_map(img * 1000.0, ref * 1000.0)
    assert np.all(np.isfinite(e1))
    np.testing.assert_allclose(e1, e2, rtol=1e-9)
    floor = metrics.relative_floor(ref)
    assert floor == pytest.approx(1e-2 * metrics.luminance(ref).mean())
    np.testing.assert_allclose(e1[:4], 0.01 / floor, rtol=1e-6)
    np.testing.assert_allclose(e1[4:], 0.1, rtol=1e-6)


def test_luminance_rec709():
    px = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]]])
    np.testing.assert_allclose(metrics.luminance(px)[0], [0.212671, 0.715160, 0.072169, 1.0])


def test_l2_and_rmse_values():
    ref = np.zeros((2, 3, 3))
    img = ref.copy()
    img[0, 0] = [3.0, 4.0, 0.0]
    assert metrics.l2_error(img, ref) == pytest.approx(5.0)
    assert metrics.rmse(img, ref) == pytest.approx(5.0 / np.sqrt(18))


def test_ciede2000_detects_colour_differences(ref):
    tinted = ref * np.array([1.0, 0.8, 1.0], dtype=np.float32)
    assert metrics.ciede2000(ref, ref) == pytest.approx(0.0, abs=1e-9)
    d = metrics.ciede2000(tinted, ref)
    assert d > 1.0  # clearly visible tint
    assert metrics.ciede2000(ref * 1.001, ref) < d


def test_alpha_channel_dropped_and_shape_mismatch_raises(ref):
    rgba = np.concatenate([ref, np.ones(ref.shape[:2] + (1,), np.float32)], axis=2)
    assert metrics.l2_error(rgba, ref) == 0.0
    with pytest.raises(LightsliceError, match="does not match"):
        metrics.avg_relative_error(ref[:-1], ref)
    with pytest.raises(LightsliceError, match="does not match"):
        metrics.all_metrics(ref, np.transpose(ref, (1, 0, 2)))
    with pytest.raises(LightsliceError, match="H x W x 3"):
        metrics.rmse(np.zeros((4, 4, 5)), np.zeros((4, 4, 5)))


def test_mitsuba_tensor_input(ref):
    mi = pytest.importorskip("mitsuba")
    import lightslice_mi  # noqa: F401  (selects libLLVM and the variant)

    if mi.variant() is None:
        mi.set_variant("llvm_ad_rgb")
    t = mi.TensorXf(ref)
    assert metrics.l2_error(t, ref) == 0.0
    bmp = mi.Bitmap(ref)
    assert metrics.avg_relative_error(bmp, ref * 1.1) > 0.0


def test_heatmap_shape_and_scale():
    rel = np.array([[0.0, 0.1, 0.2, 5.0], [np.nan, 0.05, 0.15, 0.2]])
    heat = metrics.error_heatmap(rel, vmax=0.2)
    assert heat.shape == (2, 4, 3) and heat.dtype == np.uint8
    assert heat[0, 0].sum() < heat[0, 1].sum() < heat[0, 2].sum()  # inferno gets brighter
    np.testing.assert_array_equal(heat[0, 2], heat[0, 3])  # clipped at vmax
    np.testing.assert_array_equal(heat[1, 0], heat[0, 3])  # NaN shown saturated
    with pytest.raises(LightsliceError):
        metrics.error_heatmap(np.zeros((2, 2, 3)))


# ------------------------------------------------------------------------------------------------ imageio


def test_exr_round_trip_exact(tmp_path, ref):
    p = tmp_path / "sub" / "img.exr"
    img = ref.copy()
    img[0, 0] = [0.0, 1e-30, 6.5e4]
    imageio.write_exr(p, img)
    back = imageio.read_exr(p)
    assert back.dtype == np.float32 and back.shape == img.shape
    np.testing.assert_array_equal(back, img)
    np.testing.assert_array_equal(imageio.read_image(p), img)


def test_read_mitsuba_exr_with_alpha_and_aov(tmp_path, ref):
    mi = pytest.importorskip("mitsuba")
    import lightslice_mi  # noqa: F401

    if mi.variant() is None:
        mi.set_variant("llvm_ad_rgb")
    data = np.concatenate([ref, np.ones(ref.shape[:2] + (1,), np.float32), ref * 0.5], axis=2)
    names = ["R", "G", "B", "A", "albedo.R", "albedo.G", "albedo.B"]
    p = tmp_path / "mi.exr"
    mi.Bitmap(data, mi.Bitmap.PixelFormat.MultiChannel, names).write(str(p))
    np.testing.assert_array_equal(imageio.read_exr(p), ref)


def test_tonemap_srgb_values():
    img = np.array([[[0.0, 1.0, 0.5], [2.0, -1.0, np.nan], [0.0031308, 0.18, 0.25]]], np.float32)
    out = imageio.tonemap_srgb(img)
    assert out.dtype == np.uint8 and out.shape == (1, 3, 3)
    np.testing.assert_array_equal(out[0, 0], [0, 255, 188])  # sRGB(0.5) = 0.7354
    np.testing.assert_array_equal(out[0, 1], [255, 0, 0])
    assert out[0, 2, 0] == 10  # 12.92 * 0.0031308 * 255 = 10.3
    np.testing.assert_array_equal(imageio.tonemap_srgb(img * 0.5, exposure=1.0), out)


def test_png_round_trip(tmp_path, ref):
    u8 = imageio.tonemap_srgb(ref * 0.4)
    p = tmp_path / "img.png"
    imageio.write_png(p, u8)
    lin = imageio.read_image(p)
    assert lin.shape == ref.shape and lin.dtype == np.float32
    np.testing.assert_array_equal(imageio.tonemap_srgb(lin), u8)
    with pytest.raises(LightsliceError, match="uint8"):
        imageio.write_png(p, ref)


def test_read_errors_name_the_file(tmp_path, ref):
    missing = tmp_path / "nope.exr"
    with pytest.raises(LightsliceError, match="nope.exr"):
        imageio.read_image(missing)
    bad = tmp_path / "bad.exr"
    bad.write_text("not an exr")
    with pytest.raises(LightsliceError, match="bad.exr"):
        imageio.read_exr(bad)
    with pytest.raises(LightsliceError, match="unsupported"):
        (tmp_path / "x.tiff").write_bytes(b"x")
        imageio.read_image(tmp_path / "x.tiff")
    np.save(tmp_path / "a.npy", ref)
    np.testing.assert_array_equal(imageio.read_image(tmp_path / "a.npy"), ref)


# ------------------------------------------------------------------------------------------------ compare


def test_compare_command(tmp_path, ref, capsys):
    img_p, ref_p = tmp_path / "render.exr", tmp_path / "ref.exr"
    imageio.write_exr(img_p, ref * 1.1)
    imageio.write_exr(ref_p, ref)
    parser = cmp.add_compare_arguments(argparse.ArgumentParser())
    args = parser.parse_args([str(img_p), str(ref_p), "--json", str(tmp_path / "m.json")])
    assert cmp.main_compare(args) == 0
    out = capsys.readouterr().out
    assert "avg_relative_error: 0.1" in out
    heat = tmp_path / "render_relerr.png"
    assert heat.is_file() and imageio.read_image(heat).shape == ref.shape
    record = json.loads((tmp_path / "m.json").read_text())
    assert record["avg_relative_error"] == pytest.approx(0.1, rel=1e-5)
    assert record["reference"] == str(ref_p)


def test_compare_size_mismatch(tmp_path, ref):
    imageio.write_exr(tmp_path / "a.exr", ref)
    imageio.write_exr(tmp_path / "b.exr", ref[:10])
    with pytest.raises(LightsliceError, match="32x24 but reference"):
        cmp.compare(tmp_path / "a.exr", tmp_path / "b.exr")
