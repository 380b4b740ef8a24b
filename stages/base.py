"""The one runtime every stage uses: arguments, ports, an event loop, counters, logs, a stop that always arrives.

A stage subclass declares INPUTS and OUTPUTS (ports), a Params model, and handlers named
``on_<input port>(msg)``; it may override setup(), tick() and teardown(). Everything else —
the Zenoh session, decoding (one message or a batch), counting and dropping malformed messages,
sending what a batch of input makes as batches (`batched`), the liveliness token, the heartbeat
and the signals — lives here.

run() is start() (publishers, setup), the subscriptions and the token, then a loop of tick() and
dispatch(); publishers are made by open_publisher(). The stage test kit (stages/testing.py) drives
the same start, receive/dispatch and tick without a session, recording what open_publisher's
publishers are handed.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict

from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import BLOB, MalformedMessage, Wire, decode_all, encode, encode_batch
from harvestnet.bus.session import (
    BusMisconfigured,
    BusUnreachable,
    Port,
    Publisher,
    open_session,
    subscribe,
)
from harvestnet.stages import stop_before_up
from harvestnet.storage import space
from harvestnet.storage.database import DatabaseUnreachable

HEARTBEAT_S = 1.0
# message fields that name a robot or a sampler: each must be a plain name (bus/keys.py NAME)
NAMED_FIELDS = ("robot", "sampler")
EXIT_CANNOT_START = 2  # bad configuration (a missing file, a wrong path): restarting will not help


class CannotStart(Exception):
    """setup() found the stage's configuration unusable; the message says what and where."""


class NoParams(BaseModel):
    # a field's docstring is its description: harvestnet-launch --kinds prints it (docs/topology.md)
    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)


MiB = schemas.MiB
# Default bounds, for a 2-core robot with ~1 GB to spare at 720p: a frames ring holds the source's
# pacing window (64) of raw 1280x720 frames (2.64 MiB each); the reliable inbox holds control
# messages, a model or a few items (one message is always taken, whatever its size).
RING_BYTES = 192 * MiB
INBOX_BYTES = 32 * MiB


@dataclass(frozen=True)
class Buffer:
    """A buffer of a stage that holds frames or images: its default bound in bytes (the topology's
    `stages.<name>.buffers.<buffer>` overrides it) and what happens at the bound."""

    default: int
    at_bound: str


def payload_bytes(payload: Any) -> int:
    """What a payload or an image takes in a buffer: the one place buffers measure what they hold
    (bytes, or a zero-copy buffer by its nbytes)."""
    nbytes = getattr(payload, "nbytes", None)
    return nbytes if nbytes is not None else len(payload)


class _Ring:
    """A frames port's latest-wins ring, bounded in frames (Port.ring) and in bytes."""

    def __init__(self, frames: int, max_bytes: int):
        self.items: deque = deque()
        self.frames, self.max_bytes, self.bytes, self.peak = frames, max_bytes, 0, 0


