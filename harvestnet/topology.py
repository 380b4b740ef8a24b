"""The topology file: parse, override, validate, resolve keys — before any process starts — and
answer what stages ask of it (Topology: paths relative to the file, cache names, a frame path).

Every error names the file, the line and the dotted field, e.g.
``topology.yaml:31: stages.sampler.params.cache_size: Input should be a valid integer``.
"""

from __future__ import annotations

import difflib
import json
import re
import typing
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
import zenoh
from pydantic import (
    AfterValidator,
    BaseModel,
    ByteSize,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
)
from pydantic_core import PydanticCustomError

from harvestnet import fleet
from harvestnet.bus import keys
from harvestnet.bus.session import SECURE_PROTOCOLS, zenoh_reason
from harvestnet.storage import layout
from harvestnet.storage.database import check_url
from harvestnet.storage.database import describe as describe_database

NAME = keys.NAME


class TopologyError(ValueError):
    def __init__(self, file: str, line: int | None, field: str, message: str):
        self.file, self.line, self.field, self.message = file, line, field, message
        where = f"{file}:{line}" if line else f"{file}"
        super().__init__(f"{where}: {field}: {message}" if field else f"{where}: {message}")


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RouterConfig(Strict):
    embedded: bool = True  # the launcher runs a Zenoh router in-process
    # ... the launcher of this host (`--host`); the others connect to `listen`. None: the only host's,
    # or the one launcher that runs every host's stages
    host: str | None = None
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    # raw Zenoh keys for the embedded router only, over zenoh.config: its TLS listen certificate,
    # mTLS, access_control (the router is where every client link is checked)
    config: dict[str, Any] = Field(default_factory=dict)


class ZenohConfig(Strict):
    mode: Literal["peer", "client"] = "peer"
    router: RouterConfig = Field(default_factory=RouterConfig)
    # an existing router when router.embedded is false
    connect: list[str] = Field(default_factory=list)
    # raw Zenoh keys for every session and the router
    config: dict[str, Any] = Field(default_factory=dict)

    @property
    def router_endpoints(self) -> list[str]:
        """Where sessions find the pipeline's router: the embedded one's listeners, or `connect`."""
        return self.router.listen if self.router.embedded else self.connect


class HostConfig(Strict):
    # the router(s) this host's stages connect to instead of the pipeline's (zenoh.router.listen,
    # or zenoh.connect): its site's router, itself linked to the cloud's
    router: list[str] = Field(default_factory=list)
    # this host's stages' Zenoh mode; None: zenoh.mode
    mode: Literal["peer", "client"] | None = None
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    # raw Zenoh keys for this host's stages only, over zenoh.config: e.g. its own TLS client
    # certificate and key (each host proves who it is; the router's access control keys on it)
    config: dict[str, Any] = Field(default_factory=dict)


class RoundsConfig(Strict):
    count: int = Field(4, ge=1)
    frames_per_round: int = Field(600, ge=1)
    mode: Literal["lockstep", "live"] = "lockstep"
    deadline_s: float = Field(600.0, gt=0)  # lockstep: how long the source waits for feedback


class StorageConfig(Strict):
    root: str = "./harvestnet-run"
    # The cloud's database (storage/database.py): null, a SQLite file under each host's root (one
    # cloud host); or a PostgreSQL URL, shared by annotators, trainer and tuners on any hosts.
    database: str | None = None
    # Below this much free space under the root a stage says so and the source holds its round
    # until there is room again (storage/space.py); 0: never.
    min_free: ByteSize = ByteSize(64 << 20)

    @field_validator("database")
    @classmethod
    def _server_url(cls, url: str | None) -> str | None:
        if url is not None and (problem := check_url(url)):
            raise ValueError(problem)
        return url


class RestartConfig(Strict):
    policy: Literal["never", "on-failure", "always"] = "on-failure"
    max_restarts: int = Field(3, ge=0)
    backoff_s: float = Field(1.0, ge=0)
    backoff_max_s: float = Field(30.0, ge=0)


# A buffer's bound: below 1 MiB no 720p JPEG frame fits; above 1 TiB is a typo, not a machine.
BUFFER_MIN, BUFFER_MAX = 1 << 20, 1 << 40


