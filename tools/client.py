"""What the bus tools (harvestnet-tap, harvestnet-replay, harvestnet-doctor) share as clients of a
pipeline's router: finding the bus from the topology or --connect, joining it, naming keys by
`stage.port`, receiving without stalling Zenoh's threads, stopping on a signal, and asking which
stages are alive.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import zenoh

from harvestnet import topology
from harvestnet.bus import keys, qos
from harvestnet.bus.codec import MalformedMessage, Wire, decode
from harvestnet.bus.schemas import HEARTBEAT
from harvestnet.bus.session import raw_keys, subscribe_samples, wire_of
from harvestnet.stages import registry
from harvestnet.stages.base import HEARTBEAT_S

STALE_S = 3 * HEARTBEAT_S  # three missed beats
# past this much unprocessed data a tool drops (and counts) instead of growing
MAILBOX_BYTES = 256 * 1024 * 1024


class ToolError(RuntimeError):
    """A one-line reason the command cannot go on."""


# ---- finding and joining the bus ----------------------------------------------------------------


@dataclass(frozen=True)
class Bus:
    pipeline: str
    endpoints: list[str]  # the router's
    topo: topology.Topology | None  # None with --connect: shorthands then match any host
    config: dict[str, Any]  # raw Zenoh keys from the topology (TLS, ...)


def add_bus_args(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group("where the bus is")
    g.add_argument(
        "--topology", help="the pipeline's topology file (default: topology.yaml, unless --connect)"
    )
    g.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a topology value"
    )
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="a Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (instead of the topology's)",
    )
    g.add_argument(
        "--pipeline", help="the pipeline name (required with --connect and no --topology)"
    )
    g.add_argument(
        "--connect-timeout",
        type=float,
        default=3.0,
        metavar="S",
        help="how long to wait for a router to answer (default 3)",
    )


def bus_from_args(args: argparse.Namespace) -> Bus:
    topo = None
    if args.topology or not args.connect:
        topo = topology.load(args.topology or "topology.yaml", args.set)
    pipeline = args.pipeline or (topo.pipeline if topo else None)
    if pipeline is None:
        raise ToolError("--connect needs --pipeline NAME (or --topology FILE)")
    if args.connect:
        endpoints = args.connect
    else:
        endpoints = topo.model.zenoh.router_endpoints
    return Bus(pipeline, endpoints, topo, tool_config(topo) if topo else {})


def tool_config(topo: topology.Topology) -> dict[str, Any]:
    """The tools connect with zenoh.config alone (no host's own keys), its file paths made absolute."""
    return {raw.key: raw.value for raw in raw_keys(topo, None)}


def client_config(bus: Bus, timeout_s: float) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5(
        "scouting/multicast/enabled", "false"
    )  # like the stages: links come from the topology
    cfg.insert_json5("timestamping/enabled", "true")  # replay's state publishers cache by timestamp
    cfg.insert_json5("connect/endpoints", json.dumps(bus.endpoints))
    cfg.insert_json5(
        "connect/timeout_ms", json.dumps(int(timeout_s * 1000))
    )  # keep trying a router that is starting
    # Zenoh 1.10's implicit shared-memory path (messages over 3 KB between processes on one host)
    # lost bursts of reliable frames here (docs/tools.md); the tools' own links go over TCP.
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    for key, value in bus.config.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def open_client(bus: Bus, timeout_s: float) -> zenoh.Session:
    try:
        return zenoh.open(client_config(bus, timeout_s))
    except zenoh.ZError:
        raise ToolError(
            f"no Zenoh router answered at {', '.join(bus.endpoints)} within {timeout_s:g} s"
        ) from None


def resolve(expr: str, bus: Bus) -> str:
    """A key expression, or the shorthand `stage.port` / `stage/port` (checked against the topology)."""
    if not expr.startswith(keys.ROOT + "/"):
        stage, sep, port = expr.partition("." if "/" not in expr else "/")
        if sep and "/" not in port:
            expr = _shorthand(stage, port, bus)
    try:
        zenoh.KeyExpr(expr)
    except zenoh.ZError:
        raise ToolError(f"{expr!r} is not a valid key expression") from None
    return expr


def _shorthand(stage: str, port: str, bus: Bus) -> str:
    if bus.topo is None or "*" in stage + port:
        return f"{keys.ROOT}/{bus.pipeline}/*/{stage}/{port}"
    st = bus.topo.stages.get(stage)
    if st is None:
        raise ToolError(f"no stage named {stage!r}; stages: {', '.join(bus.topo.stages)}")
    ports = [*st.outputs, keys.HEARTBEAT]  # its liveliness token is no publication: see `list`
    if port not in ports:
        raise ToolError(
            f"stage {stage!r} ({st.kind}) publishes no {port!r}; it publishes: {', '.join(ports)}"
        )
    key = keys.port_key(bus.pipeline, st.host, stage, port)
    per_robot = port in st.outputs and registry.kind(st.kind).OUTPUTS[port].per_robot
    return keys.robot_key(key, "*") if per_robot else key  # every robot's share


# ---- receiving ------------------------------------------------------------------------------------


class Received(NamedTuple):
    key: str
    payload: Wire  # len(): all its bytes
    recv_ns: int  # wall clock when it arrived here
    stamp_ns: int | None  # the publisher's Zenoh timestamp, if its session stamps


class Mailbox:
    """Zenoh callbacks only append here and the main thread does the work: a slow callback would
    stall every stream of the session. Not a stage's Inbox (per-port rings of decoded input): one
    queue for any keys, each sample with its arrival and Zenoh time, bounded in bytes, so a tool
    that falls behind (a recording of frames) drops, counted, instead of growing."""

    def __init__(self, max_bytes: int = MAILBOX_BYTES):
        self._items: deque[Received] = deque()
        self._cv = threading.Condition()
        self._bytes = 0
        self._max_bytes = max_bytes
        self.dropped = 0

    def callback(
        self, accept: Callable[[str], bool] = lambda key: True
    ) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            if not accept(key):
                return
            stamp = sample.timestamp
            item = Received(
                key,
                wire_of(sample),
                time.time_ns(),
                stamp.get_time_as_ntp64().as_nanos() if stamp else None,
            )
            with self._cv:
                if self._bytes + len(item.payload) > self._max_bytes:
                    self.dropped += 1
                    return
                self._items.append(item)
                self._bytes += len(item.payload)
                self._cv.notify()

        return on_sample

    def get(self, timeout: float) -> Received | None:
        with self._cv:
            if not self._items:
                self._cv.wait(timeout)
            if not self._items:
                return None
            item = self._items.popleft()
            self._bytes -= len(item.payload)
            return item


class Stopper:
    """SIGINT/SIGTERM end the command's loop; the command then cleans up and exits normally."""

    def __init__(self) -> None:
        self.event = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.event.set())

    def __bool__(self) -> bool:
        return self.event.is_set()


