"""What the bus tools (harvestnet-tap, harvestnet-replay, harvestnet-doctor) share as clients of a
pipeline's router: finding the bus from the topology or --connect, joining it, naming keys by
`stage.port`, receiving without stalling Zenoh's threads, stopping on a signal, and asking which
stages are alive.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import zenoh

from harvestnet import topology
from harvestnet.bus import keys, qos
from harvestnet.bus.codec import MalformedMessage, Wire, decode
from harvestnet.bus.schemas import HEARTBEAT
from harvestnet.bus.session import raw_keys, subscribe_samples, wire_of
from harvestnet.stages import registry
from harvestnet.stages.base import HEARTBEAT_S
from harvestnet.storage import layout
from harvestnet.storage.files import write_atomic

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
    run: str | None = None  # the launched run's id, where its bus facts were found
    found: str = "the topology"  # where the tool learned all this, for its first line
    run_hosts: tuple[str, ...] = ()  # the hosts whose stages that run's launcher started

    def describe(self) -> str:
        run = f"run {self.run}" if self.run else "run not known"
        return f"{', '.join(self.endpoints)}, pipeline {self.pipeline}, {run} (from {self.found})"


# ---- bus facts: what a running launcher tells the tools ----

BUS_ENV = "HARVESTNET_BUS"  # a bus facts file (or the storage root holding one)


def write_bus_facts(topo: topology.Topology, run_id: str, hosts: list[str]) -> Path:
    """The launcher's: its router's endpoints as the tools reach them (overrides applied), the
    pipeline, the run and the hosts whose stages it started (each host's launcher has a run of
    its own), and the topology, where tools beside the topology find them."""
    path = layout.bus_facts_path(topo.storage_root)
    facts = {
        "pipeline": topo.pipeline,
        "endpoints": topo.model.zenoh.router_endpoints,
        "run": run_id,
        "launcher_pid": os.getpid(),
        "host": socket.gethostname(),
        "topology": str(topo.path.resolve()),
        "hosts": sorted(hosts),
        "overrides": list(topo.overrides),
        "config": tool_config(topo),
    }
    write_atomic(path, json.dumps(facts, indent=2).encode())
    return path


def read_bus_facts(path: Path) -> dict | None:
    """The facts of a launcher that is still running (None when the file is not there, or its
    launcher has gone); a ToolError for a file that is not bus facts."""
    if path.is_dir():
        path = layout.bus_facts_path(path)
    try:
        facts = json.loads(path.read_text())
        pid, host = int(facts["launcher_pid"]), facts["host"]
        facts["pipeline"], facts["endpoints"], facts["run"]  # noqa: B018 - each is required
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ToolError(f"{path} is not a launcher's bus facts ({exc})") from None
    if host == socket.gethostname() and not _alive(pid):
        return None  # a launcher that was killed left it: its router is gone too
    return facts


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        pass
    return True


def add_bus_args(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group("where the bus is")
    g.add_argument(
        "--bus",
        metavar="FILE",
        help=f"a running launcher's bus facts (<storage root>/bus.json, or that folder); also {BUS_ENV}",
    )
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
    """Where the bus is: `--bus` / HARVESTNET_BUS (a running launcher's facts), else `--connect`,
    else the topology, with the facts its running launcher left beside its storage (so a port
    given to the launcher with --set need not be given again)."""
    named = getattr(args, "bus", None) or os.environ.get(BUS_ENV)
    if named:
        facts = read_bus_facts(Path(named))
        if facts is None:
            raise ToolError(f"no running launcher's bus facts at {named}")
        return _bus_of(facts, named)
    topo = None
    if args.topology or not args.connect:
        topo = topology.load(args.topology or "topology.yaml", args.set)
    pipeline = args.pipeline or (topo.pipeline if topo else None)
    if pipeline is None:
        raise ToolError("--connect needs --pipeline NAME (or --topology FILE)")
    if args.connect:
        return Bus(
            pipeline, args.connect, topo, tool_config(topo) if topo else {}, found="--connect"
        )
    return bus_of_topology(topo)


def bus_of_topology(topo: topology.Topology) -> Bus:
    """The topology's bus; its router's endpoints as its running launcher gave them, if one runs
    beside it (with the run's id)."""
    facts_path = layout.bus_facts_path(topo.storage_root)
    facts = read_bus_facts(facts_path)
    if facts is not None and facts["pipeline"] == topo.pipeline:
        return Bus(
            topo.pipeline,
            facts["endpoints"],
            topo,
            tool_config(topo),
            facts["run"],
            str(facts_path),
        )
    endpoints = topo.model.zenoh.router_endpoints
    return Bus(topo.pipeline, endpoints, topo, tool_config(topo), found=str(topo.path))


def _bus_of(facts: dict, named: str) -> Bus:
    path = Path(facts.get("topology", ""))
    topo = topology.load(path, facts.get("overrides", [])) if path.is_file() else None
    return Bus(
        facts["pipeline"],
        facts["endpoints"],
        topo,
        facts.get("config", {}),
        facts["run"],
        named,
        tuple(facts.get("hosts", ())),
    )


def announce(bus: Bus) -> None:
    """Every tool's first line (on stderr, so stdout stays the data): which bus it reached."""
    print(f"[bus] {bus.describe()}", file=sys.stderr, flush=True)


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
    session: zenoh.Session, bus: Bus, wait_s: float, stop: Stopper | None = None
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
        while not stop and time.monotonic() < min(deadline, settle_at or deadline):  # None: never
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
    elif msg.get("disk_low"):
        status = "DISK LOW"  # alive, but its writes are held: the pipeline waits for room
    else:
        status = "ok"
    return {
        "stage": stage,
        "host": host,
        "kind": msg.get("kind") or (known.kind if known else None),
        "status": status,
        "state": msg.get("state"),
        "pid": msg.get("pid"),
        "run": msg.get("run"),
        "uptime_s": msg.get("uptime_s"),
        "heartbeat_age_s": None if age is None else round(age, 3),
        "token": token,
        "counters": msg.get("counters", {}),
        "disk_low": msg.get("disk_low"),
    }
