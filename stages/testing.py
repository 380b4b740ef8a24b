"""A stage test kit: one stage, built from a topology as the launcher builds it, run by the test's hand.

No Zenoh session and no router: the kit swaps the stage's publisher factory
(Stage.open_publisher) for one that records, feeds input payloads through the stage's own
receive/dispatch (so size limits, the codec and malformed-message counting are the real ones),
and ticks when the test says::

    kit = StageKit(TOPOLOGY, "cache", tmp_path)
    kit.start()
    kit.feed("decisions", make.decision(seq=0))
    kit.feed("frames", make.frame(seq=0))
    kit.tick()
    kit.published("closed")  # decoded, as a subscriber would get them
    kit.stop()

`make` builds the fields of a message of every schema, with defaults that fit together (a frame,
its prediction and its decision share robot, round, seq and frame id); any field can be given.
A stage whose setup needs the bus itself (the frame source watches liveliness tokens) is not for
the kit: test it as a process.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from harvestnet import topology as topology_module
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import Wire, decode_all, encode, encode_batch
from harvestnet.images import encode_image
from harvestnet.stages import registry
from harvestnet.stages.base import Stage
from harvestnet.storage import layout

HEARTBEAT = "heartbeat"  # the port name the kit files the stage's heartbeats under


@dataclass(frozen=True)
class Put:
    """One payload the stage published: the port, the key it went to, its messages decoded (one,
    or a batch's)."""

    port: str
    key: str
    messages: list[dict]


class _Recorder:
    """Stands in for a Publisher: each put is decoded (batches into their messages) and kept."""

    def __init__(self, kit: StageKit, port: str, key: str, schema: schemas.Schema):
        self.kit, self.port, self.key, self.schema = kit, port, key, schema

    def put(self, payload: Wire) -> None:
        messages, malformed = decode_all(payload, self.schema)
        assert not malformed, f"the stage published malformed {self.schema.name}: {malformed}"
        self.kit.sent.append(Put(self.port, self.key, messages))

    def undeclare(self) -> None: ...


class _Logs(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


class StageKit:
    """Stage `name` of `topology` (YAML text or a dict, loaded through the real topology loader
    from a file in `directory`; relative paths in it are taken from there)."""

    def __init__(
        self,
        topology: str | dict,
        name: str,
        directory: Path,
        *,
        overrides: list[str] | tuple[str, ...] = (),
        run_id: str | None = None,
        restarts: int = 0,
    ):
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.path = directory / "topology.yaml"
        text = topology if isinstance(topology, str) else yaml.safe_dump(topology, sort_keys=False)
        self.path.write_text(text)
        self.topo = topology_module.load(self.path, list(overrides))
        self.spec = self.topo.stages[name]
        self.name = name
        self.run_id, self.restarts = run_id, restarts
        self.sent: list[Put] = []  # every payload the stage put, in order
        self._logs = _Logs()
        self.stage: Stage | None = None

    # ---- the stage's life ----
    def start(self) -> Stage:
        """Build the stage and run its start (publishers, setup(), rings): as run() does, less the
        session, the subscriptions and the liveliness token. A kit may start again after stop(),
        a new process of the same stage on the same disk (a restart)."""
        stage = registry.kind(self.spec.kind)(self.topo, self.spec)
        stage.run_id, stage.restarts = self.run_id, self.restarts
        stage.open_publisher = self._open_publisher
        logger = logging.getLogger(self.name)
        if self._logs not in logger.handlers:
            logger.addHandler(self._logs)
        self._level = logger.level
        logger.setLevel(logging.DEBUG)
        self.stage, self._started = stage, time.monotonic()
        stage.start()
        stage.state = "running"
        return stage

    def stop(self) -> None:
        """teardown(), and a last heartbeat, as a stop does."""
        self.stage.state = "stopping"
        self.stage.teardown()
        self.beat()
        self._unhook()

    def restart(self) -> Stage:
        """The stage killed (no teardown) and started again within the same run."""
        self._unhook()
        self.restarts += 1
        return self.start()

    def close(self) -> None:
        """Detach from logging whatever state the stage is in (for a fixture's cleanup)."""
        self._unhook()

    def _unhook(self) -> None:
        logger = logging.getLogger(self.name)
        if self._logs in logger.handlers:
            logger.removeHandler(self._logs)
            logger.setLevel(self._level)

    # ---- inputs ----
    def feed(self, port: str, *messages: dict, key: str | None = None) -> None:
        """Hand the stage messages on an input port, one payload (several: one batch) encoded as a
        publisher would, and let it handle them. `key`: the key it came on (the port's first)."""
        schema = self.stage.INPUTS[port].schema
        if len(messages) == 1:
            payload = encode(schema, **messages[0])
        else:
            payload = encode_batch(schema, list(messages))
        self.feed_payload(port, payload, key=key)

    def feed_payload(self, port: str, payload: Wire | bytes, key: str | None = None) -> None:
        """Hand the stage what a put carries on an input port (bytes: a payload without attachment;
        a malformed message, say)."""
        if key is None:
            key = self.spec.inputs[port][0]
        self.stage.receive(port, key, payload if isinstance(payload, Wire) else Wire(payload))
        self.drain()

    def drain(self) -> None:
        """Handle everything in the stage's inbox, control before frames, as its loop would."""
        while (item := self.stage.inbox.get(timeout=0)) is not None:
            self.stage.dispatch(*item)

    def tick(self) -> None:
        self.stage.tick()

    # ---- outputs ----
    def published(self, port: str) -> list[dict]:
        """The messages the stage published on a port so far, in order (every robot's key)."""
        return [m for put in self.sent if put.port == port for m in put.messages]

    def payloads(self, port: str) -> list[list[dict]]:
        """... grouped by the payload they went in (a batch is one)."""
        return [put.messages for put in self.sent if put.port == port]

    def beat(self) -> dict:
        """Publish a heartbeat now and return it."""
        self.stage.beat(self._started)
        return self.published(HEARTBEAT)[-1]

    def counters(self) -> dict:
        """The counters a heartbeat would carry now."""
        return self.stage.heartbeat_counters()

    def logs(self, level: int = logging.DEBUG) -> list[str]:
        """The stage's log messages so far (formatted, without time, name or level)."""
        return [r.getMessage() for r in self._logs.records if r.levelno >= level]

    def _open_publisher(self, key: str, qos: str, history: int = 1) -> _Recorder:
        if key == keys.heartbeat_key(self.topo.pipeline, self.spec.host, self.name):
            return _Recorder(self, HEARTBEAT, key, schemas.HEARTBEAT)
        for port, base in self.spec.outputs.items():
            if key == base or key.startswith(base + "/"):  # per-robot ports: base/<robot>
                return _Recorder(self, port, key, self.stage.OUTPUTS[port].schema)
        raise AssertionError(f"{self.name} declared a publisher on {key}, not one of its outputs")


# ---- messages ------------------------------------------------------------------------------------

CONF = np.array([0.05, 0.05, 0.1, 0.8], dtype=np.float32).tobytes()  # four classes, 3 the likeliest
EMBEDDING = np.zeros(8, dtype=np.float32).tobytes()


def frame_id(robot: str = "local", round: int = 0, seq: int = 0) -> str:
    """A frame's id as the frame source makes it."""
    return f"{robot}-r{round}-{seq:06d}"


def image(seed: int = 0, side: int = 8) -> bytes:
    """A PNG of random pixels (side x side RGB), the same for the same seed."""
    rgb = np.random.default_rng(seed).integers(0, 256, (side, side, 3), dtype=np.uint8)
    return encode_image(rgb, "png")


def _with(defaults: dict[str, Any], fields: dict[str, Any]) -> dict[str, Any]:
    return {**defaults, **fields}


class make:  # lower case: read as a namespace, make.frame(...), make.decision(...)
    """The fields of one message of each schema (pass them to StageKit.feed or codec.encode)."""

    @staticmethod
    def frame(robot="local", round=0, seq=0, side=8, **fields) -> dict:
        return _with(
            dict(
                robot=robot,
                round=round,
                seq=seq,
                frame_id=frame_id(robot, round, seq),
                t_ns=1_700_000_000_000_000_000 + seq,
                image=image(1000 * round + seq, side),
                format="png",
                shape=[side, side, 3],
                truth=seq % 4,
            ),
            fields,
        )

    @staticmethod
    def marker(robot="local", round=0, event="end", frames=0, **values) -> dict:
        """A round marker; keyword arguments beyond the listed fields are its optional figures
        (schemas.ROUND_VALUES: the sampler's `cached`, `decided`, `lost`; the inference's
        `model_version`)."""
        unknown = set(values) - set(schemas.ROUND_VALUES)
        assert not unknown, f"a round marker has no field {', '.join(sorted(unknown))}"
        return dict(robot=robot, round=round, event=event, frames=frames, **values)

    @staticmethod
    def prediction(robot="local", round=0, seq=0, **fields) -> dict:
        return _with(
            dict(
                robot=robot,
                round=round,
                seq=seq,
                frame_id=frame_id(robot, round, seq),
                label=3,
                conf=CONF,
                embedding=EMBEDDING,
                model_version=0,
                truth=seq % 4,
            ),
            fields,
        )

    @staticmethod
    def decision(robot="local", round=0, seq=0, cached=True, evicts=None, **fields) -> dict:
        """`evicts`: a frame id, or the seq of a frame of the same round."""
        if isinstance(evicts, int) and not isinstance(evicts, bool):
            evicts = frame_id(robot, round, evicts)
        return _with(
            dict(
                robot=robot,
                sampler="sampler",
                round=round,
                seq=seq,
                frame_id=frame_id(robot, round, seq),
                cached=cached,
                score=0.5 + seq / 100,
                threshold=0.5,
                params_version=1,
                model_version=0,
                policy="priority",
                label=3,
                conf=CONF,
                evicts=evicts,
            ),
            fields,
        )

    @staticmethod
    def cache_closed(robot="local", round=0, **fields) -> dict:
        return _with(
            dict(
                robot=robot,
                sampler="sampler",
                round=round,
                path=str(layout.round_cache_path(Path("/tmp/caches"), "sampler", round)),
                items=0,
                bytes=0,
                targets=0,
            ),
            fields,
        )

    @staticmethod
    def manifest(robot="local", round=0, item_ids=(), **fields) -> dict:
        return _with(
            dict(robot=robot, sampler="sampler", round=round, item_ids=list(item_ids)), fields
        )

    @staticmethod
    def item(robot="local", round=0, item_id="item-0", side=8, **fields) -> dict:
        return _with(
            dict(
                robot=robot,
                sampler="sampler",
                round=round,
                item_id=item_id,
                image=image(round, side),
                format="png",
                shape=[side, side, 3],
                truth=1,
                prediction={},
            ),
            fields,
        )

    @staticmethod
    def ack(robot="local", round=0, item_id="item-0", status="stored", **fields) -> dict:
        return _with(
            dict(robot=robot, sampler="sampler", round=round, item_id=item_id, status=status),
            fields,
        )

    @staticmethod
    def labelled(robot="local", round=0, **fields) -> dict:
        return _with(
            dict(
                robot=robot,
                sampler="sampler",
                round=round,
                items=0,
                new_items=0,
                targets=0,
                dataset_version=1,
                dataset_size=0,
            ),
            fields,
        )

    @staticmethod
    def model(version=1, payload=b"", **fields) -> dict:
        """`payload`: perception.model_to_bytes(...) for a stage that loads it."""
        return _with(
            dict(
                version=version,
                through_round=version - 1,
                arch="small_cnn",
                payload=payload,
                dataset_version=1,
                metrics={},
            ),
            fields,
        )

    @staticmethod
    def metrics(model_version=1, **fields) -> dict:
        return _with(
            dict(
                model_version=model_version,
                through_round=model_version - 1,
                dataset_version=1,
                values={},
            ),
            fields,
        )

    @staticmethod
    def params(version=1, **fields) -> dict:
        """θ v`version`, as the tuner fits it: for model v`version`-1, through the round before."""
        return _with(
            dict(
                version=version,
                through_round=version - 2,
                model_version=version - 1,
                targets=[3],
                threshold=0.5,
                method="fixed",
                fit={},
                score="confidence",
                references=None,
            ),
            fields,
        )

    @staticmethod
    def ready(stage="sampler", through_round=0, version=1, **fields) -> dict:
        return _with(dict(stage=stage, through_round=through_round, version=version), fields)

    @staticmethod
    def heartbeat(stage="sampler", **fields) -> dict:
        return _with(
            dict(
                stage=stage,
                kind=stage,
                host="local",
                pid=1,
                seq=1,
                uptime_s=0.0,
                state="running",
                counters={},
            ),
            fields,
        )
