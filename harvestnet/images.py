"""Image encoding and sizing for the bus and the stores: RGB uint8 arrays <-> PNG/JPEG/raw bytes,
and resizing to a model's input (`decode_image(..., size=)` decodes a JPEG at a fraction of its size
when that is still large enough: a 1280x720 frame for a 32x32 model is decoded at 160x90).

Arrays are always RGB (H, W, 3) uint8 in memory; OpenCV's BGR order is confined to this module
(and to the sources that read files with OpenCV).
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import cv2
import numpy as np
import PIL.Image

FORMATS = ("png", "jpeg", "raw")
_PIL_FORMATS = {"png": "PNG", "jpeg": "JPEG"}
Size = int | tuple[int, int]  # an int: a square; a pair: (width, height)
# libjpeg decodes at 1/2, 1/4 or 1/8 scale for much less work than at full size
_JPEG_REDUCED = (
    (8, cv2.IMREAD_REDUCED_COLOR_8),
    (4, cv2.IMREAD_REDUCED_COLOR_4),
    (2, cv2.IMREAD_REDUCED_COLOR_2),
)


def encode_image(rgb: np.ndarray, fmt: str = "png", jpeg_quality: int = 90) -> bytes:
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(
            f"expected an RGB uint8 array of shape (H, W, 3), got {rgb.dtype} {rgb.shape}"
        )
    if fmt == "raw":
        return np.ascontiguousarray(rgb).tobytes()
    ext = {"png": ".png", "jpeg": ".jpg"}.get(fmt)
    if ext is None:
        raise ValueError(f"unknown image format {fmt!r}; expected one of {FORMATS}")
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {rgb.shape} image as {fmt}")
    return buf.tobytes()


def decode_image(
    data: bytes, fmt: str, shape: tuple[int, int, int] | None = None, size: Size | None = None
) -> np.ndarray:
    """The image, at `size` when given (resized as `resize` does). `shape` (H, W, 3) is needed for
    raw; for JPEG it lets a reduced decode pick its scale."""
    image = _decode(data, fmt, shape, size)
    return resize(image, size)


def _decode(data, fmt: str, shape, size: Size | None) -> np.ndarray:
    if fmt == "raw":
        if shape is None:
            raise ValueError("a raw image needs its shape")
        arr = np.frombuffer(data, dtype=np.uint8)
        if arr.size != int(np.prod(shape)):
            raise ValueError(
                f"raw image has {arr.size} bytes, shape {tuple(shape)} needs {int(np.prod(shape))}"
            )
        return arr.reshape(shape)
    if fmt not in FORMATS:
        raise ValueError(f"unknown image format {fmt!r}; expected one of {FORMATS}")
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _read_flag(fmt, shape, size))
    if bgr is None:
        raise ValueError(f"bytes are not a decodable {fmt} image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _read_flag(fmt: str, shape, size: Size | None) -> int:
    """The smallest JPEG decode scale that still covers `size`; full size otherwise."""
    if fmt == "jpeg" and size is not None and shape is not None and len(shape) >= 2:
        width, height = size_wh(size)
        for factor, flag in _JPEG_REDUCED:
            if shape[1] // factor >= width and shape[0] // factor >= height:
                return flag
    return cv2.IMREAD_COLOR


def encoded_shape(data: bytes, fmt: str) -> tuple[int, int, int]:
    """The (H, W, 3) a PNG or JPEG decodes to, read off its header (Pillow reads nothing more);
    ValueError where the bytes are not such an image."""
    try:
        with PIL.Image.open(io.BytesIO(data), formats=[_PIL_FORMATS[fmt]]) as image:
            width, height = image.size
    except (OSError, KeyError, PIL.UnidentifiedImageError):
        raise ValueError(f"bytes are not a {fmt} image") from None
    return height, width, 3


# Past 8K (33 MP) no camera's frame: an image whose header claims more is refused before it is
# decoded (a few KB of PNG can claim gigabytes of pixels).
MAX_PIXELS = 40_000_000


def checked_shape(data: bytes, fmt: str, shape) -> tuple[int, int, int]:
    """The (H, W, 3) an item's image decodes to, having decoded it whole; ValueError naming what
    is wrong: bytes that are not the image they say, a shape (empty: none given) they do not have,
    more than MAX_PIXELS."""
    declared = tuple(shape or ())
    if fmt == "raw":
        if len(declared) != 3 or declared[2] != 3:
            raise ValueError(f"a raw image needs an (H, W, 3) shape, got {list(declared)}")
        found = declared
    else:
        found = encoded_shape(data, fmt) if fmt in _PIL_FORMATS else _decode(data, fmt, None, None)
        if declared and declared != found:
            raise ValueError(f"it decodes to {found}, not the {declared} it says")
    if found[0] * found[1] > MAX_PIXELS:
        raise ValueError(f"{found[1]}x{found[0]} pixels is more than any camera's ({MAX_PIXELS})")
    _decode(data, fmt, found if fmt == "raw" else None, None)  # every byte of it
    return found


@dataclass(frozen=True)
class Encoded:
    """An image as it came, still encoded (a ROS camera's JPEG): passed on as it is, it costs
    neither a decode nor an encode."""

    data: bytes
    format: str  # png or jpeg
    shape: tuple[int, int, int]  # (H, W, 3), read off the header

    @classmethod
    def of(cls, data: bytes, fmt: str) -> Encoded:
        return cls(data, fmt, encoded_shape(data, fmt))


def size_wh(size: Size) -> tuple[int, int]:
    width, height = (size, size) if isinstance(size, int) else size
    if width < 1 or height < 1:
        raise ValueError(f"a size needs positive width and height, got {size!r}")
    return int(width), int(height)


def resize(image: np.ndarray, size: Size | None) -> np.ndarray:
    """The image at `size` (an int: square; a pair: (width, height)); None keeps it as it is.
    Shrinking uses INTER_AREA, which averages pixels instead of skipping them (no aliasing)."""
    if size is None:
        return image
    width, height = size_wh(size)
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    shrinking = width <= w and height <= h
    return cv2.resize(
        image, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    )


# ---- raw pixels as ROS 2's sensor_msgs/Image and Foxglove's RawImage carry them ------------------

# encoding -> (channels, bytes per channel, what turns the pixels into RGB); the encoding names are
# ROS 2's (sensor_msgs/image_encodings.hpp), which foxglove.RawImage uses too. A Bayer mosaic's
# name gives its top-left 2x2 cell; OpenCV names the pattern by its second row's middle pair, so
# ROS's rggb is OpenCV's BG (as in cv_bridge).
_RAW_ENCODINGS: dict[str, tuple[int, int, int | None]] = {
    "rgb8": (3, 1, None),
    "bgr8": (3, 1, cv2.COLOR_BGR2RGB),
    "rgba8": (4, 1, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, 1, cv2.COLOR_BGRA2RGB),
    "mono8": (1, 1, cv2.COLOR_GRAY2RGB),
    "8UC1": (1, 1, cv2.COLOR_GRAY2RGB),
    "8UC3": (3, 1, cv2.COLOR_BGR2RGB),  # OpenCV's own order, as cv_bridge takes it
    "mono16": (1, 2, cv2.COLOR_GRAY2RGB),
    "rgb16": (3, 2, None),
    "bgr16": (3, 2, cv2.COLOR_BGR2RGB),
    "bayer_rggb8": (1, 1, cv2.COLOR_BayerBG2RGB),
    "bayer_bggr8": (1, 1, cv2.COLOR_BayerRG2RGB),
    "bayer_gbrg8": (1, 1, cv2.COLOR_BayerGR2RGB),
    "bayer_grbg8": (1, 1, cv2.COLOR_BayerGB2RGB),
    "bayer_rggb16": (1, 2, cv2.COLOR_BayerBG2RGB),
    "bayer_bggr16": (1, 2, cv2.COLOR_BayerRG2RGB),
    "bayer_gbrg16": (1, 2, cv2.COLOR_BayerGR2RGB),
    "bayer_grbg16": (1, 2, cv2.COLOR_BayerGB2RGB),
    "uyvy": (2, 1, cv2.COLOR_YUV2RGB_UYVY),  # ROS's yuv422
    "yuv422": (2, 1, cv2.COLOR_YUV2RGB_UYVY),
    "yuyv": (2, 1, cv2.COLOR_YUV2RGB_YUYV),
    "yuv422_yuy2": (2, 1, cv2.COLOR_YUV2RGB_YUYV),
}
RAW_ENCODINGS = tuple(_RAW_ENCODINGS)


def check_raw_encoding(encoding: str) -> str:
    """The encoding, if raw_to_rgb reads it; ValueError naming those it reads otherwise."""
    if encoding not in _RAW_ENCODINGS:
        raise ValueError(
            f"raw encoding {encoding!r} is not readable; readable: {', '.join(RAW_ENCODINGS)}"
        )
    return encoding


def raw_to_rgb(
    data, width: int, height: int, step: int, encoding: str, bigendian: bool = False
) -> np.ndarray:
    """RGB uint8 (H, W, 3) from a raw image's bytes in one of RAW_ENCODINGS; rows may be padded
    to `step` bytes. 16-bit pixels keep their top 8 bits. ValueError: an unknown encoding, or bytes
    that do not hold the image."""
    if encoding not in _RAW_ENCODINGS:
        raise ValueError(
            f"raw encoding {encoding!r} is not readable; readable: {', '.join(RAW_ENCODINGS)}"
        )
    channels, depth, to_rgb = _RAW_ENCODINGS[encoding]
    row_bytes = width * channels * depth
    rows = np.frombuffer(data, dtype=np.uint8)
    if width < 1 or height < 1 or step < row_bytes or rows.size < step * (height - 1) + row_bytes:
        raise ValueError(
            f"{rows.size} bytes do not hold {height} rows of step {step} ({width}x{height} {encoding})"
        )
    # the last row may lack its padding
    rows = np.pad(rows[: step * height], (0, max(0, step * height - rows.size)))
    pixels = rows.reshape(height, step)[:, :row_bytes]
    if depth == 2:
        pixels = pixels.view(">u2" if bigendian else "<u2")
        pixels = (pixels >> 8).astype(np.uint8)
    pixels = np.ascontiguousarray(pixels).reshape(height, width, channels)
    if channels == 1:
        pixels = pixels[:, :, 0]
    return cv2.cvtColor(pixels, to_rgb) if to_rgb is not None else pixels.copy()
