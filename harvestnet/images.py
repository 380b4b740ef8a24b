"""Image encoding for the bus and the stores: RGB uint8 arrays <-> PNG/JPEG/raw bytes.

Arrays are always RGB (H, W, 3) uint8 in memory; OpenCV's BGR order is confined to this module.
"""

from __future__ import annotations

import cv2
import numpy as np

FORMATS = ("png", "jpeg", "raw")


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


def decode_image(data: bytes, fmt: str, shape: tuple[int, int, int] | None = None) -> np.ndarray:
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
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"bytes are not a decodable {fmt} image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