def _buffer_bound(size: ByteSize) -> int:
    if not BUFFER_MIN <= size <= BUFFER_MAX:
        raise PydanticCustomError(
            "buffer_bound", "a buffer's bound is 1 MiB to 1 TiB, got {size} bytes", {"size": size}
        )
    return int(size)


# bytes: a number, or one with a unit (`192 MiB`, `1.5 GB`)
BufferBytes = Annotated[ByteSize, AfterValidator(_buffer_bound)]


class StageConfig(Strict):
    kind: str
    host: str | None = None  # None: the only host
    inputs: dict[str, str | list[str]] = Field(default_factory=dict)
    params: dict[str, Any] = Field(default_factory=dict)
    restart: RestartConfig = Field(default_factory=RestartConfig)
    stop_timeout_s: float = Field(10.0, gt=0)
    # buffer name -> its bound in bytes, over the kind's defaults (Stage.buffers() names them; the
    # runtime's, like stop_timeout_s, so here rather than in the kind's params)
    buffers: dict[str, BufferBytes] = Field(default_factory=dict)

    @field_validator("restart", mode="before")
    @classmethod
    def _restart_shorthand(cls, v: Any) -> Any:
        return {"policy": v} if isinstance(v, str) else v


class TopologyModel(Strict):
    pipeline: str = Field(pattern=NAME)
    # a fleet: `{robot}` templates, see harvestnet/fleet.py
    robots: list[str] = Field(default_factory=list)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    hosts: dict[str, HostConfig] = Field(default_factory=lambda: {"local": HostConfig()})
    rounds: RoundsConfig = Field(default_factory=RoundsConfig)
    storage: StorageConfig = Field(default_factory=StorageConfig)
    stages: dict[str, StageConfig]


@dataclass(frozen=True)
class ResolvedStage:
    name: str
    kind: str
    host: str
    config: StageConfig
    params: BaseModel
    inputs: dict[str, list[str]]  # port -> Zenoh keys it subscribes to
    outputs: dict[str, str]  # port -> Zenoh key it publishes on


@dataclass(frozen=True)
class Topology:
    path: Path
    overrides: tuple[str, ...]
    model: TopologyModel
    stages: dict[str, ResolvedStage]  # in file order
    attach_files: tuple[Path, ...] = ()  # extra stage files attached to a running pipeline
    attached: tuple[str, ...] = ()  # ... and the stages they add
    lines: dict = field(default_factory=dict, repr=False, compare=False)  # Lines, for error()

    def error(self, loc: tuple, message: str) -> TopologyError:
        """An error at a field found after loading (a tree the trainer names), with its line."""
        where, line = _where(self.lines, loc, str(self.path))
        return TopologyError(where, line, _dotted(loc), message)

    @property
    def pipeline(self) -> str:
        return self.model.pipeline

    @property
    def storage_root(self) -> Path:
        root = Path(self.model.storage.root)
        return root if root.is_absolute() else (self.path.parent / root).resolve()

    @property
    def cloud_database(self) -> Path | str:
        """Where the cloud stages keep the dataset, the models and θ: a SQLite file or a URL."""
        return self.model.storage.database or layout.database_path(self.storage_root)

    def stages_on(self, host: str | None) -> list[ResolvedStage]:
        return [s for s in self.stages.values() if host is None or s.host == host]

    def path_of(self, value: str | Path) -> Path:
        """A path the topology names (weights, image trees): relative to the topology file."""
        value = Path(value)
        return value if value.is_absolute() else self.path.parent / value

    def sampler_of(self, writer: ResolvedStage) -> ResolvedStage | None:
        """The sampler stage whose decisions a cache writer stores (its N_cache and targets apply)."""
        st = self.producer_of(writer, "decisions")
        return st if st is not None and st.kind == "sampler" else None

    def producer_of(self, stage: ResolvedStage, port: str) -> ResolvedStage | None:
        """The stage of this topology that publishes what `stage`'s input `port` hears, if any."""
        for key in stage.inputs.get(port, ()):
            for st in self.stages.values():
                if key in st.outputs.values():
                    return st
        return None

    def check_same_targets(self, stage: ResolvedStage, port: str, kind: str) -> None:
        """A TopologyError when `stage` works for other targets than the `kind` stage its `port`
        hears: a θ fitted, or a model scored, for one class and used for another."""
        source = self.producer_of(stage, port)
        if source is None or source.kind != kind:
            return
        mine, theirs = stage.params.targets, source.params.targets
        if sorted(mine) != sorted(theirs):
            raise self.error(
                ("stages", stage.name, "params", "targets"),
                f"{mine}, but its `{port}` input comes from {source.name}, whose targets are {theirs}: "
                "give both the same targets",
            )

    def cache_names(self) -> dict[str, str]:
        """The name each cache writer files its caches under (its sampler's, or its own) -> its robot."""
        return {
            (self.sampler_of(st) or st).name: st.host
            for st in self.stages.values()
            if st.kind == "cache_writer"
        }

    def frame_path(self, source: ResolvedStage) -> set[str]:
        """The stages that take a frame source's frames, and those it is paced and fed back by."""
        frames = source.outputs["frames"]
        path = {
            st.name for st in self.stages.values() if any(frames in ks for ks in st.inputs.values())
        }
        for port in ("ready", "progress"):
            for key in source.inputs.get(port, []):
                try:
                    path.add(keys.parse(key)[2])
                except ValueError:  # a raw key expression names no stage
                    pass
        return path - {source.name}


