"""When may a stage close round r? When it has handled as many items of r as the upstream stage
said it sent (the count rides on the upstream end-of-round marker), or — if some were lost on a
latest-wins link — when the marker is in and nothing of r has arrived for `grace_s`.

Markers travel as state that keeps the last MARKER_HISTORY of them (bus/qos.py): a stage restarted mid-round (or
cut off by a router outage) is handed the end marker it missed when it subscribes again. A marker
of a round already closed (such a replay) is ignored and counted as `repeated_markers`; at a first
start, so is one of a round before the first one the stage got items of (`markers_from_before_start`).
Markers and items travel on different keys, so a live marker may also come before its round's first
item: one that comes before any item is held until the first item says which it is."""

from __future__ import annotations

import time
from collections import Counter, deque

from harvestnet.stages.base import Stage

FEEDBACK_WAIT_S = 10.0  # how long a restarted stage's items wait for the feedback's replay


# The version of the cloud's feedback fitted after round r (round -1: D^0) is r + this: f^0 is v0,
# θ v1 is fitted for it, and each round adds one to both.
VERSION_AFTER_ROUND = {"model": 1, "θ": 2}


def out_of_run(what: str, msg: dict, rounds: int) -> str | None:
    """Why a model or θ (`what`) from the bus cannot be one this run's trainer or tuner made (None:
    it may be): its version must be the one fitted after its round, and no round lies past the
    run's last. So a forged v901 cannot hold the real versions out; a forged version within the
    run is for the secure topology's access control to keep off the bus (only the cloud may write
    the trainer's and the tuner's keys)."""
    r, version = msg["through_round"], msg["version"]
    if version != r + VERSION_AFTER_ROUND[what]:
        return f"{what} v{version} cannot be fitted through round {r}"
    if not -1 <= r < rounds:
        return f"{what} v{version} is fitted through round {r}: the run has rounds 0-{rounds - 1}"
    return None


class UntilFeedback:
    """Items that reach a restarted stage before the replay of the cloud's latest feedback it runs
    on (the model, θ): they wait here for it, at most FEEDBACK_WAIT_S, then go on as they always
    would. A first start is never held (the source waits for the feedback before round 0)."""

    def __init__(
        self,
        stage: Stage,
        active: bool,
        most: int = 256,
        max_bytes: int | None = None,
        size_of=lambda msg: 0,
    ):
        """At most `most` items, and `max_bytes` of them as `size_of` measures one; the oldest
        goes first (counted `dropped_waiting_for_feedback`)."""
        self.stage, self.active = stage, active
        self.until = time.monotonic() + FEEDBACK_WAIT_S
        self.items: deque = deque()
        self.most, self.max_bytes, self.size_of, self.bytes = most, max_bytes, size_of, 0

    def hold(self, msg: dict) -> bool:
        """True if msg is kept for later (call release() once the feedback is in)."""
        if not self.active or time.monotonic() > self.until:
            return False
        self.bytes += self.size_of(msg)
        while self.items and (
            len(self.items) >= self.most
            or (self.max_bytes is not None and self.bytes > self.max_bytes)
        ):
            self.bytes -= self.size_of(self.items.popleft())
            self.stage.counters["dropped_waiting_for_feedback"] += 1
        self.items.append(msg)
        self.stage.counters["held_for_feedback"] += 1
        self.stage.tick_by(self.until)
        return True

    def release(self) -> list[dict]:
        self.active = False
        items, self.items, self.bytes = list(self.items), deque(), 0
        return items

    def expired(self) -> bool:
        return self.active and time.monotonic() > self.until


