"""harvestnet-tap: look at a running pipeline's bus — which stages are alive, what they publish,
how fast — and record it to MCAP. The tap is a Zenoh client of the pipeline's router and only
listens; what attaching it costs the pipeline is measured in docs/tools.md.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import signal
import statistics
import sys
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import zenoh
import zenoh.ext as zx
from mcap.writer import Writer

from harvestnet import topology
from harvestnet.bus import keys
from harvestnet.bus.codec import MalformedMessage, decode, decode_all, schema_of
from harvestnet.bus.schemas import ALL, FRAME, HEARTBEAT, Schema
from harvestnet.bus.session import raw_keys
from harvestnet.stages import registry
from harvestnet.stages.base import HEARTBEAT_S

STALE_S = 3 * HEARTBEAT_S  # three missed beats
FLOAT32_FIELDS = ("conf", "embedding")  # bytes fields that carry float32 arrays (bus/schemas.py)
SHORT_FLOATS = 8  # float arrays up to this long are printed in full
MAILBOX_BYTES = (
    256 * 1024 * 1024
)  # past this much unprocessed data the tap drops (and counts) instead of growing
BYTES_TAG = "$base64"  # bytes outside a schema's bytes fields, in JSON: {"$base64": "..."}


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
    # lost bursts of reliable frames here (docs/tools.md); the tap's own link goes over TCP.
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
    payload: bytes
    recv_ns: int  # wall clock when it arrived here
    stamp_ns: int | None  # the publisher's Zenoh timestamp, if its session stamps


class Mailbox:
    """Zenoh callbacks only append here and the main thread does the work: a slow callback would
    stall every stream of the session. Bounded in bytes, so a tap that falls behind drops (counted)."""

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
                sample.payload.to_bytes(),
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


def subscribe(session: zenoh.Session, expr: str, on_sample, *, history: bool):
    """With history, the last value of every state publisher (model, θ, heartbeats) arrives at once."""
    if history:
        return zx.declare_advanced_subscriber(
            session,
            expr,
            on_sample,
            history=zx.HistoryConfig(detect_late_publishers=True, max_samples=1),
        )
    return session.declare_subscriber(expr, on_sample)


def decode_any(payload: bytes) -> tuple[list[dict[str, Any]], int]:
    """Any of our messages, one or a batch (bus/codec.py), checked against its own schema: (the
    messages, how many in the batch were malformed). A payload that is not ours raises MalformedMessage."""
    name = schema_of(payload)
    if name is None:
        raise MalformedMessage("unknown", "not a harvestnet message")
    messages, malformed = decode_all(payload, ALL[name])
    return messages, len(malformed)


def message_count(payload: bytes) -> int:
    """Messages in a payload, for rates: a batch counts as its messages. Big payloads (frames,
    models) are never batched and are not parsed to find out."""
    if len(payload) > 1 << 16:
        return 1
    try:
        return len(decode_any(payload)[0]) or 1
    except MalformedMessage:
        return 1


class Stopper:
    """SIGINT/SIGTERM end the command's loop; the command then cleans up and exits normally."""

    def __init__(self) -> None:
        self.event = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.event.set())

    def __bool__(self) -> bool:
        return self.event.is_set()


# ---- showing messages -----------------------------------------------------------------------------


