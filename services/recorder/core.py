"""Recorder core: MCAP writing, per-channel seq accounting, segments, reading back.

No Zenoh, no clock, no threads: ``RecorderCore.add(key, data, log_time_ns)`` takes
one received payload (the raw JSON bytes as they crossed Zenoh) and writes it to
its channel; ``flush()`` closes the chunk in progress and pushes the bytes to the
OS (the node calls it at least twice a second, so a kill -9 loses at most the
last flush period); ``finish()`` writes the seq accounting and the summary/index.

One channel per concrete key; schema = the message type's JSON Schema (encoding
"jsonschema", name = the type name); message_encoding "json"; log_time = receive
time, publish_time = the message's stamp_ns, sequence = the sender's seq.

A run folder holds segments ``recording.mcap``, ``recording-1.mcap``, ... (a
restarted recorder starts the next one and never overwrites); ``read_messages``
reads one file or every segment of a folder in order, and tolerates a segment
cut short by a crash (it stops at the last complete chunk).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, NamedTuple

from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from common.messages import MESSAGE_TYPES, Message, MessageError, decode, schema, type_for_key
from common.stats import Histogram

META_RUN = "flexform"  # metadata record: scenario, stack, seed, versions, commit
META_SEQ = "flexform.seq"  # metadata record written at finish: per-channel counts and gaps
CHUNK_SIZE = 64 * 1024
_SEGMENT_RE = re.compile(r"^(?P<stem>.+?)(?:-(?P<k>\d+))?\.mcap$")


# ------------------------------------------------------------------ segments

def segment_path(base: Path, k: int) -> Path:
    """k-th segment of base: recording.mcap, recording-1.mcap, recording-2.mcap, ..."""
    return base if k == 0 else base.with_name(f"{base.stem}-{k}{base.suffix}")


def open_next_segment(base: Path) -> tuple[Path, int, IO[bytes]]:
    """Create the first segment of base that does not exist yet (O_EXCL: never overwrite)."""
    base.parent.mkdir(parents=True, exist_ok=True)
    for k in range(100_000):
        path = segment_path(base, k)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            continue
        return path, k, os.fdopen(fd, "wb")
    raise RuntimeError(f"no free segment name for {base}")


def segments(path: str | Path) -> list[Path]:
    """A .mcap file -> [it]; a folder -> its recording*.mcap segments in order."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such recording or run folder")
    found = []
    for f in path.glob("recording*.mcap"):
        m = _SEGMENT_RE.match(f.name)
        if m and m["stem"] == "recording":
            found.append((int(m["k"] or 0), f))
    if not found:
        raise FileNotFoundError(f"{path}: no recording*.mcap in this folder")
    return [f for _, f in sorted(found)]


# ------------------------------------------------------------------ seq accounting

@dataclass
class ChannelBook:
    """What one channel received, judged by the sender's seq (0, 1, 2, ... per publisher)."""

    count: int = 0  # messages written
    first_seq: int = -1
    last_seq: int = -1
    gaps: int = 0  # forward jumps in seq
    missing: int = 0  # messages those jumps skipped
    sessions: int = 0  # publisher sessions: a drop in seq (to 0 after a restart) starts one

    def observe(self, seq: int) -> None:
        if self.count == 0:
            self.first_seq, self.sessions = seq, 1
        elif seq <= self.last_seq:
            # a new publisher (restart) starts again at 0; one that starts higher lost its first ones
            self.sessions += 1
            if seq > 0:
                self.gaps += 1
                self.missing += seq
        elif seq > self.last_seq + 1:
            self.gaps += 1
            self.missing += seq - self.last_seq - 1
        self.last_seq = seq
        self.count += 1


# ------------------------------------------------------------------ writing

