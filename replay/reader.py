"""Read an episode MCAP back, including one whose writer was killed.

    rec = replay.read_recording("runs/x/episode_0000.mcap")
    rec.header, rec.metadata, rec.steps        # EpisodeHeader, dict, list[StepRecord]
    for step in rec.iter_steps(): ...           # the same, with the coverage grid rebuilt
    rec.truncated, rec.n_messages, rec.n_chunks
    rec.problems, rec.incomplete                 # integrity (replay.integrity): [] / False when whole

The file is read sequentially (it needs no summary section). Chunks are taken
whole: a chunk that is cut off or fails its CRC ends the read, and everything
before it is kept; ``truncated`` is then True and ``note`` says what was
recovered. A file without the episode-end record is ``incomplete``; readers still
use everything recovered. Messages are decoded with bordertwin's own classes per
topic, never with the schema embedded in the file. A file that is not MCAP, not a
bordertwin recording, or whose metadata, channels or step states do not decode or
do not fit the episode header raises :class:`RecordingError` with a one-line message
naming the file and what is wrong.
"""

from __future__ import annotations

import dataclasses
import io
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from google.protobuf.message import DecodeError
from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from recorders.integrity import EndRecord
from recorders.mcap_recorder import EPOCH_NS, METADATA_NAME, topic_class
from recorders.schema import (
    STATE_TOPIC,
    STEP_ARRAYS,
    CoverageReplay,
    decode_seen_cells,
    decode_step,
    header_from_json,
)
from replay.integrity import check, end_of
from twin.records import EpisodeHeader, StepRecord

MAGIC = b"\x89MCAP0\r\n"


class RecordingError(ValueError):
    """A file that is not a readable bordertwin recording (one line, names the file)."""


def first_line(e: Exception) -> str:
    """An exception as one short line (its first line, or its type)."""
    text = str(e).strip()
    return text.splitlines()[0][:200] if text else type(e).__name__


@dataclass
class RawMessage:
    topic: str
    schema_name: str
    log_time_ns: int
    data: bytes
    sequence: int = 0
    chunk: int = 0  # 1, 2, ... the chunk it was read from in file order; 0 outside chunks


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
    channels: dict[int, Channel] = field(default_factory=dict)
    repeated_metadata: list[str] = field(default_factory=list)  # names of metadata records seen again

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
    if p.is_dir():
        raise RecordingError(f"{p}: is a folder, not a recording file")
    if not p.is_file():
        raise RecordingError(f"{p}: no such file")
    data = p.read_bytes()
    if not data.startswith(MAGIC):
        raise RecordingError(f"{p}: not an MCAP file")
    reader = StreamReader(io.BytesIO(data), emit_chunks=True, record_size_limit=len(data))
    sc = Scan(p, {}, [], {}, 0, False)
    try:
        for r in reader.records:
            if isinstance(r, Chunk):
                got: list[RawMessage] = []
                for x in breakup_chunk(r, validate_crc=True):
                    _take(sc, x, got, sc.n_chunks + 1)
                sc.messages.extend(got)
                sc.n_chunks += 1
            else:
                _take(sc, r, sc.messages, 0)
            if isinstance(r, Footer):
                sc.complete = True
    except InvalidMagic:
        sc.problem = "bad end magic"
    except Exception as e:  # noqa: BLE001 - any decoding failure past the magic means a cut or corrupt tail
        sc.problem = f"{type(e).__name__}: {first_line(e)}" if str(e).strip() else type(e).__name__
    return sc


def _take(sc: Scan, r, messages: list[RawMessage], chunk: int) -> None:
    if isinstance(r, Schema):
        sc.schemas[r.id] = r
    elif isinstance(r, Channel):
        sc.channels[r.id] = r
    elif isinstance(r, Message):
        ch = sc.channels.get(r.channel_id)
        if ch is None:
            raise McapError(f"message on unknown channel {r.channel_id}")
        schema = sc.schemas.get(ch.schema_id)
        messages.append(RawMessage(ch.topic, schema.name if schema else "", r.log_time, r.data, r.sequence, chunk))
    elif isinstance(r, Metadata):
        if r.name in sc.metadata:
            sc.repeated_metadata.append(r.name)
        else:
            sc.metadata[r.name] = dict(r.metadata)


def decoder_for_scan(sc: Scan):
    """A function ``(RawMessage) -> protobuf message`` for messages of this file, decoded with
    bordertwin's own classes for each topic (not the schema embedded in the file); RecordingError
    naming the topic when the bytes do not decode."""

    def decode(m: RawMessage):
        cls = topic_class(m.topic)
        if cls is None:
            raise RecordingError(f"{sc.path}: unexpected topic {m.topic}: bordertwin writes no such topic")
        try:
            return cls.FromString(m.data)
        except DecodeError as e:
            raise RecordingError(f"{sc.path}: a message on {m.topic} at t = {_t_s(m)} s does not decode as "
                                 f"{cls.DESCRIPTOR.full_name} ({first_line(e)})") from None

    return decode