def size(n: float) -> str:
    for unit, scale in (("MB", 1e6), ("KB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n:.0f} B"


def summarise_bytes(field: str, value: bytes, msg: dict[str, Any]) -> str:
    if field == "image" and "format" in msg:
        shape = "x".join(str(d) for d in msg.get("shape") or [])
        return f"<{msg['format']}{' ' + shape if shape else ''}, {size(len(value))}>"
    if field in FLOAT32_FIELDS and len(value) % 4 == 0:
        floats = np.frombuffer(value, dtype=np.float32)
        if len(floats) <= SHORT_FLOATS:
            return "[" + ", ".join(f"{x:.3g}" for x in floats) + "]"
        return f"<{len(floats)} float32>"
    return f"<{len(value)} bytes>"


def human_lines(item: Received) -> list[str]:
    """One line per message (a batch gives several)."""
    stamp = (
        time.strftime("%H:%M:%S", time.localtime(item.recv_ns / 1e9))
        + f".{item.recv_ns // 1_000_000 % 1000:03d}"
    )
    try:
        messages, malformed = decode_any(item.payload)
    except MalformedMessage:
        return [f"{stamp} {item.key} <malformed: {len(item.payload)} bytes>"]
    lines = []
    for msg in messages:
        fields = " ".join(
            f"{k}={summarise_bytes(k, v, msg) if isinstance(v, bytes) else json.dumps(v, ensure_ascii=False)}"
            for k, v in msg.items()
            if k not in ("schema", "v")
        )
        lines.append(f"{stamp} {item.key} {msg['schema'].removeprefix('harvestnet.')} {fields}")
    return lines + [f"{stamp} {item.key} <malformed: {malformed} message(s) of a batch>"] * bool(
        malformed
    )


def json_lines(item: Received) -> list[str]:
    at = {"key": item.key, "t": item.recv_ns / 1e9}
    try:
        messages, malformed = decode_any(item.payload)
    except MalformedMessage as exc:
        return [json.dumps({**at, "malformed": len(item.payload), "error": exc.kind})]
    return [json.dumps({**at, "msg": to_json(msg)}) for msg in messages] + [
        json.dumps({**at, "malformed": malformed, "error": "in-batch"})
    ] * bool(malformed)


# ---- the JSON form of a message (echo --json, record, replay) ------------------------------------


def to_json(msg: dict[str, Any]) -> dict[str, Any]:
    """Schema bytes fields as base64 strings; any other bytes tagged, so from_json restores them exactly."""
    fields = ALL[msg["schema"]].fields
    return {
        k: base64.b64encode(v).decode("ascii") if fields.get(k) is bytes else _tag_bytes(v)
        for k, v in msg.items()
    }


def from_json(body: dict[str, Any]) -> dict[str, Any]:
    fields = ALL[body["schema"]].fields
    return {
        k: base64.b64decode(v, validate=True) if fields.get(k) is bytes else _untag_bytes(v)
        for k, v in body.items()
    }


def _tag_bytes(value: Any) -> Any:
    if isinstance(value, bytes):
        return {BYTES_TAG: base64.b64encode(value).decode("ascii")}
    if isinstance(value, dict):
        return {k: _tag_bytes(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_tag_bytes(v) for v in value]
    return value


def _untag_bytes(value: Any) -> Any:
    if isinstance(value, dict):
        if value.keys() == {BYTES_TAG}:
            return base64.b64decode(value[BYTES_TAG], validate=True)
        return {k: _untag_bytes(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_untag_bytes(v) for v in value]
    return value


def to_record(msg: dict[str, Any]) -> dict[str, Any]:
    """What record writes: the JSON form; a Frame also as a foxglove.CompressedImage (its frame_id
    and format already are), with the image under `data` and a timestamp from t_ns."""
    body = to_json(msg)
    if msg["schema"] == FRAME.name:
        body["data"] = body.pop("image")
        body["timestamp"] = {
            "sec": msg["t_ns"] // 1_000_000_000,
            "nsec": msg["t_ns"] % 1_000_000_000,
        }
    return body


def from_record(body: dict[str, Any]) -> dict[str, Any]:
    """The message a recorded JSON body was made from (inverse of to_record)."""
    if body.get("schema") == FRAME.name:
        body = {k: v for k, v in body.items() if k not in ("data", "timestamp")} | {
            "image": body["data"]
        }
    return from_json(body)


# Foxglove recognises an image only by this schema name; our own name is the JSON schema's title
# and every message's "schema" field.
FOXGLOVE_IMAGE = "foxglove.CompressedImage"
_JSON_TYPES = {
    str: "string",
    int: "integer",
    float: "number",
    bool: "boolean",
    list: "array",
    dict: "object",
    type(None): "null",
}
_BASE64 = {"type": "string", "contentEncoding": "base64"}
_TIME = {
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}


def record_schema(schema: Schema) -> tuple[str, dict[str, Any]]:
    """(MCAP schema name, JSON schema) of a message type as record writes it."""
    props: dict[str, Any] = {"schema": {"const": schema.name}, "v": {"const": schema.version}}
    for field, types in (schema.fields | schema.optional).items():
        props[field] = dict(_BASE64) if types is bytes else _json_type(types)
    name = schema.name
    if schema is FRAME:
        props["data"] = props.pop("image")
        props["timestamp"] = _TIME
        name = FOXGLOVE_IMAGE
    required = sorted(props.keys() - schema.optional.keys())
    return name, {"title": schema.name, "type": "object", "properties": props, "required": required}


def _json_type(types: type | tuple[type, ...]) -> dict[str, Any]:
    names = list(
        dict.fromkeys(_JSON_TYPES[t] for t in (types if isinstance(types, tuple) else (types,)))
    )
    if "number" in names and "integer" in names:  # every JSON integer is a number
        names.remove("integer")
    return {"type": names[0] if len(names) == 1 else names}


# ---- list -----------------------------------------------------------------------------------------


def cmd_list(session: zenoh.Session, bus: Bus, args: argparse.Namespace, stop: Stopper) -> int:
    rows = live_stages(session, bus, args.wait, stop)
    if args.json:
        print(json.dumps(rows, indent=2))
    elif not rows:
        print(f"no stages of pipeline {bus.pipeline!r} on the bus")
    else:
        print_table(rows)
    return 0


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
    sub = subscribe(
        session,
        keys.pipeline_wildcard(bus.pipeline, keys.HEARTBEAT),
        mailbox.callback(),
        history=True,
    )
    beats: dict[tuple[str, str], tuple[dict, float]] = {}
    deadline = time.monotonic() + wait_s
    settle_at = (
        None  # once every token has a beat, a moment for beats without a token to arrive too
    )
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


def print_table(rows: list[dict[str, Any]]) -> None:
    head = ("STAGE", "HOST", "KIND", "STATUS", "STATE", "PID", "UPTIME", "BEAT", "COUNTERS")
    cells = [
        (
            r["stage"],
            r["host"],
            r["kind"] or "?",
            r["status"],
            r["state"] or "-",
            str(r["pid"] or "-"),
            _duration(r["uptime_s"]),
            _duration(r["heartbeat_age_s"]),
            " ".join(f"{k}={v}" for k, v in sorted(r["counters"].items())),
        )
        for r in rows
    ]
    widths = [max(len(c[i]) for c in [head, *cells]) for i in range(len(head) - 1)]
    for c in [head, *cells]:
        print("  ".join(v.ljust(w) for v, w in zip(c, widths)) + "  " + c[-1])


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    if seconds < 60:
        return f"{seconds:.1f}s"
    minutes, s = divmod(int(seconds), 60)
    return f"{minutes // 60}h{minutes % 60:02d}m" if minutes >= 60 else f"{minutes}m{s:02d}s"


# ---- echo -----------------------------------------------------------------------------------------


def cmd_echo(session: zenoh.Session, bus: Bus, args: argparse.Namespace, stop: Stopper) -> int:
    expr = resolve(args.keyexpr, bus)
    wanted = 1 if args.once else args.count
    mailbox = Mailbox()
    sub = subscribe(session, expr, mailbox.callback(), history=True)
    show = json_lines if args.json else human_lines
    deadline = time.monotonic() + args.timeout if args.timeout else None
    n = 0
    try:
        while (
            not stop
            and (wanted is None or n < wanted)
            and (deadline is None or time.monotonic() < deadline)
        ):
            item = mailbox.get(0.1)
            if item is not None:
                for line in show(item)[: None if wanted is None else wanted - n]:
                    print(line, flush=True)
                    n += 1
    finally:
        sub.undeclare()
    if args.timeout and not stop and n < (wanted or 1):
        print(
            f"error: {n} message(s) on {expr} within {args.timeout:g} s, wanted {wanted or 1}",
            file=sys.stderr,
        )
        return 1
    return 0


# ---- hz and bw ------------------------------------------------------------------------------------


def cmd_rates(session: zenoh.Session, bus: Bus, args: argparse.Namespace, stop: Stopper) -> int:
    """Every --window seconds, per key: message rate (hz) or bandwidth (bw), measured on arrival here."""
    expr = resolve(args.keyexpr, bus)
    mailbox = Mailbox()
    sub = subscribe(session, expr, mailbox.callback(), history=False)  # history would fake a burst
    report = hz_stats if args.command == "hz" else bw_stats
    last_at: dict[str, int] = {}  # so the interval across a window boundary counts
    window: dict[str, list[tuple[int, int]]] = defaultdict(list)
    started = window_start = time.monotonic()
    seen = 0
    try:
        while not stop and (args.duration is None or time.monotonic() - started < args.duration):
            item = mailbox.get(0.05)
            if item is not None:
                count = message_count(
                    item.payload
                )  # a batch: its messages, arrived together, share its bytes
                size = len(item.payload) if count == 1 else len(item.payload) / count
                window[item.key] += [(item.recv_ns, size)] * count
                seen += 1
            now = time.monotonic()
            if now - window_start >= args.window:
                _print_window(window, last_at, now - window_start, report, args.json)
                window, window_start = defaultdict(list), now
        if (
            time.monotonic() - window_start >= args.window / 2
        ):  # a sliver of a last window would mislead
            _print_window(window, last_at, time.monotonic() - window_start, report, args.json)
    finally:
        sub.undeclare()
    if not seen:
        print(f"error: no messages on {expr}", file=sys.stderr)
        return 1
    return 0


def _print_window(
    window: dict[str, list[tuple[int, int]]],
    last_at: dict[str, int],
    seconds: float,
    report: Callable,
    as_json: bool,
) -> None:
    for key in sorted(window):
        arrivals = window[key]
        times = ([last_at[key]] if key in last_at else []) + [t for t, _ in arrivals]
        intervals = [(b - a) / 1e9 for a, b in zip(times, times[1:])]
        last_at[key] = arrivals[-1][0]
        stats, text = report(arrivals, intervals, seconds)
        if as_json:
            print(
                json.dumps(
                    {"key": key, "window_s": round(seconds, 3), "count": len(arrivals), **stats}
                ),
                flush=True,
            )
        else:
            print(f"{key}: {text} ({len(arrivals)} msgs in {seconds:.1f} s)", flush=True)


def hz_stats(
    arrivals: list[tuple[int, int]], intervals: list[float], _seconds: float
) -> tuple[dict, str]:
    if not intervals:
        return {"rate_hz": None}, "no interval yet"
    mean = statistics.fmean(intervals)
    stats = {
        "rate_hz": round(1 / mean, 3) if mean > 0 else None,
        "min_s": round(min(intervals), 6),
        "max_s": round(max(intervals), 6),
        "std_s": round(statistics.pstdev(intervals), 6),
    }
    rate = f"{stats['rate_hz']:.2f} Hz" if stats["rate_hz"] else "inf Hz"
    text = f"{rate}  min {stats['min_s']:.4f} s  max {stats['max_s']:.4f} s  std {stats['std_s']:.4f} s"
    return stats, text


def bw_stats(
    arrivals: list[tuple[int, int]], _intervals: list[float], seconds: float
) -> tuple[dict, str]:
    sizes = [n for _, n in arrivals]
    stats = {
        "bytes_per_s": round(sum(sizes) / seconds, 1) if seconds > 0 else None,
        "mean_bytes": round(statistics.fmean(sizes), 1),
        "min_bytes": min(sizes),
        "max_bytes": max(sizes),
    }
    text = (
        f"{size(stats['bytes_per_s'] or 0)}/s  mean {size(stats['mean_bytes'])}  min {size(stats['min_bytes'])}"
        f"  max {size(stats['max_bytes'])}"
    )
    return stats, text


# ---- record ---------------------------------------------------------------------------------------


class Recorder:
    """Writes decoded messages to MCAP: one channel per key, JSON messages with JSON schemas."""

    def __init__(self, file) -> None:
        self._writer = Writer(file)  # chunked and indexed (Foxglove seeks), zstd
        self._writer.start(profile="", library="harvestnet-tap")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = defaultdict(int)
        self.counts: dict[str, int] = defaultdict(int)

    def add(self, key: str, msg: dict[str, Any], log_ns: int, publish_ns: int) -> None:
        data = json.dumps(to_record(msg), separators=(",", ":")).encode()
        self._sequence[key] += 1
        self._writer.add_message(
            self._channel(key, ALL[msg["schema"]]),
            log_time=log_ns,
            data=data,
            publish_time=publish_ns,
            sequence=self._sequence[key],
        )
        self.counts[key] += 1

    def _channel(self, key: str, schema: Schema) -> int:
        if key not in self._channels:
            if schema.name not in self._schemas:
                name, body = record_schema(schema)
                self._schemas[schema.name] = self._writer.register_schema(
                    name, "jsonschema", json.dumps(body).encode()
                )
            self._channels[key] = self._writer.register_channel(
                key, "json", self._schemas[schema.name]
            )
        return self._channels[key]

    def finish(self) -> None:
        self._writer.finish()


def owner(exprs: list[str]) -> Callable[[str], int | None]:
    """Which of the requested key expressions a key is recorded through: the first that takes it.
    Overlapping expressions would otherwise record a message twice; a heartbeat is taken only by an
    expression that names heartbeats explicitly."""
    parsed = [zenoh.KeyExpr(e) for e in exprs]
    explicit = [e.rstrip("/").rsplit("/", 1)[-1] == keys.HEARTBEAT for e in exprs]
    cache: dict[str, int | None] = {}

    def find(key: str) -> int | None:
        if key not in cache:
            heartbeat = key.rsplit("/", 1)[-1] == keys.HEARTBEAT
            k = zenoh.KeyExpr(key)
            cache[key] = next(
                (
                    i
                    for i, e in enumerate(parsed)
                    if e.includes(k) and (explicit[i] or not heartbeat)
                ),
                None,
            )
        return cache[key]

    return find


def cmd_record(session: zenoh.Session, bus: Bus, args: argparse.Namespace, stop: Stopper) -> int:
    exprs = [resolve(e, bus) for e in args.keyexpr] or [keys.pipeline_wildcard(bus.pipeline)]
    out = Path(args.output)
    if out.exists():
        raise ToolError(f"{out} exists; choose another -o or remove it")
    find = owner(exprs)
    mailbox = Mailbox()
    malformed = 0
    started = time.monotonic()
    with open(out, "wb") as f:
        recorder = Recorder(f)
        subs = [
            subscribe(session, e, mailbox.callback(lambda key, i=i: find(key) == i), history=True)
            for i, e in enumerate(exprs)
        ]
        print(f"recording {', '.join(exprs)} to {out}", file=sys.stderr, flush=True)
        try:
            while not stop and (
                args.duration is None or time.monotonic() - started < args.duration
            ):
                item = mailbox.get(0.1)
                if item is not None:
                    malformed += _record_one(recorder, item)
        finally:
            for sub in subs:
                sub.undeclare()
            while (item := mailbox.get(0)) is not None:  # what arrived before the undeclare
                malformed += _record_one(recorder, item)
            recorder.finish()
    total = sum(recorder.counts.values())
    print(
        f"recorded {total} messages on {len(recorder.counts)} keys in {time.monotonic() - started:.1f} s to {out}"
        f"; skipped {malformed} malformed, dropped {mailbox.dropped} (tap behind)",
        file=sys.stderr,
    )
    for key, n in sorted(recorder.counts.items()):
        print(f"  {n:8d}  {key}", file=sys.stderr)
    return 0


def _record_one(recorder: Recorder, item: Received) -> int:
    """Record the payload's messages, one MCAP message each; returns how many were malformed."""
    try:
        messages, malformed = decode_any(item.payload)
    except MalformedMessage:
        return 1
    for msg in messages:
        own = msg.get("t_ns") if msg["schema"] == FRAME.name else None
        recorder.add(
            item.key, msg, log_ns=item.recv_ns, publish_ns=own or item.stamp_ns or item.recv_ns
        )
    return malformed


# ---- command line ---------------------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="harvestnet-tap", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("list", help="the live stages: liveliness tokens joined with heartbeats")
    p.add_argument(
        "--wait",
        type=float,
        default=1.5,
        metavar="S",
        help="how long to wait for heartbeats (default 1.5)",
    )
    p.add_argument("--json", action="store_true", help="machine output: a JSON list")
    p = sub.add_parser("echo", help="decoded messages as they arrive")
    p.add_argument("keyexpr", help="a key, a key expression, or stage.port / stage/port")
    p.add_argument("--once", action="store_true", help="the first message, then exit")
    p.add_argument("--count", type=int, metavar="N", help="exit after N messages")
    p.add_argument("--json", action="store_true", help="one JSON object per line, bytes as base64")
    p.add_argument(
        "--timeout", type=float, metavar="S", help="stop after S s; exit 1 if fewer messages came"
    )
    for name, what in (("hz", "message rate"), ("bw", "bandwidth")):
        p = sub.add_parser(name, help=f"{what} per key, every --window seconds")
        p.add_argument("keyexpr", help="a key, a key expression, or stage.port / stage/port")
        p.add_argument(
            "--window", type=float, default=1.0, metavar="S", help="report period (default 1)"
        )
        p.add_argument("--duration", type=float, metavar="S", help="stop after S s")
        p.add_argument("--json", action="store_true", help="one JSON object per key and window")
    p = sub.add_parser("record", help="messages to an MCAP file (Foxglove-viewable)")
    p.add_argument(
        "keyexpr",
        nargs="*",
        help="what to record (default: harvestnet/<pipeline>/**, no heartbeats)",
    )
    p.add_argument("-o", "--output", required=True, help="the MCAP file to write (must not exist)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S s (else Ctrl-C)")
    for p in sub.choices.values():
        add_bus_args(p)
    return ap


COMMANDS = {
    "list": cmd_list,
    "echo": cmd_echo,
    "hz": cmd_rates,
    "bw": cmd_rates,
    "record": cmd_record,
}


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    stop = Stopper()
    try:
        bus = bus_from_args(args)
        session = open_client(bus, args.connect_timeout)
    except topology.TopologyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ToolError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    try:
        return COMMANDS[args.command](session, bus, args, stop)
    except ToolError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # `harvestnet-tap echo ... | head`: the reader left, which is fine
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
