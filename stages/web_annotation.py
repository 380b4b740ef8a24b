"""The annotator's web mode: a page on which a person labels each uploaded item.

`LabelDesk` holds the items waiting for a person and writes each label to the dataset the moment
it is given. The stage's thread offers it items and takes back what was stored, to acknowledge on
the bus: the web server's threads never publish. `WebServer` serves the page and a small JSON API
from a `ThreadingHTTPServer` in a daemon thread. Every request must carry the token, as the query
parameter `token` or the header `X-Harvestnet-Token`; anything else gets 403.

    GET  /?token=...           the page (inline HTML, CSS and JS: it loads nothing from elsewhere)
    GET  /api/next             the item at the head of the queue, the ones after it (small images
                               are shown as a grid of them), the classes, progress per round
    GET  /api/image/<id>       a waiting item's image (raw images as PNG)
    POST /api/label            {"item_id": ..., "label": <class index>}: store it, show the next
    POST /api/skip             {"item_id": ...}: to the back of the queue, labelled later
    POST /api/undo             the last label's item goes back to the front; its next label replaces it

Waiting items live in memory only: an item is acknowledged once labelled, so after a restart the
uploader sends the unlabelled ones again. The desk's images (waiting items and the undo history)
are bounded in bytes (`max_bytes`, the topology's `buffers.queue`): at the bound the oldest undo
entries go first (undo then reaches less far back), then a new item is refused (`Offered.FULL`):
it is not acknowledged, so it stays in the robot's cache and the uploader sends it again.
"""

from __future__ import annotations

import hmac
import itertools
import json
import logging
import socket
import sys
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, quote, urlsplit

from harvestnet.images import decode_image, encode_image, encoded_shape
from harvestnet.stages.base import MiB, payload_bytes
from harvestnet.storage.dataset import Dataset, harvest_fields

TOKEN_HEADER = "X-Harvestnet-Token"
# Class i's key: its digit for the first ten (the key is the index the model and the export use),
# then letters; u and U are undo's, so they name no class.
SHORTCUTS = "0123456789" + "abcdefghijklmnopqrstvwxyz" + "ABCDEFGHIJKLMNOPQRSTVWXYZ"
# An image this small (its longer side, in pixels) is shown in a grid with the items after it, so a
# person sees a track's frames side by side and labels a selection at once.
GRID_SIDE = 128
GRID_ITEMS = 48  # the head and the items after it in the grid
UNDO_DEPTH = 100  # how many labels back undo can go
QUEUE_BYTES = 256 * MiB  # the desk's images: ~1,700 720p JPEGs, or 97 raw 720p frames
MAX_BODY = 16 * 1024  # a label request is a few dozen bytes
# A person's page makes a request or two at a time: these bound what stalled or hostile clients hold.
WORKERS = 16  # requests served at once; past that a connection gets 503 at once
REQUEST_TIMEOUT_S = 10.0  # a connection that sends nothing for this long is closed
_BUSY = b'{"error": "too many requests at once: try again"}'
BUSY_RESPONSE = (
    b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
    b"Connection: close\r\nContent-Length: %d\r\n\r\n%s" % (len(_BUSY), _BUSY)
)
_CONTENT_TYPES = {"png": "image/png", "jpeg": "image/jpeg", "raw": "image/png"}


@dataclass(frozen=True)
class RoundProgress:
    """One open round as the page shows it: its caches' items, how many still lack a label (here or
    on another page), and when the robot stops waiting for its feedback (lockstep; monotonic)."""

    round: int
    items: int
    to_go: int
    deadline: float | None = None

    def view(self, now: float) -> dict:
        left = None if self.deadline is None else max(0.0, self.deadline - now)
        return {
            "round": self.round,
            "items": self.items,
            "to_go": self.to_go,
            "seconds_left": None if left is None else round(left),
        }


class Offered(Enum):
    QUEUED = "queued"
    ALREADY_WAITING = "already_waiting"  # a resend of an item that waits for its label
    ALREADY_STORED = "already_stored"  # labelled in the meantime: acknowledge it as a duplicate
    FULL = "full"  # the desk holds max_bytes of images: not queued, nor acknowledged


@dataclass(frozen=True)
class Stored:
    """A label the desk wrote to the dataset, for the stage to acknowledge."""

    msg: dict  # the Item message
    item_id: str
    label: int
    inserted: bool  # False: the item was already in the dataset (stored meanwhile by someone else)
    relabelled: bool  # the label replaced one given before an undo