# ---- YAML with line numbers -------------------------------------------------------------------

_SCALARS = yaml.SafeLoader("")  # only its scalar constructors are used
MAX_VALUES = (
    100_000  # a topology holds hundreds; a fleet of a thousand robots some tens of thousands
)


Lines = dict[tuple, tuple[str, int | None]]  # a value's path -> (file, line); "--set" for overrides


def _read(path: Path) -> tuple[Any, Lines]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise TopologyError(str(path), None, "", f"cannot read: {exc.strerror}") from None
    return _compose(text, str(path))


def _compose(text: str, file: str) -> tuple[Any, Lines]:
    """Load YAML into plain values plus a map from each value's path to its file and line (1-based)."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc)
        raise TopologyError(
            file, mark.line + 1 if mark else None, "", f"not valid YAML: {problem}"
        ) from None
    lines: Lines = {}
    inside: set[int] = set()  # the nodes being built: an alias to one of them is a loop

    def build(node: yaml.Node, path: tuple) -> Any:
        lines[path] = (file, node.start_mark.line + 1)
        # aliases are shared nodes: a loop never ends, and nested ones ("billion laughs") expand
        # exponentially; a topology has hundreds of values
        if id(node) in inside:
            raise TopologyError(
                file, node.start_mark.line + 1, _dotted(path), "a YAML alias that contains itself"
            )
        if len(lines) > MAX_VALUES:
            raise TopologyError(
                file,
                node.start_mark.line + 1,
                _dotted(path),
                f"more than {MAX_VALUES} values once its aliases are expanded",
            )
        if isinstance(node, yaml.CollectionNode):
            inside.add(id(node))
            try:
                return build_collection(node, path)
            finally:
                inside.discard(id(node))
        return _SCALARS.construct_object(node)

    def build_collection(node: yaml.CollectionNode, path: tuple) -> Any:
        if isinstance(node, yaml.MappingNode):
            out = {}
            for k, v in node.value:
                if not isinstance(k, yaml.ScalarNode):
                    raise TopologyError(
                        file, k.start_mark.line + 1, _dotted(path), "keys must be plain names"
                    )
                key = k.value
                if key in out:  # YAML itself would silently keep the last one
                    why = "; each stage needs a name of its own" if path == ("stages",) else ""
                    raise TopologyError(
                        file,
                        k.start_mark.line + 1,
                        _dotted(path + (key,)),
                        f"duplicate key {key!r}: already given at line {lines[path + (key,)][1]}{why}",
                    )
                out[key] = build(v, path + (key,))
                lines[path + (key,)] = (file, k.start_mark.line + 1)
            return out
        return [build(v, path + (i,)) for i, v in enumerate(node.value)]

    return (build(root, ()) if root is not None else None), lines


def _dotted(path: tuple) -> str:
    return ".".join(str(p) for p in path)


def _where(lines: Lines, path: tuple, default: str) -> tuple[str, int | None]:
    for n in range(len(path), -1, -1):  # the deepest part of the path that exists in the file
        if path[:n] in lines:
            return lines[path[:n]]
    return default, None


def apply_override(data: dict, assignment: str, lines: Lines) -> None:
    """``--set stages.sampler.params.cache_size=100``: the value is read as YAML."""
    dotted, sep, raw = assignment.partition("=")
    if not sep or not dotted:
        raise TopologyError("--set", None, assignment, "expected dotted.key=value")
    path = tuple(dotted.split("."))
    node = data
    for depth, part in enumerate(path[:-1], 1):
        if part not in node:
            lines[path[:depth]] = ("--set", None)  # made by this --set, not the file
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise TopologyError("--set", None, dotted, f"{part!r} is not a mapping")
    node[path[-1]] = yaml.safe_load(raw) if raw != "" else ""
    for below in [k for k in lines if k[: len(path)] == path]:  # what the file had there is gone
        del lines[below]
    lines[path] = ("--set", None)


# ---- Zenoh configuration ----------------------------------------------------------------------

# the topology's own fields set these (connect/timeout_ms and the like stay free)
OWNED_ZENOH_KEYS = ("mode", "listen", "connect", "listen/endpoints", "connect/endpoints")


# the link protocols of Zenoh 1.x (zenoh-link-*)
ZENOH_PROTOCOLS = (
    "tcp",
    "udp",
    "tls",
    "quic",
    "ws",
    "unixsock-stream",
    "unixpipe",
    "serial",
    "vsock",
)


def endpoint_problem(endpoint: str) -> str | None:
    """Why a Zenoh endpoint (`tcp/127.0.0.1:7447`) is malformed, or None: its form checked by Zenoh,
    its protocol against Zenoh's."""
    try:
        zenoh.Config().insert_json5("listen/endpoints", json.dumps([endpoint]))
    except zenoh.ZError:
        return f"{endpoint!r} is not a Zenoh endpoint: expected <protocol>/<address>, e.g. tcp/{endpoint}"
    protocol = endpoint.split("/", 1)[0]
    if protocol not in ZENOH_PROTOCOLS:
        return (
            f"{endpoint!r}: no Zenoh protocol {protocol!r}{_did_you_mean(protocol, ZENOH_PROTOCOLS)}; "
            f"known: {', '.join(ZENOH_PROTOCOLS)}"
        )
    return None