class Inbox:
    """Where Zenoh callbacks drop payloads for the stage's single worker thread.

    Reliable ports share one FIFO, so their messages are handled in arrival order; each frames
    port has its own ring. Both are bounded in bytes (payload_bytes):

    - a ring drops its oldest frame when a new one would pass its frame count or its bytes
      (counted as `dropped.<port>`); the newest frame always stays;
    - the FIFO never drops: a put that would pass its bytes waits for room (counted in
      `waited.inbox` and `waited_ms.inbox`). The Zenoh thread that delivered it waits, so the link's
      reception stops and the publisher's BLOCK congestion control holds the sender back. An
      empty FIFO takes a message of any size, a put from the worker thread itself never waits
      (it would wait for itself), nor does one after close() (the stage is stopping).
    """

    def __init__(self, fifo_bytes: int = INBOX_BYTES) -> None:
        lock = threading.Lock()
        self._cv = threading.Condition(lock)  # the worker waits here for messages
        self._room = threading.Condition(lock)  # Zenoh threads wait here for room in the FIFO
        self._fifo: deque = deque()
        self.fifo_bytes = fifo_bytes
        self._fifo_held = self._fifo_peak = 0
        self._rings: dict[str, _Ring] = {}
        self.dropped: Counter = Counter()
        # per port: payloads over the schema's limit, never queued
        self.oversized: Counter = Counter()
        self._waits, self._waited_s = 0, 0.0
        self._woken = self._closed = False
        self.worker: int | None = None  # the worker thread's ident (Stage.start)

    def add_ring(self, port: str, size: int, max_bytes: int = RING_BYTES) -> None:
        self._rings[port] = _Ring(size, max_bytes)

    def put(self, port: str, key: str, payload: bytes) -> None:
        size = payload_bytes(payload)
        with self._cv:
            ring = self._rings.get(port)
            if ring is None:
                self._wait_for_room(size)
                self._fifo.append((port, key, payload, size))
                self._fifo_held += size
                self._fifo_peak = max(self._fifo_peak, self._fifo_held)
            else:
                ring.items.append((port, key, payload, size))
                ring.bytes += size
                while len(ring.items) > 1 and (
                    len(ring.items) > ring.frames or ring.bytes > ring.max_bytes
                ):
                    ring.bytes -= ring.items.popleft()[3]
                    self.dropped[port] += 1
                ring.peak = max(ring.peak, ring.bytes)
            self._cv.notify()

    def _wait_for_room(self, size: int) -> None:
        if threading.get_ident() == self.worker:
            return
        if self._fifo and self._fifo_held + size > self.fifo_bytes and not self._closed:
            self._waits += 1
            began = time.monotonic()
            while self._fifo and self._fifo_held + size > self.fifo_bytes and not self._closed:
                self._room.wait()
            self._waited_s += time.monotonic() - began

    def refuse(self, port: str) -> int:
        """Counts a payload dropped before queueing; returns how many the port has dropped so."""
        with self._cv:
            self.oversized[port] += 1
            return self.oversized[port]

    def wake(self) -> None:
        with self._cv:
            self._woken = True
            self._cv.notify()

    def close(self) -> None:
        """The stage is stopping: no put waits for room any more."""
        with self._cv:
            self._closed = True
            self._room.notify_all()

    def get(self, timeout: float):
        """The next (port, key, payload) (control before frames), or None on timeout or wake()."""
        with self._cv:
            end = time.monotonic() + timeout
            while True:
                if self._fifo:
                    port, key, payload, size = self._fifo.popleft()
                    self._fifo_held -= size
                    self._room.notify_all()
                    return port, key, payload
                for ring in self._rings.values():
                    if ring.items:
                        port, key, payload, size = ring.items.popleft()
                        ring.bytes -= size
                        return port, key, payload
                left = end - time.monotonic()
                if self._woken or left <= 0:
                    self._woken = False
                    return None
                self._cv.wait(left)

    def waiting(self) -> int:
        """How many messages wait now, in the FIFO and the rings."""
        with self._cv:
            return len(self._fifo) + sum(len(ring.items) for ring in self._rings.values())

    def drop_counts(self) -> tuple[dict, dict]:
        """(dropped, oversized) per port, copied under the lock: Zenoh threads add to them."""
        with self._cv:
            return dict(self.dropped), dict(self.oversized)

    def buffer_counters(self) -> dict[str, int]:
        """The FIFO's waits for room, and each buffer's peak bytes, for the heartbeat."""
        with self._cv:
            out = {
                "waited.inbox": self._waits,
                "waited_ms.inbox": int(1000 * self._waited_s),
                "peak_bytes.inbox": self._fifo_peak,
            }
            out.update({f"peak_bytes.{port}": r.peak for port, r in self._rings.items()})
            return out

    def pending(self) -> int:
        with self._cv:
            return len(self._fifo) + sum(len(r.items) for r in self._rings.values())


