"""How each message schema travels on the bus: its quality of service and, for state, how many of
its latest samples a late joiner is handed. One table, read by the stages' ports (bus.session.Port),
by harvestnet-tap record and by harvestnet-replay, so a recording replays as its stages sent it.

- frames: latest-wins. The publisher drops under congestion; the reader keeps a small ring.
- stream: reliable and in order.
- state:  reliable, versioned, and delivered to late joiners: the publisher caches its last
          `history` samples and a subscriber started later queries them at once (Zenoh's advanced
          pub/sub).

A frame source paced by its consumer publishes its frames as stream instead (it must lose none);
that is a choice of one run, made where the stage runs (FrameSource.output_qos, replay --rate 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from harvestnet.bus import schemas

QoS = Literal["frames", "stream", "state"]


@dataclass(frozen=True)
class Delivery:
    qos: QoS
    history: int = 1  # state: how many of the latest samples a late joiner (a restarted stage) gets


# Two: the source's `done` follows its last round's `end` at once, and a replay must hold that `end`.
MARKER_HISTORY = 2
# The last few rounds' announcements are replayed: a restarted trainer learns which caches are
# labelled already (one `labelled` per cache; a handful of rounds of several samplers), and a
# launcher whose host was cut off the metrics of the models trained meanwhile (its round table
# waits for each round's).
ROUNDS_HISTORY = 32

_STREAM, _STATE = Delivery("stream"), Delivery("state")
BY_SCHEMA: dict[str, Delivery] = {
    schemas.FRAME.name: Delivery("frames"),
    schemas.ROUND.name: Delivery("state", MARKER_HISTORY),
    schemas.PREDICTION.name: _STREAM,
    schemas.DECISION.name: _STREAM,
    schemas.CACHE_CLOSED.name: _STREAM,
    schemas.MANIFEST.name: _STREAM,
    schemas.ITEM.name: _STREAM,
    schemas.ACK.name: _STREAM,
    schemas.LABELLED.name: Delivery("state", ROUNDS_HISTORY),
    schemas.MODEL.name: _STATE,
    schemas.METRICS.name: Delivery("state", ROUNDS_HISTORY),
    schemas.PARAMS.name: _STATE,
    schemas.READY.name: _STATE,
    schemas.HEARTBEAT.name: _STATE,
}

# What a subscriber to many keys at once (a recording) asks of each state publisher: the deepest
# history any schema keeps, so each publisher hands over its whole cache, as to its own late joiner.
# (Asked for 1, Zenoh 1.10 hands a wildcard subscriber one sample per publishing session, not per
# publisher: measured here, so a late recording held one of a stage's state values.)
DEEPEST_HISTORY = max(d.history for d in BY_SCHEMA.values())


def delivery_of(schema: schemas.Schema) -> Delivery:
    """How messages of `schema` travel; a reader's view (Progress) travels as the schemas it reads."""
    return BY_SCHEMA[schema.accepted[0]]