def check_zenoh(model: TopologyModel, error) -> None:
    """The raw Zenoh keys, checked by Zenoh itself (names, types, values) so a typo fails here with
    its line rather than at start; and the links the topology secures must not be bypassed."""
    z = model.zenoh
    endpoints = [
        (("zenoh", "router", "listen"), z.router.listen),
        (("zenoh", "connect"), z.connect),
    ]
    for name, host in model.hosts.items():
        endpoints += [
            (("hosts", name, f), getattr(host, f)) for f in ("router", "listen", "connect")
        ]
    for loc, values in endpoints:
        for i, endpoint in enumerate(values):
            problem = endpoint_problem(endpoint)
            if problem:
                raise error(loc + (i,), problem)
    sections = [(("zenoh", "config"), z.config), (("zenoh", "router", "config"), z.router.config)]
    sections += [(("hosts", name, "config"), host.config) for name, host in model.hosts.items()]
    for loc, items in sections:
        cfg = (
            zenoh.Config()
        )  # in order, as the sessions will: a later key may refine an earlier one
        for key, value in items.items():
            if key.strip("/") in OWNED_ZENOH_KEYS:
                raise error(
                    loc + (key,),
                    "set by the topology's own fields (zenoh.mode, zenoh.router.listen, "
                    "zenoh.connect, hosts.<name>.listen/connect), not as a raw key",
                )
            try:
                cfg.insert_json5(key, json.dumps(value))
            except (TypeError, ValueError) as exc:
                raise error(loc + (key,), f"not a JSON value: {exc}") from None
            except zenoh.ZError as exc:
                raise error(loc + (key,), f"Zenoh refuses it: {zenoh_reason(exc)}") from None
    if z.router.config and not z.router.embedded:
        raise error(
            ("zenoh", "router", "config"),
            "only the embedded router takes a config (router.embedded is false)",
        )
    peers = {name: host for name, host in model.hosts.items() if (host.mode or z.mode) == "peer"}
    if not peers:
        return
    if z.router.embedded and _acl_enabled(z.config, z.router.config):
        # Measured: with gossip, peers open links to each other that never pass the router.
        raise error(
            ("zenoh", "mode"),
            "the router's access_control only sees links through the router, and peers "
            "link to each other directly: use mode: client",
        )
    router_endpoints = z.router_endpoints
    for name, host in peers.items():
        if not host.listen and any(
            e.startswith(SECURE_PROTOCOLS) for e in router_endpoints + host.connect
        ):
            raise error(
                ("hosts", name),
                "with tls/ endpoints, peers would still link to each other over their "
                "default plain tcp/127.0.0.1:0 listener: give this host tls/ listen endpoints "
                "(and a listen certificate in its config), or use zenoh.mode: client",
            )


