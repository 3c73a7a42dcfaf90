"""What makes a recording's damage detectable: message sequence numbers, a running digest and
the episode-end record.

Every message carries ``Message.sequence``, counting 1, 2, 3 ... per channel, so a removed,
duplicated or reordered chunk shows as a jump, a repeat or a step back. When the recorder
closes the file it writes the MCAP metadata record ``bordertwin.end`` (:data:`END_METADATA_NAME`):

* ``steps``: state messages written; ``ended``: ``"true"`` if the episode had ended
  (last step at ``max_steps`` or no drone active), ``"false"`` if it was stopped earlier;
* ``messages``: JSON ``{topic: count}``;
* ``digest``: ``sha256:<hex>`` of :class:`Digest` over the ``bordertwin`` metadata and every
  message (topic, sequence, log time, payload) in write order.

A file without it was not closed (the writer was killed) and is *incomplete*. The digest is no
signature: it catches damage and naive edits; whoever recomputes it after editing is caught only
by re-simulation (``replay.verify``).
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass

END_METADATA_NAME = "bordertwin.end"
DIGEST_PREFIX = "sha256:"


def _field(data: bytes) -> bytes:
    return struct.pack("<Q", len(data)) + data


class Digest:
    """Running sha256 over the metadata and the messages, in the order they are written."""

    def __init__(self, metadata: dict[str, str]):
        self._h = hashlib.sha256(b"bordertwin-recording-digest-1")
        self._h.update(_field(json.dumps(metadata, sort_keys=True).encode()))

    def add(self, topic: str, sequence: int, log_time_ns: int, data: bytes) -> None:
        self._h.update(_field(topic.encode()) + struct.pack("<QQ", sequence, log_time_ns) + _field(data))

    def text(self) -> str:
        return DIGEST_PREFIX + self._h.hexdigest()


def end_record(steps: int, ended: bool, counts: dict[str, int], digest: Digest) -> dict[str, str]:
    """The ``bordertwin.end`` metadata of a closed recording."""
    return {"steps": str(steps), "ended": "true" if ended else "false",
            "messages": json.dumps(dict(sorted(counts.items()))), "digest": digest.text()}


@dataclass(frozen=True)
class EndRecord:
    steps: int
    ended: bool
    messages: dict[str, int]
    digest: str


def parse_end_record(meta: dict[str, str]) -> EndRecord:
    """The end record's values; ValueError naming the key that is missing or malformed."""
    try:
        steps = int(meta["steps"])
        ended = {"true": True, "false": False}[meta["ended"]]
        counts = json.loads(meta["messages"])
        digest = meta["digest"]
    except KeyError as e:
        raise ValueError(f"key {e} missing or malformed") from None
    except (ValueError, TypeError) as e:
        raise ValueError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    if not isinstance(counts, dict) or not all(isinstance(k, str) and type(v) is int for k, v in counts.items()):
        raise ValueError("'messages' is not a {topic: count} object")
    if steps < 0 or not digest.startswith(DIGEST_PREFIX):
        raise ValueError("'steps' or 'digest' malformed")
    return EndRecord(steps, ended, counts, digest)
