"""harvestnet-tap: look at a running pipeline's bus — which stages are alive, what they publish,
how fast — record it to MCAP, serve it live to Foxglove, or publish its decisions and θ as ROS 2
topics; `info` describes an MCAP file (a recording or a round cache). The tap is a Zenoh client of the
pipeline's router and only listens; what attaching it costs the pipeline is measured in
docs/tools.md.
"""

# (The docstring is the --help text.) This module is the command line: joining the bus is
# tools/client.py, the JSON and MCAP form of messages bus/records.py, the Foxglove channels
# tools/foxglove_bridge.py, the ROS 2 topics tools/ros2_bridge.py.

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import zenoh

from harvestnet import topology
from harvestnet.bus import keys, qos
from harvestnet.bus.codec import MalformedMessage, decode_all, schema_of
from harvestnet.bus.records import Recorder, to_json
from harvestnet.bus.schemas import ALL, FRAME
from harvestnet.bus.session import subscribe_samples
from harvestnet.stages import registry
from harvestnet.tools import mcap_info, ros2_bridge
from harvestnet.tools.client import (
    Bus,
    Mailbox,
    Received,
    Stopper,
    ToolError,
    add_bus_args,
    announce,
    bus_from_args,
    live_stages,
    open_client,
    resolve,
)
from harvestnet.tools.console import add_version
from harvestnet.tools.foxglove_bridge import Bridge

SHORT_FLOATS = 8  # float arrays up to this long are printed in full


# ---- reading any of our messages ------------------------------------------------------------------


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
    if field in ALL[msg["schema"]].float32 and len(value) % 4 == 0:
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


# ---- list -----------------------------------------------------------------------------------------


def cmd_list(session: zenoh.Session, bus: Bus, args: argparse.Namespace, stop: Stopper) -> int:
    rows = live_stages(session, bus, args.wait, stop)
    if args.json:
        print(json.dumps(rows, indent=2))
    elif not rows:
        print(f"no stages of pipeline {bus.pipeline!r} on the bus")
    else:
        print_table(rows)
        # on the hosts that run's launcher started, a stage of another run: the same pipeline
        # name, launched again elsewhere (another host's launcher has a run of its own)
        others = sorted(
            {
                r["run"]
                for r in rows
                if r["host"] in bus.run_hosts and r["run"] not in (None, bus.run)
            }
        )
        if others:
            print(f"warning: stages of another run ({', '.join(others)}) answer on this bus")
    return 0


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
    # as state: the last value of every state publisher (model, θ, heartbeats) arrives at once
    sub = subscribe_samples(session, expr, "state", mailbox.callback())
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
    # no history: the cached values would arrive together and fake a burst
    sub = subscribe_samples(session, expr, "stream", mailbox.callback())
    report = hz_stats if args.command == "hz" else bw_stats
    last_at: dict[str, int] = {}  # so the interval across a window boundary counts
    window: dict[str, list[tuple[int, int]]] = defaultdict(list)
    started = window_start = time.monotonic()
    seen = 0
    try:
        while not stop and (args.duration is None or time.monotonic() - started < args.duration):
            item = mailbox.get(0.05)
            if item is not None:
                # a batch: its messages, arrived together, share its bytes
                count = message_count(item.payload)
                size = len(item.payload) if count == 1 else len(item.payload) / count
                window[item.key] += [(item.recv_ns, size)] * count
                seen += 1
            now = time.monotonic()
            if now - window_start >= args.window:
                _print_window(window, last_at, now - window_start, report, args.json)
                window, window_start = defaultdict(list), now
        # a sliver of a last window would mislead
        if time.monotonic() - window_start >= args.window / 2:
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


def subscribe_all(
    session: zenoh.Session, exprs: list[str], mailbox: Mailbox
) -> list[zenoh.Subscriber]:
    """What record and foxglove hear: every message on the expressions, each once, and each state
    publisher's whole late-joiner cache (bus/qos.py), as a stage joining now gets it."""
    find = owner(exprs)
    return [
        subscribe_samples(
            session,
            e,
            "state",
            mailbox.callback(lambda key, i=i: find(key) == i),
            qos.DEEPEST_HISTORY,
        )
        for i, e in enumerate(exprs)
    ]


