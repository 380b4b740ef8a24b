"""ROS 2 messages as HarvestNet reads and writes them: camera images (sensor_msgs/msg/Image and
sensor_msgs/msg/CompressedImage) in CDR, through the `rosbags` library's typestore of ROS 2 Jazzy's
message definitions, and ROS 2 bags written in MCAP. The rosbag source, the live ros2 source and
the rosbag2 export all go through here; how the pixels of a raw image become RGB is harvestnet/images.py's `raw_to_rgb`.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from harvestnet.images import Encoded, Size, check_raw_encoding, decode_image, raw_to_rgb, resize


@functools.cache
def typestore():
    """Jazzy's message definitions: the first release rmw_zenoh ships with, and whose type hashes
    its key expressions carry. Built at first use (0.2 s of imports): a topology that names a ROS 2
    source is checked without it."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)
STRING = "std_msgs/msg/String"
# CompressedImage.format: "jpeg", "png", or image_transport's "<encoding>; <codec> compressed <...>"
_CODECS = ("jpeg", "png")


def deserialize(raw: bytes | memoryview, msgtype: str) -> Any:
    """A CDR message (with its 4-byte encapsulation header) as rosbags' message object;
    ValueError where the bytes are not one."""
    try:
        return typestore().deserialize_cdr(raw, msgtype)
    except Exception as exc:  # rosbags raises struct, index and assertion errors alike
        raise ValueError(f"not a CDR {msgtype}: {type(exc).__name__}: {exc}") from None


def stamp_ns(msg: Any) -> int:
    """A stamped message's header stamp, in ns."""
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def check_image(msg: Any, msgtype: str) -> None:
    """ValueError naming what is not readable about an image message's encoding or format, so a
    source can refuse a topic at its first message rather than fail frame by frame."""
    if msgtype == IMAGE:
        check_raw_encoding(msg.encoding)
    elif msgtype == COMPRESSED_IMAGE:
        _codec(msg.format)
    else:
        raise ValueError(f"{msgtype} is not an image type ({', '.join(IMAGE_TYPES)})")


def frame_image(
    msg: Any, msgtype: str, size: Size | None
) -> tuple[np.ndarray | None, Encoded | None]:
    """An image message as a source frame's (pixels, encoded image) at `size` (None: its own).
    A CompressedImage at its own size stays encoded (its header read, not its pixels); at another
    size a JPEG is decoded at a fraction of its size where that still covers it. ValueError where
    the image is not readable."""
    if msgtype == IMAGE:
        pixels = raw_to_rgb(
            msg.data, msg.width, msg.height, msg.step, msg.encoding, bool(msg.is_bigendian)
        )
        return resize(pixels, size), None
    if msgtype == COMPRESSED_IMAGE:
        encoded = Encoded.of(bytes(msg.data), _codec(msg.format))
        if size is None:
            return None, encoded
        return decode_image(encoded.data, encoded.format, encoded.shape, size), None
    raise ValueError(f"{msgtype} is not an image type ({', '.join(IMAGE_TYPES)})")


def image_message(rgb: np.ndarray, t_ns: int, frame_id: str = "camera") -> Any:
    """sensor_msgs/msg/Image (rgb8) of an RGB uint8 array."""
    h, w = rgb.shape[:2]
    Image = typestore().types[IMAGE]
    return Image(
        header=header(t_ns, frame_id),
        height=h,
        width=w,
        encoding="rgb8",
        is_bigendian=0,
        step=w * 3,
        data=np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1),
    )


def compressed_message(data: bytes, fmt: str, t_ns: int, frame_id: str = "camera") -> Any:
    """sensor_msgs/msg/CompressedImage of encoded bytes (fmt: "jpeg" or "png")."""
    CompressedImage = typestore().types[COMPRESSED_IMAGE]
    return CompressedImage(
        header=header(t_ns, frame_id),
        format=fmt,
        data=np.frombuffer(data, dtype=np.uint8),
    )


def header(t_ns: int, frame_id: str) -> Any:
    Header, Time = (
        typestore().types["std_msgs/msg/Header"],
        typestore().types["builtin_interfaces/msg/Time"],
    )
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def serialize(msg: Any) -> bytes:
    """A message in CDR (little endian, with its encapsulation header)."""
    return bytes(typestore().serialize_cdr(msg, msg.__msgtype__))


def type_hash(msgtype: str) -> str:
    """ROS 2's type hash of a message type ("RIHS01_<sha256>"), as Jazzy computes it."""
    return typestore().hash_rihs01(msgtype)


def _codec(fmt: str) -> str:
    """The codec a CompressedImage's format names, as images.FORMATS names it (png, jpeg)."""
    codec = fmt.split(";")[-1].strip().split(" ")[0].lower()
    codec = "jpeg" if codec == "jpg" else codec
    if codec not in _CODECS:  # compressedDepth, theora, ...
        raise ValueError(
            f"CompressedImage format {fmt!r} is not readable; readable: jpeg, png "
            "(as image_transport's compressed plugin writes them)"
        )
    return codec


def write_bag(path: str | Path, messages: Iterable[tuple[str, Any, int]]) -> int:
    """A rosbag2 bag in MCAP storage (the default since Iron) at `path`, a folder that must not
    exist yet, of (topic, message, log time in ns); each topic's type is its first message's.
    Returns how many messages it holds."""
    connections: dict[str, Any] = {}
    count = 0
    from rosbags.rosbag2 import StoragePlugin, Writer

    with Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for topic, msg, log_ns in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(
                    topic, msg.__msgtype__, typestore=typestore()
                )
            writer.write(connections[topic], int(log_ns), serialize(msg))
            count += 1
    return count
