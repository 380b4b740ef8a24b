"""The messages on the bus: a name, a version and typed fields for each.

A message is a msgpack map {"schema": name, "v": version, **fields} (a Frame's or an Item's image
rides beside it as the Zenoh payload: bus/codec.py). Fields not listed are
allowed (a newer minor writer may add some) and ignored; listed fields must be present and typed;
optional ones may be absent (an older writer's message) and are typed when present.
Each schema has a size limit: a bigger payload is dropped unread (counted `malformed.<port>.oversized`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

Optional = type(None)


@dataclass(frozen=True)
class Schema:
    name: str
    version: int
    fields: dict[str, type | tuple[type, ...]]
    max_bytes: int = 1 << 20  # larger payloads are refused before they are parsed
    optional: dict[str, type | tuple[type, ...]] = field(default_factory=dict)
    # A reader's view (never published): the messages of these schemas, read by the fields above.
    reads: tuple[str, ...] = ()
    # bytes fields that hold a float32 array (little-endian): numbers in the JSON form (bus/records.py)
    float32: frozenset[str] = frozenset()

    @property
    def accepted(self) -> tuple[str, ...]:
        """The schema names a port of this schema takes."""
        return self.reads or (self.name,)


def _s(
    name: str,
    max_bytes: int = 1 << 20,
    optional: dict | None = None,
    float32: tuple[str, ...] = (),
    **fields,
) -> Schema:
    return Schema(
        f"harvestnet.{name}", 1, fields, max_bytes, optional or {}, float32=frozenset(float32)
    )


MiB = 1 << 20
# Images are the big messages: a raw 4K RGB frame is 24.9 MiB. A model payload holds every
# weight (ResNet-20: 1.1 MiB). A manifest lists up to ~60k item ids. Everything else is control.
IMAGE_MAX, MODEL_MAX, LIST_MAX = 32 * MiB, 64 * MiB, 4 * MiB


NUM = (int, float)

# track: the stretch of one physical object or clip the frame shows (a GTSRB track, a video's
# stretch); frames of one track are near-copies, so the dataset keeps them on one side of train/val.
TRACK = {"track": (str, Optional)}
FRAME = _s(
    "Frame",
    IMAGE_MAX,
    optional=TRACK,
    robot=str,
    round=int,
    seq=int,
    frame_id=str,
    t_ns=int,
    image=bytes,
    format=str,
    shape=list,
    truth=(int, Optional),
)  # truth rides along for the oracle and annotator only
# What a follower's end-of-round marker adds (a source's markers carry none): inference the model
# version it ran and the frames it lost; the sampler what the round's cache must hold (`cached`),
# its cached decisions, evicted ones included (`decided`: the writes the cache writer waits for),
# the frames it lost, and the θ, θ's version and the model version it ran on.
ROUND_VALUES = {
    "cached": int,
    "decided": int,
    "lost": int,
    "threshold": NUM,
    "params_version": int,
    "model_version": int,
}
# event: start|end|done
ROUND = _s("RoundMarker", optional=ROUND_VALUES, robot=str, round=int, event=str, frames=int)


def marker_values(marker: dict) -> dict:
    """The ROUND_VALUES a round marker carries. An older writer's marker carries them in an untyped
    `info` map instead: those of the right type are read from there."""
    info = marker.get("info")
    old = info if isinstance(info, dict) else {}
    values = {}
    for name, types in ROUND_VALUES.items():
        value = marker.get(name, old.get(name))
        if isinstance(value, types) and not isinstance(value, bool):
            values[name] = value
    return values


PREDICTION = _s(
    "Prediction",
    float32=("conf", "embedding"),
    robot=str,
    round=int,
    seq=int,
    frame_id=str,
    label=int,
    conf=bytes,
    embedding=bytes,
    model_version=int,
    truth=(int, Optional),
)  # the frame's truth, passed on for the oracle sampler only
DECISION = _s(
    "Decision",
    optional={"resent": bool},  # sent again by a restarted sampler (stages/sampler.py)
    float32=("conf",),
    robot=str,
    sampler=str,
    round=int,
    seq=int,
    frame_id=str,
    cached=bool,
    score=NUM,
    threshold=NUM,
    params_version=int,
    model_version=int,
    policy=str,
    label=int,
    conf=bytes,
    evicts=(str, Optional),
)  # evicts: a frame cached earlier this round that this one displaces
CACHE_CLOSED = _s(
    "CacheClosed",
    robot=str,
    sampler=str,
    round=int,
    path=str,
    items=int,
    bytes=int,
    targets=(int, Optional),
)
MANIFEST = _s("CacheManifest", LIST_MAX, robot=str, sampler=str, round=int, item_ids=list)
ITEM = _s(
    "Item",
    IMAGE_MAX,
    optional=TRACK,
    robot=str,
    sampler=str,
    round=int,
    item_id=str,
    image=bytes,
    format=str,
    shape=list,
    truth=(int, Optional),
    prediction=dict,
)
ACK = _s("Ack", robot=str, sampler=str, round=int, item_id=str, status=str)
LABELLED = _s(
    "Labelled",
    robot=str,
    sampler=str,
    round=int,
    items=int,
    new_items=int,
    targets=int,
    dataset_version=int,
    dataset_size=int,
)
MODEL = _s(
    "Model",
    MODEL_MAX,
    version=int,
    through_round=int,
    arch=str,
    payload=bytes,
    dataset_version=int,
    metrics=dict,
)
METRICS = _s("Metrics", model_version=int, through_round=int, dataset_version=int, values=dict)
# score: "confidence" (θ on conf[target]) or "distance" (ρ on the median squared L2 distance from a
# frame's embedding to the references: the target images' embeddings under model_version).
PARAMS = _s(
    "Params",
    LIST_MAX,
    version=int,
    through_round=int,
    model_version=int,
    targets=list,
    threshold=NUM,
    method=str,
    fit=dict,
    score=str,
    references=(list, Optional),
)
# a robot stage holds feedback for this round
READY = _s("Ready", stage=str, through_round=int, version=int)
HEARTBEAT = _s(
    "Heartbeat",
    # run: the launcher's run id (which run a tool reached); disk_low: why the stage's storage
    # root has too little room (storage/space.py), while it has
    optional={"run": (str, Optional), "disk_low": (str, Optional)},
    stage=str,
    kind=str,
    host=str,
    pid=int,
    seq=int,
    uptime_s=NUM,
    state=str,
    counters=dict,
)
# What a paced source counts: a frame its consumer has taken (its prediction or its decision).
PROGRESS = Schema(
    "harvestnet.Progress",
    1,
    dict(robot=str, round=int, seq=int, frame_id=str),
    reads=(PREDICTION.name, DECISION.name),
)

ALL = {
    s.name: s
    for s in (
        FRAME,
        ROUND,
        PREDICTION,
        DECISION,
        CACHE_CLOSED,
        MANIFEST,
        ITEM,
        ACK,
        LABELLED,
        MODEL,
        METRICS,
        PARAMS,
        READY,
        HEARTBEAT,
    )
}
