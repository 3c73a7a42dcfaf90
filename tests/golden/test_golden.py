"""Golden-log regression: each golden episode re-run now must give the same decoded
messages (floats within tests.golden.regenerate.REL_TOL / ABS_TOL), and verify."""

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from replay import read_recording, scan, verify
from tests.golden.regenerate import CASES, GOLDEN_DIR, compare, first_difference, record_case

REGENERATE = ("If this behaviour change is intended, regenerate the golden logs on purpose with "
              "`make golden` (python -m tests.golden.regenerate) and commit them.")


def test_golden_logs_are_small():
    sizes = [(GOLDEN_DIR / f"{c.name}.mcap").stat().st_size for c in CASES]
    assert sum(sizes) <= 2 * 1024 * 1024


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_golden_episode_is_reproduced(case, tmp_path):
    golden = GOLDEN_DIR / f"{case.name}.mcap"
    now = record_case(case, tmp_path)
    diff = compare(golden, now)
    assert diff is None, f"golden log {golden.name} differs: {diff}. {REGENERATE}"


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_golden_file_reads_with_the_independent_reader(case):
    with open(GOLDEN_DIR / f"{case.name}.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        n = sum(1 for _ in reader.iter_decoded_messages())
    assert n == summary.statistics.message_count == len(scan(GOLDEN_DIR / f"{case.name}.mcap").messages)


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_golden_file_verifies(case):
    result = verify(read_recording(GOLDEN_DIR / f"{case.name}.mcap"))
    assert result.ok, f"{case.name}.mcap does not re-simulate: {result.divergence}. {REGENERATE}"
    assert result.steps == 60 and not result.truncated


def test_the_comparison_names_the_field_and_honours_the_tolerance():
    assert first_difference({"a": [1.0, 2.0]}, {"a": [1.0, 2.0 * (1 + 1e-12)]}) is None
    assert first_difference({"a": [1.0, 2.0]}, {"a": [1.0, 2.001]}) == ".a[1]: golden 2.0 vs now 2.001"
    assert first_difference({"a": "x"}, {"a": "y", "b": 1}) == ".a: golden 'x' vs now 'y'"


def test_golden_cases_cover_losses_and_jamming():
    events = {c.name: [e.kind for r in read_recording(GOLDEN_DIR / f"{c.name}.mcap").steps for e in r.events]
              for c in CASES}
    assert "failure" in events["agent_loss"]
    assert "jam_enter" in events["adversarial"] and "spawn" in events["normal"]