@dataclass
class _Waiting:
    msg: dict
    stored_label: int | None = None  # set after an undo: the item is in the dataset with this label

    @property
    def shape(self) -> list:
        """(H, W, 3): the item's own, else its image header's (a cache's PNG and JPEG items
        travel without one)."""
        shape = self.msg["shape"]
        if not shape and self.msg["format"] != "raw":
            shape = list(encoded_shape(self.msg["image"], self.msg["format"]))
        return shape


class LabelDesk:
    """The queue of items waiting for a person, shared by the stage's thread and the web threads.

    One lock guards the queue and the dataset connection (opened with any_thread=True), so a label
    is checked, stored and recorded as one step.
    """

    def __init__(
        self,
        dataset: Dataset,
        class_names: Sequence[str] | None = None,
        *,
        annotator: str = "web",
        undo_depth: int = UNDO_DEPTH,
        max_bytes: int = QUEUE_BYTES,
    ):
        self._dataset = dataset
        self._class_names = tuple(class_names) if class_names else None
        self._annotator = annotator
        self._lock = threading.Lock()
        self._waiting: OrderedDict[str, _Waiting] = OrderedDict()  # item id -> item, head first
        self._history: deque[tuple[dict, int]] = deque()  # (msg, label), newest last
        self._undo_depth = undo_depth
        self._stored: list[Stored] = []
        self._labelled = 0
        self._rounds: list[RoundProgress] = []  # the stage's view of the open rounds (set_rounds)
        # the images held, waiting or in the undo history (a message moves between the two)
        self.max_bytes, self._bytes, self.peak_bytes = max_bytes, 0, 0

    def offer(self, msg: dict) -> Offered:
        """Queues an Item message whose image the caller checked: it hashes to its item_id and decodes."""
        item_id = msg["item_id"]
        with self._lock:
            if item_id in self._waiting:
                return Offered.ALREADY_WAITING
            if self._dataset.contains(item_id):
                return Offered.ALREADY_STORED
            size = payload_bytes(msg["image"])
            while self._history and self._bytes + size > self.max_bytes:
                self._forget_oldest_undo()
            if self._waiting and self._bytes + size > self.max_bytes:
                return Offered.FULL  # an empty desk takes an item of any size
            self._waiting[item_id] = _Waiting(msg)
            self._bytes += size
            self.peak_bytes = max(self.peak_bytes, self._bytes)
            return Offered.QUEUED

    def _forget_oldest_undo(self) -> None:
        msg, _ = self._history.popleft()
        self._bytes -= payload_bytes(msg["image"])

    def is_waiting(self, item_id: str) -> bool:
        with self._lock:
            return item_id in self._waiting

    def waiting_ids(self) -> list[str]:
        with self._lock:
            return list(self._waiting)

    def next(self) -> dict:
        """What the page shows: the head of the queue (or None) and, for small images, the items
        after it (`grid`); the classes, progress here and per open round, undo."""
        with self._lock:
            heads = list(itertools.islice(self._waiting.values(), GRID_ITEMS))
            head = heads[0] if heads else None
            classes = self._classes(head.msg) if head is not None else (self._class_names or ())
            grid = head is not None and _small(head.shape)
            now = time.monotonic()
            return {
                "item": None if head is None else _item_view(head, classes),
                "grid": [_item_view(w, classes) for w in heads] if grid else [],
                "classes": [
                    {"label": i, "name": name, "key": SHORTCUTS[i] if i < len(SHORTCUTS) else None}
                    for i, name in enumerate(classes)
                ],
                "can_undo": bool(self._history),
                "progress": self._progress(),
                "rounds": [r.view(now) for r in self._rounds],
            }

    def set_rounds(self, rounds: list[RoundProgress]) -> None:
        """The stage's: the rounds whose caches still miss labels, for the page's progress."""
        with self._lock:
            self._rounds = list(rounds)

    def skip(self, item_id: object) -> None:
        """Sends a waiting item to the back of the queue (the person is unsure: later, or another
        page after a restart). LookupError: the item is not waiting."""
        with self._lock:
            if not isinstance(item_id, str) or item_id not in self._waiting:
                raise LookupError(f"item {item_id!r} is not waiting for a label")
            self._waiting.move_to_end(item_id)

    def label(self, item_id: object, label: object) -> Stored:
        """Stores the label of a waiting item. LookupError: the item is not waiting; ValueError: not a class."""
        with self._lock:
            waiting = self._waiting.get(item_id) if isinstance(item_id, str) else None
            if waiting is None:
                raise LookupError(
                    f"item {item_id!r} is not waiting for a label (labelled already, or unknown)"
                )
            classes = self._classes(waiting.msg)
            if not classes:
                raise ValueError(
                    "no classes are known for this item: the topology names none and the robot "
                    "sent no confidences to count them"
                )
            if (
                isinstance(label, bool)
                or not isinstance(label, int)
                or not 0 <= label < len(classes)
            ):
                raise ValueError(
                    f"label must be a class index from 0 to {len(classes) - 1}, got {label!r}"
                )
            msg = waiting.msg
            if waiting.stored_label is None:
                stored_id, inserted = self._dataset.add(
                    **harvest_fields(msg), label=label, annotator=self._annotator
                )
                if stored_id != item_id:  # offer() takes only items whose hash the stage checked
                    raise RuntimeError(f"item {item_id} was stored as {stored_id}")
                stored = Stored(msg, item_id, label, inserted, relabelled=False)
            else:
                self._dataset.relabel(item_id, label, annotator=self._annotator)
                stored = Stored(msg, item_id, label, inserted=False, relabelled=True)
            del self._waiting[item_id]
            self._history.append((msg, label))
            if len(self._history) > self._undo_depth:
                self._forget_oldest_undo()
            self._labelled += 1
            self._stored.append(stored)
            return stored

    def undo(self) -> str:
        """Puts the last labelled item back at the front of the queue; returns its id.
        LookupError when there is nothing to undo."""
        with self._lock:
            if not self._history:
                raise LookupError("nothing to undo")
            msg, label = self._history.pop()
            self._waiting[msg["item_id"]] = _Waiting(msg, stored_label=label)
            self._waiting.move_to_end(msg["item_id"], last=False)
            self._labelled -= 1
            return msg["item_id"]

    def image(self, item_id: str) -> tuple[bytes, str]:
        """A waiting item's image and its content type; LookupError when it is not waiting."""
        with self._lock:
            waiting = self._waiting.get(item_id)
            if waiting is None:
                raise LookupError(f"item {item_id!r} is not waiting for a label")
            msg = waiting.msg
        if msg["format"] == "raw":  # browsers cannot show raw RGB
            return encode_image(
                decode_image(msg["image"], "raw", tuple(msg["shape"])), "png"
            ), "image/png"
        return msg["image"], _CONTENT_TYPES[msg["format"]]

    def take_stored(self) -> list[Stored]:
        """The labels stored since the last call, oldest first (the stage acknowledges them)."""
        with self._lock:
            stored, self._stored = self._stored, []
            return stored

    def progress(self) -> dict:
        with self._lock:
            return self._progress()

    def held_bytes(self) -> tuple[int, int]:
        """The image bytes held now (waiting and undo), and the most held at once."""
        with self._lock:
            return self._bytes, self.peak_bytes

    def close(self) -> None:
        with self._lock:
            self._dataset.close()

    def _progress(self) -> dict:
        return {"labelled": self._labelled, "waiting": len(self._waiting)}

    def _classes(self, msg: dict) -> tuple[str, ...]:
        """The topology's class names, else numbers, as many as the robot gave confidences for."""
        if self._class_names is not None:
            return self._class_names
        confidences = (msg.get("prediction") or {}).get("confidences")
        return (
            tuple(str(i) for i in range(len(confidences))) if isinstance(confidences, list) else ()
        )


