"""The per-round table `harvestnet-launch` prints, joined from what the stages publish.

Row i is round i: the model and θ the robot ran, what it saw and cached, and the test scores of
the model trained on D^{i+1} (the data including round i's cache). Row "D0" is the bootstrap.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from harvestnet.bus import schemas

SCORES = ("accuracy", "target_f1")  # the metrics the table shows: each in [0, 1]
HEADER = (
    f"{'round':>5} {'model':>5} {'θ (ver)':>12} {'seen':>6} {'cached':>6} {'targets':>7} "
    f"{'acc':>6} {'F1':>6}   (acc, F1: held-out test set, model trained after the round)"
)


@dataclass
class Row:
    round: int
    sampler: dict = field(default_factory=dict)  # sampler end-of-round values, per sampler
    caches: dict = field(default_factory=dict)  # cache closed, per sampler
    metrics: dict | None = None
    params: dict | None = None
    metrics_at: float = 0.0  # when the metrics came (the clock's time)


class RoundReport:
    # How long a round whose model is out waits for the robot's own markers. Those are stream
    # messages: sent while a robot was cut off from the cloud, they never reach this launcher,
    # though the caches they announce do (the trainer's metrics say so).
    GRACE_S = 3.0

    def __init__(self, rounds: int, samplers: int, clock=time.monotonic):
        self.rounds, self.samplers, self.clock = rounds, samplers, clock
        self.rows: dict[int, Row] = {}
        self.printed: set[int] = set()
        self.ignored = 0  # messages of no round of this run, or metrics without scores

    def _row(self, r: int) -> Row:
        return self.rows.setdefault(r, Row(r))

    def _in_run(self, r: int) -> bool:
        """A round of this run (or -1, the bootstrap): what names another is not put in the table
        (counted in `ignored`)."""
        if -1 <= r < self.rounds:
            return True
        self.ignored += 1
        return False

    def on_source_round(self, msg: dict) -> None:
        """A source with fewer rounds than the topology asks for (a folder of two days' clips) ends
        the run early: its `done` marker names the last round."""
        if msg["event"] == "done" and self._in_run(msg["round"]):
            self.rounds = min(self.rounds, msg["round"] + 1)

    def on_sampler_round(self, stage: str, msg: dict) -> None:
        # the first: a restarted sampler may close a round again, empty
        if msg["event"] == "end" and self._in_run(msg["round"]):
            self._row(msg["round"]).sampler.setdefault(
                stage, {"seen": msg["frames"], "robot": msg["robot"], **schemas.marker_values(msg)}
            )

    def on_cache_closed(self, msg: dict) -> None:
        if self._in_run(msg["round"]):
            self._row(msg["round"]).caches[msg["sampler"]] = msg

    def on_metrics(self, msg: dict) -> None:
        values = msg["values"]
        scores = [values.get(k) for k in SCORES]
        if not all(isinstance(v, (int, float)) and 0 <= v <= 1 for v in scores):
            self.ignored += 1  # the table and the summary print these: a score or nothing
            return
        if self._in_run(msg["through_round"]):
            row = self._row(msg["through_round"])
            row.metrics = {"model_version": msg["model_version"], **values}
            row.metrics_at = self.clock()

    def on_params(self, msg: dict) -> None:
        if self._in_run(msg["through_round"]):
            self._row(msg["through_round"]).params = msg

    def complete(self, r: int) -> bool:
        row = self.rows.get(r)
        # a θ fitted after a later round stands for this one's (missed while this host was cut off)
        theta = any(self.rows[q].params is not None for q in self.rows if q >= r)
        if row is None or row.metrics is None or not theta:
            return False
        # a cache the trainer went on without (a robot past the round's deadline) is not waited for either
        missing = len(row.metrics.get("caches_missing", []))
        seen_all = (
            len(row.sampler) + missing >= self.samplers
            and len(row.caches) + missing >= self.samplers
        )
        return r < 0 or seen_all or self.clock() - row.metrics_at > self.GRACE_S

    @property
    def done(self) -> bool:
        return all(self.complete(r) for r in range(-1, self.rounds))

    def new_lines(self) -> list[str]:
        """Rows that just became complete, in round order."""
        out = []
        for r in range(-1, self.rounds):
            if r in self.printed:
                continue
            if not self.complete(r):
                break
            self.printed.add(r)
            out.append(self.format(r))
        return out

    def table(self) -> list[str]:
        """Every row printed so far, in round order."""
        return [self.format(r) for r in sorted(self.printed)]

    def format(self, r: int) -> str:
        row = self.rows[r]
        m = row.metrics
        scores = f"{m['accuracy']:>6.3f} {m['target_f1']:>6.3f}"
        if r < 0:
            return f"{'D0':>5} {'-':>5} {'-':>12} {'-':>6} {'-':>6} {'-':>7} {scores}   bootstrap: f^0 trained on D^0"
        s = next(iter(row.sampler.values()), None)  # None: its markers never reached this launcher
        model = f"v{s['model_version']}" if s else "?"
        theta = f"{s['threshold']:.3f} (v{s['params_version']})" if s else "?"
        if row.caches:
            cached = sum(c["items"] for c in row.caches.values())
            targets = sum(c["targets"] or 0 for c in row.caches.values())
        else:  # as labelled in the cloud
            cached, targets = m.get("labelled", "?"), m.get("targets_labelled", "?")
        missing = f"   without {', '.join(m['caches_missing'])}" if m.get("caches_missing") else ""
        if unwritten := self.unwritten(r):
            missing += f"   {unwritten} cached but not written"
        return (
            f"{r:>5} {model:>5} {theta:>12} {self.seen(r) if s else '?':>6} {cached:>6} {targets:>7} "
            f"{scores}{missing}"
        )

    def unwritten(self, r: int) -> int:
        """Frames the samplers cached in round r that their closed caches do not hold: lost with a
        killed cache writer's process, or refused over its budget."""
        row = self.rows[r]
        return sum(
            max(0, s.get("cached", 0) - row.caches[name]["items"])
            for name, s in row.sampler.items()
            if name in row.caches
        )

    def seen(self, r: int) -> int:
        """Frames the robots saw in round r: each robot's once, however many samplers it runs."""
        per_robot = {}
        for s in self.rows[r].sampler.values():
            per_robot.setdefault(s["robot"], s["seen"])
        return sum(per_robot.values())

    def summary(self) -> dict:
        first, last = self.rows[-1].metrics, self.rows[self.rounds - 1].metrics
        return {
            "rounds": self.rounds,
            "frames_seen": sum(self.seen(r) for r in range(self.rounds)),
            "frames_cached": sum(
                c["items"] for r in range(self.rounds) for c in self.rows[r].caches.values()
            ),
            "frames_cached_not_written": sum(self.unwritten(r) for r in range(self.rounds)),
            "targets_cached": sum(
                c["targets"] or 0 for r in range(self.rounds) for c in self.rows[r].caches.values()
            ),
            "f1_first": first["target_f1"],
            "f1_last": last["target_f1"],
            "accuracy_first": first["accuracy"],
            "accuracy_last": last["accuracy"],
            "final_model_version": last["model_version"],
            "rows": {
                r: {
                    "sampler": row.sampler,
                    "caches": row.caches,
                    "metrics": row.metrics,
                    "params": row.params,
                }
                for r, row in sorted(self.rows.items())
            },
        }
