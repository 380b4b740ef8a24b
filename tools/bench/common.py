"""What harvestnet-bench and the performance scripts share: the header line, free ports, topology
files, stage processes, /proc readings.

Not a benchmark itself: each of these is written here once, for every module of the package.
"""

from __future__ import annotations

import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]  # the repository
TICKS = os.sysconf("SC_CLK_TCK")


def machine_line() -> str:
    """The header every script prints first: the figures below mean little without the load."""
    load = os.getloadavg()
    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus, load {load[0]:.1f}/{load[1]:.1f}, "
        f"python {platform.python_version()}, torch {metadata.version('torch')}, eclipse-zenoh "
        f"{metadata.version('eclipse-zenoh')}"
    )


def free_port() -> int:
    """A loopback TCP port that was free a moment ago (another process may take it before use)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    """A Zenoh endpoint on a free loopback port: where a run's embedded router listens."""
    return f"tcp/127.0.0.1:{free_port()}"


def write_topology(path: Path, topo: dict, comment: str | None = None) -> Path:
    """`topo` as the topology file `path` (keys in the order given), `comment` as its first line."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(topo, sort_keys=False)
    path.write_text(f"# {comment}\n{text}" if comment else text)
    return path


SHM_KEY = "transport/shared_memory/enabled"  # Zenoh's shared-memory switch, measured on and off


def write_robot_topology(
    path: Path,
    *,
    pipeline: str,
    endpoint: str,
    shm: bool | None,
    rounds: int,
    frames: int,
    source: dict,
    inference_params: dict,
    sampler_params: dict | None = None,
) -> Path:
    """The robot's four stages (source -> inference -> sampler -> cache writer) on one host, live
    rounds, an embedded router at `endpoint`: the topology the pipeline and real-time benches run.
    `source` is the frame_source stage's entry (params, and a progress input if paced)."""
    zen = {"mode": "peer", "router": {"embedded": True, "listen": [endpoint]}}
    if shm is not None:
        zen["config"] = {SHM_KEY: shm}
    sampler = {"kind": "sampler"}
    if sampler_params:
        sampler["params"] = sampler_params
    sampler["inputs"] = {"predictions": "inference.predictions", "rounds": "inference.rounds"}
    topo = {
        "pipeline": pipeline,
        "zenoh": zen,
        "hosts": {"local": {}},
        "rounds": {"count": rounds, "frames_per_round": frames, "mode": "live"},
        "storage": {"root": str(path.parent / "run")},
        "stages": {
            "source": {"kind": "frame_source", **source},
            "inference": {
                "kind": "inference",
                "params": inference_params,
                "inputs": {"frames": "source.frames", "rounds": "source.rounds"},
            },
            "sampler": sampler,
            "cache": {
                "kind": "cache_writer",
                "inputs": {
                    "frames": "source.frames",
                    "decisions": "sampler.decisions",
                    "rounds": "sampler.rounds",
                },
            },
        },
    }
    return write_topology(path, topo)


def percentiles(values, qs=(50, 99)) -> list[float]:
    if not len(values):
        return [float("nan")] * len(qs)
    return [float(np.percentile(values, q)) for q in qs]


# ---- /proc ---------------------------------------------------------------------------------------
def cpu_s(pid: int | str = "self") -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS  # utime, stime


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds per thread name (/proc/<pid>/task/*/comm): the Python main thread vs Zenoh's runtime."""
    out: dict[str, float] = {}
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except FileNotFoundError:
        return out
    for tid in tasks:
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = f.read().strip()
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        group = "python main" if tid == str(pid) else name.rstrip("0123456789-_") or name
        out[group] = out.get(group, 0.0) + (int(fields[11]) + int(fields[12])) / TICKS
    return out


def memory_kb(pid: int | str) -> dict[str, int] | None:
    """VmRSS and VmHWM (peak RSS) from /proc/<pid>/status, Pss from smaps_rollup where readable.
    None once the process is gone. Pss shares each shared page among the processes mapping it, so
    Pss sums to what a set of processes really holds; RSS sums count torch's libraries once per process."""
    out: dict[str, int] = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("VmRSS:", "VmHWM:")):
                    out[line.split(":")[0]] = int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError):
        return None
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    out["Pss"] = int(line.split()[1])
                    break
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return out if "VmRSS" in out else None


def stage_pids(topo_path: Path) -> dict[str, int]:
    """The `python -m harvestnet.stages TOPO NAME` processes of one topology file, by stage name,
    found in /proc (for stages a launcher started, whose pids this process does not hold)."""
    want = str(topo_path)
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                argv = f.read().decode(errors="replace").split("\0")
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
        if "harvestnet.stages" in argv and want in argv:
            i = argv.index(want)
            if i + 1 < len(argv):
                out[argv[i + 1]] = int(entry)
    return out


# ---- stage processes -----------------------------------------------------------------------------
def start_stage(
    topo_path: Path, name: str, logs: dict, extra: list[str] | tuple = ()
) -> subprocess.Popen:
    """`python -m harvestnet.stages TOPO NAME` as the launcher runs it, its output in logs[name]."""
    logs[name] = tempfile.TemporaryFile(mode="w+")
    return subprocess.Popen(
        [sys.executable, "-m", "harvestnet.stages", str(topo_path), name, *extra],
        cwd=ROOT,
        stdout=logs[name],
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def stop_stages(procs: dict[str, subprocess.Popen], order: list[str], timeout: float = 15) -> None:
    """SIGINT in `order` (sources first, as the launcher stops them), then wait; kill what hangs."""
    for name in order:
        p = procs.get(name)
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGINT)
    end = time.monotonic() + timeout
    for p in procs.values():
        try:
            p.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def log_tails(logs: dict, chars: int = 1500) -> str:
    out = []
    for name, f in logs.items():
        f.seek(0)
        out.append(f"--- {name}\n" + f.read()[-chars:])
    return "\n".join(out)


def wait_until(
    cond, what: str, timeout: float, procs: dict[str, subprocess.Popen], logs: dict
) -> None:
    """Poll cond() until true; fail with the stages' log tails if one exits or time runs out."""
    end = time.monotonic() + timeout
    while not cond():
        if any(p.poll() is not None for p in procs.values()):
            raise RuntimeError(f"a stage exited while waiting for {what}:\n{log_tails(logs)}")
        if time.monotonic() > end:
            raise RuntimeError(f"timed out waiting for {what}:\n{log_tails(logs)}")
        time.sleep(0.05)