def _small(shape: list) -> bool:
    """Whether an image of this (H, W, ...) shape goes in the grid; a compressed image sent without
    its shape is not."""
    sides = shape[:2]
    return len(sides) == 2 and all(isinstance(n, int) and 0 < n <= GRID_SIDE for n in sides)


def _item_view(waiting: _Waiting, classes: Sequence[str]) -> dict:
    msg = waiting.msg
    return {
        "id": msg["item_id"],
        "robot": msg["robot"],
        "sampler": msg["sampler"],
        "round": msg["round"],
        "shape": waiting.shape,
        "prediction": _prediction(msg.get("prediction"), classes),
        "stored_label": waiting.stored_label,
    }


def _prediction(prediction: object, classes: Sequence[str]) -> dict | None:
    """The robot's guess as the page shows it; None when the item carries no usable one."""
    if not isinstance(prediction, dict):
        return None
    label, confidences = prediction.get("label"), prediction.get("confidences")
    if isinstance(label, bool) or not isinstance(label, int) or not 0 <= label < len(classes):
        return None
    confidence = None
    if (
        isinstance(confidences, list)
        and label < len(confidences)
        and isinstance(confidences[label], (int, float))
    ):
        confidence = float(confidences[label])
    version = prediction.get("model_version")
    return {
        "label": label,
        "name": classes[label],
        "confidence": confidence,
        "model_version": version if isinstance(version, int) else None,
    }


