"""What the tests share: the bus (a real router of the test's own, and client sessions on a
router), the launcher and stage processes in the background, and reading their logs.

A test that needs no real bus runs its stage with the stage test kit (harvestnet.stages.testing).
"""

import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from pgserver import PostgresServer

from harvestnet import topology
from harvestnet.bus.codec import decode_all
from harvestnet.bus.session import Publisher, open_router, subscribe
from harvestnet.tools.bench.common import free_endpoint, free_port

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


@pytest.fixture(scope="session")
def postgres():
    """A real PostgreSQL server for the session (tests/pgserver.py); skipped where there is none."""
    server = PostgresServer()
    yield server
    server.close()


@pytest.fixture(params=["sqlite", "postgresql"])
def new_database(request, tmp_path):
    """Makes a new, empty cloud database on each call, in each engine: a SQLite file, or a
    database of its own on the PostgreSQL server. Returns where it is (a path, or a URL)."""
    made = iter(range(1000))
    if request.param == "sqlite":
        return lambda: tmp_path / f"cloud-{next(made)}.sqlite"
    server = request.getfixturevalue("postgres")
    return server.new_database


@pytest.fixture
def router_endpoint() -> str:
    return free_endpoint()


def wait_for(predicate, timeout: float = 30.0) -> bool:
    """Poll until predicate() is true; False after `timeout` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return False


# ---- the bus ---------------------------------------------------------------------------------


def client_config(endpoint: str, raw: dict | None = None) -> zenoh.Config:
    """A Zenoh client of the test's own, configured by hand outside any topology (as an outsider
    would): `raw` adds config keys (a TLS certificate, say)."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5(
        "timestamping/enabled", "true"
    )  # its state publishers keep a late-joiner cache
    for key, value in (raw or {}).items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def listen(endpoint: str, key: str, schema, out: list, stop) -> None:
    """A tap of our own on the bus (run it in a thread): every message on `key` until `stop` is set,
    waiting for the launcher's router to come up. (Client does the same without a thread.)"""
    session = None
    while session is None and not stop.is_set():
        try:
            session = zenoh.open(client_config(endpoint))
        except zenoh.ZError:  # the launcher's router is not up yet
            stop.wait(0.2)
    if session is None:
        return
    try:
        sub = subscribe(session, key, "stream", lambda _k, p: out.extend(decode_all(p, schema)[0]))
        stop.wait()
        sub.undeclare()
    finally:
        session.close()


class Client:
    """A client session on a router: what the stages publish, as it happens, and publishers of the
    test's own. A launcher's router may not be up yet: it waits for it (`wait_s`)."""

    def __init__(self, endpoint: str, wait_s: float = 60.0):
        self.session = None
        assert wait_for(lambda: self._open(endpoint), timeout=wait_s), (
            f"no Zenoh router came up at {endpoint}"
        )
        self._declared: list = []

    def _open(self, endpoint: str) -> bool:
        try:
            self.session = zenoh.open(client_config(endpoint))
            return True
        except zenoh.ZError:  # a client's open fails at once while no router answers
            return False

    def on(self, key: str, callback, qos: str = "stream", history: int = 1) -> None:
        """callback(key, payload) for each payload on `key` (a key expression)."""
        self._declared.append(subscribe(self.session, key, qos, callback, history=history))

    def listen(self, key: str, schema, qos: str = "stream", history: int = 1) -> list[dict]:
        """Every message on `key`, decoded (batches into their messages), appended as it comes."""
        out: list[dict] = []
        self.on(key, lambda _k, p: out.extend(decode_all(p, schema)[0]), qos, history)
        return out

    def publisher(self, key: str, qos: str = "stream") -> Publisher:
        pub = Publisher(self.session, key, qos)
        self._declared.append(pub)
        return pub

    def tokens(self, key: str) -> list[str]:
        """The liveliness token's changes on `key`, as they come: 'SampleKind.PUT' / '...DELETE'."""
        kinds: list[str] = []
        self._declared.append(
            self.session.liveliness().declare_subscriber(
                key, lambda s: kinds.append(str(s.kind)), history=True
            )
        )
        return kinds

    def declare_token(self, key: str) -> None:
        """A liveliness token of the test's own: on the bus as a stage, until close()."""
        self._declared.append(self.session.liveliness().declare_token(key))

    def close(self) -> None:
        for declared in reversed(self._declared):
            declared.undeclare()
        self._declared = []
        self.session.close()


class Bus(Client):
    """A real Zenoh router on a free loopback port in the test's process (as the launcher embeds
    it), and a client session on it. Stage processes reach it with the `overrides`."""

    def __init__(self):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.overrides = [f"zenoh.router.listen=[{self.endpoint}]"]
        self.router = open_router(topology.load(ROOT / "topology.yaml", self.overrides))
        super().__init__(self.endpoint, wait_s=10)

    def close(self) -> None:
        super().close()
        self.router.close()


