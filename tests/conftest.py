import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from harvestnet.bus.codec import decode_all

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def router_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def launch(*args: str, timeout: float) -> subprocess.CompletedProcess:
    """Run harvestnet-launch as a user would, in its own process."""
    return subprocess.run(
        [sys.executable, "-m", "harvestnet.tools.launch", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def listen(endpoint: str, key: str, schema, out: list, stop) -> None:
    """A tap of our own on the bus (run it in a thread): every message on `key` until `stop` is set,
    waiting for the launcher's router to come up."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    session = None
    while session is None and not stop.is_set():
        try:
            session = zenoh.open(cfg)
        except zenoh.ZError:  # the launcher's router is not up yet
            stop.wait(0.2)
    if session is None:
        return
    try:
        sub = session.declare_subscriber(
            key, lambda s: out.extend(decode_all(s.payload.to_bytes(), schema)[0])
        )
        stop.wait()
        sub.undeclare()
    finally:
        session.close()


def wait_for(predicate, timeout: float = 30.0) -> bool:
    """Poll until predicate() is true; False after `timeout` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return False