def _check_peer_link(
    model: TopologyModel, consumer: ResolvedStage, producer: ResolvedStage, error
) -> None:
    """Measured (tests/netns.py): peers link to each other directly, and the router does not relay
    between two peers that cannot, so two peer hosts that exchange messages across machines must
    each listen where the other reaches it."""
    z = model.zenoh
    a, b = model.hosts[consumer.host], model.hosts[producer.host]
    if (
        consumer.host == producer.host
        or (a.mode or z.mode) != "peer"
        or (b.mode or z.mode) != "peer"
    ):
        return
    if all(_loopback(e) for e in z.router_endpoints):
        return  # one machine: every loopback listener is reachable
    for name, host in ((consumer.host, a), (producer.host, b)):
        if not host.listen:
            raise error(
                ("hosts", name),
                f"{consumer.name} on {consumer.host} takes {producer.name}'s messages on "
                f"{producer.host}, both Zenoh peers, and the router does not relay between "
                "peers: make one host a client (hosts.<name>.mode: client, e.g. the cloud), "
                "or give both listen endpoints the other reaches (e.g. [tcp/0.0.0.0:0])",
            )


def _loopback(endpoint: str) -> bool:
    """tcp/127.0.0.1:7447, tls/localhost:7447, tcp/[::1]:7447: only this machine can reach it."""
    address = endpoint.partition("/")[2].rpartition(":")[0].strip("[]")
    return address in ("localhost", "::1") or address.startswith("127.")


def _acl_enabled(*configs: dict[str, Any]) -> bool:
    cfg = zenoh.Config()
    for items in configs:
        for key, value in items.items():
            cfg.insert_json5(key, json.dumps(value))
    return json.loads(cfg.get_json("access_control/enabled")) is True


# ---- validation -------------------------------------------------------------------------------


def attach_stages(data: dict, lines: Lines, extra: Path) -> list[str]:
    """Merge an attach file (a mapping with only `stages:`) into the topology; new names only."""
    more, more_lines = _read(extra)
    if (
        not isinstance(more, dict)
        or set(more) != {"stages"}
        or not isinstance(more["stages"], dict)
    ):
        raise TopologyError(
            str(extra), 1, "", "an attach file holds one mapping: stages: {name: stage, ...}"
        )
    stages = data.setdefault("stages", {})
    for name in more["stages"]:
        if name in stages:
            file, line = more_lines[("stages", name)]
            raise TopologyError(
                file, line, f"stages.{name}", "a stage of that name is already in the pipeline"
            )
    stages.update(more["stages"])
    lines.update({p: w for p, w in more_lines.items() if len(p) > 1})
    return list(more["stages"])


def read_model(
    path: str | Path, model: type[BaseModel], overrides: tuple[str, ...] | list[str] = ()
) -> BaseModel:
    """Read a YAML file (this one's format, or another of ours, e.g. a bench spec), apply ``--set``
    overrides and validate it as `model`; errors name the file, the line and the field."""
    path = Path(path)
    data, lines = _read(path)
    if not isinstance(data, dict):
        raise TopologyError(str(path), 1, "", "expected a mapping at the top level")
    for assignment in overrides:
        apply_override(data, assignment, lines)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where, line = _where(lines, tuple(first["loc"]), str(path))
        raise TopologyError(where, line, _dotted(tuple(first["loc"])), _message(first)) from None