ROUTER = """
import json, signal, sys, zenoh
cfg = zenoh.Config()
cfg.insert_json5("mode", '"router"')
cfg.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
cfg.insert_json5("connect/endpoints", json.dumps(sys.argv[2:]))
cfg.insert_json5("scouting/multicast/enabled", "false")
cfg.insert_json5("timestamping/enabled", "true")
session = zenoh.open(cfg)
print("router up", flush=True)
signal.sigwait({signal.SIGINT, signal.SIGTERM})
session.close()
"""


def start_router(listen: str, *connect: str) -> subprocess.Popen:
    """A Zenoh router as a process of its own (one to kill, or a site's linked to `connect`);
    stop it with terminate()."""
    proc = subprocess.Popen(
        [sys.executable, "-c", ROUTER, listen, *connect], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "router up"
    return proc


@pytest.fixture
def bus():
    b = Bus()
    try:
        yield b
    finally:
        b.close()


# ---- processes -------------------------------------------------------------------------------

LAUNCHER = ("-m", "harvestnet.tools.launch")
STAGE = ("-m", "harvestnet.stages")


def sets(overrides) -> list[str]:
    """The --set arguments for topology overrides."""
    return [arg for o in overrides for arg in ("--set", o)]


def launch(*args: str, timeout: float) -> subprocess.CompletedProcess:
    """Run harvestnet-launch to its end, as a user would, in its own process."""
    return subprocess.run(
        [sys.executable, *LAUNCHER, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def _python(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], **kwargs)


class Running:
    """A harvestnet process in the background (`python ARGS`, from the project's root), every line
    of its output kept with the time it was read. `python`: how to start it (in a network
    namespace, say: netns.Hosts.python bound to a host)."""

    def __init__(self, *args: str, python=_python, **popen):
        self.proc = python(
            *args,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            **popen,
        )
        self.lines: list[tuple[float, str]] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line))

    @property
    def out(self) -> str:
        return "".join(line for _, line in list(self.lines))

    def expect(self, text: str, timeout: float) -> None:
        """Wait until a line of its output holds `text`; fail with the output if none does."""
        assert wait_for(lambda: text in self.out, timeout=timeout), self.out[-3000:]

    def ups(self, stage: str) -> list[tuple[float, int]]:
        """(when, pid) of each start of the stage, from its 'up (pid N)' log line."""
        pattern = log_line(stage, "INFO", r"up \(pid (\d+)\)")
        return [(t, int(m.group(1))) for t, line in list(self.lines) if (m := pattern.match(line))]

    def pids(self) -> dict[str, int]:
        """Each stage's latest pid, from its 'up' log lines."""
        found = re.compile(r"^\S+ (\S+) +INFO +up \(pid (\d+)\)")
        return {
            m.group(1): int(m.group(2)) for _, line in list(self.lines) if (m := found.match(line))
        }

    def wait(self, timeout: float) -> int:
        """Its exit code; killed if it has not exited within `timeout`."""
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            self.kill()

    def stop(self, timeout: float = 120, sig: int = signal.SIGINT) -> int:
        """Ctrl-C (or `sig`), and its exit code once it has stopped (killed past `timeout`)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.wait(timeout)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=30)
        self.reader.join(timeout=10)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.kill()


def start_launcher(*args: str, overrides=(), **kwargs) -> Running:
    """harvestnet-launch ARGS --set OVERRIDE ... in the background."""
    return Running(*LAUNCHER, *args, *sets(overrides), **kwargs)


def start_stage(
    name: str, overrides=(), *args: str, topology_file="topology.yaml", **kwargs
) -> Running:
    """One stage as the launcher starts it (`python -m harvestnet.stages`), in the background."""
    return Running(*STAGE, str(topology_file), name, *sets(overrides), *args, **kwargs)


# ---- logs ------------------------------------------------------------------------------------


def assert_every_round_in_a_dataset_equal_to_the_caches(root, rounds: int) -> None:
    """A default run's outcome: every round in report.json, a cache per round, and the dataset's
    harvest exactly the caches' items, each once."""
    import sqlite3

    from harvestnet.storage import layout
    from harvestnet.storage.dataset import content_hash
    from harvestnet.storage.round_cache import read_round_cache

    report = json.loads((root / "report.json").read_text())
    assert sorted(int(r) for r in report["rows"]) == list(range(-1, rounds))
    caches = layout.round_caches(layout.cache_dir(root, "local") / "sampler")
    assert len(caches) == rounds
    harvested = {content_hash(it.image) for c in caches for it in read_round_cache(c)}
    db = sqlite3.connect(layout.database_path(root))
    stored = [i for (i,) in db.execute("SELECT id FROM items WHERE round >= 0")]
    db.close()
    assert sorted(stored) == sorted(harvested), "an item is missing, stored twice, or not cached"


def log_line(stage: str, level: str, message: str) -> re.Pattern:
    """A stage's log line (`HH:MM:SS.mmm <stage> <LEVEL> <message>`) whose message starts with the
    regular expression `message`; the padding between the fields is the format's business."""
    return re.compile(rf"^\S+ {re.escape(stage)} +{level} +{message}", re.M)


def logged(out: str, stage: str, level: str, text: str) -> re.Match | None:
    """The first line of `out` where the stage logged a message starting with `text` (literal)."""
    return log_line(stage, level, re.escape(text)).search(out)
