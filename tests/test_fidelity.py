"""The fidelity table: every row measured by flying the twin, pinned against the cited figure
(spec sheet, dock spec, Zeng 2019, WMO gust factor, ITU-R P.526, camera FOV)."""

import json

import pytest

from bordertwin import fidelity
from bordertwin.cli import main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def rows():
    return {r.quantity.split(" (")[0]: r for r in fidelity.measure("normal")}


def test_every_row_is_within_its_tolerance(rows):
    bad = [f"{q}: twin {r.twin_text} vs {r.reference_text}" for q, r in rows.items() if not r.ok]
    assert not bad


@pytest.mark.parametrize("quantity, cited, rel", [
    ("hover endurance", 42.0, 0.10),  # Mavic 3E spec sheet
    ("top speed, still air", 21.0, 0.05),  # Mavic 3E spec sheet; the P-only loop reached 18.7
    ("wind resistance", 12.0, 0.20),  # Mavic 3E spec sheet; held 23 m/s and flew in 40 before
    ("dock recharge 20 -> 90 %", 32.0, 0.10),  # DJI Dock 2; 0 -> 100 % took 18.8 min before
    ("minimum power / hover power", 0.748, 0.05),  # Zeng et al. 2019
    ("camera footprint at 80 m AGL", 115.2, 0.05),  # 71.5 deg across: the 3E wide camera's 84 deg DFOV
])
def test_row_against_the_cited_number(rows, quantity, cited, rel):
    assert rows[quantity].twin == pytest.approx(cited, rel=rel)


def test_link_past_a_ridge_loses_the_itu_grazing_6_db(rows):
    assert rows["link past a ridge at grazing"].twin == pytest.approx(6.0, abs=0.5)


def test_link_range_is_the_design_range_in_clear_air_and_grows_with_altitude_over_terrain(rows):
    assert rows["median link range, flat ground, 80 m AGL"].twin == pytest.approx(800.0, rel=0.05)
    low, mid, high = (float(v) for v in rows["median link range over normal's terrain at 30 / 80 / 150 m AGL"]
                      .twin_text.split(" / "))
    assert low < mid <= high


def test_fidelity_command_prints_the_table_and_exits_by_tolerance(rows, monkeypatch, capsys):
    monkeypatch.setattr(fidelity, "measure", lambda scenario: list(rows.values()))
    assert main(["fidelity", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out) == len(rows) and all(r["ok"] for r in out)
    worse = [rows["top speed, still air"].__class__(**{**vars(r), "twin": r.reference * 2}) for r in rows.values()]
    monkeypatch.setattr(fidelity, "measure", lambda scenario: worse)
    assert main(["fidelity"]) == 1
    assert "**no**" in capsys.readouterr().out