def _t_s(m: RawMessage) -> str:
    return f"{(m.log_time_ns - EPOCH_NS) / 1e9:g}"


def check_channels(sc: Scan) -> None:
    """Every channel of a topic bordertwin writes must carry protobuf of that topic's schema."""
    for ch in sc.channels.values():
        cls = topic_class(ch.topic)
        if cls is None:
            continue
        schema = sc.schemas.get(ch.schema_id)
        want = cls.DESCRIPTOR.full_name
        got = (ch.message_encoding, schema.encoding if schema else "", schema.name if schema else "")
        if got != ("protobuf", "protobuf", want):
            raise RecordingError(f"{sc.path}: topic {ch.topic} has message encoding {got[0]!r}, schema "
                                 f"{got[2]!r} ({got[1]!r}); expected protobuf {want}")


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
    problems: list[str] = field(default_factory=list)  # integrity problems (replay.integrity), [] if none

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
    def incomplete(self) -> bool:
        """No usable episode-end record, or cut off: the writer did not finish the file."""
        return self.truncated or end_of(self.scan)[0] is None

    @property
    def end(self) -> EndRecord | None:
        return end_of(self.scan)[0]

    @property
    def n_messages(self) -> int:
        return len(self.scan.messages)

    @property
    def n_chunks(self) -> int:
        return self.scan.n_chunks

    @property
    def note(self) -> str:
        return self.scan.note


def _header(sc: Scan, meta: dict[str, str]) -> EpisodeHeader:
    try:
        return header_from_json(meta["header"])
    except KeyError as e:
        raise RecordingError(f"{sc.path}: unreadable episode header: key {e} missing") from None
    except (ValueError, TypeError, AttributeError) as e:
        raise RecordingError(f"{sc.path}: unreadable episode header: {first_line(e)}") from None


def _step_of(sc: Scan, msg, m: RawMessage, header: EpisodeHeader):
    """The StepRecord and seen cells of a state message, checked against the header's swarm size."""
    try:
        rec, seen = decode_step(msg), decode_seen_cells(msg)
    except (ValueError, TypeError) as e:
        raise RecordingError(f"{sc.path}: state message at t = {_t_s(m)} s is malformed ({first_line(e)})") from None
    where = f"{sc.path}: state of step {rec.step}"
    rows = {"intruder": len(rec.intruder_id), "alert": len(rec.alert_xy), "track": len(rec.track_id)}
    n = header.n_drones
    for name, *_ in STEP_ARRAYS:
        want = rows.get(name.split("_", 1)[0], n)
        got = len(getattr(rec, name))
        if got != want:
            raise RecordingError(f"{where}: {name} has {got} rows, expected {want}")
    for name, values in rec.reward_terms.items():
        if len(values) != n:
            raise RecordingError(f"{where}: reward term {name} has {len(values)} values, expected {n}")
    if seen is not None:
        (rows, cols), cells = seen
        if rows <= 0 or cols <= 0 or (len(cells) and (cells.min() < 0 or cells.max() >= rows * cols)):
            raise RecordingError(f"{where}: seen cells outside the {rows} x {cols} coverage grid")
    return rec, seen


def read_recording(path: str | Path) -> Recording:
    """Decode the metadata, header and every recovered step of an episode MCAP; ``problems`` lists
    what the integrity checks found (:func:`replay.integrity.check`)."""
    sc = scan(path)
    meta = sc.metadata.get(METADATA_NAME)
    if meta is None or "header" not in meta:
        why = f" ({sc.problem})" if sc.problem else ""
        raise RecordingError(f"{sc.path}: not a bordertwin recording (no '{METADATA_NAME}' metadata){why}")
    header = _header(sc, meta)
    check_channels(sc)
    decode = decoder_for_scan(sc)
    steps, seen = [], []
    topics: Counter = Counter()
    for m in sc.messages:
        topics[m.topic] += 1
        if m.topic == STATE_TOPIC:
            rec, cells = _step_of(sc, decode(m), m, header)
            steps.append(rec)
            seen.append(cells)
    shapes = {s[0] for s in seen if s is not None}
    if len(shapes) > 1:
        raise RecordingError(f"{sc.path}: the coverage grid changes shape between steps ({sorted(shapes)})")
    return Recording(sc.path, meta, header, steps, seen, topics, sc, check(sc, meta, header))
