"""harvestnet-tap foxglove on a real router, as a process of its own: a WebSocket client, as the
Foxglove app is one, checks the channels it advertises and receives frames, decisions, θ and
metrics that this test publishes on the bus."""

import asyncio
import json
import re
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import websockets
from conftest import ROOT, Client, Running, start_router
from foxglove.messages import CompressedImage, RawImage, Timestamp

from harvestnet.bus import keys, records, schemas
from harvestnet.bus.codec import encode, encode_batch
from harvestnet.images import encode_image

TAP = ("-m", "harvestnet.tools.tap", "foxglove")
# What foxglove-sdk 0.30's server speaks (it refuses a client that offers only foxglove.websocket.v1).
SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # a binary frame: opcode, u32 subscription id, u64 log time, the message
# foxglove-sdk (0.30, and its main branch) sends a new channel's advertisement before it records the
# channel as advertised to the client: a client that subscribes at once may be refused with this
# status. A client subscribes again (docs/tools.md).
UNKNOWN = re.compile(r"Unknown channel ID: (\d+)$")

FRAMES = keys.port_key("demo", "robot-1", "source-robot-1", "frames")
RAW_FRAMES = keys.port_key("demo", "robot-2", "source-robot-2", "frames")
DECISIONS = keys.port_key("demo", "robot-1", "sampler-robot-1", "decisions")
PARAMS = keys.port_key("demo", "cloud", "tuner", "params")
METRICS = keys.port_key("demo", "cloud", "trainer", "metrics")
JUNK = keys.port_key("demo", "robot-1", "junk", "out")

rng = np.random.default_rng(0)
PNG = encode_image(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8), "png")
RAW = rng.integers(
    0, 256, (16, 24, 3), dtype=np.uint8
)  # not square: width and height must not swap
THETA = 0.42


def frame(robot: str, seq: int, image: bytes, fmt: str, shape: list[int]) -> dict:
    return dict(
        robot=robot,
        round=0,
        seq=seq,
        frame_id=f"{robot}-r0-{seq:06d}",
        t_ns=time.time_ns(),
        image=image,
        format=fmt,
        shape=shape,
        truth=3,
    )


def decision(seq: int) -> dict:
    return dict(
        robot="robot-1",
        sampler="sampler-robot-1",
        round=0,
        seq=seq,
        frame_id=f"robot-1-r0-{seq:06d}",
        cached=seq % 2 == 0,
        score=0.8,
        threshold=THETA,
        params_version=1,
        model_version=0,
        policy="threshold",
        label=3,
        conf=np.array([0.1, 0.05, 0.05, 0.8], np.float32).tobytes(),
        evicts=None,
    )


@pytest.fixture
def bus(router_endpoint):
    """A Zenoh router process of its own (no topology: nothing to validate, no torch to import)
    and a client session on it: (its endpoint, the session)."""
    router = start_router(router_endpoint)
    client = None
    try:
        client = Client(router_endpoint, wait_s=10)
        yield router_endpoint, client
    finally:
        if client is not None:
            client.close()
        router.terminate()
        router.wait(timeout=10)


class Traffic(threading.Thread):
    """Every 50 ms: a png and a raw frame, two decisions in one batch (as the sampler sends a model
    call's), a round's metrics and a payload that is no message of ours."""

    def __init__(self, client: Client):
        super().__init__(daemon=True)
        self.pubs = {
            key: client.publisher(key, qos)
            for key, qos in (
                (FRAMES, "frames"),
                (RAW_FRAMES, "frames"),
                (DECISIONS, "stream"),
                (METRICS, "stream"),
                (JUNK, "stream"),
            )
        }
        self.frames: dict[int, dict] = {}  # by t_ns: what a received image must be
        self.done = threading.Event()

    def run(self) -> None:
        seq = 0
        while not self.done.wait(0.05):
            for key, robot, image, fmt, shape in (
                (FRAMES, "robot-1", PNG, "png", [32, 32, 3]),
                (RAW_FRAMES, "robot-2", RAW.tobytes(), "raw", list(RAW.shape)),
            ):
                msg = frame(robot, seq, image, fmt, shape)
                self.frames[msg["t_ns"]] = msg
                self.pubs[key].put(encode(schemas.FRAME, **msg))
            self.pubs[DECISIONS].put(
                encode_batch(schemas.DECISION, [decision(seq), decision(seq + 1)])
            )
            self.pubs[METRICS].put(
                encode(
                    schemas.METRICS,
                    model_version=1,
                    through_round=0,
                    dataset_version=7,
                    values={"accuracy": 0.75, "target_f1": 0.5},
                )
            )
            self.pubs[JUNK].put(b"\xc1 not msgpack")
            seq += 2


