"""Fuzzing: hypothesis-drawn damage to the bytes of a small recording. verify and audit must exit 0, 1
or 2 with at most one line on stderr and no exception, and verify says OK only when every recovered
message is the original's."""

import contextlib
import io

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bordertwin.cli import main
from replay import scan
from tests.test_forgery import chunk_ranges, small_recording

FUZZ = settings(max_examples=100, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    path = small_recording(d / "ep.mcap", steps=12, drones=2, chunk_size=2048)
    return path, path.read_bytes(), chunk_ranges(path), _messages(path), d


def _messages(path):
    return [(m.topic, m.sequence, m.log_time_ns, m.data) for m in scan(path).messages]


def _flip(data, ranges, draw):
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(out) - 1))
        out[i] ^= draw(st.integers(1, 255))
    return bytes(out)


def _truncate(data, ranges, draw):
    return data[:draw(st.integers(0, len(data) - 1))]


def _span(data, draw):
    a = draw(st.integers(0, len(data) - 1))
    return a, min(len(data), a + draw(st.integers(1, 400)))


def _delete(data, ranges, draw):
    a, b = _span(data, draw)
    return data[:a] + data[b:]


def _duplicate(data, ranges, draw):
    a, b = _span(data, draw)
    return data[:b] + data[a:b] + data[b:]


def _swap_ranges(data, ranges, draw):
    a, b = sorted(draw(st.lists(st.integers(0, len(data)), min_size=2, max_size=2)))
    c, d = sorted(draw(st.lists(st.integers(b, len(data)), min_size=2, max_size=2)))
    return data[:a] + data[c:d] + data[b:c] + data[a:b] + data[d:]


def _chunks(data, ranges, draw):
    i, j = sorted(draw(st.lists(st.integers(0, len(ranges) - 1), min_size=2, max_size=2, unique=True)))
    (a0, a1), (b0, b1) = ranges[i], ranges[j]
    how = draw(st.sampled_from(["swap", "drop", "repeat"]))
    if how == "swap":
        return data[:a0] + data[b0:b1] + data[a1:b0] + data[a0:a1] + data[b1:]
    if how == "drop":
        return data[:a0] + data[a1:]
    return data[:b1] + data[a0:a1] + data[b1:]


DAMAGE = (_flip, _truncate, _delete, _duplicate, _swap_ranges, _chunks)


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@FUZZ
@given(st.data())
def test_damaged_recordings_never_crash_and_never_falsely_verify(sample, data):
    path, original, ranges, messages, d = sample
    damage = data.draw(st.sampled_from(DAMAGE))
    damaged = damage(original, ranges, data.draw)
    target = d / "damaged.mcap"
    target.write_bytes(damaged)
    for cmd in ("verify", "audit"):
        code, out, err = _run([cmd, str(target)])
        assert code in (0, 1, 2), (cmd, code)
        assert len(err.strip().splitlines()) <= 1, (cmd, err)
        assert "Traceback" not in err + out
        if code == 2:
            assert str(target) in err
        if cmd == "verify" and code == 0:
            assert damaged != original or _messages(target) == messages
            assert _messages(target) == messages, f"verify said OK after {damage.__name__}"