def load(
    path: str | Path,
    overrides: tuple[str, ...] | list[str] = (),
    attach: tuple[str | Path, ...] | list[str | Path] = (),
) -> Topology:
    """Read, override (``--set``), attach extra stages, validate and resolve keys."""
    path = Path(path)
    file = str(path)
    data, lines = _read(path)
    if not isinstance(data, dict):
        raise TopologyError(file, 1, "", "expected a mapping at the top level")
    for assignment in overrides:
        apply_override(data, assignment, lines)

    def error(loc: tuple, message: str) -> TopologyError:
        where, line = _where(lines, loc, file)
        return TopologyError(where, line, _dotted(loc), message)

    attached = [name for extra in attach for name in attach_stages(data, lines, Path(extra))]
    fleet.expand(data, lines, error)
    attached = fleet.expand_names(attached, data.get("robots"))

    try:
        model = TopologyModel.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise error(
            tuple(first["loc"]),
            _stage_message(first, data, lines) or _message(first, TopologyModel),
        ) from None

    from harvestnet.stages import registry  # stage kinds know their ports and parameters

    if not model.hosts:
        raise error(("hosts",), "at least one host is needed")
    for name in model.hosts:  # a key chunk, and a robot's folder name
        if not re.match(NAME, name):
            raise error(("hosts", name), "a host name may hold only letters, digits, '_' and '-'")
    check_zenoh(model, error)
    if model.zenoh.router.host is not None and model.zenoh.router.host not in model.hosts:
        raise error(
            ("zenoh", "router", "host"),
            f"unknown host {model.zenoh.router.host!r}; hosts: {', '.join(model.hosts)}",
        )
    resolved: dict[str, ResolvedStage] = {}
    outputs_by_stage: dict[str, dict[str, str]] = {}
    kinds = {}
    for name, st in model.stages.items():
        loc = ("stages", name)
        if not re.match(NAME, name):
            raise error(loc, "a stage name may hold only letters, digits, '_' and '-'")
        try:
            kinds[name] = registry.kind(st.kind)
        except KeyError:
            raise error(
                loc + ("kind",),
                f"unknown stage kind {st.kind!r}{_did_you_mean(st.kind, registry.KINDS)}; "
                f"known: {', '.join(registry.KINDS)}",
            ) from None
        host = st.host
        if host is None:
            if len(model.hosts) != 1:
                raise error(loc, "'host' is needed when the topology has several hosts")
            host = next(iter(model.hosts))
        elif host not in model.hosts:
            raise error(loc + ("host",), f"unknown host {host!r}; hosts: {', '.join(model.hosts)}")
        outputs_by_stage[name] = {
            p: keys.port_key(model.pipeline, host, name, p) for p in kinds[name].OUTPUTS
        }
        try:
            params = kinds[name].Params.model_validate(st.params)
        except ValidationError as exc:
            first = exc.errors()[0]
            message = _message(first, kinds[name].Params)
            raise error(loc + ("params",) + tuple(first["loc"]), message) from None
        known = kinds[name].buffers()
        for buffer in st.buffers:
            if buffer not in known:
                raise error(
                    loc + ("buffers", buffer),
                    f"{st.kind} has no buffer {buffer!r}{_did_you_mean(buffer, known)}; "
                    f"buffers: {', '.join(known)}",
                )
        resolved[name] = ResolvedStage(name, st.kind, host, st, params, {}, outputs_by_stage[name])

    producer = {key: name for name, outs in outputs_by_stage.items() for key in outs.values()}
    for name, st in model.stages.items():
        cls = kinds[name]
        for port, refs in st.inputs.items():
            loc = ("stages", name, "inputs", port)
            if port not in cls.INPUTS:
                raise error(
                    loc,
                    f"{st.kind} has no input {port!r}; inputs: {', '.join(cls.INPUTS) or 'none'}",
                )
            spec = cls.INPUTS[port]
            ref_list = refs if isinstance(refs, list) else [refs]
            if len(ref_list) > 1 and not spec.many:
                raise error(loc, "this input takes one source")
            resolved[name].inputs[port] = [
                _resolve_ref(ref, spec, model, kinds, outputs_by_stage, lambda m: error(loc, m))
                for ref in ref_list
            ]
        for port, spec in cls.INPUTS.items():
            if spec.required and port not in st.inputs:
                raise error(
                    ("stages", name, "inputs"),
                    f"{st.kind} needs input {port!r} ({' or '.join(spec.schema.accepted)})",
                )
        for port, ks in resolved[name].inputs.items():
            for key in ks:
                if key in producer:
                    _check_peer_link(model, resolved[name], resolved[producer[key]], error)
            if cls.INPUTS[port].per_robot:  # it hears its own robot's share only (Port.per_robot)
                resolved[name].inputs[port] = [
                    keys.robot_key(key, resolved[name].host) for key in ks
                ]
    return Topology(
        path.resolve(),
        tuple(overrides),
        model,
        resolved,
        tuple(Path(a).resolve() for a in attach),
        tuple(attached),
        lines,
    )


