"""The `ros2` kind: a live ROS 2 image topic as rmw_zenoh puts it on Zenoh (harvestnet/rmw_zenoh.py),
heard through the robot's Zenoh router, in rounds of frames_per_round frames that never run out.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import zenoh
from pydantic import Field, field_validator

from harvestnet import rmw_zenoh, ros2
from harvestnet.bus.session import BusUnreachable, zenoh_reason
from harvestnet.images import Size
from harvestnet.sources.base import Source, SourceFrame
from harvestnet.sources.capture import FrameSubsampler, stretch_start
from harvestnet.sources.spec import PositiveInt, RunContext, SizeSpec, Spec
from harvestnet.topology import endpoint_problem  # the topology's own rule for an endpoint

# A camera driver keeps a few frames and drops the oldest: so does this queue (and at most
# QUEUE_BYTES of them, the newest always kept), so the pipeline takes the latest frames.
QUEUE_FRAMES = 4
QUEUE_BYTES = 64 * 2**20
WAIT_S = 0.1  # a wait for the next frame looks this often whether the stage is stopping
# A topic silent this long is logged with the image topics that do have publishers (a typo, or
# the camera's other topic: image_raw/compressed), and again each time as long again has passed.
SILENT_LOG_S = 30.0
ROUTER_WAIT_S = 10.0  # as long as a stage waits for its own router
COUNTERS = ("undecodable", "wrong_type", "dropped", "missed")
# In the ROS graph: a node with a subscription of each image type the topic's publishers have
# (a publisher may send only while it has one), best effort so that it matches every publisher.
NODE = "harvestnet_source"
SUBSCRIPTION_QOS = rmw_zenoh.QoS(reliability=rmw_zenoh.BEST_EFFORT, depth=QUEUE_FRAMES)

log = logging.getLogger(__name__)


class Ros2Spec(Spec):
    kind: Literal["ros2"]
    topic: str  # a sensor_msgs/msg/Image or CompressedImage topic, e.g. /camera/image_raw
    domain_id: int = Field(0, ge=0)  # the robot's ROS_DOMAIN_ID
    connect: list[str] = Field(default_factory=lambda: [rmw_zenoh.ROUTER], min_length=1)
    size: SizeSpec | None = 32
    every_n: PositiveInt = 1

    @property
    def gives_truth(self) -> bool:
        return False

    @field_validator("topic")
    @classmethod
    def _topic(cls, v: str) -> str:
        return rmw_zenoh.topic_name(v)

    @field_validator("connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for endpoint in v:
            problem = endpoint_problem(endpoint)
            if problem:
                raise ValueError(problem)
        return v


@dataclass(frozen=True)
class _Sample:
    msgtype: str
    payload: bytes
    attachment: rmw_zenoh.Attachment
    arrived_ns: int


class Ros2Source(Source):
    """The images on one ROS 2 topic, sensor_msgs/msg/Image (the raw encodings of
    harvestnet/images.py) or sensor_msgs/msg/CompressedImage (jpeg, png), the type read off each
    message's key. Its own Zenoh session, in client mode, connects to `connect` (the robot's
    rmw_zenohd) and subscribes to the topic of every type and type hash, volatile: what was sent
    before it subscribed is not asked for. In the ROS graph it is node /harvestnet_source with a
    best-effort subscription of the image type of each of the topic's publishers. Rounds are
    consecutive stretches of frames_per_round frames and never run out; there is no truth. A frame
    keeps its header stamp (the publish time where the stamp is 0, the arrival where that is 0
    too); its track is the VIDEO_TRACK_S stretch of that time, as a camera's.

    Counted (`counters`): `undecodable`, a message whose attachment, CDR or pixels do not decode;
    `wrong_type`, a message on the topic that is no image; `dropped`, frames that came faster than
    the pipeline took them (the oldest go); `missed`, gaps in a publisher's sequence numbers (sent
    but never heard: best-effort QoS, a congested link). Each is logged the first time."""

    def __init__(
        self,
        topic: str,
        frames_per_round: int,
        *,
        domain_id: int = 0,
        connect: list[str] | tuple[str, ...] = (rmw_zenoh.ROUTER,),
        size: Size | None = None,
        every_n: int = 1,
        clock=time.time_ns,
        router_wait_s: float = ROUTER_WAIT_S,
        silent_log_s: float = SILENT_LOG_S,
    ):
        if frames_per_round < 1:
            raise ValueError(f"frames_per_round must be >= 1, got {frames_per_round}")
        self.topic = rmw_zenoh.topic_name(topic)
        self.frames_per_round, self.size = frames_per_round, size
        self.subsampler = FrameSubsampler(every_n)
        # The heartbeat copies it from its own thread: its keys are all there from the start.
        self.counters: Counter = Counter(dict.fromkeys(COUNTERS, 0))
        self._clock = clock
        self._silent_log_s = silent_log_s
        self._ready = threading.Condition()
        self._queue: deque[_Sample] = deque()
        self._queued_bytes = 0
        self._arrived = 0  # image messages heard, for every_n
        self._last_seq: dict[bytes, int] = {}  # publisher gid -> its last sequence number
        self._stopped = False  # a plain flag: interrupt() may run in a signal handler
        self._session = _open_client(list(connect), router_wait_s)
        key = rmw_zenoh.topic_subscription(domain_id, self.topic)
        self._subscriber = self._session.declare_subscriber(key, self._on_sample)
        self._domain_id, self._zid = domain_id, str(self._session.info.zid())
        node = rmw_zenoh.node_token(domain_id, self._zid, 0, NODE)
        self._tokens = {None: self._session.liveliness().declare_token(node)}  # msgtype -> token
        self._graph = self._session.liveliness().declare_subscriber(
            rmw_zenoh.topic_tokens(domain_id, rmw_zenoh.PUBLISHER, self.topic),
            self._on_publisher,
            history=True,
        )

    @classmethod
    def from_spec(cls, spec: Ros2Spec, run: RunContext) -> Ros2Source:
        """Rounds of the run's frames_per_round."""
        return cls(
            spec.topic,
            run.frames_per_round,
            domain_id=spec.domain_id,
            connect=spec.connect,
            size=spec.size,
            every_n=spec.every_n,
        )

    def rounds(self) -> None:
        return None

    def round_frames(self, r: int) -> Iterator[SourceFrame]:
        self._check_round(r)
        kept = 0
        while kept < self.frames_per_round:
            sample = self._next()
            if sample is None:
                return  # interrupted: the stage is stopping
            try:
                msg = ros2.deserialize(sample.payload, sample.msgtype)
                pixels, encoded = ros2.frame_image(msg, sample.msgtype, self.size)
            except ValueError as exc:
                self._count("undecodable", str(exc))
                continue
            stamp = ros2.stamp_ns(msg) or sample.attachment.source_timestamp_ns or sample.arrived_ns
            yield SourceFrame(
                pixels,
                None,
                None,
                f"ros2:{self.topic}#{sample.attachment.sequence_number}",
                f"ros2:{self.topic}@{stretch_start(stamp / 1e9)}s",
                captured_ns=stamp,
                encoded=encoded,
            )
            kept += 1

    def interrupt(self) -> None:
        self._stopped = True

    def close(self) -> None:
        with self._ready:
            self._stopped = True  # no token is declared past here
        self._graph.undeclare()
        for token in self._tokens.values():
            token.undeclare()
        self._subscriber.undeclare()
        self._session.close()

    def _on_publisher(self, sample: zenoh.Sample) -> None:
        """On a Zenoh thread: a publisher of the topic came; a subscription of its image type
        joins the graph, once per type."""
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            endpoint = rmw_zenoh.parse_endpoint_token(str(sample.key_expr))
            msgtype = rmw_zenoh.ros_type(endpoint.dds_type)
        except ValueError:
            return  # not rmw_zenoh's: none of our business
        with self._ready:
            if msgtype not in ros2.IMAGE_TYPES or msgtype in self._tokens or self._stopped:
                return
            token = rmw_zenoh.endpoint_token(
                rmw_zenoh.SUBSCRIPTION,
                self._domain_id,
                self._zid,
                0,
                len(self._tokens),
                NODE,
                self.topic,
                msgtype,
                endpoint.type_hash,
                SUBSCRIPTION_QOS,
            )
            self._tokens[msgtype] = self._session.liveliness().declare_token(token)

    def _next(self) -> _Sample | None:
        """The oldest queued frame, waiting for one; None once interrupted."""
        since, silent_for = time.monotonic(), self._silent_log_s
        while True:
            with self._ready:
                if self._queue:
                    sample = self._queue.popleft()
                    self._queued_bytes -= len(sample.payload)
                    return sample
                if self._stopped:
                    return None
                self._ready.wait(WAIT_S)
            if time.monotonic() - since >= silent_for:  # the graph is asked outside the lock
                log.warning(
                    "%s: no image for %.0f s; image topics with a publisher in domain %d: %s",
                    self.topic,
                    silent_for,
                    self._domain_id,
                    self._published_images() or "none",
                )
                silent_for += self._silent_log_s

    def _published_images(self) -> str:
        """The image topics that rmw_zenoh publishers declare in the domain, with their types."""
        found = set()
        tokens = rmw_zenoh.topic_tokens(self._domain_id, rmw_zenoh.PUBLISHER, None)
        for reply in self._session.liveliness().get(tokens, timeout=1.0):
            try:
                endpoint = rmw_zenoh.parse_endpoint_token(str(reply.ok.key_expr))
                msgtype = rmw_zenoh.ros_type(endpoint.dds_type)
            except (ValueError, AttributeError):  # an error reply, or a token not rmw_zenoh's
                continue
            if msgtype in ros2.IMAGE_TYPES:
                found.add(f"{endpoint.topic} ({msgtype})")
        return ", ".join(sorted(found))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """On a Zenoh thread: checks the key and attachment, and queues the payload undecoded."""
        key = str(sample.key_expr)
        try:
            msgtype = rmw_zenoh.parse_topic_key(key).msgtype
        except ValueError:
            msgtype = key
        if msgtype not in ros2.IMAGE_TYPES:
            images = ", ".join(ros2.IMAGE_TYPES)
            self._count("wrong_type", f"a {msgtype} message, not an image ({images})")
            return
        try:
            raw = sample.attachment
            attachment = rmw_zenoh.Attachment.parse(None if raw is None else raw.to_bytes())
        except ValueError as exc:
            self._count("undecodable", str(exc))
            return
        arrived = self._clock()
        with self._ready:
            last = self._last_seq.get(attachment.gid)
            self._last_seq[attachment.gid] = attachment.sequence_number
            if last is not None and attachment.sequence_number > last + 1:
                self._count(
                    "missed",
                    "a publisher's messages that never arrived",
                    n=attachment.sequence_number - last - 1,
                )
            index, self._arrived = self._arrived, self._arrived + 1
            if not self.subsampler.keep(index, None):
                return
            payload = sample.payload.to_bytes()
            self._queue.append(_Sample(msgtype, payload, attachment, arrived))
            self._queued_bytes += len(payload)
            while len(self._queue) > 1 and (
                len(self._queue) > QUEUE_FRAMES or self._queued_bytes > QUEUE_BYTES
            ):
                self._queued_bytes -= len(self._queue.popleft().payload)
                self._count("dropped", "frames come faster than the pipeline takes them")
            self._ready.notify()

    def _count(self, counter: str, why: str, n: int = 1) -> None:
        with self._ready:
            self.counters[counter] += n
            first = self.counters[counter] == n
        if first:
            log.warning(
                "%s: %s (counted as source.%s; only the first is logged)", self.topic, why, counter
            )


def _open_client(connect: list[str], wait_s: float) -> zenoh.Session:
    """A Zenoh client session on the robot's router; BusUnreachable if none answers in time."""
    cfg = rmw_zenoh.client_config(connect)
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return zenoh.open(cfg)
        except zenoh.ZError as exc:  # a client's open fails at once while no router answers
            reason = zenoh_reason(exc)
        if time.monotonic() > deadline:
            raise BusUnreachable(
                f"ros2 source: no Zenoh router answered at {', '.join(connect)} within "
                f"{wait_s:.0f} s ({reason}): is the robot's rmw_zenohd running there?"
            )
        time.sleep(0.25)
