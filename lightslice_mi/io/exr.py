"""Image files: linear-radiance EXR in and out, tone-mapped sRGB PNG out.

Images are ``numpy`` arrays of shape H x W x 3 (float32, linear RGB radiance). Reading and writing EXR uses
the OpenEXR >= 3.3 Python API (``OpenEXR.File``); PNGs go through Pillow when installed, else matplotlib.
Every failure to read or write raises :class:`~lightslice_mi.errors.LightsliceError` naming the file.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from lightslice_mi.errors import LightsliceError

__all__ = [
    "as_rgb",
    "read_exr",
    "read_image",
    "srgb_to_linear",
    "tonemap_srgb",
    "write_exr",
    "write_png",
]

PathLike = str | os.PathLike


def as_rgb(img, name: str = "image", dtype=np.float32) -> np.ndarray:
    """``img`` (numpy array, Mitsuba ``TensorXf`` or ``Bitmap``) as an H x W x 3 array of ``dtype``.

    A 4th (alpha) channel is dropped and a single channel is replicated to grey RGB; anything else is
    rejected, so that metrics never silently compare AOV channels.
    """
    try:
        arr = np.asarray(img, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise LightsliceError(f"{name}: cannot convert {type(img).__name__} to an array ({exc})") from exc
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 3, 4) or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise LightsliceError(
            f"{name}: expected an H x W x 3 (or x 4 with alpha) image, got shape {arr.shape}"
        )
    if arr.shape[2] == 1:
        arr = np.repeat(arr, 3, axis=2)
    return arr[:, :, :3]


def _prepare_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LightsliceError(f"cannot create the directory for {path}: {exc.strerror or exc}") from exc


def write_exr(path: PathLike, img) -> None:
    """Write ``img`` (H x W x 3, linear) as a float32, ZIP-compressed scanline EXR with R, G, B channels."""
    import OpenEXR

    path = Path(path)
    rgb = np.ascontiguousarray(as_rgb(img, name=str(path)))
    _prepare_parent(path)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    try:
        with OpenEXR.File(header, {"RGB": rgb}) as f:
            f.write(str(path))
    except Exception as exc:  # OpenEXR raises RuntimeError / its own error type
        raise LightsliceError(f"cannot write EXR file {path}: {exc}") from exc


def _check_readable(path: Path) -> None:
    if not path.exists():
        raise LightsliceError(f"image file not found: {path}")
    if not path.is_file():
        raise LightsliceError(f"not a file: {path}")


def read_exr(path: PathLike) -> np.ndarray:
    """Read the R, G, B channels (or a single Y channel, as grey) of an EXR file as H x W x 3 float32.

    Extra channels (alpha, Mitsuba AOV layers such as ``albedo.R``) are ignored. Half-float files are
    converted to float32.
    """
    import OpenEXR

    path = Path(path)
    _check_readable(path)
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            channels = {name: ch.pixels for name, ch in f.channels().items()}
    except Exception as exc:
        raise LightsliceError(f"cannot read EXR file {path}: {exc}") from exc
    if all(c in channels for c in "RGB"):
        planes = [channels[c] for c in "RGB"]
    elif "Y" in channels:
        planes = [channels["Y"]] * 3
    else:
        raise LightsliceError(f"EXR file {path} has no R, G, B or Y channels (channels: {sorted(channels)})")
    return np.stack([np.asarray(p, dtype=np.float32) for p in planes], axis=-1)


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """Inverse sRGB OETF (IEC 61966-2-1) of values in [0, 1]."""
    v = np.asarray(v, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def tonemap_srgb(img, exposure: float = 0.0) -> np.ndarray:
    """Linear radiance -> 8-bit sRGB: scale by 2^exposure, clip to [0, 1], sRGB OETF, round.

    NaN and negative values map to 0, +inf to 255. Returns uint8 H x W x 3.
    """
    rgb = as_rgb(img).astype(np.float64) * (2.0**exposure)
    rgb = np.clip(np.nan_to_num(rgb, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(rgb, 1.0 / 2.4) - 0.055)
    return np.clip(np.round(srgb * 255.0), 0, 255).astype(np.uint8)


def write_png(path: PathLike, img_uint8: np.ndarray) -> None:
    """Write an 8-bit H x W x 3 image (e.g. from :func:`tonemap_srgb`) as PNG."""
    path = Path(path)
    arr = np.asarray(img_uint8)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise LightsliceError(
            f"write_png({path}): expected a uint8 H x W x 3 array, got {arr.dtype} with shape {arr.shape}"
        )
    _prepare_parent(path)
    try:
        try:
            from PIL import Image
        except ImportError:  # Pillow is optional; matplotlib (a dependency) can write PNGs too
            import matplotlib.image

            matplotlib.image.imsave(str(path), np.ascontiguousarray(arr), format="png")
        else:
            Image.fromarray(np.ascontiguousarray(arr)).save(str(path), format="PNG")
    except OSError as exc:
        raise LightsliceError(f"cannot write PNG file {path}: {exc}") from exc


def _read_png(path: Path) -> np.ndarray:
    try:
        try:
            from PIL import Image
        except ImportError:
            import matplotlib.image

            arr = matplotlib.image.imread(str(path), format="png")  # float in [0, 1]
            arr = np.round(np.asarray(arr, dtype=np.float64) * 255.0)
        else:
            with Image.open(path) as im:
                arr = np.asarray(im.convert("RGB"), dtype=np.float64)
    except (OSError, SyntaxError, ValueError) as exc:
        raise LightsliceError(f"cannot read PNG file {path}: {exc}") from exc
    return srgb_to_linear(as_rgb(arr, name=str(path)) / 255.0)


def read_image(path: PathLike) -> np.ndarray:
    """Read an image as linear float32 H x W x 3, by extension.

    ``.exr``: :func:`read_exr`. ``.png``: 8-bit sRGB decoded to linear with :func:`srgb_to_linear` (so
    ``tonemap_srgb(read_image(p))`` gives the PNG's pixels back). ``.npy``: an H x W x 3 (or x 4, or H x W)
    array saved with ``numpy.save``.
    """
    path = Path(path)
    _check_readable(path)
    ext = path.suffix.lower()
    if ext == ".exr":
        return read_exr(path)
    if ext == ".png":
        return _read_png(path)
    if ext == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise LightsliceError(f"cannot read .npy file {path}: {exc}") from exc
        return np.ascontiguousarray(as_rgb(arr, name=str(path)))
    raise LightsliceError(f"unsupported image format {ext!r} for {path} (use .exr, .png or .npy)")
