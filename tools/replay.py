"""harvestnet-replay: publish a recording made by `harvestnet-tap record` back onto its keys, at the
recorded speed, as the very msgpack messages the stages read (bytes fields restored from base64)."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader

from harvestnet import topology
from harvestnet.bus.qos import BY_SCHEMA, Delivery
from harvestnet.bus.records import payload_of
from harvestnet.bus.schemas import FRAME
from harvestnet.bus.session import Publisher
from harvestnet.tools.client import (
    Stopper,
    ToolError,
    add_bus_args,
    announce,
    bus_from_args,
    open_client,
    resolve,
)
from harvestnet.tools.console import add_version

SETTLE_KEY = "harvestnet/replay-settle"  # matches no token; only the round trip matters


def delivery_of(schema_name: str, rate: float) -> Delivery:
    """As the stages publish it (bus/qos.py): a stage that joins late still gets the state it would."""
    if schema_name == FRAME.name and rate == 0:
        # Like a paced frame_source: as fast as possible means as fast as the readers take, losing
        # nothing, so frames block instead of dropping; at a recorded pace they are latest-wins.
        return Delivery("stream")
    return BY_SCHEMA[schema_name]


def remapper(rules: list[str]) -> Callable[[str], str]:
    """--remap FROM=TO rewrites a key's prefix; the first rule that matches applies."""
    pairs = []
    for rule in rules:
        old, sep, new = rule.partition("=")
        if not sep or not old:
            raise ToolError(f"--remap {rule!r}: expected FROM_PREFIX=TO_PREFIX")
        pairs.append((old, new))

    def remap(key: str) -> str:
        return next((new + key[len(old) :] for old, new in pairs if key.startswith(old)), key)

    return remap


def selector(exprs: list[str]) -> Callable[[str], bool]:
    """Whether a recorded key is one of --topics (all keys when none are given)."""
    parsed = [zenoh.KeyExpr(e) for e in exprs]
    cache: dict[str, bool] = {}

    def selected(topic: str) -> bool:
        if topic not in cache:
            cache[topic] = not parsed or any(e.includes(zenoh.KeyExpr(topic)) for e in parsed)
        return cache[topic]

    return selected


class Replayer:
    def __init__(
        self,
        session: zenoh.Session,
        rate: float,
        selected: Callable[[str], bool],
        remap: Callable[[str], str],
        stop: Stopper,
    ):
        self.session, self.rate, self.selected, self.remap, self.stop = (
            session,
            rate,
            selected,
            remap,
            stop,
        )
        self.publishers: dict[str, Publisher] = {}
        self.sent = self.skipped = 0

    def play(self, path: str) -> None:
        """One pass over the recording in log-time order, waiting out the recorded gaps / rate."""
        with open(path, "rb") as f:
            first_log, started = None, time.monotonic()
            for _schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
                if self.stop:
                    return
                if not self.selected(channel.topic):
                    continue
                try:
                    schema_name, payload = payload_of(message.data)
                except (ValueError, KeyError, TypeError):
                    self.skipped += 1
                    continue
                if self.rate > 0:
                    first_log = message.log_time if first_log is None else first_log
                    delay = (
                        started
                        + (message.log_time - first_log) / 1e9 / self.rate
                        - time.monotonic()
                    )
                    if delay > 0 and self.stop.event.wait(delay):
                        return
                self._publisher(self.remap(channel.topic), schema_name).put(payload)
                self.sent += 1

    def _publisher(self, key: str, schema_name: str) -> Publisher:
        if key not in self.publishers:
            how = delivery_of(schema_name, self.rate)
            self.publishers[key] = Publisher(self.session, key, how.qos, history=how.history)
        return self.publishers[key]

    def close(self) -> None:
        settle(self.session)
        for pub in self.publishers.values():
            pub.undeclare()


def settle(session: zenoh.Session, timeout_s: float = 5.0) -> None:
    """Return once the router holds everything published so far. Closing a session right after a
    burst can lose its queued tail (measured here: 6 of 42 bursts of 450 messages lost up to 75%;
    none of 42 with this); a liveliness query queues behind them and only the router answers it."""
    list(session.liveliness().get(SETTLE_KEY, timeout=timeout_s))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="harvestnet-replay", description=__doc__)
    add_version(ap)
    ap.add_argument("recording", help="an MCAP file written by harvestnet-tap record")
    ap.add_argument(
        "--rate", type=float, default=1.0, help="speed factor; 0 = as fast as possible (default 1)"
    )
    ap.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    ap.add_argument(
        "--topics",
        nargs="+",
        default=[],
        metavar="KEYEXPR",
        help="replay only these keys (key expressions or stage.port shorthands)",
    )
    ap.add_argument(
        "--remap",
        action="append",
        default=[],
        metavar="FROM_PREFIX=TO_PREFIX",
        help="publish under another key prefix, e.g. harvestnet/demo/=harvestnet/test/",
    )
    add_bus_args(ap)
    args = ap.parse_args(argv)
    stop = Stopper()
    try:
        if args.rate < 0:
            raise ToolError("--rate must be 0 (as fast as possible) or more")
        remap = remapper(args.remap)
        try:
            open(args.recording, "rb").close()  # say so before connecting anywhere
        except OSError as exc:
            raise ToolError(f"cannot read {args.recording}: {exc.strerror}") from None
        bus = bus_from_args(args)
        selected = selector([resolve(e, bus) for e in args.topics])
        session = open_client(bus, args.connect_timeout)
        announce(bus)
    except topology.TopologyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ToolError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    replayer = Replayer(session, args.rate, selected, remap, stop)
    started, passes = time.monotonic(), 0
    try:
        while not stop:
            replayer.play(args.recording)
            passes += 1
            if not args.loop or not replayer.sent:
                break
    except (OSError, McapError) as exc:
        print(f"error: cannot read {args.recording}: {exc}", file=sys.stderr)
        return 1
    finally:
        replayer.close()
        session.close()  # flushes what is still queued
    print(
        f"replayed {replayer.sent} messages on {len(replayer.publishers)} keys in {time.monotonic() - started:.2f} s"
        f" ({passes} pass{'es' if passes != 1 else ''}, {replayer.skipped} skipped)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
