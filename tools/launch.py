"""harvestnet-launch: validate a topology, start the embedded Zenoh router, one process per stage,
merge their logs, apply restart policies, print the round table, and stop everything in order.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from harvestnet import topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import MalformedMessage, decode_all
from harvestnet.bus.session import BusUnreachable, open_router, open_session, routers_of, subscribe
from harvestnet.stages import registry
from harvestnet.stages.base import EXIT_CANNOT_START
from harvestnet.storage import layout, models
from harvestnet.storage.database import START_WAIT_S, server_endpoint
from harvestnet.storage.database import describe as describe_database
from harvestnet.tools.client import (
    STALE_S,
    bus_of_topology,
    live_stages,
    read_bus_facts,
    write_bus_facts,
)
from harvestnet.tools.console import LEVELS, Console, add_version
from harvestnet.tools.doctor import probe
from harvestnet.tools.kinds import kinds_markdown
from harvestnet.tools.report import HEADER, RoundReport

CLOUD_KINDS = ("annotator", "trainer", "threshold_tuner")

SIGTERM_GRACE_S = 3.0  # after SIGTERM, how long before SIGKILL
CONNECT_WAIT_S = 10.0  # how long open_session waits for a router (its default)
ATTACH_LOOK_S = 2.0  # how long an attach looks for stages of the same names on the bus


_console = Console()  # main() sets --quiet on it


def say(*lines: str) -> None:
    _console.say(*lines)


@dataclass
class StageProcess:
    spec: topology.ResolvedStage
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0
    restart_at: float | None = None
    finished: bool = False  # exited and will not be restarted
    failed: bool = False  # ... because it failed for good
    threads: list = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.spec.name

    def start(self) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        try:
            argv = self.argv + (["--restart", str(self.restarts)] if self.restarts else [])
            self.proc = subprocess.Popen(
                argv,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,
            )  # Ctrl-C reaches the launcher only: it stops stages in order
        except OSError as exc:
            raise RuntimeError(f"stage {self.name} cannot start: {exc}") from None
        t = threading.Thread(target=self._pump, args=(self.proc,), daemon=True)
        t.start()
        self.threads.append(t)

    def _pump(self, proc: subprocess.Popen) -> None:
        """The stage's output to its log file and the console. The pipe is drained whatever the
        file does, or the stage would block on its next line: lines that cannot be written (a full
        disk) go to the console only, said once, and the file goes on when they can."""
        log, unwritten = None, 0
        for raw in proc.stdout:
            line = raw.decode(errors="replace").rstrip("\n")
            try:
                if log is None:
                    log = os.open(self.log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
                os.write(log, (line + "\n").encode())
            except OSError as exc:
                if not unwritten:
                    say(f"[launch] cannot write {self.log_path} ({exc.strerror}): console only")
                unwritten += 1
            else:
                if unwritten:
                    say(f"[launch] writing {self.log_path} again ({unwritten} lines not in it)")
                    unwritten = 0
            _console.stage_line(line)
        if log is not None:
            os.close(log)

    def signal(self, sig: int) -> None:
        if self.proc and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass


class Launcher:
    def __init__(self, topo: topology.Topology, host: str | None):
        self.topo, self.host = topo, host
        # attaching: only the attached stages, beside a pipeline that is already running
        self.stages = (
            [topo.stages[n] for n in topo.attached] if topo.attached else topo.stages_on(host)
        )
        root = topo.storage_root
        layout.logs_dir(root).mkdir(parents=True, exist_ok=True)
        # Restarts of a stage within this run share it, so a restarted stage can tell its own progress
        # on disk from an earlier run's.
        self.run_id = f"{os.getpid()}-{time.time_ns()}"
        self.facts: Path | None = None  # the bus facts this launcher wrote
        self.procs = [
            StageProcess(s, self._argv(s.name), layout.logs_dir(root) / f"{s.name}.log")
            for s in self.stages
        ]
        samplers = sum(1 for s in topo.stages.values() if s.kind == "sampler")
        self.report = RoundReport(topo.model.rounds.count, samplers)
        self.alive: set[str] = set()
        self.all_up = False
        self.interrupted = 0
        self._lock = threading.Lock()
        self._subs = []

    def _argv(self, name: str) -> list[str]:
        argv = [
            sys.executable,
            "-m",
            "harvestnet.stages",
            str(self.topo.path),
            name,
            "--parent-pid",
            str(os.getpid()),
            "--run-id",
            self.run_id,
            "--name-width",
            str(max(len(n) for n in self.topo.stages)),
        ]
        for s in self.topo.overrides:
            argv += ["--set", s]
        for f in self.topo.attach_files:
            argv += ["--attach", str(f)]
        return argv

    # ---- watching the bus ----
    def _watch_rounds(self, session) -> None:
        handlers = {
            "frame_source": ("rounds", schemas.ROUND, lambda _s, m: self.report.on_source_round(m)),
            "sampler": ("rounds", schemas.ROUND, self.report.on_sampler_round),
            "cache_writer": (
                "closed",
                schemas.CACHE_CLOSED,
                lambda _s, m: self.report.on_cache_closed(m),
            ),
            "trainer": ("metrics", schemas.METRICS, lambda _s, m: self.report.on_metrics(m)),
            "threshold_tuner": ("params", schemas.PARAMS, lambda _s, m: self.report.on_params(m)),
        }
        for st in self.topo.stages.values():
            if st.kind in handlers:
                port, schema, handler = handlers[st.kind]
                out = registry.kind(st.kind).OUTPUTS[port]
                self._subs.append(
                    subscribe(
                        session,
                        st.outputs[port],
                        out.qos,
                        self._on(st.name, schema, handler),
                        history=out.history,
                    )
                )

    def _watch_liveliness(self, session) -> None:
        self._subs.append(
            session.liveliness().declare_subscriber(
                keys.pipeline_wildcard(self.topo.pipeline, keys.ALIVE), self._on_alive, history=True
            )
        )

    def _on(self, stage: str, schema, handler):
        def callback(_key: str, payload: bytes) -> None:
            try:
                messages, _ = decode_all(payload, schema)
            except MalformedMessage:
                return
            with self._lock:
                for msg in messages:
                    handler(stage, msg)
                lines = self.report.new_lines()
            if lines:
                say(*(f"[round] {line}" for line in lines))

        return callback

    def _on_alive(self, sample) -> None:
        _, _, stage, _ = keys.parse(str(sample.key_expr))
        with self._lock:
            if str(sample.kind).endswith("PUT"):
                self.alive.add(stage)
                if self.alive >= {s.name for s in self.stages} and not self.all_up:
                    self.all_up = True
                    say(f"[launch] all {len(self.stages)} stages up")
                    if not self.topo.attached:
                        say(f"[round] {HEADER}")
            else:
                self.alive.discard(stage)

    def _refuse_other_run(self, session) -> None:
        """Attach only to the run this topology's launcher started: the router the topology names
        may be another pipeline's of the same name (a second run on this machine, on that port)."""
        facts = read_bus_facts(layout.bus_facts_path(self.topo.storage_root))
        bus = bus_of_topology(self.topo)
        runs: set[str] = set()  # the run ids the live stages beat with
        end = time.monotonic() + 3 * ATTACH_LOOK_S
        while not runs and time.monotonic() < end:  # a new peer session hears beats in a moment
            runs = {
                r["run"]
                for r in live_stages(session, bus, ATTACH_LOOK_S)
                if r["run"] and (r["heartbeat_age_s"] or STALE_S + 1) <= STALE_S
            }
        where = ", ".join(bus.endpoints)
        if not runs:
            raise RuntimeError(
                f"no stage of pipeline {self.topo.pipeline!r} answers at {where}: nothing to attach to"
            )
        if facts is None:  # attaching from another host: that host's launcher's run cannot be told
            return
        if facts["run"] not in runs:  # other hosts' stages may beat with their launchers' runs
            raise RuntimeError(
                f"the stages at {where} are of run {', '.join(sorted(runs))}, not of run "
                f"{facts['run']} that this topology's launcher started: attach refused"
            )
        # the attached stages join that run: the tools see one run, and its id in their beats
        self.run_id = facts["run"]
        for p in self.procs:
            p.argv = self._argv(p.name)

    def _refuse_running(self, session) -> None:
        """Attaching a stage that is already on the bus would run it twice: refuse."""
        # A new session learns the existing tokens only after the router has told it: ask for a while.
        end = time.monotonic() + ATTACH_LOOK_S
        while time.monotonic() < end:
            for st in self.stages:
                if list(
                    session.liveliness().get(
                        keys.alive_key(self.topo.pipeline, st.host, st.name), timeout=1.0
                    )
                ):
                    raise RuntimeError(
                        f"stage {st.name!r} is already running in pipeline {self.topo.pipeline!r}: "
                        "attach refused"
                    )
            time.sleep(0.2)
        say(
            f"[launch] attaching {', '.join(s.name for s in self.stages)} to the running pipeline "
            f"{self.topo.pipeline!r}; Ctrl-C detaches them"
        )

    def _probe_endpoints(self) -> None:
        """Says at once which endpoints the topology names do not answer, rather than let the sessions
        wait for them in silence: the router to connect to, and the extra links of this run's hosts."""
        hosts = sorted({s.host for s in self.stages})
        routers = {e for h in hosts for e in routers_of(self.topo, h)} - set(
            self.topo.model.zenoh.router.listen if self._runs_router() else []
        )
        ends = [
            ("the Zenoh router at", e, f"waiting up to {CONNECT_WAIT_S:.0f} s for it")
            for e in sorted(routers)
        ]
        for h in hosts:
            ends += [
                (f"host {h}'s link to", e, "its stages reach the others only through the router")
                for e in self.topo.model.hosts[h].connect
            ]
        database = server_endpoint(self.topo.cloud_database)
        if database and any(s.kind in CLOUD_KINDS for s in self.stages):
            wait = f"its stages wait up to {START_WAIT_S:.0f} s for it at each start"
            ends.append(("the cloud database at", database, wait))
        for what, endpoint, meaning in ends:
            why = probe(endpoint)
            if why is not None and not why.startswith("not checked"):
                say(f"[launch] warning: {what} {endpoint} does not answer ({why}): {meaning}")

    def _runs_router(self) -> bool:
        """This launcher runs the embedded router: it starts the pipeline on its host (or on every host)."""
        router = self.topo.model.zenoh.router
        return (
            router.embedded
            and not self.topo.attached
            and (self.host is None or router.host in (None, self.host))
        )

    # ---- running ----
    def _refuse_shared_root(self) -> None:
        """Two runs on one storage root would write one dataset and one set of caches: a second
        launcher of this machine on a root whose launcher still runs refuses, saying whose it is."""
        facts = read_bus_facts(layout.bus_facts_path(self.topo.storage_root))
        if facts is not None and facts["host"] == socket.gethostname():
            raise RuntimeError(
                f"storage root {self.topo.storage_root} is in use by run {facts['run']} "
                f"(pipeline {facts['pipeline']!r} on {', '.join(facts['endpoints'])}, launcher "
                f"pid {facts['launcher_pid']}): stop that run, or give this one a root of its own "
                "(--set storage.root=DIR)"
            )

    def _refuse_earlier_run(self) -> None:
        """A root whose embedded cloud database holds models an earlier run trained on its rounds
        cannot hold this run: its trainer would resume past this run's rounds and train none of
        them (it stalled). f^0 alone may stay: a run starts from it (as the bench's arms do). A
        server's database is not this host's to judge. Not a --check: the topology is sound."""
        if self.topo.model.storage.database is not None:
            return
        trained = models.trained_versions(layout.database_path(self.topo.storage_root))
        if trained:
            raise RuntimeError(
                f"storage root {self.topo.storage_root} holds an earlier run (models "
                f"v{trained[0]}-v{trained[-1]} trained on its rounds): remove it, or give this "
                "run a root of its own (--set storage.root=DIR)"
            )

    def run(self) -> int:
        z = self.topo.model.zenoh
        if not self.topo.attached:
            self._refuse_shared_root()  # first: a root in use says whose run it is
            self._refuse_earlier_run()
        if self._runs_router():
            session = open_router(self.topo)
            say(f"[launch] embedded Zenoh router listening on {', '.join(z.router.listen)}")
            self._probe_endpoints()
        else:
            self._probe_endpoints()  # first: opening the session waits for the router
            session = open_session(
                self.topo, self.host or self.stages[0].host, wait_s=CONNECT_WAIT_S
            )
        try:
            if self.topo.attached:
                self._refuse_other_run(session)
                self._refuse_running(session)
            else:
                # the tools find the bus here
                self.facts = write_bus_facts(
                    self.topo, self.run_id, sorted({s.host for s in self.stages})
                )
                self._watch_rounds(session)
            self._watch_liveliness(session)
            for p in self.procs:
                p.start()
            say(
                f"[launch] started {len(self.procs)} stages: {', '.join(p.name for p in self.procs)}; "
                f"logs in {layout.logs_dir(self.topo.storage_root)}"
            )
            code = self._supervise()
            self._stop_all()
            if not self.topo.attached and self.report.printed:  # the whole table, far from its rows
                say("", f"[round] {HEADER}", *(f"[round] {line}" for line in self.report.table()))
            if code == 0 and self.report.done:
                self._summarise()
            elif self.report.printed:
                say(
                    f"[launch] stopped after {len(self.report.printed) - 1} of {self.report.rounds} rounds"
                )
            return code
        finally:
            if self.facts is not None:
                self.facts.unlink(missing_ok=True)  # the router goes with this launcher
            for sub in self._subs:
                sub.undeclare()
            session.close()

    def _supervise(self) -> int:
        # A host with a cloud stage is done with the run: the last model and θ are out
        track = any(s.kind in CLOUD_KINDS for s in self.stages)
        while True:
            if self.interrupted:
                say("[launch] interrupted: stopping stages in order")
                return 130
            with self._lock:
                lines = self.report.new_lines()  # rows that completed by waiting, not by a message
                if lines:
                    say(*(f"[round] {line}" for line in lines))
                if track and self.report.done:
                    say("[launch] all rounds complete: stopping stages in order")
                    return 0
            now = time.monotonic()
            for p in self.procs:
                if p.finished:
                    continue
                if p.restart_at is not None:
                    if now >= p.restart_at:
                        p.restart_at = None
                        p.start()
                    continue
                code = p.proc.poll()
                if code is None:
                    continue
                policy = p.spec.config.restart
                wants = policy.policy == "always" or (policy.policy == "on-failure" and code != 0)
                wants = (
                    wants and code != EXIT_CANNOT_START
                )  # its configuration is wrong: say so once
                if wants and p.restarts < policy.max_restarts:
                    delay = min(policy.backoff_s * 2**p.restarts, policy.backoff_max_s)
                    p.restarts += 1
                    p.restart_at = now + delay
                    say(
                        f"[launch] stage {p.name} exited with {code}; restart {p.restarts}/{policy.max_restarts} "
                        f"in {delay:.1f} s"
                    )
                    continue
                p.finished = True
                if code != 0:
                    p.failed = True
                    say(
                        f"[launch] stage {p.name} failed for good (exit {code}, {p.restarts} restarts); "
                        f"log: {p.log_path}"
                    )
                    return 1
                say(f"[launch] stage {p.name} finished")
            if all(p.finished for p in self.procs):
                return 0
            time.sleep(0.1)

    def _stop_all(self) -> None:
        """SIGINT each stage in pipeline order; SIGTERM past its deadline, then SIGKILL."""
        for p in self.procs:
            p.restart_at = None
            if p.proc is None or p.proc.poll() is not None:
                continue
            p.signal(signal.SIGINT)
            if not self._wait(p, p.spec.config.stop_timeout_s):
                say(
                    f"[launch] {p.name} ignored SIGINT for {p.spec.config.stop_timeout_s:.0f} s: SIGTERM"
                )
                p.signal(signal.SIGTERM)
                if not self._wait(p, SIGTERM_GRACE_S):
                    say(f"[launch] {p.name} ignored SIGTERM: SIGKILL")
                    p.signal(signal.SIGKILL)
                    p.proc.wait()
        for p in self.procs:
            for t in p.threads:
                t.join(timeout=2)

    def _wait(self, p: StageProcess, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if p.proc.poll() is not None:
                return True
            if self.interrupted > 1:  # a second Ctrl-C: no more patience
                return False
            time.sleep(0.05)
        return p.proc.poll() is not None

    def _summarise(self) -> None:
        s = self.report.summary()
        root = self.topo.storage_root
        (root / "report.json").write_text(json.dumps(s, indent=2, default=str))
        say(
            "",
            f"Summary: {s['rounds']} rounds, {s['frames_seen']} frames seen, {s['frames_cached']} cached "
            f"({s['targets_cached']} true targets).",
            f"  target F1 {s['f1_first']:.3f} (f^0) -> {s['f1_last']:.3f} (v{s['final_model_version']}); "
            f"accuracy {s['accuracy_first']:.3f} -> {s['accuracy_last']:.3f}",
            f"  caches:  {root / 'robots'}",
            f"  dataset and models: {describe_database(self.topo.cloud_database)}",
            f"  logs:    {layout.logs_dir(root)}",
            f"  report:  {root / 'report.json'}",
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="harvestnet-launch", description=__doc__)
    ap.add_argument("topology", nargs="?", help="the topology YAML file")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a value, e.g. --set rounds.count=3 --set stages.sampler.params.cache_size=20",
    )
    ap.add_argument("--host", help="start only this host's stages")
    ap.add_argument(
        "--attach",
        action="append",
        default=[],
        metavar="FILE",
        help="add the stages in FILE (a `stages:` mapping) to the pipeline already running",
    )
    ap.add_argument(
        "--check", action="store_true", help="validate and print the resolved stages and keys"
    )
    ap.add_argument(
        "--graph", action="store_true", help="check, and print the stage graph as Mermaid"
    )
    ap.add_argument(
        "--kinds",
        action="store_true",
        help="print every stage kind's ports and params (docs/topology.md holds this text)",
    )
    ap.add_argument(
        "--quiet",
        action="store_true",
        help="show only the stages' warnings and errors (logs keep all)",
    )
    ap.add_argument(
        "--log-level",
        choices=LEVELS,
        type=str.upper,
        help="the stages' log level (default INFO; HARVESTNET_LOG sets it too)",
    )
    add_version(ap)
    args = ap.parse_args(argv)
    _console.quiet = args.quiet
    if args.log_level:
        os.environ["HARVESTNET_LOG"] = args.log_level  # the stages' processes inherit it
    if args.kinds:
        print(kinds_markdown(), end="")
        return 0
    if args.topology is None:
        ap.error("the topology file is required (or --kinds)")
    try:
        topo = topology.load(args.topology, args.set, args.attach)
        if args.host and args.host not in topo.model.hosts:
            raise topology.TopologyError(
                args.topology,
                None,
                "--host",
                f"no host {args.host!r}; hosts: {', '.join(topo.model.hosts)}",
            )
        router = topo.model.zenoh.router
        if args.host and router.embedded and router.host is None and len(topo.model.hosts) > 1:
            raise topology.TopologyError(
                args.topology,
                None,
                "zenoh.router.host",
                "with --host, say which host's launcher runs the embedded router "
                "(the others connect to zenoh.router.listen)",
            )
        for st in topo.stages_on(args.host):  # another host's files are not here to check
            registry.kind(st.kind).check(topo, st)
        if problem := layout.root_problem(topo.storage_root):
            raise topo.error(("storage", "root"), problem)
    except topology.TopologyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.check or args.graph:  # --graph draws the topology, it never starts it
        print(
            topology.mermaid(topo, args.host) if args.graph else topology.describe(topo, args.host)
        )
        return 0
    launcher = Launcher(topo, args.host)

    def on_signal(signum, _frame):
        launcher.interrupted += 1

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        return launcher.run()
    except (BusUnreachable, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        launcher._stop_all()
        return 1


if __name__ == "__main__":
    sys.exit(main())