class _ApiError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


class _Handler(BaseHTTPRequestHandler):
    # set per server by WebServer
    desk: LabelDesk
    token: bytes
    log: logging.Logger

    server_version = "harvestnet-annotator"
    sys_version = ""
    timeout: float  # the socket's, set per server: a stalled client is let go

    def do_GET(self) -> None:
        self._serve(self._get)

    def do_POST(self) -> None:
        self._serve(self._post)

    def _serve(self, route) -> None:
        url = urlsplit(self.path)
        try:
            self._check_token(url.query)
            route(url.path)
        except _ApiError as exc:
            if exc.status == 403:  # one short line: who knocked without the token, and where
                self.log.warning(
                    "web annotator: refused %s %s from %s: %s",
                    self.command,
                    url.path,
                    self.client_address[0],
                    exc,
                )
            self._json(exc.status, {"error": str(exc)})
        except _CLIENT_GONE:
            raise  # the server's handle_error says so in one line
        except Exception as exc:  # a bug must not take the server down; the person sees what failed
            self.log.exception("web annotator: %s %s failed", self.command, url.path)
            self._json(500, {"error": f"internal error: {exc}"})

    def _check_token(self, query: str) -> None:
        given = self.headers.get(TOKEN_HEADER) or next(iter(parse_qs(query).get("token", [])), "")
        # compare_digest: the time taken does not tell how much of a guess was right
        if not given or not hmac.compare_digest(given.encode(), self.token):
            raise _ApiError(
                403, "missing or wrong token: open the URL the annotator wrote to its .url file"
            )

    def _get(self, path: str) -> None:
        if path == "/":
            self._send(
                200, PAGE, "text/html; charset=utf-8", {"Content-Security-Policy": _PAGE_CSP}
            )
        elif path == "/api/next":
            self._json(200, self.desk.next())
        elif path.startswith("/api/image/"):
            try:
                data, content_type = self.desk.image(path.removeprefix("/api/image/"))
            except LookupError as exc:
                raise _ApiError(404, str(exc)) from None
            self._send(200, data, content_type)
        else:
            raise _ApiError(404, f"no such page: {path}")

    def _post(self, path: str) -> None:
        body = self._body()
        if path == "/api/label":
            try:
                stored = self.desk.label(body.get("item_id"), body.get("label"))
            except LookupError as exc:
                raise _ApiError(404, str(exc)) from None
            except ValueError as exc:
                raise _ApiError(400, str(exc)) from None
            self._json(
                200,
                {
                    "item_id": stored.item_id,
                    "label": stored.label,
                    "relabelled": stored.relabelled,
                    "progress": self.desk.progress(),
                },
            )
        elif path == "/api/skip":
            try:
                self.desk.skip(body.get("item_id"))
            except LookupError as exc:
                raise _ApiError(404, str(exc)) from None
            self._json(200, {"item_id": body["item_id"], "progress": self.desk.progress()})
        elif path == "/api/undo":
            try:
                item_id = self.desk.undo()
            except LookupError as exc:
                raise _ApiError(409, str(exc)) from None
            self._json(200, {"item_id": item_id, "progress": self.desk.progress()})
        else:
            raise _ApiError(404, f"no such endpoint: POST {path}")

    def _body(self) -> dict:
        try:
            length = int(self.headers.get("Content-Length", "0"))
        except ValueError:
            raise _ApiError(400, "Content-Length is not a number") from None
        if not 0 <= length <= MAX_BODY:
            raise _ApiError(413, f"a request body may hold at most {MAX_BODY} bytes")
        raw = self.rfile.read(length) if length else b"{}"
        try:
            body = json.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise _ApiError(400, f"the body is not JSON: {exc}") from None
        except RecursionError:  # nested deeper than the parser goes: no request of ours is
            raise _ApiError(400, "the body is not a label request: nested too deep") from None
        if not isinstance(body, dict):
            raise _ApiError(400, "the body must be a JSON object")
        return body

    def _json(self, status: int, payload: dict) -> None:
        self._send(status, json.dumps(payload).encode(), "application/json")

    def _send(
        self, status: int, data: bytes, content_type: str, headers: dict | None = None
    ) -> None:
        self.send_response(status)
        for name, value in {
            "Content-Type": content_type,
            "Content-Length": str(len(data)),
            "Cache-Control": "no-store",
            "X-Content-Type-Options": "nosniff",
            "Referrer-Policy": "no-referrer",
            "X-Frame-Options": "DENY",
            **(headers or {}),
        }.items():
            self.send_header(name, value)
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, fmt: str, *args) -> None:
        # the default writes every request to stderr, query string (the token) included
        # (a request that timed out before its request line has no command or path yet)
        path = urlsplit(getattr(self, "path", "")).path
        self.log.debug("web annotator: %s %s: %s", getattr(self, "command", "-"), path, fmt % args)