def _resolve_ref(ref, spec, model, kinds, outputs_by_stage, fail) -> str:
    """An input names ``stage.port`` (checked against the stage's outputs) or a raw key expression."""
    if "/" in ref:
        return _raw_key(ref, spec, model, kinds, outputs_by_stage, fail)
    stage, sep, port = ref.partition(".")
    if not sep:
        raise fail(f"{ref!r} should be 'stage.port' or a key expression")
    if stage not in model.stages:
        raise fail(
            f"no stage named {stage!r}{_did_you_mean(stage, model.stages)}; stages: {', '.join(model.stages)}"
        )
    out = kinds[stage].OUTPUTS.get(port)
    if out is None:
        raise fail(
            f"stage {stage!r} ({model.stages[stage].kind}) publishes no {port!r}; it publishes: "
            f"{', '.join(kinds[stage].OUTPUTS)}"
        )
    if out.schema.name not in spec.schema.accepted:
        raise fail(
            f"{ref} carries {out.schema.name}, this input expects {' or '.join(spec.schema.accepted)}"
        )
    return outputs_by_stage[stage][port]


def _raw_key(ref, spec, model, kinds, outputs_by_stage, fail) -> str:
    """A raw key expression must be one; one in this pipeline's key space that names a stage of this
    topology must be a key that stage publishes (a stage not in the topology may be a replay's or an
    attached stage's)."""
    try:
        zenoh.KeyExpr(ref)
    except zenoh.ZError as exc:
        raise fail(f"{ref!r} is not a Zenoh key expression: {zenoh_reason(exc)}") from None
    parts = ref.split("/")
    if (
        len(parts) != 5
        or parts[:2] != [keys.ROOT, model.pipeline]
        or parts[3] not in outputs_by_stage
        or any("*" in p or "$" in p for p in parts)
    ):
        return ref
    stage = parts[3]
    port = next((p for p, key in outputs_by_stage[stage].items() if key == ref), None)
    if port is None:
        raise fail(
            f"no stage publishes {ref}: stage {stage!r} ({model.stages[stage].kind}) publishes "
            f"{', '.join(outputs_by_stage[stage].values())}"
        )
    return _resolve_ref(f"{stage}.{port}", spec, model, kinds, outputs_by_stage, fail)


def _stage_message(error: dict, data: dict, lines: Lines) -> str | None:
    """A stage with no kind that a `--set` made is a stage name the file does not have: a typo."""
    loc = tuple(error["loc"])
    if error["type"] != "missing" or len(loc) != 3 or loc[0] != "stages" or loc[2] != "kind":
        return None
    if lines.get(loc[:2], ("",))[0] != "--set":
        return None  # the file's own stage, without its kind: pydantic says so
    others = [
        n for n, st in (data.get("stages") or {}).items() if isinstance(st, dict) and "kind" in st
    ]
    return f"no stage {loc[1]!r} here{_did_you_mean(str(loc[1]), others)}, and a new stage needs a kind"


