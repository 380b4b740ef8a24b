"""Image encoding and sizing for the bus and the stores: RGB uint8 arrays <-> PNG/JPEG/raw bytes,
and resizing to a model's input (`decode_image(..., size=)` decodes a JPEG at a fraction of its size
when that is still large enough: a 1280x720 frame for a 32x32 model is decoded at 160x90).

Arrays are always RGB (H, W, 3) uint8 in memory; OpenCV's BGR order is confined to this module
(and to the sources that read files with OpenCV).
"""

from __future__ import annotations

import cv2
import numpy as np

FORMATS = ("png", "jpeg", "raw")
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