def own_time(item: Received, msg: dict[str, Any]) -> int:
    """A message's own time: a Frame's t_ns, else the publisher's Zenoh timestamp, else its arrival."""
    own = msg.get("t_ns") if msg["schema"] == FRAME.name else None
    return own or item.stamp_ns or item.recv_ns


def cmd_record(session: zenoh.Session, bus: Bus, args: argparse.Namespace, stop: Stopper) -> int:
    exprs = [resolve(e, bus) for e in args.keyexpr] or [keys.pipeline_wildcard(bus.pipeline)]
    out = Path(args.output)
    if out.exists():
        raise ToolError(f"{out} exists; choose another -o or remove it")
    mailbox = Mailbox()
    malformed = 0
    started = time.monotonic()
    with open(out, "wb") as f:
        recorder = Recorder(f)
        subs = subscribe_all(session, exprs, mailbox)
        print(f"recording {', '.join(exprs)} to {out}", file=sys.stderr, flush=True)
        try:
            malformed = _pump(
                mailbox, lambda item: _record_one(recorder, item), stop, args, started
            )
        finally:
            for sub in subs:
                sub.undeclare()
            while (item := mailbox.get(0)) is not None:  # what arrived before the undeclare
                malformed += _record_one(recorder, item)
            recorder.finish()
    _summary("recorded", f"to {out}", started, recorder.counts, malformed, mailbox.dropped)
    absent = [k for k in expected_state(bus, exprs) if k not in recorder.counts]
    if absent:
        print(
            f"warning: nothing came on {len(absent)} state key(s) that a stage joining now is "
            "handed (not published yet, or missed):",
            file=sys.stderr,
        )
        for key in absent:
            print(f"            {key}", file=sys.stderr)
    return 0


def expected_state(bus: Bus, exprs: list[str]) -> list[str]:
    """The topology's state keys (each stage's latest model, θ, ready, markers, ...) that the
    expressions record: a recording should hold each, as a late joiner would get them. Per-robot
    shares and unknown topologies (--connect) name none."""
    if bus.topo is None:
        return []
    find = owner(exprs)
    return [
        key
        for st in bus.topo.stages.values()
        for port, key in st.outputs.items()
        if (spec := registry.kind(st.kind).OUTPUTS[port]).qos == "state"
        and not spec.per_robot
        and find(key) is not None
    ]


def _summary(
    done: str, where: str, started: float, counts: dict[str, int], malformed: int, dropped: int
) -> None:
    """The line on exit, then each key's count."""
    print(
        f"{done} {sum(counts.values())} messages on {len(counts)} keys in "
        f"{time.monotonic() - started:.1f} s {where}; skipped {malformed} malformed, "
        f"dropped {dropped} (tap behind)",
        file=sys.stderr,
    )
    for key, n in sorted(counts.items()):
        print(f"  {n:8d}  {key}", file=sys.stderr)


def _pump(mailbox: Mailbox, handle, stop: Stopper, args: argparse.Namespace, started: float) -> int:
    """Hands each message that arrives to `handle` (which says how many were malformed) until a
    stop or --duration; returns how many were malformed."""
    malformed = 0
    while not stop and (args.duration is None or time.monotonic() - started < args.duration):
        item = mailbox.get(0.1)
        if item is not None:
            malformed += handle(item)
    return malformed


def _record_one(recorder: Recorder, item: Received) -> int:
    """Record the payload's messages, one MCAP message each; returns how many were malformed."""
    return _each_message(
        item,
        lambda msg: recorder.add(
            item.key, msg, log_ns=item.recv_ns, publish_ns=own_time(item, msg)
        ),
    )


def _each_message(item: Received, add: Callable[[dict], None]) -> int:
    """Hands each of the payload's messages to `add`; returns how many were malformed (a payload
    that does not decode, or a message `add` refuses: a Frame that is no image)."""
    try:
        messages, malformed = decode_any(item.payload)
    except MalformedMessage:
        return 1
    for msg in messages:
        try:
            add(msg)
        except ValueError:
            malformed += 1
    return malformed