# a client that went away mid-request: a reset, a broken pipe, a timed-out read
_CLIENT_GONE = (ConnectionError, TimeoutError)


class _Server(ThreadingHTTPServer):
    """At most WORKERS requests at once, each on a thread of its own: past that a connection is
    answered 503 at once, so stalled clients cannot pile up threads. A client that goes away
    mid-request is one short line, not a traceback."""

    log: logging.Logger
    request_queue_size = 64  # the listen backlog: a burst is taken (and answered) at once
    BUSY_LOG_S = 10.0  # at most one line this often about connections refused as busy

    def __init__(self, address, handler) -> None:
        super().__init__(address, handler)
        self._slots = threading.BoundedSemaphore(WORKERS)
        self._busy, self._busy_said = 0, -self.BUSY_LOG_S

    def process_request(self, request, client_address) -> None:
        if not self._slots.acquire(blocking=False):
            self._busy += 1
            if time.monotonic() - self._busy_said >= self.BUSY_LOG_S:
                self._busy_said = time.monotonic()
                self.log.warning(
                    "web annotator: refused %d connection(s), the last from %s: %d requests at "
                    "once already",
                    self._busy,
                    client_address[0],
                    WORKERS,
                )
                self._busy = 0
            try:
                request.sendall(BUSY_RESPONSE)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()

    def handle_error(self, request, client_address) -> None:
        exc = sys.exc_info()[1]
        if isinstance(exc, _CLIENT_GONE):
            self.log.info(
                "web annotator: a request from %s ended early: %s",
                client_address[0],
                type(exc).__name__,
            )
        else:
            self.log.exception("web annotator: a request from %s failed", client_address[0])


class _Server6(_Server):
    address_family = socket.AF_INET6


class WebServer:
    """Serves a LabelDesk's page on host:port (port 0: a free one) from a daemon thread."""

    def __init__(
        self,
        desk: LabelDesk,
        *,
        host: str,
        port: int,
        token: str,
        log: logging.Logger,
        request_timeout_s: float = REQUEST_TIMEOUT_S,
    ):
        handler = type(
            "Handler",
            (_Handler,),
            {"desk": desk, "token": token.encode(), "log": log, "timeout": request_timeout_s},
        )
        server = type("Server", (_Server6 if ":" in host else _Server,), {"log": log})
        self._httpd = server((host, port), handler)
        self._token = token
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": 0.2},
            name="web-annotator",
            daemon=True,
        )

    @property
    def port(self) -> int:
        return self._httpd.server_address[1]

    @property
    def url(self) -> str:
        host = self._httpd.server_address[0]
        if host in (
            "0.0.0.0",
            "::",
        ):  # bound to every interface: this machine reaches it on loopback
            host = "127.0.0.1" if host == "0.0.0.0" else "::1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/?token={quote(self._token, safe='')}"

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        if self._thread.is_alive():
            self._httpd.shutdown()
            self._thread.join()
        self._httpd.server_close()