class Stage:
    kind: ClassVar[str]
    Params: ClassVar[type[BaseModel]] = NoParams
    INPUTS: ClassVar[dict[str, Port]] = {}
    OUTPUTS: ClassVar[dict[str, Port]] = {}
    TICK_S: ClassVar[float] = 0.5
    # the kind's own buffers beyond the inbox and its frames rings (see buffers())
    BUFFERS: ClassVar[dict[str, Buffer]] = {}
    # whether it writes under the storage root: then each heartbeat says how much room is left there
    WRITES: ClassVar[bool] = True

    def __init__(self, topo, spec) -> None:
        self.topo = topo
        self.spec = spec
        self.name: str = spec.name
        self.host: str = spec.host
        self.params = spec.params
        self.log = logging.getLogger(self.name)
        self.counters: Counter = Counter()
        self.state = "starting"
        self._stop_reason: str | None = None
        self.in_setup = False  # inside setup(), where a stop ends the process
        self._exit_code = 0
        self._publishers: dict[str, Publisher] = {}  # by port
        self._robot_publishers: dict[str, Publisher] = {}  # a per-robot port's, by key
        # inside batched(): (port, messages) in order
        self._held: list[tuple[str, list[dict]]] | None = None
        self.inbox = Inbox(self.buffer_bytes("inbox"))
        self.session = None
        self._heartbeat_publisher: Publisher | None = None  # declared by start()
        # Set by the launcher, the same for every start of this stage in one run: a stage that finds
        # its own run's progress on disk was restarted and resumes; None (started by hand): never resumes.
        self.run_id: str | None = None
        self.restarts = 0  # how often the launcher restarted this stage before this start
        self._beats_done = threading.Event()
        self._beat_seq = 0
        self._loop_at = 0.0
        self._next_tick = 0.0
        self.disk_low: str | None = None  # while the storage root's disk has too little room: why

    @classmethod
    def buffers(cls) -> dict[str, Buffer]:
        """Every buffer of the kind that the topology bounds (`stages.<name>.buffers`): the reliable
        inbox, a ring per frames input, and the kind's own."""
        out = {
            "inbox": Buffer(
                INBOX_BYTES,
                "the reliable inputs' FIFO: a message waits for room (back-pressure on its "
                "sender; counted `waited.inbox`), none is dropped",
            )
        }
        for port, spec in cls.INPUTS.items():
            if spec.qos == "frames":
                out[port] = Buffer(
                    RING_BYTES,
                    f"the `{port}` ring (also at most {spec.ring} frames): the oldest frame is "
                    f"dropped, counted `dropped.{port}`",
                )
        return {**out, **cls.BUFFERS}

    def buffer_bytes(self, name: str) -> int:
        """The bound of one of buffers(): the topology's, else the kind's default."""
        return self.spec.config.buffers.get(name, self.buffers()[name].default)

    # ---- for subclasses ----
    def output_qos(self, port: str) -> str:
        return self.OUTPUTS[port].qos

    @classmethod
    def check(cls, topo, spec) -> None:
        """What `harvestnet-launch --check` can find wrong in the stage's configuration beyond its
        params' own validation, from names alone (no pixels, no bus): a TopologyError at the field."""

    def setup(self) -> None: ...
    def tick(self) -> None: ...
    def teardown(self) -> None: ...

    def tick_by(self, at: float) -> None:
        """Run tick() no later than time.monotonic() value `at` (sooner than TICK_S if need be)."""
        self._next_tick = min(self._next_tick, at)

    def count_dropped(self, kind: str, message: str, *args: Any) -> None:
        """An input dropped as `kind`: counted, and the first of each kind logged (a flood of them
        is one line and a counter)."""
        self.counters[kind] += 1
        if self.counters[kind] == 1:
            self.log.warning(f"{message} (dropped; further ones are counted as {kind})", *args)

    def publish(self, port: str, **fields: Any) -> None:
        self.counters[f"out.{port}"] += 1
        if self._held is not None and self.output_qos(port) == "stream":
            if self._held and self._held[-1][0] == port:
                self._held[-1][1].append(fields)
            else:
                self._held.append((port, [fields]))
            return
        self._send_held()  # what was held goes first: the order on the bus is the order published
        self._publisher(port, fields).put(encode(self.OUTPUTS[port].schema, **fields))

    def _publisher(self, port: str, message: dict) -> Publisher:
        spec = self.OUTPUTS[port]
        if not spec.per_robot:
            return self._publishers[port]
        key = keys.robot_key(self.spec.outputs[port], message["robot"])
        if key not in self._robot_publishers:  # a robot's first message: its key is declared now
            self._robot_publishers[key] = self.open_publisher(key, spec.qos, spec.history)
        return self._robot_publishers[key]

    @contextmanager
    def batched(self) -> Iterator[None]:
        """Stream messages published inside go out at the end, consecutive ones to a port as one
        payload (codec.encode_batch): one put per batch instead of one per message. State ports are
        not held back; the held messages go out before them, so the order stays as published."""
        if self._held is not None:  # nested: the outer one sends
            yield
            return
        self._held = []
        try:
            yield
        finally:
            self._send_held()
            self._held = None

    def _send_held(self) -> None:
        if not self._held:
            return
        held, self._held = self._held, []
        for port, messages in held:
            self._put_many(port, messages)

    def _put_many(self, port: str, messages: list[dict]) -> None:
        if self.OUTPUTS[port].per_robot and len({m["robot"] for m in messages}) > 1:
            for robot in dict.fromkeys(m["robot"] for m in messages):  # each robot's in their order
                self._put_many(port, [m for m in messages if m["robot"] == robot])
            return
        schema = self.OUTPUTS[port].schema
        if schema.name in BLOB and len(messages) > 1:  # an image is a put's payload, alone
            for msg in messages:
                self._publisher(port, msg).put(encode(schema, **msg))
            return
        payload = (
            encode(schema, **messages[0]) if len(messages) == 1 else encode_batch(schema, messages)
        )
        # too big for the receivers to read: halve it
        if len(payload) > schema.max_bytes and len(messages) > 1:
            half = len(messages) // 2
            self._put_many(port, messages[:half])
            self._put_many(port, messages[half:])
            return
        self._publisher(port, messages[0]).put(payload)

    def stop(self, reason: str, exit_code: int = 0) -> None:
        """Ask the loop to finish; safe from any thread and from a signal handler."""
        if self._stop_reason is None:
            self._stop_reason, self._exit_code = reason, exit_code
        self.inbox.wake()

    @property
    def stopping(self) -> bool:
        return self._stop_reason is not None

    @property
    def rounds(self):
        return self.topo.model.rounds

    @property
    def storage(self):
        return self.topo.storage_root

    # ---- runtime ----
    def open_publisher(self, key: str, qos: str, history: int = 1) -> Publisher:
        """Every publisher the stage declares is made here; the test kit (stages/testing.py) swaps
        it for one that records, so a stage runs without a session."""
        return Publisher(self.session, key, qos, history=history)

    def start(self) -> None:
        """All of a start that needs no bus of its own: the output publishers and the heartbeat's,
        setup(), and the rings of the frames ports. run() subscribes after it."""
        for port, key in self.spec.outputs.items():
            self._publishers[port] = self.open_publisher(
                key, self.output_qos(port), history=self.OUTPUTS[port].history
            )
        self._heartbeat_publisher = self.open_publisher(
            keys.heartbeat_key(self.topo.pipeline, self.host, self.name), "state"
        )
        try:
            self.in_setup = True  # a stop now ends the process at once (main's signal handler)
            self.setup()
        except (ValueError, FileNotFoundError, NotADirectoryError, PermissionError) as exc:
            # a source folder that does not exist, a bad model file; other OSErrors may pass
            # (a busy device, a full disk) and take the restart policy
            raise CannotStart(str(exc)) from exc
        finally:
            self.in_setup = False
        for port in self.spec.inputs:
            spec = self.INPUTS[port]
            if spec.qos == "frames":
                self.inbox.add_ring(port, spec.ring, self.buffer_bytes(port))
        self.inbox.worker = threading.get_ident()  # run()'s loop, or the test kit's thread

    def run(self, parent_pid: int | None = None) -> int:
        started = time.monotonic()
        try:
            self.session = open_session(self.topo, self.host)
        except (
            BusMisconfigured
        ) as exc:  # e.g. a certificate file that is not there: a restart would fail alike
            raise CannotStart(str(exc)) from exc
        subscribers = []
        token = None
        try:
            self.start()
            for port, key_list in self.spec.inputs.items():
                spec = self.INPUTS[port]
                for key in key_list:
                    subscribers.append(
                        subscribe(
                            self.session,
                            key,
                            spec.qos,
                            lambda k, p, port=port: self.receive(port, k, p),
                            history=spec.history,
                        )
                    )
            token = self.session.liveliness().declare_token(
                keys.alive_key(self.topo.pipeline, self.host, self.name)
            )
            self.state = "running"
            self.log.info("up (pid %d) on host %s", os.getpid(), self.host)
            beating = threading.Thread(
                target=self._heartbeat, args=(started, parent_pid), daemon=True
            )
            beating.start()
            self._next_tick = 0.0
            # What came in during a tick is handled before the next one: after a tick longer than
            # TICK_S the next is due at once, and one message a tick went through (an uploader
            # resending 3,000 items took in one ack a pass).
            backlog = 0
            while not self.stopping:
                # _loop_at: when the work in hand began (0 while waiting), for the heartbeat's loop lag
                self._loop_at = now = time.monotonic()
                if now >= self._next_tick and backlog <= 0:
                    self._next_tick = now + self.TICK_S
                    self.tick()
                    backlog = self.inbox.waiting()
                self._loop_at = 0.0
                item = self.inbox.get(timeout=max(0.0, self._next_tick - time.monotonic()))
                backlog -= 1
                if item is not None:
                    self._loop_at = time.monotonic()
                    self.dispatch(*item)
            self.state = "stopping"
            self.inbox.close()
            self.log.info("stopping: %s", self._stop_reason)
            self.teardown()
            self._beats_done.set()
            beating.join(timeout=2 * HEARTBEAT_S)
            self.beat(started)
        finally:
            self.inbox.close()  # a Zenoh thread waiting for room must not hold up the undeclare
            for sub in subscribers:
                sub.undeclare()
            if token is not None:
                token.undeclare()
            self.session.close()
        return self._exit_code

    def receive(self, port: str, key: str, payload: Wire) -> None:
        """On a Zenoh thread. An oversized payload is dropped here, so a flood of them never fills the inbox."""
        schema = self.INPUTS[port].schema
        if len(payload) > schema.max_bytes:
            if self.inbox.refuse(port) == 1:
                self.log.warning(
                    "dropped a malformed message on %s (%s): oversized: %d bytes > %d for %s",
                    port,
                    key,
                    len(payload),
                    schema.max_bytes,
                    schema.name,
                )
            return
        self.inbox.put(port, key, payload)

    def dispatch(self, port: str, key: str, payload: Wire) -> None:
        """Decode one payload taken from the inbox and hand each message to its handler."""
        try:
            messages, malformed = decode_all(payload, self.INPUTS[port].schema)
        except MalformedMessage as exc:
            messages, malformed = [], [exc]
        malformed, fit = list(malformed), []
        for msg in messages:
            if (problem := self._unfit(msg)) is None:
                fit.append(msg)
            else:
                malformed.append(problem)
        messages = fit
        for exc in malformed:
            tag = f"malformed.{port}.{exc.kind}"
            self.counters[tag] += 1
            if self.counters[tag] == 1:  # once per kind: a flood must not flood the log too
                self.log.warning("dropped a malformed message on %s (%s): %s", port, key, exc)
        if len(messages) == 1:
            self._handle(port, key, messages[0])
        elif messages:
            with self.batched():  # what a batch of input makes goes out batched too
                for msg in messages:
                    self._handle(port, key, msg)

    def _unfit(self, msg: dict) -> MalformedMessage | None:
        """What a schema cannot say of a message's fields: a name becomes a folder and a key chunk
        ("../../x" must not lead anywhere), and a round a budget, a file and a closing (one of no
        round of the run would start a round of its own)."""
        field = next((f for f in NAMED_FIELDS if f in msg and not keys.is_name(msg[f])), None)
        if field is not None:
            return MalformedMessage("bad_name", f"{field} {msg[field]!r} is no plain name")
        rounds = self.rounds.count
        if "round" in msg and not 0 <= msg["round"] < rounds:
            return MalformedMessage(
                "bad_round", f"round {msg['round']} is none of the run's (0-{rounds - 1})"
            )
        return None

    def _handle(self, port: str, key: str, msg: dict) -> None:
        self.counters[f"in.{port}"] += 1
        try:
            getattr(self, f"on_{port}")(msg)
        # a message its handler cannot take (an undecodable image, say) must not end the stage
        except Exception:
            tag = f"handler_failed.{port}"
            self.counters[tag] += 1
            if self.counters[tag] == 1:
                self.log.exception(
                    "handling a message on %s (%s) failed; dropped it and went on", port, key
                )

    def _heartbeat(self, started: float, parent_pid: int | None) -> None:
        """On its own thread, so a long handler (training) still beats; loop_lag_s shows it is busy."""
        while not self._beats_done.wait(HEARTBEAT_S):
            self.beat(started)
            if parent_pid and os.getppid() != parent_pid:
                self.stop("the launcher is gone")

    def heartbeat_counters(self) -> dict:
        """The counters a heartbeat carries: the stage's, the inbox's drops, and the loop lag."""
        counters = dict(self.counters)
        dropped, oversized = self.inbox.drop_counts()
        counters.update({f"dropped.{p}": n for p, n in dropped.items()})
        counters.update({f"malformed.{p}.oversized": n for p, n in oversized.items()})
        counters.update(self.inbox.buffer_counters())
        counters["loop_lag_ms"] = (
            int(1000 * (time.monotonic() - self._loop_at)) if self._loop_at else 0
        )
        return counters

    def check_room(self) -> None:
        """Measure the room left where this stage writes; say once when it falls below
        storage.min_free and once when it is back (the frame source holds meanwhile)."""
        needed = self.topo.model.storage.min_free
        if not self.WRITES or not needed:
            return
        try:
            room = space.room(self.storage, needed)
        except OSError as exc:  # the disk went away: a state to report like a full one
            low = f"{self.storage}: {exc.strerror or exc}"
        else:
            self.counters["disk_free_mib"] = int(room.free / MiB)
            low = room.describe() if room.low else None
        if low and not self.disk_low:
            self.log.warning("disk low: %s; the pipeline holds until there is room", low)
        elif self.disk_low and not low:
            self.log.warning(
                "disk: %s has room again (%s MiB free)", self.storage, room.free // MiB
            )
        self.disk_low = low

    def beat(self, started: float) -> None:
        """Publish one heartbeat; `started`: the time.monotonic() of the start, for the uptime."""
        self.check_room()
        self._beat_seq += 1
        now = time.monotonic()
        self._heartbeat_publisher.put(
            encode(
                schemas.HEARTBEAT,
                stage=self.name,
                kind=self.kind,
                host=self.host,
                pid=os.getpid(),
                seq=self._beat_seq,
                uptime_s=round(now - started, 3),
                state=self.state,
                counters=self.heartbeat_counters(),
                run=self.run_id,
                disk_low=self.disk_low,
            )
        )


