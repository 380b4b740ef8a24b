"""harvestnet-tap info FILE.mcap: what an MCAP file holds — a recording (harvestnet-tap record) or a
round cache (or its journal, `.mcap.part`) — without a bus: its time span, its metadata, and per
channel the topic, schema and message count.

A finished file is described from its summary (no message is read); a file without one (a journal,
a recording cut off by a kill) is scanned, and a truncated tail is reported, not raised.
"""

from __future__ import annotations

import json
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader


@dataclass
class Info:
    path: str
    bytes: int
    library: str = ""
    profile: str = ""
    start_ns: int | None = None
    end_ns: int | None = None
    summary: bool = True  # described from the summary, else scanned
    truncated: str | None = None  # what stopped a scan early
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: list[dict[str, Any]] = field(
        default_factory=list
    )  # topic, schema, encoding, messages

    @property
    def messages(self) -> int:
        return sum(c["messages"] for c in self.channels)

    @property
    def duration_s(self) -> float:
        return 0.0 if self.start_ns is None else (self.end_ns - self.start_ns) / 1e9


def read_info(path: Path) -> Info:
    """OSError when the file cannot be read; McapError when it is no MCAP file at all."""
    info = Info(str(path), path.stat().st_size)
    with open(path, "rb") as f:
        try:
            reader = SeekingReader(f)
            summary = reader.get_summary()
        except (McapError, ValueError, EOFError, OSError):  # OSError: a seek before its start
            summary = None
        if summary is None or summary.statistics is None:
            f.seek(0)
            _scan(f, info)
            return info
        header = reader.get_header()
        info.library, info.profile = header.library, header.profile
        stats = summary.statistics
        if stats.message_count:
            info.start_ns, info.end_ns = stats.message_start_time, stats.message_end_time
        for channel_id, channel in sorted(summary.channels.items()):
            schema = summary.schemas.get(channel.schema_id)
            info.channels.append(
                _channel(channel, schema, stats.channel_message_counts.get(channel_id, 0))
            )
        for record in reader.iter_metadata():
            info.metadata[record.name] = dict(record.metadata)
    return info


def _channel(channel: Channel, schema: Schema | None, messages: int) -> dict[str, Any]:
    return {
        "topic": channel.topic,
        "schema": schema.name if schema else "",
        "encoding": channel.message_encoding,
        "messages": messages,
    }


def _scan(f, info: Info) -> None:
    """Every record in order, counting messages per channel, as far as the file is whole."""
    info.summary = False
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: dict[int, int] = {}
    whole = 0  # where the last whole record ends (the reader takes exactly each record's bytes)
    try:
        for record in StreamReader(f).records:
            whole = f.tell()
            if isinstance(record, Header):
                info.library, info.profile = record.library, record.profile
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
                t = record.log_time
                info.start_ns = t if info.start_ns is None else min(info.start_ns, t)
                info.end_ns = t if info.end_ns is None else max(info.end_ns, t)
            elif isinstance(record, Metadata):
                info.metadata[record.name] = dict(record.metadata)
    except EndOfFile:  # a journal ends so (no footer follows its last record), or a cut file
        if info.bytes > whole:
            info.truncated = f"{info.bytes - whole} bytes after the last whole record"
    except (McapError, EOFError, ValueError, struct.error) as exc:  # a damaged record
        info.truncated = str(exc) or type(exc).__name__
    for channel_id, channel in sorted(channels.items()):
        schema = schemas.get(channel.schema_id)
        info.channels.append(_channel(channel, schema, counts.get(channel_id, 0)))


def _clock(ns: int) -> str:
    return (
        time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(ns / 1e9)) + f".{ns // 1_000_000 % 1000:03d}"
    )


def lines(info: Info) -> list[str]:
    span = (
        "no messages"
        if info.start_ns is None
        else f"{info.duration_s:.1f} s, {_clock(info.start_ns)} to {_clock(info.end_ns)} UTC"
    )
    out = [
        f"{info.path}: {info.bytes / 1e6:.2f} MB, {info.messages} messages on "
        f"{len(info.channels)} channels, {span}",
        f"  written by {info.library or 'an unnamed writer'}"
        + ("" if info.summary else "; no summary (a journal, or a writer that was cut off): read")
        + (f"; a damaged or cut-off record follows ({info.truncated})" if info.truncated else ""),
    ]
    for name, values in info.metadata.items():
        out.append(f"  metadata {name}: " + ", ".join(f"{k}={v}" for k, v in values.items()))
    if info.channels:
        width = max(len(c["schema"]) for c in info.channels)
        out.append(f"  {'messages':>8}  {'rate':>8}  {'schema':<{width}}  topic")
        for c in info.channels:
            # over less than a second a rate says nothing
            rate = f"{c['messages'] / info.duration_s:.1f}/s" if info.duration_s >= 1 else "-"
            out.append(f"  {c['messages']:8d}  {rate:>8}  {c['schema']:<{width}}  {c['topic']}")
    return out


def main(path: str, as_json: bool) -> int:
    try:
        info = read_info(Path(path))
    except OSError as exc:
        print(f"error: cannot read {path}: {exc.strerror}", file=sys.stderr)
        return 1
    if not info.summary and not info.library:  # not even a header
        print(f"error: {path} is not an MCAP file ({info.truncated or 'empty'})", file=sys.stderr)
        return 1
    if as_json:
        body = {**info.__dict__, "messages": info.messages, "duration_s": info.duration_s}
        print(json.dumps(body))
    else:
        print("\n".join(lines(info)))
    return 0
