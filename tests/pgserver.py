"""A throwaway PostgreSQL server for a test: Debian's binaries (the `postgresql` package, which
.ci/run installs), a cluster made with initdb in a temporary folder, trust authentication, a free
port. Run as the `postgres` user when the tests run as root (postgres refuses root). A test that
needs one skips where the binaries are not there."""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
import time
import uuid
from pathlib import Path

import pytest


def bin_dir() -> Path | None:
    found = shutil.which("pg_ctl")
    if found:
        return Path(os.path.realpath(found)).parent
    versions = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"))
    return Path(versions[-1]).parent if versions else None


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class PostgresServer:
    """`prefix`: a command to run the server under (`ip netns exec <ns>`: a host of its own)."""

    def __init__(self, *, host: str = "127.0.0.1", prefix: list[str] | None = None):
        bindir = bin_dir()
        if bindir is None:
            pytest.skip("no PostgreSQL server binaries (Debian's postgresql package)")
        self.host, self.port = host, free_port() if prefix is None else 5432
        self.prefix = prefix or []
        # the postgres user must reach the folder: not under a root-only tmp_path
        self.root = Path(tempfile.mkdtemp(prefix="hn-pg-"))
        self.data = self.root / "data"
        self.as_user = []
        if os.geteuid() == 0:
            self.as_user = ["runuser", "-u", "postgres", "--"]
            shutil.chown(self.root, "postgres")
            os.chmod(self.root, 0o755)
        self._run(
            [
                str(bindir / "initdb"),
                "-D",
                str(self.data),
                "-A",
                "trust",
                "-U",
                "postgres",
                "--no-sync",
            ]
        )
        if prefix is not None:  # hosts in namespaces reach it over their private network
            with open(self.data / "pg_hba.conf", "a") as hba:
                hba.write(f"host all all {host}/24 trust\n")
        self.proc = subprocess.Popen(
            [
                *self.prefix,
                *self.as_user,
                str(bindir / "postgres"),
                "-D",
                str(self.data),
                "-p",
                str(self.port),
                "-c",
                f"listen_addresses={host}",
                "-c",
                f"unix_socket_directories={self.root}",
                "-c",
                "fsync=off",  # a test's cluster: it is thrown away
            ],
            stdout=subprocess.DEVNULL,
            stderr=open(self.root / "server.log", "w"),
        )
        self._wait_ready(bindir)

    def _run(self, argv: list[str]) -> None:
        subprocess.run([*self.as_user, *argv], check=True, capture_output=True)

    def _wait_ready(self, bindir: Path) -> None:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"postgres exited: {(self.root / 'server.log').read_text()}")
            ready = subprocess.run(
                [str(bindir / "pg_isready"), "-h", str(self.root), "-p", str(self.port)],
                capture_output=True,
            )
            if ready.returncode == 0:
                return
            time.sleep(0.1)
        raise RuntimeError("postgres did not become ready within 30 s")

    def url(self, dbname: str = "postgres") -> str:
        """Over TCP, at the server's address (in its namespace, where it has one of its own)."""
        return f"postgresql://postgres@{self.host}:{self.port}/{dbname}"

    def socket_url(self, dbname: str = "postgres") -> str:
        """Over its Unix socket: from this machine, whatever network namespace it listens in."""
        return f"postgresql://postgres@/{dbname}?host={self.root}&port={self.port}"

    def new_database(self) -> str:
        """A fresh, empty database on the server; its URL (TCP)."""
        import psycopg

        name = f"t{uuid.uuid4().hex[:12]}"
        with psycopg.connect(self.socket_url(), autocommit=True) as conn:
            conn.execute(f"CREATE DATABASE {name}")
        return self.url(name)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()  # SIGTERM: a smart shutdown
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self.root, ignore_errors=True)
