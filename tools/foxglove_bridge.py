"""What `harvestnet-tap foxglove` serves: the bus's messages as the channels of a Foxglove WebSocket
server (foxglove-sdk), one channel per key with the key as its topic, as `record` writes them, so
a layout made on a recording opens the live pipeline too.

- A Frame is its Foxglove image (bus/records.py frame_image) on the SDK's own typed channel:
  png and jpeg as a foxglove.CompressedImage, their bytes as they came; raw RGB as a
  foxglove.RawImage (rgb8).
- Every other message is its JSON form (bus/records.py) with the JSON schema made from
  bus/schemas.py, named as ours (harvestnet.Decision, ...).
- A message is turned into its channel's form only while a client subscribes to the channel.
- A client that subscribes late gets what a stage joining late would (bus/qos.py: the current θ and
  model, the last round markers, ...) and the last ROUNDS_KEPT rounds' metrics, so its plots of θ
  and F1 start full. The SDK sends to every subscriber of a channel: clients already subscribed
  get those messages again, at their first log time.
"""

from __future__ import annotations

import json
import threading
from collections import defaultdict, deque
from typing import Any

import foxglove
from foxglove.channels import CompressedImageChannel, RawImageChannel
from foxglove.messages import CompressedImage, RawImage, Timestamp
from foxglove.websocket import ChannelView, Client, ServerListener

from harvestnet.bus import qos, records
from harvestnet.bus.schemas import ALL, FRAME, METRICS, Schema

ROUNDS_KEPT = 1000  # a trainer's metrics per channel kept for late clients: one per round
_IMAGES = {
    records.COMPRESSED_IMAGE: (CompressedImageChannel, CompressedImage),
    records.RAW_IMAGE: (RawImageChannel, RawImage),
}


def _kept(schema: Schema) -> int:
    """How many of a channel's latest messages a late subscriber gets."""
    if schema is METRICS:
        return ROUNDS_KEPT
    delivery = qos.delivery_of(schema)
    return delivery.history if delivery.qos == "state" else 0


class Bridge(ServerListener):
    """The channels of one foxglove.Context; add() from one thread, the server calls on_subscribe
    from its own."""

    def __init__(self, context: foxglove.Context):
        self._context = context
        # by key and a Frame's Foxglove schema (it depends on the Frame's format); None for others
        self._channels: dict[tuple[str, str | None], Any] = {}
        # by channel id, for the channels a late subscriber gets something of: (channel, messages)
        self._latest: dict[int, tuple[Any, deque[tuple[dict[str, Any], int]]]] = {}
        self._lock = threading.Lock()
        self.counts: dict[str, int] = defaultdict(int)

    def add(self, key: str, msg: dict[str, Any], log_ns: int) -> None:
        """Serves one decoded message at `log_ns`; ValueError (nothing served) for a Frame that is
        no image."""
        schema = ALL[msg["schema"]]
        image = records.frame_image(msg) if schema is FRAME else None
        channel = self._channel(key, schema, image[0] if image else None)
        with self._lock:
            if channel.id() in self._latest:
                self._latest[channel.id()][1].append((msg, log_ns))
        if channel.has_sinks():
            self._log(channel, msg, image, log_ns)
        self.counts[key] += 1

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            served, latest = self._latest.get(channel.id, (None, ()))
            latest = list(latest)
        for msg, log_ns in latest:
            self._log(served, msg, None, log_ns)

    def _channel(self, key: str, schema: Schema, image: str | None):
        found = self._channels.get((key, image))
        if found is None:
            if image:
                found = _IMAGES[image][0](key, context=self._context)
            else:
                name, body = records.record_schema(schema)
                found = foxglove.Channel(
                    key,
                    schema=foxglove.Schema(
                        name=name, encoding="jsonschema", data=json.dumps(body).encode()
                    ),
                    message_encoding="json",
                    context=self._context,
                )
            kept = _kept(schema)
            if kept:
                with self._lock:
                    self._latest[found.id()] = (found, deque(maxlen=kept))
            self._channels[key, image] = found
        return found

    @staticmethod
    def _log(channel, msg: dict[str, Any], image: tuple | None, log_ns: int) -> None:
        if msg["schema"] == FRAME.name:
            name, fields = image or records.frame_image(msg)
            stamp = fields["timestamp"]
            message = _IMAGES[name][1](
                **{**fields, "timestamp": Timestamp(stamp["sec"], stamp["nsec"])}
            )
            channel.log(message, log_time=log_ns)
        else:
            body = json.dumps(records.to_record(msg), separators=(",", ":")).encode()
            channel.log(body, log_time=log_ns)
