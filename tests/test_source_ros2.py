"""rmw_zenoh's wire format (harvestnet/rmw_zenoh.py): its keys and its attachment."""

import pytest
import zenoh
from zenoh.ext import Int64, z_serialize

from harvestnet import rmw_zenoh, ros2

TOPIC = "/camera/image_raw"
GID = bytes(range(16))


def test_keys_are_rmw_zenohs():
    h = ros2.type_hash(ros2.IMAGE)
    key = rmw_zenoh.topic_key(0, TOPIC, ros2.IMAGE, h)
    assert key == f"0/camera/image_raw/sensor_msgs::msg::dds_::Image_/{h}"
    assert h.startswith("RIHS01_") and len(h) == len("RIHS01_") + 64
    parsed = rmw_zenoh.parse_topic_key(key)
    assert (parsed.domain_id, parsed.topic, parsed.msgtype, parsed.type_hash) == (
        0,
        TOPIC,
        ros2.IMAGE,
        h,
    )
    assert rmw_zenoh.topic_subscription(7, "camera/image_raw") == "7/camera/image_raw/*/*"
    sub = zenoh.KeyExpr(rmw_zenoh.topic_subscription(0, TOPIC))
    assert sub.intersects(zenoh.KeyExpr(key))
    # another topic below this one, or another domain, is not heard
    assert not sub.intersects(zenoh.KeyExpr(rmw_zenoh.topic_key(0, TOPIC + "/x", ros2.IMAGE, h)))
    assert not sub.intersects(zenoh.KeyExpr(rmw_zenoh.topic_key(1, TOPIC, ros2.IMAGE, h)))
    for bad in ("camera/image_raw/T/H", "0/T/H", "0/a//T/H"):
        with pytest.raises(ValueError):
            rmw_zenoh.parse_topic_key(bad)
    with pytest.raises(ValueError, match="not an rmw_zenoh type name"):
        rmw_zenoh.ros_type("sensor_msgs/msg/Image")
    for bad in ("/camera//image", "/camera/image/", "/2d/image", "~/image", "/{ns}/image", ""):
        with pytest.raises(ValueError, match="not a ROS 2 topic name"):
            rmw_zenoh.topic_name(bad)


def test_the_attachment_is_zenoh_ext_serialization_of_seq_stamp_and_gid():
    a = rmw_zenoh.Attachment(5, -2, GID)
    # Zenoh's own serializer writes what rmw_zenoh's (zenoh-cpp's) does for (int64, int64, array)
    assert a.to_bytes() == z_serialize((Int64(5), Int64(-2), GID)).to_bytes()
    assert len(a.to_bytes()) == 33
    assert rmw_zenoh.Attachment.parse(a.to_bytes()) == a
    assert rmw_zenoh.Attachment.parse(a.to_bytes() + b"later") == a
    good = a.to_bytes()
    for bad, why in [
        (None, "no attachment"),
        (good[:32], "32 bytes"),
        (good[:16] + b"\x0f" + good[17:], "gid is 15 bytes"),
    ]:
        with pytest.raises(ValueError, match=why):
            rmw_zenoh.Attachment.parse(bad)