async def watch(port: int, wanted: dict[str, int], timeout: float = 10.0):
    """Connect, subscribe to the wanted topics as they are advertised, and collect messages until
    each has its count: (advertised channels by topic, [(log time, message)] by topic)."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        channels: dict[str, dict] = {}
        topic_of: dict[int, str] = {}  # by subscription id
        got: dict[str, list] = {topic: [] for topic in wanted}
        end = time.monotonic() + timeout
        while any(len(got[t]) < n for t, n in wanted.items()):
            try:
                data = await asyncio.wait_for(ws.recv(), max(0.0, end - time.monotonic()))
            except TimeoutError:
                short = {t: f"{len(got[t])} of {n}" for t, n in wanted.items() if len(got[t]) < n}
                raise AssertionError(f"within {timeout:g} s: {short}") from None
            if isinstance(data, str):
                op = json.loads(data)
                if op["op"] == "advertise":
                    new = [c for c in op["channels"] if c["topic"] in wanted]
                elif op["op"] == "status" and (refused := UNKNOWN.match(op["message"])):
                    new = [c for c in channels.values() if c["id"] == int(refused.group(1))]
                else:
                    continue
                subscriptions = []
                for channel in new:
                    channels[channel["topic"]] = channel
                    topic_of[len(topic_of) + 1] = channel["topic"]
                    subscriptions.append({"id": len(topic_of), "channelId": channel["id"]})
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
            elif data[0] == MESSAGE_DATA:
                subscription, log_time = struct.unpack_from("<IQ", data, 1)
                got[topic_of[subscription]].append((log_time, data[13:]))
        return channels, got


def test_foxglove_serves_the_camera_decisions_theta_and_metrics(bus):
    endpoint, client = bus
    # θ is published once, before the tap and the client: they get it as a late joiner would
    client.publisher(PARAMS, "state").put(
        encode(
            schemas.PARAMS,
            version=1,
            through_round=-1,
            model_version=0,
            targets=[3],
            threshold=THETA,
            method="logistic",
            fit={"auc": 1.0},
            score="confidence",
            references=None,
        )
    )
    started_ns = time.time_ns()
    with Running(*TAP, "--port", "0", "--connect", endpoint, "--pipeline", "demo") as tap:
        tap.expect("serving harvestnet/demo/** to Foxglove at ws://127.0.0.1:", timeout=15)
        port = int(re.search(r"ws://127\.0\.0\.1:(\d+)", tap.out).group(1))
        traffic = Traffic(client)
        traffic.start()
        try:
            wanted = {FRAMES: 1, RAW_FRAMES: 1, DECISIONS: 2, PARAMS: 1, METRICS: 1}
            channels, got = asyncio.run(watch(port, wanted))
        finally:
            traffic.done.set()
            traffic.join(timeout=5)
        assert tap.stop(timeout=15) == 0, tap.out  # Ctrl-C
    assert {t: (c["schemaName"], c["encoding"]) for t, c in channels.items()} == {
        FRAMES: ("foxglove.CompressedImage", "protobuf"),
        RAW_FRAMES: ("foxglove.RawImage", "protobuf"),
        DECISIONS: ("harvestnet.Decision", "json"),
        PARAMS: ("harvestnet.Params", "json"),
        METRICS: ("harvestnet.Metrics", "json"),
    }
    for topic, schema in ((DECISIONS, schemas.DECISION), (PARAMS, schemas.PARAMS)):
        assert channels[topic]["schemaEncoding"] == "jsonschema"
        assert json.loads(channels[topic]["schema"]) == records.record_schema(schema)[1]

    # an image at its own stamp, its bytes as published (the SDK's encoding of the same fields)
    log_time, data = got[FRAMES][0]
    sent = traffic.frames[log_time]
    stamp = Timestamp(log_time // 1_000_000_000, log_time % 1_000_000_000)
    assert (
        data
        == CompressedImage(
            timestamp=stamp, frame_id=sent["frame_id"], data=PNG, format="png"
        ).encode()
    )
    log_time, data = got[RAW_FRAMES][0]
    sent = traffic.frames[log_time]
    stamp = Timestamp(log_time // 1_000_000_000, log_time % 1_000_000_000)
    assert (
        data
        == RawImage(
            timestamp=stamp,
            frame_id=sent["frame_id"],
            width=24,
            height=16,
            encoding="rgb8",
            step=72,
            data=RAW.tobytes(),
        ).encode()
    )

    # each decision of a batch a message of its own, at the publisher's Zenoh time
    (t1, first), (t2, second) = got[DECISIONS][:2]
    first, second = json.loads(first), json.loads(second)
    assert (first["score"], first["threshold"]) == (0.8, THETA)
    assert second["seq"] == first["seq"] + 1 and first["seq"] % 2 == 0
    assert started_ns < t1 <= t2 < time.time_ns()
    assert first == records.to_record(
        decision(first["seq"]) | {"schema": schemas.DECISION.name, "v": 1}
    )
    assert json.loads(got[PARAMS][0][1])["threshold"] == THETA
    assert json.loads(got[METRICS][0][1])["values"]["target_f1"] == 0.5

    # the summary on exit, the junk counted and dropped
    summary = re.search(r"served (\d+) messages on (\d+) keys .*; skipped (\d+) malformed", tap.out)
    assert summary, tap.out
    served, served_keys, malformed = map(int, summary.groups())
    assert served_keys == 5 and served >= 7 and malformed >= 1
    assert re.search(rf"^ +\d+  {re.escape(DECISIONS)}$", tap.out, re.M)


def test_a_port_in_use_is_one_clear_line(bus):
    endpoint, _ = bus
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = subprocess.run(
            [
                sys.executable,
                *TAP,
                "--port",
                str(port),
                "--connect",
                endpoint,
                "--pipeline",
                "demo",
            ],
            capture_output=True,
            text=True,
            timeout=30,
            cwd=ROOT,
        )
    assert done.returncode == 1
    assert done.stderr.splitlines() == [
        f"[bus] {endpoint}, pipeline demo, run not known (from --connect)",
        f"error: cannot serve Foxglove on 127.0.0.1:{port}: Address already in use (os error 98)",
    ]
