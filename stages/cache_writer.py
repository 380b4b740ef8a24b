"""cache_writer: C^i.Append(x^t) iff a^t = 1 (Algorithm 1, line 9) — one MCAP file per round.

Decisions and frames arrive on separate keys, so each waits here for the other by frame id, in
either order. Each joined item is appended to the round's journal at once (storage/round_cache.py);
the round's file is compacted, fsynced and renamed when the round closes.

The contract with the sampler:

- A decision with ``cached=True`` asks for its frame to be written. One with ``evicts=<frame id>``
  also displaces that earlier cached frame of the same round (a priority-queue or reservoir policy
  with a full N_cache): the evicted frame is not in the closed cache, whether its frame came before
  this decision or comes after it (it is then not written at all). The journal records it on
  "/evicted" as {frame_id, by}, so a crash does not bring the frame back.
- The sampler's end-of-round marker carries ``cached``, the frames its closed cache must hold
  (cached decisions less evictions), and ``decided``, its decisions with ``cached=True``
  (bus/schemas.py ROUND_VALUES; a marker without ``decided`` promises nothing).
- A restarted sampler sends its round's cached decisions again, marked ``resent``: the writer
  takes only those it has not dealt with (one the killed sampler noted but never sent).
- The writer closes the round once it has dealt with ``decided`` frames — each written, refused
  (over a budget, or its write failed), or made unnecessary by its eviction coming first — or, if
  some never arrived, once the marker is in and nothing of the round came for the grace period
  (counted as ``frames_missing``).

The join buffer (frames whose decision is on its way) is bounded in bytes (`buffers.join`). At
the bound the oldest frame goes: it is the likeliest to have no decision coming (one lost on the
way), and every frame in the buffer is still undecided, so this is the only choice that never
touches a frame known to be wanted. It is counted `join_dropped`; if its decision then comes and
caches it, the frame is refused in the journal as `lost_in_join_buffer` (counted `join_lost`), so
the round closes on its count without waiting for the grace, and its close says how many were
lost so. A round's frames still waiting when it closes can have no use and are let go.

Budgets: ``max_items`` (default: the sampler's N_cache) bounds the items in the cache at any time;
``max_bytes`` bounds the round's final file. An item over either is not written; the stage counts
it and warns once per round. A failed write (a full disk) is logged once per round and counted;
the round's journal keeps every item written before it, and the stage keeps going.

Restart: the journal of a round this writer did not close is resumed at start — its intact prefix
stands (evictions applied), and the round goes on with the frames and decisions still to come.
It closes at its end marker, or, since a marker published while the writer was down is lost, when
a later round shows up: at once on a later round's decision or marker (the sampler has finished
this one), or once this round is quiet for the grace period after a later round's frame (a live
source runs ahead of the sampler). Frames missed while down are never waited for: they are counted
missing when the marker says how many there were. A decision that came before the crash for a frame
that had not is lost with the process (decisions are not journaled). A round whose final file exists
is never rewritten.
"""

from __future__ import annotations

import signal
import threading
import time
from collections import Counter, OrderedDict
from pathlib import Path

import numpy as np
from pydantic import Field

from harvestnet.bus import schemas
from harvestnet.bus.session import Port
from harvestnet.stages.base import Buffer, MiB, NoParams, payload_bytes
from harvestnet.stages.rounds import RoundFollower
from harvestnet.storage import layout
from harvestnet.storage.round_cache import Added, CachedItem, RoundCacheWriter

# A held frame's decoded fields beyond its image (ids, shape, timestamps), counted against the bound.
FRAME_OVERHEAD = 1024
# a round whose file could not be finished (disk full) is tried again this often
RETRY_CLOSE_S = 5.0


class Params(NoParams):
    max_items: int | None = Field(None, ge=0)
    """Frames one round's cache holds; null: the `cache_size` of the sampler feeding it."""
    max_bytes: int | None = Field(None, ge=1)
    """The most bytes a round's final file may take; null: no limit."""


