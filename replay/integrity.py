"""The integrity checks of a recording, from the file alone (no re-simulation).

    problems = replay.integrity.check(scan, metadata, header)   # [] when nothing is wrong

Each problem is one line naming what is wrong: the file cut off; no episode-end record
(*incomplete*: the writer was killed); a per-channel sequence that jumps (a chunk removed),
repeats (duplicated) or goes back (reordered), with the chunk; message or step counts that
differ from the end record; a digest that does not match (messages or metadata edited);
metadata that contradicts the episode header; topics or repeated metadata records the
recorder never writes. See :mod:`recorders.integrity` for what the recorder writes and
for the limits (the digest is no signature: only ``verify`` catches a forger who recomputes it).
"""

from __future__ import annotations

from collections import Counter

from recorders.integrity import END_METADATA_NAME, Digest, EndRecord, parse_end_record
from recorders.mcap_recorder import EPOCH_NS, METADATA_NAME, topic_class
from recorders.schema import STATE_TOPIC
from twin.records import EpisodeHeader

HEADER_KEYS = ("seed", "scenario_name", "scenario_text", "scenario_path")


def end_of(sc) -> tuple[EndRecord | None, str]:
    """The parsed end record, or (None, why it is missing or unusable)."""
    meta = sc.metadata.get(END_METADATA_NAME)
    if meta is None:
        return None, ""
    try:
        return parse_end_record(meta), ""
    except ValueError as e:
        return None, f"episode-end record unreadable ({e})"


def _sequence_problems(messages) -> list[str]:
    last: dict[str, int] = {}
    present = {(m.topic, m.sequence) for m in messages}
    out, reported = [], set()
    for m in messages:
        prev = last.get(m.topic, 0)
        if m.sequence != prev + 1 and m.topic not in reported:
            where = f"chunk {m.chunk}" if m.chunk else "outside chunks"
            if m.sequence > prev + 1 and (m.topic, prev + 1) in present:
                what = f"sequence jumps {prev} -> {m.sequence} (message {prev + 1} comes later: reordered chunks)"
            elif m.sequence > prev + 1:
                what = f"sequence jumps {prev} -> {m.sequence} ({m.sequence - prev - 1} messages missing)"
            elif m.sequence == prev:
                what = f"sequence {m.sequence} repeated (duplicated messages)"
            else:
                what = f"sequence goes back {prev} -> {m.sequence} (reordered or duplicated messages)"
            out.append(f"{where}: {what} on {m.topic}")
            reported.add(m.topic)
        last[m.topic] = m.sequence
    return out


def _count_problems(end: EndRecord, messages) -> list[str]:
    got = Counter(m.topic for m in messages)
    out = []
    if end.steps != got[STATE_TOPIC]:
        out.append(f"episode-end record says {end.steps} steps, {got[STATE_TOPIC]} recovered")
    for topic in sorted(set(end.messages) | set(got)):
        want = end.messages.get(topic, 0)
        if want != got[topic]:
            out.append(f"episode-end record says {want} messages on {topic}, {got[topic]} recovered")
    return out


def _digest_of(sc) -> str:
    d = Digest(sc.metadata.get(METADATA_NAME, {}))
    for m in sc.messages:
        d.add(m.topic, m.sequence, m.log_time_ns, m.data)
    return d.text()


def _header_problems(meta: dict[str, str], header: EpisodeHeader) -> list[str]:
    out = []
    for key in HEADER_KEYS:
        if key in meta and meta[key] != str(getattr(header, key)):
            out.append(f"metadata {key} {_short(meta[key])} but header {key} {_short(str(getattr(header, key)))}")
    if meta.get("epoch_ns", str(EPOCH_NS)) != str(EPOCH_NS):
        out.append(f"metadata epoch_ns {_short(meta['epoch_ns'])} but the log times count from {EPOCH_NS}")
    return out


def _short(text: str) -> str:
    return repr(text if len(text) <= 40 else text[:37] + "...")


def check(sc, meta: dict[str, str], header: EpisodeHeader) -> list[str]:
    """Every integrity problem of a scanned recording (see the module docstring)."""
    out = [] if sc.complete else [sc.note]
    end, why = end_of(sc)
    n_steps = sum(m.topic == STATE_TOPIC for m in sc.messages)
    if end is None:
        cause = ("the file has its footer: written by an older bordertwin, or the record was removed" if sc.complete
                 else "the recorder did not close the file: killed?")
        out.append(why or f"incomplete: no episode-end record ({cause}); {n_steps} steps recovered")
    out += [f"metadata record {name!r} appears more than once" for name in sorted(set(sc.repeated_metadata))]
    out += _header_problems(meta, header)
    unknown = Counter(m.topic for m in sc.messages if topic_class(m.topic) is None)
    out += [f"unexpected topic {t} ({n} messages): bordertwin writes no such topic" for t, n in sorted(unknown.items())]
    if end is not None or any(m.sequence for m in sc.messages):
        out += _sequence_problems(sc.messages)
    if end is not None:
        out += _count_problems(end, sc.messages)
        if _digest_of(sc) != end.digest:
            out.append("digest mismatch: messages or metadata changed since the recorder closed the file")
    return out
