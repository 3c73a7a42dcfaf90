"""Fast protobuf encoding of many same-shaped sub-messages (a sphere per drone, line points).

In protobuf's wire format a repeated message field is just its elements one after
another, each as ``tag, length, bytes``, and appending serialized fields to a
message's bytes extends it. An element whose double fields are all written (the
template holds non-zero sentinel values) has a fixed byte layout, so N elements are
N copies of the template with those doubles overwritten: one numpy array, no
per-element Python. The result decodes with the ordinary generated classes
(``tests/test_recording.py`` checks it against them).
"""

from __future__ import annotations

import struct

import numpy as np


def varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def field_record(number: int, data: bytes) -> bytes:
    """``data`` as a length-delimited field ``number`` (a sub-message) of some parent."""
    return varint(number << 3 | 2) + varint(len(data)) + data


class PackedItems:
    """Serialized elements of repeated field ``field_name`` of ``parent_cls``, built with numpy.

    ``template`` is one element with ``sentinels[name]`` in each double field to be
    filled (distinct, non-zero, appearing nowhere else in it)."""

    def __init__(self, parent_cls, field_name: str, template, sentinels: dict[str, float]):
        parent = parent_cls()
        getattr(parent, field_name).add().CopyFrom(template)
        rec = parent.SerializeToString()
        offsets = []
        for name, value in sentinels.items():
            pattern = struct.pack("<d", value)
            if rec.count(pattern) != 1:
                raise ValueError(f"sentinel for {name} is not unique in the template")
            offsets.append(rec.find(pattern))
        self.template = np.frombuffer(rec, dtype=np.uint8)
        self.dtype = np.dtype({"names": list(sentinels), "formats": ["<f8"] * len(sentinels),
                               "offsets": offsets, "itemsize": len(rec)})

    def encode(self, **columns) -> bytes:
        """Bytes of len(column) elements, field ``name`` of element k set to ``columns[name][k]``."""
        n = len(next(iter(columns.values())))
        buf = np.empty((n, len(self.template)), dtype=np.uint8)
        buf[:] = self.template
        items = buf.view(self.dtype)[:, 0]
        for name, values in columns.items():
            items[name] = values
        return buf.tobytes()