class CacheWriter(RoundFollower):
    kind = "cache_writer"
    Params = Params
    INPUTS = {
        "frames": Port(schemas.FRAME, required=True, ring=512),
        "decisions": Port(schemas.DECISION, required=True),
        "rounds": Port(schemas.ROUND, required=True),
    }
    OUTPUTS = {"closed": Port(schemas.CACHE_CLOSED)}
    BUFFERS = {
        "join": Buffer(
            192 * MiB,
            "frames waiting for their decision: the oldest is dropped (`join_dropped`); if it "
            "was to be cached it counts as `join_lost` and the round's close reports it",
        )
    }

    def setup(self) -> None:
        super().setup()
        sampler = self.topo.sampler_of(self.spec)
        self.sampler_name = sampler.name if sampler else self.name
        self.targets = set(sampler.params.targets) if sampler else set()
        self.max_items = self.params.max_items
        if self.max_items is None and sampler is not None:
            self.max_items = sampler.params.cache_size
        # the join buffer: frames waiting for their decision, oldest first, and their bytes
        self.frames: OrderedDict[str, dict] = OrderedDict()
        self.frames_bytes = 0
        self.join_bound = self.buffer_bytes("join")
        self.join_dropped: dict[str, int] = {}  # frame id -> round, of frames the bound let go
        self.join_lost: Counter = Counter()  # per round: cached frames lost so
        self.waiting: dict[str, dict] = {}  # cached decisions whose frame has not arrived yet
        self.writers: dict[int, RoundCacheWriter] = {}
        self.promised: dict[
            int, int
        ] = {}  # the marker's info.cached, to check the closed cache against
        self.unended: dict[
            int, str
        ] = {}  # resumed rounds whose end marker may have been lost: robot
        self.later_frame_at: dict[int, float] = {}  # ... and when a later round's frame last showed
        self.unfinished: dict[
            int, tuple[str, RoundCacheWriter, float]
        ] = {}  # closing failed: retry at
        self.told: set[tuple[int, str]] = set()  # (round, what): warnings given once per round
        if threading.current_thread() is threading.main_thread():
            # A file size limit then fails the write (EFBIG, handled like a full disk) instead of
            # killing the process.
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        self._resume()

    # ---- restart --------------------------------------------------------------------------------
    def _resume(self) -> None:
        """Reopen the rounds a previous run left open (killed, or stopped mid-round)."""
        folders = layout.sampler_cache_dirs(self.storage, self.sampler_name)
        for part in [part for folder in folders for part in layout.journals(folder)]:
            final = layout.cache_of_journal(part)
            if final.exists():  # killed between finishing the round's file and removing its journal
                part.unlink()
                self.log.warning(
                    "%s: removed a leftover journal; %s is complete", part.name, final.name
                )
                continue
            try:
                writer = RoundCacheWriter.resume(
                    part, max_items=self.max_items, max_bytes=self.params.max_bytes
                )
            except ValueError as exc:
                self.log.warning("%s holds no items (%s); removing it", part.name, exc)
                part.unlink()
                continue
            except OSError as exc:
                self.log.error(
                    "%s: cannot reopen it (%s); its round is left as it is", part.name, exc
                )
                self.counters["write_failed"] += 1
                continue
            r = writer.round_index
            self.saw(r)  # its marker may be a replay: it is this writer's round all the same
            self.writers[r] = writer
            self.unended[r] = writer.robot
            self.closer.count(r, writer.arrived)
            self.counters["rounds_resumed"] += 1
            self.log.warning(
                "round %d: resumed from a previous run with %d items (%d evicted); continuing it",
                r,
                writer.count,
                writer.evicted_count,
            )
        # Rounds closed before: the sampler's replayed markers for them change nothing.
        for folder in folders:
            self.closer.closed.update(
                layout.round_of(final) for final in layout.round_caches(folder)
            )

    def _later_round(self, r: int, *, by_frame: bool) -> None:
        """Round r showed up: a resumed round before it whose marker may have been lost is over."""
        for q in [q for q in self.unended if q < r]:
            if by_frame:
                self.later_frame_at.setdefault(q, time.monotonic())
            else:
                self._end_without_marker(q, f"round {r} began")

    def _end_without_marker(self, r: int, why: str) -> None:
        robot = self.unended.pop(r)
        self.later_frame_at.pop(r, None)
        self.counters["rounds_ended_without_marker"] += 1
        self.log.warning(
            "round %d: its end marker was lost while this writer was down; closing it as %s "
            "(frames cached while it was down are missing)",
            r,
            why,
        )
        self._robots[r] = robot
        self.closer.expect(r, self.closer.handled[r])
        self.close_due()

    # ---- inputs ---------------------------------------------------------------------------------
    def on_frames(self, msg: dict) -> None:
        self.saw(msg["round"])
        self._later_round(msg["round"], by_frame=True)
        decision = self.waiting.pop(msg["frame_id"], None)
        if decision is not None:
            self._write(msg, decision)
            return
        if msg["round"] in self.closer.closed or msg["frame_id"] in self.frames:
            return  # no decision of a closed round is written; a duplicate changes nothing
        self.frames[msg["frame_id"]] = msg
        self.frames_bytes += _held_bytes(msg)
        while self.frames_bytes > self.join_bound and len(self.frames) > 1:
            frame_id, old = self.frames.popitem(last=False)
            self.frames_bytes -= _held_bytes(old)
            self.join_dropped[frame_id] = old["round"]
            self.counters["join_dropped"] += 1
        self.counters["peak_bytes.join"] = max(self.counters["peak_bytes.join"], self.frames_bytes)

    def _unhold(self, frame_id: str) -> dict | None:
        frame = self.frames.pop(frame_id, None)
        if frame is not None:
            self.frames_bytes -= _held_bytes(frame)
        return frame

    def on_decisions(self, msg: dict) -> None:
        self.saw(msg["round"])
        self._later_round(msg["round"], by_frame=False)
        if msg.get("resent") and self._had(msg):
            self.counters["resent_had"] += 1
            return
        frame = self._unhold(msg["frame_id"])
        dropped = self.join_dropped.pop(msg["frame_id"], None) is not None
        if not msg["cached"]:
            return
        if msg["evicts"] is not None:
            self._evict(msg)  # first: the displaced frame makes room for this one
        if dropped:
            self._lost_in_join(msg)
        elif frame is None:
            self.waiting[msg["frame_id"]] = msg
        else:
            self._write(frame, msg)

    def _had(self, decision: dict) -> bool:
        """Whether this writer has dealt with the decision already: its frame and its eviction."""
        writer = self.writers.get(decision["round"])
        if writer is None or not writer.dealt_with(decision["frame_id"]):
            return decision["frame_id"] in self.waiting
        return decision["evicts"] is None or writer.evicted(decision["evicts"])

    def _lost_in_join(self, decision: dict) -> None:
        """A cached decision for a frame the join buffer's bound let go: refused in the journal, so
        the round counts it as dealt with (now, and after a restart)."""
        r = decision["round"]
        self.counters["join_lost"] += 1
        self.join_lost[r] += 1
        try:
            writer = self._writer(decision["robot"], r)
            if writer is None:
                self.counters["round_already_closed"] += 1
                return
            arrived = writer.arrived
            writer.refuse(decision["frame_id"], "lost_in_join_buffer")
        except OSError as exc:
            self._write_failed(r, decision["robot"], exc)
            self._progress(r, 1)
            return
        self._progress(r, writer.arrived - arrived)

    def on_rounds(self, msg: dict) -> None:
        r = msg["round"]
        if msg["event"] == "end" and r in self.closer.closed:
            self.counters["repeated_markers"] += 1
            return
        if msg["event"] == "end" and self.from_before(msg):
            return
        self._later_round(r, by_frame=False)
        if msg["event"] == "end":
            self.unended.pop(r, None)
            self.later_frame_at.pop(r, None)
            self.promised[r] = schemas.marker_values(msg).get("cached", 0)
        elif msg["event"] == "done":
            for q in list(self.unended):
                self._end_without_marker(q, "the source is done")
        super().on_rounds(msg)

    def expected(self, marker: dict) -> int:
        return schemas.marker_values(marker).get("decided", 0)

    # ---- writing --------------------------------------------------------------------------------
    def _writer(self, robot: str, r: int) -> RoundCacheWriter | None:
        """The round's open writer; None once the round is closed (by this run or an earlier one)."""
        if r in self.writers:
            return self.writers[r]
        directory = layout.cache_dir(self.storage, robot)
        if (
            r in self.unfinished
            or layout.round_cache_path(directory, self.sampler_name, r).exists()
        ):
            return None
        self.writers[r] = RoundCacheWriter(
            directory,
            robot=robot,
            sampler=self.sampler_name,
            round_index=r,
            max_items=self.max_items,
            max_bytes=self.params.max_bytes,
        )
        return self.writers[r]

    def _evict(self, decision: dict) -> None:
        r, victim = decision["round"], decision["evicts"]
        self.waiting.pop(victim, None)  # its frame is not needed any more
        self._unhold(victim)
        try:
            writer = self._writer(decision["robot"], r)
        except OSError as exc:  # the round's journal cannot even be created
            self._write_failed(r, decision["robot"], exc)
            self._progress(r, 1)
            return
        if writer is None:
            self.counters["round_already_closed"] += 1
            return
        arrived = writer.arrived
        self.counters["evicted"] += 1
        try:
            writer.evict(victim, by=decision["frame_id"])
        except OSError as exc:  # it still holds for this run: close() leaves the frame out
            self._write_failed(r, decision["robot"], exc)
        self._progress(r, writer.arrived - arrived)

    def _write(self, frame: dict, decision: dict) -> None:
        r = frame["round"]
        item = CachedItem(
            frame_id=frame["frame_id"],
            seq=frame["seq"],
            t_ns=frame["t_ns"],
            image=frame["image"],
            image_format=frame["format"],
            shape=tuple(frame["shape"]),
            truth=frame["truth"],
            track=frame.get("track"),
            prediction={
                "frame_id": frame["frame_id"],
                "seq": frame["seq"],
                "label": decision["label"],
                "confidences": _floats(decision["conf"]),
                "model_version": decision["model_version"],
            },
            decision={
                "frame_id": frame["frame_id"],
                "seq": frame["seq"],
                "cached": True,
                "score": decision["score"],
                "threshold": decision["threshold"],
                "params_version": decision["params_version"],
                "policy": decision["policy"],
            },
        )
        writer = None
        try:
            writer = self._writer(frame["robot"], r)
            if writer is None:
                self.counters["round_already_closed"] += 1
                self._progress(r, 1)
                return
            arrived = writer.arrived
            added = writer.add(item)
        except OSError as exc:
            self._write_failed(r, frame["robot"], exc)
            self._progress(r, 1 if writer is None else writer.arrived - arrived)
            return
        except ValueError as exc:  # a duplicate, or an image that cannot be stored as it says
            self.counters["unwritable"] += 1
            self._once(
                r, "unwritable", "round %d: frame %s not cached: %s", r, frame["frame_id"], exc
            )
            self._progress(r, writer.arrived - arrived)
            return
        if added is Added.WRITTEN:
            self.counters["cached"] += 1
        elif added is Added.ALREADY_EVICTED:
            self.counters["evicted_before_written"] += 1
        else:
            self.counters[added.value] += 1
            limit = self.max_items if added is Added.OVER_MAX_ITEMS else self.params.max_bytes
            self._once(
                r,
                added.value,
                "round %d: the cache is full (%s = %s); cached frames beyond it are "
                "dropped and counted as %s",
                r,
                added.value.removeprefix("over_"),
                limit,
                added.value,
            )
        self._progress(r, writer.arrived - arrived)

    def _progress(self, r: int, arrived: int) -> None:
        if arrived and r in self.later_frame_at:  # still busy: the later round's frame ran ahead
            self.later_frame_at[r] = time.monotonic()
        self.handled(r, arrived)

    def _write_failed(self, r: int, robot: str, exc: OSError) -> None:
        self.counters["write_failed"] += 1
        journal = layout.journal_path(
            layout.round_cache_path(layout.cache_dir(self.storage, robot), self.sampler_name, r)
        )
        self._once(
            r,
            "write_failed",
            "round %d: cannot write to %s (%s); the frames written so far are kept, "
            "frames that cannot be written are dropped (counted as write_failed)",
            r,
            journal,
            exc,
            error=True,
        )

    def _once(self, r: int, what: str, message: str, *args, error: bool = False) -> None:
        if (r, what) not in self.told:
            self.told.add((r, what))
            (self.log.error if error else self.log.warning)(message, *args)

    # ---- closing --------------------------------------------------------------------------------
    def close_round(self, r: int, robot: str, missing: int) -> None:
        if missing:
            self.log.warning(
                "round %d: %d cached frames never arrived; closing without them", r, missing
            )
            self.counters["frames_missing"] += missing
        if self.join_lost[r]:
            self.log.warning(
                "round %d: %d cached frames were lost in the join buffer, dropped at its bound "
                "(buffers.join = %d bytes) before their decision came",
                r,
                self.join_lost[r],
                self.join_bound,
            )
        self.join_lost.pop(r, None)
        self.waiting = {k: d for k, d in self.waiting.items() if d["round"] != r}
        for frame_id in [k for k, f in self.frames.items() if f["round"] == r]:
            self._unhold(frame_id)  # decisions of a closed round are not written
        self.join_dropped = {k: q for k, q in self.join_dropped.items() if q != r}
        try:
            # a round that cached nothing still gets its (empty) file
            writer = self._writer(robot, r)
        except OSError as exc:
            self.counters["close_failed"] += 1
            self.log.error(
                "round %d: cannot create its cache file (%s); the round is not announced", r, exc
            )
            return
        if writer is None:
            self.log.warning(
                "round %d: its cache was closed by an earlier run; not announcing it again", r
            )
            return
        del self.writers[r]
        self._finish(r, robot, writer)

    def _finish(self, r: int, robot: str, writer: RoundCacheWriter) -> None:
        started = time.monotonic()
        try:
            path = writer.close()
        except OSError as exc:
            self.counters["close_failed"] += 1
            self._once(
                r,
                "close_failed",
                "round %d: cannot finish its cache file (%s); its journal is kept and "
                "finishing is retried every %.0f s",
                r,
                exc,
                RETRY_CLOSE_S,
                error=True,
            )
            self.unfinished[r] = (robot, writer, time.monotonic() + RETRY_CLOSE_S)
            return
        self.unfinished.pop(r, None)
        self.told = {(q, what) for q, what in self.told if q != r}
        promised = self.promised.pop(r, None)
        if promised is not None and promised != writer.count:
            self.log.warning(
                "round %d: the sampler cached %d frames, the cache holds %d (see the counters)",
                r,
                promised,
                writer.count,
            )
        targets = sum(truth in self.targets for truth in writer.truths)
        size = Path(path).stat().st_size
        self.publish(
            "closed",
            robot=robot,
            sampler=self.sampler_name,
            round=r,
            path=str(path),
            items=writer.count,
            bytes=size,
            targets=targets,
        )
        self.log.info(
            "round %d: cache closed, %d frames (%d true targets, %d evicted) in %s, %d bytes; "
            "compacted in %.0f ms",
            r,
            writer.count,
            targets,
            writer.evicted_count,
            path,
            size,
            1000 * (time.monotonic() - started),
        )

    def tick(self) -> None:
        now = time.monotonic()
        for r, seen in list(self.later_frame_at.items()):
            if now - seen > self.closer.grace_s:
                self._end_without_marker(r, "a later round's frames came and this one went quiet")
        for r, (robot, writer, retry_at) in list(self.unfinished.items()):
            if now >= retry_at:
                self._finish(r, robot, writer)
        super().tick()

    def teardown(self) -> None:
        # Every item is in its journal already; an open round is resumed by the next run.
        for r in list(self.writers) + list(self.unfinished):
            self.log.warning(
                "round %d: stopped with its cache still open; the next start resumes its journal", r
            )


def _held_bytes(frame: dict) -> int:
    return payload_bytes(frame["image"]) + FRAME_OVERHEAD


def _floats(conf: bytes) -> list[float]:
    return [round(float(x), 6) for x in np.frombuffer(conf, dtype=np.float32)]