def _did_you_mean(word: str, known) -> str:
    close = difflib.get_close_matches(word, list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _message(error: dict, model: type[BaseModel] | None = None) -> str:
    """pydantic's message, in the file's terms where pydantic names its own classes; an unknown
    field of `model` (what was validated) with the nearest known name."""
    if error["type"] == "extra_forbidden" and model is not None:
        known = _fields_at(model, error["loc"][:-1])
        if known:
            return f"unknown field{_did_you_mean(str(error['loc'][-1]), known)}; fields: {', '.join(known)}"
    if error["type"] in ("model_type", "dict_type"):
        return f"should be a mapping, got {_yaml_type(error['input'])}"
    if error["type"] in ("byte_size", "byte_size_unit"):
        return f"should be a size in bytes (e.g. 192 MiB, 1.5 GB), got {_yaml_type(error['input'])}"
    if error["type"] == "value_error" and "error" in error.get("ctx", {}):
        return str(
            error["ctx"]["error"]
        )  # our validator's words, without pydantic's "Value error, "
    return error["msg"]


def _fields_at(model: Any, loc: tuple) -> list[str]:
    """The field names of the pydantic model that `loc` leads to from `model` (through nested
    models, optional ones, and dicts and lists of them), or [] where it leads elsewhere."""
    for part in loc:
        if isinstance(model, type) and issubclass(model, BaseModel):
            field = model.model_fields.get(part) if isinstance(part, str) else None
            if field is None:
                return []
            model = field.annotation
        elif typing.get_origin(model) in (dict, list):
            model = typing.get_args(model)[-1]  # a key or an index: the values' type
        else:
            return []
        models = [
            a for a in typing.get_args(model) if isinstance(a, type) and issubclass(a, BaseModel)
        ]
        if typing.get_origin(model) not in (dict, list) and models:
            model = models[0]  # Optional[Model], Model | None
    if isinstance(model, type) and issubclass(model, BaseModel):
        return list(model.model_fields)
    return []


def _yaml_type(value: Any) -> str:
    if isinstance(value, str):
        return f"the string {value!r}"
    return {
        bool: "a boolean",
        int: "a number",
        float: "a number",
        list: "a list",
        type(None): "nothing (null)",
    }.get(type(value), type(value).__name__)


def describe(topo: Topology, host: str | None = None) -> str:
    """What ``--check`` prints: every stage with its host, kind and keys."""
    out = [
        f"pipeline {topo.pipeline!r} from {topo.path}",
        f"rounds: {topo.model.rounds.count} x "
        f"{topo.model.rounds.frames_per_round} frames, {topo.model.rounds.mode}",
        f"storage: {topo.storage_root}",
        f"cloud database: {describe_database(topo.cloud_database)}",
    ]
    z = topo.model.zenoh
    out.append(
        f"zenoh: mode {z.mode}, "
        + (
            f"embedded router on {', '.join(z.router.listen)}"
            if z.router.embedded
            else f"connect {', '.join(z.connect)}"
        )
    )
    for st in topo.stages_on(host):
        out.append(f"- {st.name} ({st.kind}) on {st.host}, restart {st.config.restart.policy}")
        for port, ks in st.inputs.items():
            out.extend(f"    in  {port:<12} <- {k}" for k in ks)
        for port, k in st.outputs.items():
            out.append(f"    out {port:<12} -> {k}")
    return "\n".join(out)


def mermaid(topo: Topology, host: str | None = None) -> str:
    """The stage graph as a Mermaid flowchart: a box per stage, grouped by host, an edge per input."""
    producer = {
        key: (st.name, port) for st in topo.stages.values() for port, key in st.outputs.items()
    }
    shown = {st.name for st in topo.stages_on(host)}
    out = ["flowchart LR"]
    for i, h in enumerate(topo.model.hosts):
        members = [st for st in topo.stages_on(h) if st.name in shown]
        if members:
            out.append(f'  subgraph host{i}["{h}"]')
            out.extend(f'    {st.name}["{st.name}<br/><small>{st.kind}</small>"]' for st in members)
            out.append("  end")
    for st in topo.stages.values():
        for port, ks in st.inputs.items():
            for key in ks:
                # a per-robot input hears `<output>/<robot>` (keys.robot_key): its producer's output
                parent = key.rsplit("/", 1)[0]
                src, out_port = producer.get(key) or producer.get(parent) or (None, key)
                if st.name in shown or src in shown:
                    source = src or f'key{zlib.crc32(key.encode())}["{key}"]'
                    label = out_port if out_port == port else f"{out_port} → {port}"
                    out.append(f"  {source} -- {label} --> {st.name}")
    return "\n".join(out)