# ---- foxglove -------------------------------------------------------------------------------------


def cmd_foxglove(session: zenoh.Session, bus: Bus, args: argparse.Namespace, stop: Stopper) -> int:
    exprs = [resolve(e, bus) for e in args.keyexpr] or [keys.pipeline_wildcard(bus.pipeline)]
    context = foxglove.Context()
    bridge = Bridge(context)
    try:
        server = foxglove.start_server(
            name=f"harvestnet {bus.pipeline}",
            host=args.host,
            port=args.port,
            context=context,
            server_listener=bridge,
        )
    except RuntimeError as exc:  # the SDK's FoxgloveError: "...: Failed to bind port: <why>"
        why = str(exc).rpartition("Failed to bind port: ")[2]
        raise ToolError(f"cannot serve Foxglove on {args.host}:{args.port}: {why}") from None
    mailbox = Mailbox()
    malformed = 0
    started = time.monotonic()
    url = f"ws://{f'[{args.host}]' if ':' in args.host else args.host}:{server.port}"
    try:
        subs = subscribe_all(session, exprs, mailbox)
        print(
            f"serving {', '.join(exprs)} to Foxglove at {url} (Open connection > Foxglove WebSocket)",
            file=sys.stderr,
            flush=True,
        )
        try:
            malformed = _pump(mailbox, lambda item: _serve_one(bridge, item), stop, args, started)
        finally:
            for sub in subs:
                sub.undeclare()
    finally:
        server.stop()
    _summary("served", f"at {url}", started, bridge.counts, malformed, mailbox.dropped)
    return 0


def _serve_one(bridge: Bridge, item: Received) -> int:
    """Serve the payload's messages, each at its own time; returns how many were malformed."""
    return _each_message(item, lambda msg: bridge.add(item.key, msg, own_time(item, msg)))


# ---- command line ---------------------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="harvestnet-tap", description=__doc__)
    add_version(ap)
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
    p = sub.add_parser(
        "foxglove", help="a Foxglove WebSocket server of the bus: camera, decisions, θ, metrics"
    )
    p.add_argument(
        "keyexpr",
        nargs="*",
        help="what to serve (default: harvestnet/<pipeline>/**, no heartbeats)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument(
        "--port", type=_port, default=8765, help="port to listen on (default 8765; 0: any free one)"
    )
    p.add_argument("--duration", type=float, metavar="S", help="stop after S s (else Ctrl-C)")
    ros2_bridge.add_args(sub.add_parser("ros2", help=ros2_bridge.HELP))
    for p in sub.choices.values():
        add_bus_args(p)
    p = sub.add_parser("info", help="what an MCAP file holds (a recording or a round cache)")
    p.add_argument("file", help="an MCAP file: harvestnet-tap record's, or a round cache")
    p.add_argument("--json", action="store_true", help="machine output: one JSON object")
    return ap


def _port(text: str) -> int:
    if not text.isdigit() or int(text) > 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port (0-65535)")
    return int(text)


COMMANDS = {
    "list": cmd_list,
    "echo": cmd_echo,
    "hz": cmd_rates,
    "bw": cmd_rates,
    "record": cmd_record,
    "foxglove": cmd_foxglove,
    "ros2": ros2_bridge.cmd_ros2,
}


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if args.command == "info":  # a file, no bus
        return _quiet_on_broken_pipe(lambda: mcap_info.main(args.file, args.json))
    stop = Stopper()
    try:
        bus = bus_from_args(args)
        session = open_client(bus, args.connect_timeout)
        announce(bus)
    except topology.TopologyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ToolError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    try:
        return _quiet_on_broken_pipe(lambda: COMMANDS[args.command](session, bus, args, stop))
    except ToolError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        session.close()


def _quiet_on_broken_pipe(command: Callable[[], int]) -> int:
    try:
        return command()
    except BrokenPipeError:  # `harvestnet-tap echo ... | head`: the reader left, which is fine
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