class RecorderCore:
    """Received payloads -> one MCAP stream. ``validate`` decodes each payload fully first."""

    def __init__(self, stream: IO[bytes], metadata: dict[str, str] | None = None, *,
                 chunk_size: int = CHUNK_SIZE, compression: CompressionType = CompressionType.ZSTD,
                 validate: bool = True):
        self.writer = Writer(stream, chunk_size=chunk_size, compression=compression)
        self.writer.start(profile="", library="flexform-recorder")
        self.validate = validate
        self.books: dict[str, ChannelBook] = {}
        self.rejected: dict[str, int] = {}
        self.last_reason: dict[str, str] = {}
        self._channels: dict[str, tuple[int, type[Message]]] = {}
        self._schemas: dict[str, int] = {}
        self.written = 0
        self.finished = False
        # how late payloads reach the recorder: receive time (log_time) - publish stamp, ms
        self.arrival_lag = Histogram(bin_ms=0.5, top_ms=10_000.0)
        if metadata is not None:
            self.writer.add_metadata(META_RUN, metadata)

    def _channel(self, key: str) -> tuple[int, type[Message]] | None:
        ch = self._channels.get(key)
        if ch is None:
            cls = type_for_key(key)
            if cls is None:
                return None
            sid = self._schemas.get(cls.__name__)
            if sid is None:
                sid = self.writer.register_schema(cls.__name__, "jsonschema",
                                                  json.dumps(schema(cls)).encode())
                self._schemas[cls.__name__] = sid
            ch = self._channels[key] = (self.writer.register_channel(key, "json", sid), cls)
            self.books[key] = ChannelBook()
        return ch

    def add(self, key: str, data: bytes, log_time_ns: int) -> bool:
        """Write one payload; False (and counted in ``rejected``) if it is not a valid message."""
        try:
            ch = self._channel(key)
            if ch is None:
                raise MessageError("no message type is carried on this key")
            cid, cls = ch
            msg = decode(cls, data) if self.validate else read_header(data)
        except MessageError as e:
            self.rejected[key] = self.rejected.get(key, 0) + 1
            self.last_reason[key] = e.reason
            return False
        self.writer.add_message(cid, log_time_ns, data, msg.stamp_ns, msg.seq)
        self.arrival_lag.add((log_time_ns - msg.stamp_ns) * 1e-6)
        self.books[key].observe(msg.seq)
        self.written += 1
        return True

    @property
    def taken(self) -> int:
        """Payloads handed to ``add``: written or rejected (what a replay counts as delivered)."""
        return self.written + sum(self.rejected.values())

    def flush(self) -> None:
        """Close the chunk in progress and hand every byte to the OS (survives a kill -9)."""
        self.writer.flush()

    def seq_report(self) -> dict:
        books = {k: asdict(b) for k, b in sorted(self.books.items())}
        return {"written": self.written, "channels": books,
                "gaps": sum(b.gaps for b in self.books.values()),
                "missing": sum(b.missing for b in self.books.values()),
                "rejected": dict(self.rejected), "arrival_lag_ms": self.arrival_lag.summary()}

    def finish(self, extra: dict[str, str] | None = None) -> dict:
        """Write the seq accounting record and the summary/index; returns the accounting."""
        report = self.seq_report()
        if not self.finished:
            self.finished = True
            meta = {"seq": json.dumps(report), **(extra or {})}
            self.writer.add_metadata(META_SEQ, meta)
            self.writer.finish()
        return report


class _Header(Message, forbid_unknown_fields=False):
    """The common header alone: what the recorder needs when it does not validate."""


def read_header(data: bytes) -> Message:
    """A payload's common header (tick, t, stamp_ns, seq) without validating the rest."""
    import msgspec

    try:
        return msgspec.json.decode(data, type=_Header)
    except (msgspec.DecodeError, ValueError) as e:
        raise MessageError(str(e)) from None


# ------------------------------------------------------------------ reading

class Recorded(NamedTuple):
    topic: str
    schema_name: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    segment: int  # index into segments(...)


@dataclass
class ReadStats:
    segments: list[str]
    truncated: list[str]  # segments cut short (a crash): read up to their last complete chunk
    messages: int = 0


def read_messages(path: str | Path, topics: Iterable[str] | None = None,
                  stats: ReadStats | None = None) -> Iterator[Recorded]:
    """Every message of a recording (file or run folder), in file order, segment by segment."""
    want = set(topics) if topics is not None else None
    files = segments(path)
    if stats is not None:
        stats.segments = [str(f) for f in files]
    for k, f in enumerate(files):
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        with open(f, "rb") as fh:
            try:
                for rec in StreamReader(fh).records:
                    kind = type(rec).__name__
                    if kind == "Schema":
                        schemas[rec.id] = rec.name
                    elif kind == "Channel":
                        channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                    elif kind == "Message":
                        topic, sname = channels[rec.channel_id]
                        if want is None or topic in want:
                            if stats is not None:
                                stats.messages += 1
                            yield Recorded(topic, sname, rec.log_time, rec.publish_time, rec.sequence,
                                           bytes(rec.data), k)
            except Exception:  # noqa: BLE001 - a crash leaves a torn last record: stop there
                if stats is not None:
                    stats.truncated.append(str(f))


def read_metadata(path: str | Path) -> list[tuple[int, str, dict[str, str]]]:
    """(segment, name, data) of every metadata record, segment by segment."""
    out = []
    for k, f in enumerate(segments(path)):
        with open(f, "rb") as fh:
            try:
                for rec in StreamReader(fh).records:
                    if type(rec).__name__ == "Metadata":
                        out.append((k, rec.name, dict(rec.metadata)))
            except Exception:  # noqa: BLE001 - truncated segment: what was read stands
                pass
    return out


def decode_recorded(r: Recorded) -> Message:
    """The message of a recorded payload, by its channel's schema name (else by its key)."""
    cls = MESSAGE_TYPES.get(r.schema_name) or type_for_key(r.topic)
    if cls is None:
        raise MessageError(f"{r.topic}: no message type for schema {r.schema_name!r}")
    return decode(cls, r.data)