# ---- who is on the bus ----------------------------------------------------------------------------


def live_stages(
    session: zenoh.Session, bus: Bus, wait_s: float, stop: Stopper
) -> list[dict[str, Any]]:
    """Liveliness tokens joined with each stage's last heartbeat.

    A stopped process cannot answer the heartbeat history query while the router still holds its
    token (until the lease runs out), so a token without a beat within `wait_s` is STALE too.
    """
    replies = session.liveliness().get(
        keys.pipeline_wildcard(bus.pipeline, keys.ALIVE), timeout=wait_s
    )
    tokens = {keys.parse(str(r.ok.key_expr))[1:3] for r in replies if r.ok}
    mailbox = Mailbox()
    beats_qos = qos.delivery_of(HEARTBEAT)  # each stage's last beat arrives at once
    sub = subscribe_samples(
        session,
        keys.pipeline_wildcard(bus.pipeline, keys.HEARTBEAT),
        beats_qos.qos,
        mailbox.callback(),
        beats_qos.history,
    )
    beats: dict[tuple[str, str], tuple[dict, float]] = {}
    deadline = time.monotonic() + wait_s
    # once every token has a beat, a moment for beats without a token to arrive too
    settle_at = None
    try:
        while not stop and time.monotonic() < min(deadline, settle_at or deadline):
            item = mailbox.get(0.05)
            if item is not None:
                try:
                    beat = decode(item.payload, HEARTBEAT)
                except MalformedMessage:
                    continue
                age = (time.time_ns() - (item.stamp_ns or item.recv_ns)) / 1e9
                beats[keys.parse(item.key)[1:3]] = (beat, age)
            if settle_at is None and tokens and tokens <= beats.keys():
                settle_at = time.monotonic() + 0.2
    finally:
        sub.undeclare()
    order = list(bus.topo.stages) if bus.topo else []
    rows = [
        _row(host, stage, (host, stage) in tokens, beats.get((host, stage)), bus)
        for host, stage in tokens | beats.keys()
    ]
    return sorted(
        rows,
        key=lambda r: (
            order.index(r["stage"]) if r["stage"] in order else len(order),
            r["host"],
            r["stage"],
        ),
    )


def _row(
    host: str, stage: str, token: bool, beat: tuple[dict, float] | None, bus: Bus
) -> dict[str, Any]:
    msg, age = beat if beat else ({}, None)
    known = bus.topo.stages.get(stage) if bus.topo else None
    if not token:
        status = "gone"  # a beat but no token: the stage is closing (or the beat is a replayed one)
    elif age is None or age > STALE_S:
        status = "STALE"
    else:
        status = "ok"
    return {
        "stage": stage,
        "host": host,
        "kind": msg.get("kind") or (known.kind if known else None),
        "status": status,
        "state": msg.get("state"),
        "pid": msg.get("pid"),
        "uptime_s": msg.get("uptime_s"),
        "heartbeat_age_s": None if age is None else round(age, 3),
        "token": token,
        "counters": msg.get("counters", {}),
    }