_PAGE_CSP = (
    "default-src 'none'; img-src 'self'; style-src 'unsafe-inline'; script-src 'unsafe-inline'; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)

PAGE = b"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>HarvestNet annotator</title>
<link rel="icon" href="data:,">
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
 [hidden] { display: none !important; }
 html, body { height: 100%; }
 body { font: 16px system-ui, sans-serif; margin: 0; background: #1d1f21; color: #e8e8e8;
        display: flex; flex-direction: column; }
 header { display: flex; flex-wrap: wrap; align-items: center; gap: .4em 1.2em; padding: .4em 1em;
          background: #2a2d30; }
 header .grow { flex: 1; } #rounds { color: #ffd479; }
 main { flex: 1; min-height: 0; display: flex; flex-direction: column; align-items: center;
        gap: .6em; padding: .8em 1em; }
 /* the image takes what the rest leaves: the classes and actions stay on screen at any size */
 #view { flex: 1; min-height: 6em; width: 100%; display: flex; justify-content: center; }
 #image { width: 100%; height: 100%; object-fit: contain; background: #000; border: 1px solid #444; }
 #image.small, #grid img { image-rendering: pixelated; }  /* thumbnails blown up: crisp, not blur */
 #grid { width: 100%; overflow: auto; display: grid; gap: .4em; align-content: start;
         grid-template-columns: repeat(auto-fill, minmax(7em, 1fr)); }
 #grid figure { margin: 0; padding: .25em; border: 2px solid #444; border-radius: .3em; cursor: pointer;
                background: #26292c; }
 #grid img { width: 100%; aspect-ratio: 1; object-fit: contain; background: #000; display: block; }
 #grid figcaption { font-size: .75em; color: #bbb; text-align: center; white-space: nowrap;
                    overflow: hidden; text-overflow: ellipsis; }
 #grid figure.current { border-color: #ffd479; } #grid figure.selected { border-color: #6cb6ff;
                background: #203448; }
 #empty { flex: 1; display: flex; align-items: center; color: #aaa; }
 #prediction { font-size: 1.1em; } #prediction b { color: #ffd479; }
 #meta, #status { color: #aaa; font-size: .9em; min-height: 1.2em; text-align: center; }
 #status.error { color: #ff8080; }
 #classes { display: flex; flex-wrap: wrap; justify-content: center; gap: .4em; max-width: 70em; }
 button { font: inherit; padding: .4em .8em; border-radius: .4em; border: 1px solid #555; background: #33373b;
          color: inherit; cursor: pointer; } button:hover:enabled { background: #45494e; }
 button.predicted { border-color: #ffd479; } button:disabled { opacity: .4; cursor: default; }
 kbd { font: .8em monospace; padding: .1em .35em; border: 1px solid #777; border-radius: .25em; margin-right: .3em; }
 #help { position: fixed; inset: 0; background: #000c; display: flex; align-items: center;
         justify-content: center; } #help div { background: #2a2d30; padding: 1em 2em; border-radius: .5em; }
 #help td { padding: .2em .8em; }
</style></head>
<body>
<header>
 <span>HarvestNet annotator</span><span id="progress">&hellip;</span><span id="rounds"></span>
 <span class="grow"></span>
 <button id="accept" disabled><kbd>Enter</kbd>Accept</button>
 <button id="skip" disabled><kbd>Space</kbd>Skip</button>
 <button id="undo" disabled><kbd>u</kbd>Undo</button>
 <button id="help-button"><kbd>?</kbd>Help</button>
</header>
<main>
 <div id="view" hidden><img id="image" alt="the item to label"></div>
 <div id="grid" hidden></div>
 <div id="empty">Loading&hellip;</div>
 <div id="prediction"></div>
 <div id="meta"></div>
 <div id="classes"></div>
 <div id="status"></div>
</main>
<div id="help" hidden><div>
 <h3>Keys</h3>
 <table>
  <tr><td><kbd>0</kbd>&hellip;<kbd>9</kbd>, letters</td><td>label with the class the button shows</td></tr>
  <tr><td><kbd>Enter</kbd></td><td>accept the robot's prediction</td></tr>
  <tr><td><kbd>Space</kbd></td><td>skip: to the back of the queue</td></tr>
  <tr><td><kbd>u</kbd> or <kbd>Backspace</kbd></td><td>undo the last label</td></tr>
  <tr><td>click, <kbd>Shift</kbd>+click</td><td>grid: select images (a key then labels them all)</td></tr>
  <tr><td><kbd>Esc</kbd></td><td>clear the selection; close this help</td></tr>
  <tr><td><kbd>?</kbd></td><td>this help</td></tr>
 </table>
</div></div>
<script>
"use strict";
const token = new URLSearchParams(location.search).get("token") || "";
const $ = (id) => document.getElementById(id);
let current = null, busy = false, acted = 0, keys = {}, classesShown = "", gridShown = "", view = null;
let selected = new Set(), anchor = null;
const imageUrl = (id) => "/api/image/" + encodeURIComponent(id) + "?token=" + encodeURIComponent(token);

async function api(method, path, body) {
  const headers = {"X-Harvestnet-Token": token, "Content-Type": "application/json"};
  const response = await fetch(path, {method, headers,
                                      body: body === undefined ? undefined : JSON.stringify(body)});
  const data = await response.json();
  if (!response.ok) throw new Error(data.error || ("HTTP " + response.status));
  return data;
}

function status(text, isError) { $("status").textContent = text; $("status").className = isError ? "error" : ""; }

function clock(seconds) {
  const m = Math.floor(seconds / 60), s = seconds % 60;
  return m + ":" + String(s).padStart(2, "0");
}

function showClasses(classes, predicted) {
  const signature = JSON.stringify(classes);
  if (signature !== classesShown) {
    classesShown = signature; keys = {};
    const box = $("classes"); box.replaceChildren();
    for (const c of classes) {
      const button = document.createElement("button");
      button.dataset.label = c.label;
      if (c.key) {
        const k = document.createElement("kbd"); k.textContent = c.key; button.append(k); keys[c.key] = c.label;
      }
      button.append(c.name);
      button.addEventListener("click", () => label(c.label));
      box.append(button);
    }
  }
  for (const button of $("classes").children) {
    button.disabled = !current;
    button.classList.toggle("predicted", predicted !== null && Number(button.dataset.label) === predicted);
  }
}

function showGrid(items) {
  const ids = items.map((i) => i.id);
  selected = new Set([...selected].filter((id) => ids.includes(id)));
  const signature = JSON.stringify(items.map((i) => [i.id, i.prediction && i.prediction.label]));
  if (signature !== gridShown) {
    gridShown = signature;
    const old = new Map([...$("grid").children].map((f) => [f.dataset.id, f]));
    $("grid").replaceChildren(...items.map((item) => old.get(item.id) || cell(item)));
  }
  for (const figure of $("grid").children) {
    figure.classList.toggle("current", current !== null && figure.dataset.id === current.id);
    figure.classList.toggle("selected", selected.has(figure.dataset.id));
  }
}

function cell(item) {
  const figure = document.createElement("figure"), img = document.createElement("img");
  const caption = document.createElement("figcaption");
  figure.dataset.id = item.id;
  img.src = imageUrl(item.id); img.alt = "item " + item.id;
  caption.textContent = item.prediction ? item.prediction.name : "?";
  figure.append(img, caption);
  figure.addEventListener("click", (event) => select(item.id, event.shiftKey));
  return figure;
}

function select(id, range) {
  const ids = [...$("grid").children].map((f) => f.dataset.id);
  if (range && anchor !== null && ids.includes(anchor)) {
    const [a, b] = [ids.indexOf(anchor), ids.indexOf(id)].sort((x, y) => x - y);
    for (const i of ids.slice(a, b + 1)) selected.add(i);
  } else {
    if (selected.has(id)) selected.delete(id); else selected.add(id);
    anchor = id;
  }
  showGrid(view.grid);
  showMeta();
}

function show(next) {
  view = next;
  const p = view.progress;
  $("progress").textContent = p.labelled + " labelled here \\u00b7 " + p.waiting + " waiting";
  $("rounds").textContent = view.rounds.map((r) => "round " + r.round + ": " + r.to_go + " of "
    + r.items + " to go" + (r.seconds_left === null ? ""
      : r.seconds_left > 0 ? " \\u00b7 " + clock(r.seconds_left) + " left" : " \\u00b7 deadline passed")).join("  |  ");
  $("undo").disabled = !view.can_undo;
  const item = view.item, grid = view.grid.length > 0;
  const changed = (item && item.id) !== (current && current.id)
    || (item && current && item.stored_label !== current.stored_label);
  current = item;
  $("accept").disabled = $("skip").disabled = !item;
  $("view").hidden = !item || grid; $("grid").hidden = !grid; $("empty").hidden = !!item;
  $("empty").textContent = "Nothing waiting: new uploads appear here by themselves.";
  if (grid) showGrid(view.grid); else { selected.clear(); gridShown = ""; $("grid").replaceChildren(); }
  if (changed) {
    // a camera frame at its own size; only an image smaller than the box is shown pixelated
    $("image").onload = e => e.target.classList.toggle("small", e.target.naturalWidth < e.target.clientWidth);
    if (item && !grid) $("image").src = imageUrl(item.id);
    const pred = item && item.prediction;
    $("prediction").replaceChildren();
    if (pred) {
      const name = document.createElement("b"); name.textContent = pred.name;
      $("prediction").append("Robot says ", name,
        pred.confidence === null ? "" : " (" + (100 * pred.confidence).toFixed(1) + " % confident)");
    } else if (item) {
      $("prediction").textContent = "No prediction came with this item";
    }
  }
  showMeta();
  showClasses(view.classes, item && item.prediction ? item.prediction.label : null);
}

function showMeta() {
  const item = current, pred = item && item.prediction;
  let meta = item ? "round " + item.round + " \\u00b7 " + item.robot + "/" + item.sampler : "";
  if (item && pred && pred.model_version !== null) meta += " \\u00b7 model v" + pred.model_version;
  if (item && item.stored_label !== null) {
    const before = view.classes[item.stored_label];
    meta += " \\u00b7 undone: you had labelled it " + (before ? before.name : item.stored_label)
      + "; your next label replaces that";
  }
  if (selected.size) {
    meta = selected.size + " selected: a class key labels them all, Enter accepts each one's prediction";
  }
  $("meta").textContent = meta;
}

async function act(work) {
  if (busy) return;  // one action at a time: a label always belongs to the images on screen
  busy = true; acted += 1;
  try {
    status(await work(), false);
    show(await api("GET", "/api/next"));
  }
  catch (error) { status(error.message, true); }
  finally { busy = false; }
}

// New uploads and other pages' labels show up without a reload. A refresh never holds up a key
// (that key would be lost), and one that an action overtook is not shown.
async function refresh() {
  if (busy) return;
  const before = acted;
  try {
    const next = await api("GET", "/api/next");
    if (!busy && before === acted) show(next);
  } catch (error) { if (!busy && before === acted) status(error.message, true); }
}

// What a key or button acts on: the grid's selection, in grid order, else the item on screen.
function targets() {
  if (!current) return [];
  if (!selected.size) return [current];
  return view.grid.filter((item) => selected.has(item.id));
}

function labelEach(pick) {
  const items = targets();
  if (!items.length) return;
  act(async () => {
    let unlabelled = 0;
    for (const item of items) {
      const index = pick(item);
      if (index === null) { unlabelled += 1; continue; }
      await api("POST", "/api/label", {item_id: item.id, label: index});
      selected.delete(item.id);
    }
    return unlabelled ? unlabelled + " had no prediction to accept: pick their class" : "";
  });
}

const label = (index) => labelEach(() => index);
const accept = () => labelEach((item) => item.prediction ? item.prediction.label : null);

function skip() {
  const items = targets();
  if (!items.length) return;
  act(async () => {
    for (const item of items) { await api("POST", "/api/skip", {item_id: item.id}); selected.delete(item.id); }
    return "Skipped " + items.length + ": back of the queue";
  });
}

function undo() { act(async () => { await api("POST", "/api/undo", {}); return "Undone: label it again"; }); }

function help(open) { $("help").hidden = !open; }

// A clicked button keeps no focus, so Space and Enter stay the page's keys and never press it again.
document.addEventListener("mousedown", (event) => { if (event.target.closest("button")) event.preventDefault(); });
$("undo").addEventListener("click", undo);
$("skip").addEventListener("click", skip);
$("accept").addEventListener("click", accept);
$("help-button").addEventListener("click", () => help(true));
$("help").addEventListener("click", () => help(false));
document.addEventListener("keydown", (event) => {
  if (event.ctrlKey || event.metaKey || event.altKey) return;
  if (event.key === "?") { event.preventDefault(); help($("help").hidden); return; }
  if (event.key === "Escape") { help(false); selected.clear(); if (view) show(view); return; }
  if (!$("help").hidden) return;
  if (event.key === "u" || event.key === "U" || event.key === "Backspace") { event.preventDefault(); undo(); }
  else if (event.key === "Enter") { event.preventDefault(); accept(); }
  else if (event.key === " ") { event.preventDefault(); skip(); }
  else if (event.key in keys) { event.preventDefault(); label(keys[event.key]); }
});
setInterval(refresh, 1500);
refresh();
</script>
</body></html>
"""
