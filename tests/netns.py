"""Hosts for a test: one network namespace per host (ip netns), each with its own loopback, all
joined by veth pairs to a bridge in the first host's namespace, on a private /24 the test picks.
Nothing leaves the namespaces; a test skips where they cannot be made (not root, no `ip`)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid

import pytest


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


class Hosts:
    def __init__(self, names: list[str]):
        if os.geteuid() != 0 or shutil.which("ip") is None:
            pytest.skip("network namespaces need root and iproute2")
        self.names = names
        tag = uuid.uuid4().hex[:6]
        self.ns = {name: f"hn{tag}{i}" for i, name in enumerate(names)}
        subnet = 10, 200 + os.getpid() % 50, int(tag[:2], 16)
        self.addr = {name: ".".join(map(str, (*subnet, i + 1))) for i, name in enumerate(names)}
        self.link = {}  # host -> its veth end on the bridge (cutting it cuts the host off)
        self.procs: list[subprocess.Popen] = []
        try:
            self._make(tag)
        except (subprocess.CalledProcessError, OSError) as exc:
            self.close()
            pytest.skip(f"cannot make network namespaces here: {getattr(exc, 'stderr', '') or exc}")

    def _make(self, tag: str) -> None:
        hub = self.names[0]
        for name in self.names:
            _ip("netns", "add", self.ns[name])
            _ip("-n", self.ns[name], "link", "set", "lo", "up")
        _ip("-n", self.ns[hub], "link", "add", "br0", "type", "bridge")
        _ip("-n", self.ns[hub], "addr", "add", f"{self.addr[hub]}/24", "dev", "br0")
        _ip("-n", self.ns[hub], "link", "set", "br0", "up")
        for i, name in enumerate(self.names[1:], start=1):
            near, far = f"hb{tag}{i}", f"hh{tag}{i}"  # the bridge's end, the host's end
            _ip("link", "add", near, "type", "veth", "peer", "name", far)
            _ip("link", "set", near, "netns", self.ns[hub])
            _ip("link", "set", far, "netns", self.ns[name])
            _ip("-n", self.ns[hub], "link", "set", near, "master", "br0", "up")
            _ip("-n", self.ns[name], "addr", "add", f"{self.addr[name]}/24", "dev", far)
            _ip("-n", self.ns[name], "link", "set", far, "up")
            self.link[name] = near

    def popen(self, host: str, argv: list[str], **kwargs) -> subprocess.Popen:
        """A process in the host's namespace (same files, same Python)."""
        proc = subprocess.Popen(["ip", "netns", "exec", self.ns[host], *argv], **kwargs)
        self.procs.append(proc)
        return proc

    def python(self, host: str, *args: str, **kwargs) -> subprocess.Popen:
        return self.popen(host, [sys.executable, *args], **kwargs)

    def cut(self, host: str) -> None:
        """The host's link to the others goes down: a partition, as a pulled cable."""
        _ip("-n", self.ns[self.names[0]], "link", "set", self.link[host], "down")

    def heal(self, host: str) -> None:
        _ip("-n", self.ns[self.names[0]], "link", "set", self.link[host], "up")

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=30)
        for ns in self.ns.values():
            subprocess.run(
                ["ip", "netns", "del", ns], capture_output=True
            )  # takes its veth ends along

    def __enter__(self) -> Hosts:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
