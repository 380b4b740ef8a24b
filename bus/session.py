"""A Zenoh session opened from the topology, and the publishers and subscribers of the three
qualities of service (bus/qos.py says which schema travels with which)."""

from __future__ import annotations

import base64
import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh
import zenoh.ext as zx

from harvestnet.bus.codec import Wire
from harvestnet.bus.qos import QoS, delivery_of
from harvestnet.bus.schemas import Schema


@dataclass(frozen=True)
class Port:
    schema: Schema
    required: bool = False  # an input the topology must connect
    many: bool = False  # an input that may list several sources
    ring: int = 64  # frames: how many the reader keeps before dropping the oldest
    # One key per robot, `<key>/<robot>` (keys.robot_key): an output sends each message to its `robot`
    # field's; an input hears only its own host's. So N uploaders each get their own acks, not N x theirs.
    per_robot: bool = False

    @property
    def qos(self) -> QoS:
        """The schema's, from bus/qos.py."""
        return delivery_of(self.schema).qos

    @property
    def history(self) -> int:
        """state: how many of the latest samples a late joiner gets (the schema's, from bus/qos.py)."""
        return delivery_of(self.schema).history


class BusUnreachable(RuntimeError):
    pass


class BusMisconfigured(BusUnreachable):
    """A session's own configuration is wrong (a certificate file that is not there): retrying will not help."""


# Raw config keys whose value is a file; a relative path is taken from the topology file's folder,
# like every other path in the topology.
FILE_KEYS = frozenset(
    {
        "root_ca_certificate",
        "listen_private_key",
        "listen_certificate",
        "connect_private_key",
        "connect_certificate",
        "dictionary_file",
        "public_key_file",
        "private_key_file",
        "known_keys_file",
    }
)
SECURE_PROTOCOLS = ("tls/", "quic/")


@dataclass(frozen=True)
class RawKey:
    field: (
        str  # where the topology set it: zenoh.config, zenoh.router.config or hosts.<name>.config
    )
    key: str  # a Zenoh config path, e.g. transport/link/tls/root_ca_certificate
    value: object  # file paths made absolute


def raw_keys(topo, host: str | None, *, router: bool = False) -> list[RawKey]:
    """The raw Zenoh keys one session gets, in the order they apply: zenoh.config, then the router's
    or the host's own config (a later key of the same path wins)."""
    z = topo.model.zenoh
    sections = [("zenoh.config", z.config)]
    if router:
        sections.append(("zenoh.router.config", z.router.config))
    elif host:
        sections.append((f"hosts.{host}.config", topo.model.hosts[host].config))
    base = topo.path.parent
    return [
        RawKey(field, key, _absolute_files(key, value, base))
        for field, items in sections
        for key, value in items.items()
    ]


def _absolute_files(key: str, value, base: Path):
    if isinstance(
        value, dict
    ):  # a key may also carry a whole sub-tree, e.g. transport/link/tls: {...}
        return {k: _absolute_files(f"{key}/{k}", v, base) for k, v in value.items()}
    if isinstance(value, str) and key.rstrip("/").rsplit("/", 1)[-1] in FILE_KEYS:
        path = Path(value).expanduser()
        return str(path if path.is_absolute() else base / path)
    return value


def _files(key: str, value) -> list[tuple[str, str]]:
    if isinstance(value, dict):
        return [f for k, v in value.items() for f in _files(f"{key}/{k}", v)]
    return [(key, value)] if isinstance(value, str) and key.rsplit("/", 1)[-1] in FILE_KEYS else []


_PEM_BLOCK = re.compile(r"-----BEGIN ([A-Z0-9 ]+)-----(.*?)-----END \1-----", re.S)


def _pem_problem(key: str, path: Path) -> str | None:
    """What is wrong with a certificate or key file, or None. Zenoh refuses a bad one only at the
    handshake, which then reads like a router that is down: check here, and name the file."""
    name = key.rsplit("/", 1)[-1]
    kind = (
        "CERTIFICATE"
        if name.endswith("certificate")
        else "PRIVATE KEY"
        if name.endswith("private_key")
        else None
    )
    if kind is None:
        return None
    try:
        # replace, not refuse: text around the blocks (openssl's "Bag Attributes") may be UTF-8
        text = path.read_text(encoding="ascii", errors="replace")
    except OSError as exc:
        return f"cannot be read ({exc.strerror})"
    blocks = _PEM_BLOCK.findall(text)
    if not any(label.endswith(kind) for label, _ in blocks):
        found = ", ".join(sorted({label for label, _ in blocks})) or "nothing in PEM form"
        return f"holds no PEM {kind.lower()} (found {found})"
    for label, body in blocks:
        try:
            base64.b64decode("".join(body.split()), validate=True)
        except ValueError:
            return f"has a damaged {label} block (not base64)"
    return None


def zenoh_reason(exc: Exception) -> str:
    """Zenoh's message without the Rust source locations it appends (`... at /root/.cargo/...rs:86.`)."""
    text = str(exc)
    inner = re.search(r'msg: "(.*?)", location', text)  # a JSON5 error: the message alone
    if inner:
        return inner.group(1).replace('\\"', '"')
    text = re.sub(r'^Str\("(.*)"\)', r"\1", re.sub(r"\s+at \S+\.rs:\d+\.?", "", text).strip())
    return text or type(exc).__name__


