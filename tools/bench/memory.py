"""Memory, measured in one run: resident memory per stage and in all of the default pipeline, vs the import floor.

    python -m harvestnet.tools.bench.memory [--rounds R] [--frames F] [--bootstrap-epochs E0] [--epochs E]
                                            [--interval S]

The pipeline: `harvestnet-launch topology.yaml` (the repository's default topology, copied into a
temporary folder so its storage lands there) with fewer rounds and frames (`--set rounds.count=R
--set rounds.frames_per_round=F`), fewer training epochs (the trainer's peak is one epoch's: the
same data and batches every epoch; `--bootstrap-epochs 40 --epochs 15` are the defaults, and take
minutes more here) and a free router port. While it runs, every `--interval` s this
process reads, for the launcher (which also holds the embedded Zenoh router) and every stage
process: VmRSS and VmHWM (the peak RSS the kernel saw) from /proc/<pid>/status, and Pss from
/proc/<pid>/smaps_rollup. RSS counts every shared page (torch's libraries, ~all of the floor) in
each process that maps it, so RSS sums overstate what the pipeline holds; Pss divides shared pages
among the processes mapping them, so Pss sums to the real total.

Baseline in the same run, before the pipeline starts: processes that only import and wait —
`python -c "import torch, zenoh"` (the floor every stage pays), a bare interpreter, the floor plus
every stage module (each stage imports them all: validating the topology loads every kind it
names; sklearn, OpenCV, mcap, pydantic ...), and that plus an open Zenoh session (peer, loopback,
no router to talk to).

Not a test: it prints figures. Sizes depend on the machine's libraries and load less than times
do, but compare within one run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from harvestnet import topology
from harvestnet.tools.bench.common import ROOT, free_endpoint, machine_line, memory_kb, stage_pids

# Every stage process validates the whole topology, which imports every stage kind it names.
ALL_KINDS = "from harvestnet.stages import registry; [registry.kind(k) for k in registry.KINDS]"
SESSION = (
    "cfg = zenoh.Config(); cfg.insert_json5('scouting/multicast/enabled', 'false'); "
    "cfg.insert_json5('listen/endpoints', '[\"tcp/127.0.0.1:0\"]'); session = zenoh.open(cfg)"
)
FLOORS = [
    ("python (bare interpreter)", ""),
    ("python -c 'import torch, zenoh' (the floor)", "import torch, zenoh"),
    ("  + every stage module imported", f"import torch, zenoh; {ALL_KINDS}"),
    ("  + every stage module + a Zenoh session", f"import torch, zenoh; {ALL_KINDS}; {SESSION}"),
]


def floor_memory(code: str) -> dict[str, int]:
    """The memory of a process that has run `code` and waits (read once it says so)."""
    script = f"{code}\nimport sys\nprint('ready', flush=True)\nsys.stdin.read()"
    p = subprocess.Popen(
        [sys.executable, "-c", script],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert p.stdout.readline().strip() == "ready"
        time.sleep(0.3)
        return memory_kb(p.pid)
    finally:
        p.stdin.close()
        p.wait(timeout=30)


class Sampler(threading.Thread):
    """Reads every process of the run each `interval` s; keeps per-process peaks and the peak sums."""

    def __init__(self, topo_path: Path, launcher_pid: int, interval: float):
        super().__init__(daemon=True)
        self.topo_path, self.launcher_pid, self.interval = topo_path, launcher_pid, interval
        self.stop = threading.Event()
        self.peak: dict[str, dict[str, int]] = {}  # process -> max of each field
        self.last: dict[
            str, dict[str, int]
        ] = {}  # process -> its last reading (VmHWM: its peak to then)
        self.sum_peak = {"VmRSS": (0, 0.0), "Pss": (0, 0.0)}  # field -> (kB, when)
        self.samples = 0
        self.started = time.monotonic()
        self.timeline: list[tuple[float, int, int]] = []  # (s, RSS sum, Pss sum)

    def run(self) -> None:
        while not self.stop.wait(self.interval):
            procs = {"launcher + router": self.launcher_pid, **stage_pids(self.topo_path)}
            sums = {"VmRSS": 0, "Pss": 0}
            for name, pid in procs.items():
                m = memory_kb(pid)
                if m is None:
                    continue
                self.last[name] = m
                peak = self.peak.setdefault(name, {})
                for k, v in m.items():
                    peak[k] = max(peak.get(k, 0), v)
                for k in sums:
                    sums[k] += m.get(k, 0)
            now = time.monotonic() - self.started
            for k, v in sums.items():
                if v > self.sum_peak[k][0]:
                    self.sum_peak[k] = (v, now)
            self.timeline.append((now, sums["VmRSS"], sums["Pss"]))
            self.samples += 1


def mib(kb: int | None) -> str:
    return f"{kb / 1024:9.0f}" if kb else f"{'-':>9s}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m harvestnet.tools.bench.memory", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--frames", type=int, default=500, help="frames per round")
    ap.add_argument(
        "--bootstrap-epochs",
        type=int,
        default=10,
        help="the trainer's epochs_bootstrap (default 40)",
    )
    ap.add_argument(
        "--epochs", type=int, default=5, help="the trainer's epochs per round (default 15)"
    )
    ap.add_argument("--interval", type=float, default=0.25, help="seconds between samples")
    ap.add_argument("--timeout", type=float, default=400.0)
    args = ap.parse_args(argv)
    with open("/proc/meminfo") as f:
        total_mem = int(f.readline().split()[1])
    print(f"# {machine_line()}; {total_mem / 2**20:.1f} GiB RAM")

    floors = [(name, floor_memory(code)) for name, code in FLOORS]
    floor, imports = floors[1][1], floors[3][1]  # torch + zenoh; every stage module + a session

    folder = Path(tempfile.mkdtemp(prefix="bench-memory-"))
    topo_path = folder / "topology.yaml"
    shutil.copy(ROOT / "topology.yaml", topo_path)
    sets = [
        f"rounds.count={args.rounds}",
        f"rounds.frames_per_round={args.frames}",
        f"stages.trainer.params.epochs_bootstrap={args.bootstrap_epochs}",
        f"stages.trainer.params.epochs={args.epochs}",
        f"zenoh.router.listen=[{free_endpoint()}]",
    ]
    argv_launch = [sys.executable, "-m", "harvestnet.tools.launch", str(topo_path)]
    for s in sets:
        argv_launch += ["--set", s]
    log = folder / "launch.out"
    started = time.monotonic()
    with open(log, "w") as out:
        launcher = subprocess.Popen(argv_launch, cwd=folder, stdout=out, stderr=subprocess.STDOUT)
        sampler = Sampler(topo_path, launcher.pid, args.interval)
        sampler.start()
        try:
            code = launcher.wait(timeout=args.timeout)
        except subprocess.TimeoutExpired:
            launcher.terminate()
            code = launcher.wait()
        sampler.stop.set()
        sampler.join()
    wall = time.monotonic() - started
    text = log.read_text()
    if code != 0:
        print(text[-3000:])
        raise SystemExit(f"the launcher exited with {code}")
    summary = [
        line for line in text.splitlines() if line.startswith(("Summary", "  target F1", "[round]"))
    ]
    load = os.getloadavg()
    shutil.rmtree(folder, ignore_errors=True)

    print("\n## baseline: processes that only import, then wait (read 0.3 s after their imports)")
    print(f"{'process':48s} {'VmRSS MiB':>9s} {'VmHWM MiB':>9s} {'Pss MiB':>9s}")
    for name, m in floors:
        print(f"{name:48s} {mib(m['VmRSS'])} {mib(m['VmHWM'])} {mib(m.get('Pss'))}")

    print(
        f"\n## the default pipeline: harvestnet-launch topology.yaml --set {' --set '.join(sets[:4])} "
        f"({wall:.0f} s, {sampler.samples} samples every {args.interval:g} s)"
    )
    print(
        "   peak: the highest reading over the run; VmHWM: the kernel's peak RSS at the last reading; "
        "- floor, x floor: VmHWM against the floor's VmRSS; - imports: VmHWM less that of every stage module + "
        "a session (the stage's own working set)"
    )
    print(
        f"{'process':20s} {'peak RSS':>9s} {'VmHWM':>9s} {'- floor':>9s} {'x floor':>8s} {'- imports':>9s} "
        f"{'peak Pss':>9s} {'end RSS':>9s}   (MiB)"
    )
    order = [
        "launcher + router",
        *topology.load(ROOT / "topology.yaml").stages,
    ]  # as the file lists them
    names = [n for n in order if n in sampler.peak] + [n for n in sampler.peak if n not in order]
    hwm_sum = 0
    for name in names:
        peak, last = sampler.peak[name], sampler.last[name]
        hwm = last.get("VmHWM", peak["VmRSS"])
        hwm_sum += hwm
        print(
            f"{name:20s} {mib(peak['VmRSS'])} {mib(hwm)} {mib(hwm - floor['VmRSS'])} "
            f"{hwm / floor['VmRSS']:8.2f} {(hwm - imports['VmRSS']) / 1024:9.0f} {mib(peak.get('Pss'))} "
            f"{mib(last['VmRSS'])}"
        )
    (rss_peak, rss_at), (pss_peak, pss_at) = sampler.sum_peak["VmRSS"], sampler.sum_peak["Pss"]
    n = len(names)
    print(
        f"{'sum of VmHWM':20s} {'':9s} {mib(hwm_sum)} {mib(hwm_sum - n * floor['VmRSS'])} "
        f"{hwm_sum / floor['VmRSS']:8.2f}   ({n} processes: {n} x the floor would be {n * floor['VmRSS'] / 1024:.0f})"
    )
    print(
        f"   peak of the RSS sum: {rss_peak / 1024:.0f} MiB at {rss_at:.0f} s; peak of the Pss sum (what the "
        f"pipeline really holds): {pss_peak / 1024:.0f} MiB at {pss_at:.0f} s, "
        f"{pss_peak / total_mem:.1%} of RAM"
    )
    print(
        f"   floor process alone: RSS {floor['VmRSS'] / 1024:.0f} MiB, Pss {floor.get('Pss', 0) / 1024:.0f} MiB; "
        f"load after the run {load[0]:.1f}"
    )
    for line in summary[-3:]:
        print(f"   {line}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