def main(argv: list[str] | None = None) -> int:
    """``python -m harvestnet.stages TOPOLOGY STAGE [--set k=v ...]``: run one stage in this process."""
    import argparse

    from harvestnet import topology
    from harvestnet.stages import registry

    ap = argparse.ArgumentParser(prog="python -m harvestnet.stages", description=main.__doc__)
    ap.add_argument("topology")
    ap.add_argument("stage")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--attach", action="append", default=[], metavar="FILE")
    ap.add_argument("--parent-pid", type=int, default=None)
    ap.add_argument(
        "--run-id", default=None, help="the launcher's run: a restart within it resumes"
    )
    ap.add_argument(
        "--restart", type=int, default=0, help="how often the launcher restarted this stage"
    )
    ap.add_argument(
        "--name-width", type=int, default=10, help="the log's name column: the longest stage name"
    )
    args = ap.parse_args(argv)
    name = args.stage.replace("%", "%%")
    logging.basicConfig(
        level=os.environ.get("HARVESTNET_LOG", "INFO"),
        stream=sys.stderr,
        # every record of the process is its stage's, whichever module logged it (a source's)
        format=f"%(asctime)s.%(msecs)03d {name:<{args.name_width}} %(levelname)-5s %(message)s",
        datefmt="%H:%M:%S",
    )
    try:
        topo = topology.load(args.topology, args.set, args.attach)
    except topology.TopologyError as exc:
        print(exc, file=sys.stderr)
        return 2
    if args.stage not in topo.stages:
        print(f"{args.topology}: no stage named {args.stage!r}", file=sys.stderr)
        return 2
    spec = topo.stages[args.stage]
    stage = registry.kind(spec.kind)(topo, spec)
    stage.run_id, stage.restarts = args.run_id, args.restart
    deadline = spec.config.stop_timeout_s

    def on_signal(signum, _frame):
        if stage.in_setup:
            # setup() may wait long (a database that does not answer yet, f^0's training) and has
            # nothing to hand on: stop there, as a stop while still importing does
            stop_before_up(signum)
        stage.stop(signal.Signals(signum).name)
        # The stop always arrives: past the deadline the process ends whatever the loop is doing.
        t = threading.Timer(
            deadline,
            lambda: (
                logging.getLogger(stage.name).error(
                    "did not stop within %.0f s; exiting hard", deadline
                ),
                os._exit(3),
            ),
        )
        t.daemon = True
        t.start()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        return stage.run(args.parent_pid)
    except CannotStart as exc:
        logging.getLogger(stage.name).error("cannot start: %s", exc)
        return EXIT_CANNOT_START
    except BusUnreachable as exc:
        logging.getLogger(stage.name).error("cannot start: %s", exc)
        return 1
    except DatabaseUnreachable as exc:  # the server may come back: the restart policy decides
        logging.getLogger(stage.name).error("%s", exc)
        return 1