def zenoh_config(topo, host: str | None, *, router: bool = False) -> zenoh.Config:
    z = topo.model.zenoh
    cfg = zenoh.Config()
    # No multicast: every link comes from the topology, so nothing depends on the LAN.
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("timestamping/enabled", "true")  # the late-joiner cache needs timestamps
    if router:
        cfg.insert_json5("mode", '"router"')
        cfg.insert_json5("listen/endpoints", json.dumps(z.router.listen))
        connect = z.connect
    else:
        h = topo.model.hosts[host] if host else None
        mode = (h.mode if h else None) or z.mode
        cfg.insert_json5("mode", json.dumps(mode))
        connect = routers_of(topo, host) + (h.connect if h else [])
        listen = h.listen if h and h.listen else (["tcp/127.0.0.1:0"] if mode == "peer" else [])
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    for raw in raw_keys(topo, host, router=router):
        # Zenoh would only say "Unable to connect" for a missing certificate: say which one.
        for key, path in _files(raw.key, raw.value):
            if not Path(path).is_file():
                raise BusMisconfigured(
                    f"{raw.field}: {key}: no such file {path} (relative paths are taken from "
                    f"the topology file's folder)"
                )
            problem = _pem_problem(key, Path(path))
            if problem:
                raise BusMisconfigured(f"{raw.field}: {key}: {path} {problem}")
        cfg.insert_json5(raw.key, json.dumps(raw.value))
    return cfg


def routers_of(topo, host: str | None) -> list[str]:
    """The router endpoints a host's sessions connect to: its own (a site's), else the pipeline's."""
    own = topo.model.hosts[host].router if host else []
    return own or topo.model.zenoh.router_endpoints


def open_session(topo, host: str | None, *, wait_s: float = 10.0) -> zenoh.Session:
    """Open a stage's session and check it reached a router: an unreachable bus fails loudly."""
    deadline = time.monotonic() + wait_s
    session = None
    while True:
        if session is None:
            try:
                session = zenoh.open(zenoh_config(topo, host))
            except zenoh.ZError:
                pass  # a client's open fails at once while no router answers (not up yet): try again
        if session is not None and list(session.info.routers_zid()):
            return session
        if time.monotonic() > deadline:
            break
        time.sleep(0.05 if session is not None else 0.25)
    if session is not None:
        session.close()
    where = routers_of(topo, host)
    hint = ""
    if any(e.startswith(SECURE_PROTOCOLS) for e in where):
        # A refused TLS handshake reads exactly like a router that is down.
        hint = (
            " (over TLS this is also what a refused handshake looks like: is the router's certificate signed "
            "by root_ca_certificate and made out to the endpoint's name; with mTLS, has this host a certificate "
            "of that CA?)"
        )
    raise BusUnreachable(
        f"no Zenoh router answered at {', '.join(where)} within {wait_s:.0f} s{hint}"
    )


def open_router(topo) -> zenoh.Session:
    endpoints = ", ".join(topo.model.zenoh.router.listen)
    try:
        return zenoh.open(zenoh_config(topo, None, router=True))
    except zenoh.ZError as exc:
        reason = (
            "the port is taken (another pipeline running? Give this one a port of its own: "
            "--set zenoh.router.listen=[tcp/127.0.0.1:PORT]; its tools find it in its bus.json)"
            if "in use" in str(exc)
            else zenoh_reason(exc)
        )
        raise BusUnreachable(
            f"cannot start the embedded Zenoh router on {endpoints}: {reason}"
        ) from None
    except BusMisconfigured as exc:
        raise BusMisconfigured(
            f"cannot start the embedded Zenoh router on {endpoints}: {exc}"
        ) from None


class Publisher:
    def __init__(self, session: zenoh.Session, key: str, qos: QoS, history: int = 1):
        self.key = key
        if qos == "state":
            self._pub = zx.declare_advanced_publisher(
                session,
                key,
                cache=zx.CacheConfig(max_samples=history),
                publisher_detection=True,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        elif qos == "frames":
            self._pub = session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA
            )
        else:
            self._pub = session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )

    def put(self, wire: Wire | bytes) -> None:
        """One put: a codec.Wire, or bare bytes (a payload without attachment)."""
        if isinstance(wire, Wire):
            self._pub.put(wire.payload, attachment=wire.attachment)
        else:
            self._pub.put(wire)

    def undeclare(self) -> None:
        self._pub.undeclare()


def subscribe(
    session: zenoh.Session,
    key: str,
    qos: QoS,
    on_payload: Callable[[str, Wire], None],
    history: int = 1,
):
    """The callback runs on a Zenoh thread: it must only hand the message over (see stages.base.Inbox)."""

    def callback(sample: zenoh.Sample) -> None:
        on_payload(str(sample.key_expr), wire_of(sample))

    return subscribe_samples(session, key, qos, callback, history)


def wire_of(sample: zenoh.Sample) -> Wire:
    """A sample's payload and attachment as Python bytes: the one copy out of Zenoh's buffers
    (zenoh-python's ZBytes has no buffer protocol, so no view of them can be had)."""
    attachment = sample.attachment
    return Wire(sample.payload.to_bytes(), None if attachment is None else attachment.to_bytes())


def subscribe_samples(
    session: zenoh.Session,
    key: str,
    qos: QoS,
    on_sample: Callable[[zenoh.Sample], None],
    history: int = 1,
):
    """subscribe, handing over the whole sample (the tools read its timestamp). With the state QoS,
    the last `history` samples of every state publisher on `key` arrive at once."""
    if qos == "state":
        return zx.declare_advanced_subscriber(
            session,
            key,
            on_sample,
            history=zx.HistoryConfig(detect_late_publishers=True, max_samples=history),
        )
    return session.declare_subscriber(key, on_sample)