class RoundCloser:
    def __init__(self, grace_s: float = 5.0):
        self.grace_s = grace_s
        self.handled: Counter = Counter()
        self._expected: dict[int, int] = {}
        self._last_progress: dict[int, float] = {}
        self.closed: set[int] = set()

    def count(self, round_index: int, items: int = 1) -> None:
        if items:
            self.handled[round_index] += items
            self._last_progress[round_index] = time.monotonic()

    def expect(self, round_index: int, items: int) -> bool:
        """Takes the upstream count for a round; False (and nothing changes) for a round already
        closed or already expected: the marker is a repeat."""
        if round_index in self.closed or round_index in self._expected:
            return False
        self._expected[round_index] = items
        self._last_progress.setdefault(round_index, time.monotonic())
        self._last_progress[round_index] = max(self._last_progress[round_index], time.monotonic())
        return True

    def due(self, replayed_before: int | None = None) -> list[tuple[int, int]]:
        """Rounds ready to close, oldest first, as (round, items missing); each is returned once.

        Rounds close in order: a round waits while an earlier one may still get items. A restarted
        stage names the round it went on with (`replayed_before`): rounds before it are over, and
        their replayed markers close at once. Waiting out the grace for them put their markers
        after the current round's, which a 2-deep marker history then lost downstream."""
        now = time.monotonic()
        out = []
        for r in sorted(self._expected):
            missing = max(0, self._expected[r] - self.handled[r])
            over = replayed_before is not None and r < replayed_before
            if not (missing == 0 or over or now - self._last_progress[r] > self.grace_s):
                break
            out.append((r, missing))
            del self._expected[r]
            self._last_progress.pop(r, None)
            self.closed.add(r)
        return out


class RoundFollower(Stage):
    """A stage that closes each round after its upstream stage did (inference, sampler, cache_writer).

    It reads the upstream end-of-round marker on its `rounds` input and gets
    `close_round(r, robot, missing)` once per round. Of its items it says `self.handled(r)` once
    each is dealt with; a stage that holds items before it deals with them (a batch, a join) also
    says `self.saw(r)` as each arrives.
    """

    def setup(self) -> None:
        self.closer = RoundCloser()
        self._robots: dict[int, str] = {}
        self.first_round: int | None = None  # of the first item this start got (see saw())
        self._held_markers: list[
            dict
        ] = []  # end markers that came before any item (see from_before())

    def expected(self, marker: dict) -> int:
        """How many items of the round the upstream marker promises."""
        return marker["frames"]

    def busy(self) -> bool:
        """True while items already taken are not yet handled (e.g. a batch in progress)."""
        return False

    def close_round(self, r: int, robot: str, missing: int) -> None:
        raise NotImplementedError

    def saw(self, r: int) -> None:
        """An item of round r arrived (its round is then this start's first, if none came before)."""
        if self.first_round is None:
            self.first_round = r

    def handled(self, r: int, items: int = 1) -> None:
        """`items` items of round r are dealt with: counted against the upstream marker's promise,
        and the rounds that are then complete are closed."""
        self.saw(r)
        self.closer.count(r, items)
        self.close_due()

    def from_before(self, marker: dict) -> bool:
        """A replayed marker of a round that ended before this stage first started (an attached
        stage is handed the last two): it promises items, and comes before the first round this
        start got items of. A restarted stage takes every marker: its round may have ended while
        it was down. One that comes before any item is held (True) and handled again at the
        first tick after an item came."""
        r = marker["round"]
        if self.restarts or not self.expected(marker):
            return False
        if self.first_round is None:
            self._held_markers.append(marker)
            return True
        if r >= self.first_round:
            return False
        self.counters["markers_from_before_start"] += 1
        return True

    def on_rounds(self, msg: dict) -> None:
        if msg["event"] != "end" or self.from_before(msg):
            return
        if not self.closer.expect(msg["round"], self.expected(msg)):
            self.counters["repeated_markers"] += 1
            return
        self._robots[msg["round"]] = msg["robot"]
        self.close_due()

    def tick(self) -> None:
        if self._held_markers and self.first_round is not None:
            held, self._held_markers = self._held_markers, []
            for marker in held:
                self.on_rounds(marker)
        self.close_due()

    def close_due(self) -> None:
        if self.busy():
            return
        for r, missing in self.closer.due(self.first_round if self.restarts else None):
            self.close_round(r, self._robots.pop(r), missing)
