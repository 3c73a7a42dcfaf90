"""Read an episode MCAP back, including one whose writer was killed.

    rec = replay.read_recording("runs/x/episode_0000.mcap")
    rec.header, rec.metadata, rec.steps        # EpisodeHeader, dict, list[StepRecord]
    for step in rec.iter_steps(): ...           # the same, with the coverage grid rebuilt
    rec.truncated, rec.n_messages, rec.n_chunks

The file is read sequentially (it needs no summary section). Chunks are taken
whole: a chunk that is cut off or fails its CRC ends the read, and everything
before it is kept; ``truncated`` is then True and ``note`` says what was
recovered. A file that is not MCAP, or is unusable before its first message,
raises :class:`RecordingError` with a one-line message naming the file.
"""

from __future__ import annotations

import dataclasses
import io
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_protobuf.decoder import DecoderFactory

from recorders.mcap_recorder import METADATA_NAME
from recorders.schema import (
    STATE_TOPIC,
    CoverageReplay,
    decode_seen_cells,
    decode_step,
    header_from_json,
)
from twin.records import EpisodeHeader, StepRecord

MAGIC = b"\x89MCAP0\r\n"


class RecordingError(ValueError):
    """A file that is not a readable bordertwin recording (one line, names the file)."""


@dataclass
class RawMessage:
    topic: str
    schema_name: str
    log_time_ns: int
    data: bytes


@dataclass
class Scan:
    """Everything recovered from one MCAP file, undecoded."""

    path: Path
    metadata: dict[str, dict[str, str]]
    messages: list[RawMessage]
    schemas: dict[int, Schema]
    n_chunks: int
    complete: bool  # footer reached
    problem: str = ""  # why reading stopped early, if it did

    @property
    def truncated(self) -> bool:
        return not self.complete

    @property
    def note(self) -> str:
        if self.complete:
            return ""
        return (f"{self.path}: file is truncated ({self.problem}); recovered {len(self.messages)} messages "
                f"in {self.n_chunks} complete chunks")


def scan(path: str | Path) -> Scan:
    """Read every complete record of ``path``; raise RecordingError if it is not MCAP at all."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: no such file")
    data = p.read_bytes()
    if not data.startswith(MAGIC):
        raise RecordingError(f"{p}: not an MCAP file")
    reader = StreamReader(io.BytesIO(data), emit_chunks=True, record_size_limit=len(data))
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[RawMessage] = []
    metadata: dict[str, dict[str, str]] = {}
    n_chunks, complete, problem = 0, False, ""

    def take(r) -> None:
        if isinstance(r, Schema):
            schemas[r.id] = r
        elif isinstance(r, Channel):
            channels[r.id] = r
        elif isinstance(r, Message):
            ch = channels.get(r.channel_id)
            if ch is None:
                raise McapError(f"message on unknown channel {r.channel_id}")
            sc = schemas.get(ch.schema_id)
            messages.append(RawMessage(ch.topic, sc.name if sc else "", r.log_time, r.data))
        elif isinstance(r, Metadata):
            metadata[r.name] = dict(r.metadata)

    try:
        for r in reader.records:
            if isinstance(r, Chunk):
                inner = breakup_chunk(r, validate_crc=True)
                for x in inner:
                    take(x)
                n_chunks += 1
            else:
                take(r)
            if isinstance(r, Footer):
                complete = True
    except InvalidMagic:
        problem = "bad end magic"
    except Exception as e:  # noqa: BLE001 - any decoding failure past the magic means a cut or corrupt tail
        problem = f"{type(e).__name__}: {e}".rstrip(": ") if str(e) else type(e).__name__
    return Scan(p, metadata, messages, schemas, n_chunks, complete, problem)


def decoder_for_scan(sc: Scan):
    """A function ``(RawMessage) -> protobuf message`` for messages of this file."""
    factory = DecoderFactory()
    by_name = {s.name: s for s in sc.schemas.values()}
    cache = {}

    def decode(m: RawMessage):
        fn = cache.get(m.schema_name)
        if fn is None:
            fn = cache[m.schema_name] = factory.decoder_for("protobuf", by_name[m.schema_name])
        return fn(m.data)

    return decode


@dataclass
class Recording:
    """A decoded episode recording."""

    path: Path
    metadata: dict[str, str]  # the ``bordertwin`` metadata record
    header: EpisodeHeader
    steps: list[StepRecord]  # coverage_last_seen is None here; see iter_steps
    seen: list  # per step: (grid shape, seen cell indices) or None
    topics: Counter = field(default_factory=Counter)  # messages per topic
    scan: Scan | None = None

    @property
    def has_coverage(self) -> bool:
        return bool(self.seen) and all(s is not None for s in self.seen)

    def iter_steps(self, grids: bool = True) -> Iterator[StepRecord]:
        """The steps in order, with the truth coverage grid rebuilt (a fresh copy each)
        when ``grids`` and the recording has the seen cells."""
        if not (grids and self.has_coverage):
            yield from self.steps
            return
        cov = CoverageReplay(self.seen[0][0])
        for rec, (_, cells) in zip(self.steps, self.seen, strict=True):
            grid = cov.apply(rec.t_s, cells)
            yield dataclasses.replace(rec, coverage_last_seen=grid.copy())

    @property
    def truncated(self) -> bool:
        return self.scan.truncated

    @property
    def n_messages(self) -> int:
        return len(self.scan.messages)

    @property
    def n_chunks(self) -> int:
        return self.scan.n_chunks

    @property
    def note(self) -> str:
        return self.scan.note


def read_recording(path: str | Path) -> Recording:
    """Decode the metadata, header and every recovered step of an episode MCAP."""
    sc = scan(path)
    meta = sc.metadata.get(METADATA_NAME)
    if meta is None or "header" not in meta:
        why = f" ({sc.problem})" if sc.problem else ""
        raise RecordingError(f"{sc.path}: not a bordertwin recording (no '{METADATA_NAME}' metadata){why}")
    try:
        header = header_from_json(meta["header"])
    except (ValueError, TypeError, KeyError) as e:
        raise RecordingError(f"{sc.path}: unreadable episode header: {e}") from None
    decode = decoder_for_scan(sc)
    steps, seen = [], []
    topics: Counter = Counter()
    for m in sc.messages:
        topics[m.topic] += 1
        if m.topic == STATE_TOPIC:
            msg = decode(m)
            steps.append(decode_step(msg))
            seen.append(decode_seen_cells(msg))
    return Recording(sc.path, meta, header, steps, seen, topics, sc)
