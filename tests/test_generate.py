"""``bordertwin scenario generate`` and twin/generator.py: deterministic draws, valid files that pass
``scenario check``, a distribution that covers its documented ranges, and the CLI's refusals."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bordertwin.cli import main
from bordertwin.commands.scenarios import try_scenario
from twin.config import estimate_memory_bytes, load_scenario
from twin.generator import (
    GENERATOR_VERSION,
    draw_scenario_data,
    generate_scenario,
    scenario_file_name,
    scenario_toml,
    write_scenarios,
)
from twin.terrain import build_map
from twin.world import check_batchable

DRAWS = [draw_scenario_data(seed, 0) for seed in range(300)]


def one_line_error(capsys, *parts: str) -> None:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for p in parts:
        assert p in err, err


def test_same_seed_and_index_give_the_same_scenario_whatever_n(tmp_path):
    for seed, index in [(0, 0), (3, 4), (2**32 - 1, 17)]:
        a, b = draw_scenario_data(seed, index), draw_scenario_data(seed, index)
        assert a == b and scenario_toml(a) == scenario_toml(b)
        assert a["name"] == f"gen-{seed}-{index}"
    assert draw_scenario_data(0, 1) != draw_scenario_data(0, 0) != draw_scenario_data(1, 0)
    few, many = write_scenarios(5, 2, tmp_path / "few"), write_scenarios(5, 6, tmp_path / "many")
    assert [p.name for p in few] == [scenario_file_name(5, i) for i in range(2)]
    assert [p.read_text() for p in few] == [p.read_text() for p in many[:2]]


def test_a_fixed_swarm_size_changes_only_the_swarm():
    drawn, fixed = draw_scenario_data(8, 2), draw_scenario_data(8, 2, n_drones=20)
    assert fixed["swarm"] == {"n_drones": 20}
    assert {k: v for k, v in fixed.items() if k not in ("swarm", "description")} == \
        {k: v for k, v in drawn.items() if k not in ("swarm", "description")}


def test_toml_text_reads_back_as_the_data():
    for d in DRAWS[:60]:
        text = scenario_toml(d)
        assert tomllib.loads(text) == d
        assert f"generator version {GENERATOR_VERSION}" in text.splitlines()[0]


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), index=st.integers(0, 10**6))
def test_any_seed_draws_a_valid_scenario(seed, index):
    sc = generate_scenario(seed, index)
    assert sc.name == f"gen-{seed}-{index}" and 10 <= sc.swarm.n_drones <= 50
    assert sum(b for _, b, _ in estimate_memory_bytes(sc)) < 1.0 * 2**30


def test_written_files_load_and_place_everything_in_the_corridor(tmp_path):
    """30 (seed, index) pairs: the file loads as the generator's scenario; bases, no-fly zones and obstacles lie
    in the corridor that the map builder draws, no base under a no-fly zone."""
    for seed in range(6):
        for i, path in enumerate(write_scenarios(seed, 5, tmp_path)):
            sc = load_scenario(path)
            assert sc == generate_scenario(seed, i)
            bm = build_map(sc.map, str(path))
            assert len(sc.map.bases) == len(bm.base_xy) and bm.in_corridor(bm.base_xy).all()
            assert not bm.in_no_fly(bm.base_xy).any()
            for shape in [z.polygon for z in sc.map.no_fly] + [o.points for o in sc.map.obstacles]:
                assert bm.in_corridor(np.asarray(shape)).all(), (path, shape)


def _pick(predicates) -> list[tuple[int, dict]]:
    """The first draw of DRAWS matching each predicate (one draw each, all distinct)."""
    chosen: list[tuple[int, dict]] = []
    for pred in predicates:
        seed, d = next((s, d) for s, d in enumerate(DRAWS) if pred(d) and s not in [c[0] for c in chosen])
        chosen.append((seed, d))
    return chosen


def test_generated_files_pass_scenario_check(tmp_path, capsys):
    """The real default (camera, CNN): five draws that between them have every border shape, jamming, decoys
    and emitters, failures, three bases, and the largest map of the 300."""
    largest = max(range(len(DRAWS)), key=lambda s: DRAWS[s]["map"]["length_m"] * DRAWS[s]["map"]["depth_m"])
    picks = [(largest, DRAWS[largest])] + _pick([
        lambda d: d["map"]["border_shape"] == "river" and d["map"]["jamming"] and d["decoys"]["emitters"],
        lambda d: d["map"]["border_shape"] == "curved" and len(d["map"]["bases"]) == 3 and d["map"]["no_fly"],
        lambda d: d["map"]["border_shape"] == "straight" and d["failures"]["scheduled"] and d["decoys"]["count"],
        lambda d: d["weather"]["rain_mm_per_h"] > 0 and d["wind"]["mean_speed_mps"] > 8,
    ])
    for seed, _ in picks:
        (path,) = write_scenarios(seed, 1, tmp_path / str(seed))
        assert main(["scenario", "check", str(path)]) == 0
        assert capsys.readouterr().out.startswith(f"{path}: OK")


def test_try_scenario_steps_a_fixed_size_swarm():
    sc = generate_scenario(11, 3, n_drones=4)
    assert sc.swarm.n_drones == 4
    try_scenario(sc)


def test_distribution_covers_its_documented_ranges():
    maps = [d["map"] for d in DRAWS]
    assert {m["border_shape"] for m in maps} == {"straight", "curved", "river"}
    assert {len(m["bases"]) for m in maps} == {1, 2, 3}
    assert {len(m["no_fly"]) for m in maps} == {0, 1, 2, 3}
    length, depth = [m["length_m"] for m in maps], [m["depth_m"] for m in maps]
    assert 3000 <= min(length) < 3300 and 7700 < max(length) <= 8000
    assert 600 <= min(depth) < 650 and 1450 < max(depth) <= 1500
    drones = [d["swarm"]["n_drones"] for d in DRAWS]
    assert min(drones) == 10 and max(drones) == 50
    kinds = {o["kind"] for m in maps for o in m["obstacles"]}
    assert kinds == {"mast", "ridge"}
    rectangles = [len({x for x, _ in z["polygon"]}) == 2 for m in maps for z in m["no_fly"]]
    assert any(rectangles) and not all(rectangles)
    for key in ("jamming", "obstacles", "no_fly"):
        assert 0 < sum(bool(m[key]) for m in maps) < len(maps), key
    for has in (lambda d: d["decoys"]["count"], lambda d: d["decoys"]["emitters"],
                lambda d: d["failures"]["scheduled"], lambda d: d["failures"]["random_rate_per_h"],
                lambda d: d["weather"]["rain_mm_per_h"], lambda d: d["weather"]["visibility_m"] < 2000,
                lambda d: d["wind"]["mean_speed_mps"] > 10):
        assert 0 < sum(bool(has(d)) for d in DRAWS) < len(DRAWS)
    rates = [d["intruders"]["rate_per_h"] for d in DRAWS]
    assert 5 <= min(rates) < 7 and 80 < max(rates) <= 100
    assert max(d["wind"]["mean_speed_mps"] for d in DRAWS) <= 12


def test_scenarios_of_one_swarm_size_share_a_batch():
    check_batchable([generate_scenario(s, 0, n_drones=20) for s in range(4)])


def test_write_refuses_existing_files_and_writes_nothing(tmp_path):
    (tmp_path / scenario_file_name(0, 1)).write_text("keep me")
    with pytest.raises(FileExistsError):
        write_scenarios(0, 3, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [scenario_file_name(0, 1)]
    with pytest.raises(ValueError):
        write_scenarios(0, 0, tmp_path)


def test_cli_generate_writes_refuses_and_forces(tmp_path, capsys):
    out = tmp_path / "gen"
    assert main(["scenario", "generate", "--seed", "4", "--n", "0", "--out", str(out)]) == 2
    one_line_error(capsys, "--n")
    assert not out.exists()
    assert main(["scenario", "generate", "--seed", "4", "--n", "2", "--drones", "12", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    first = out / scenario_file_name(4, 0)
    assert len(lines) == 2 and lines[0].startswith(f"{first}: ") and "12 drones" in lines[0]
    assert load_scenario(first).swarm.n_drones == 12
    first.write_text("# edited\n" + first.read_text())
    edited = first.read_text()
    assert main(["scenario", "generate", "--seed", "4", "--n", "3", "--out", str(out)]) == 2
    one_line_error(capsys, str(first), "--force")
    assert first.read_text() == edited and not (out / scenario_file_name(4, 2)).exists()
    assert main(["scenario", "generate", "--seed", "4", "--n", "3", "--out", str(out), "--force"]) == 0
    assert first.read_text() == scenario_toml(draw_scenario_data(4, 0))
    assert main(["scenario", "generate", "--seed", "4", "--drones", "0", "--out", str(out)]) == 2
    one_line_error(capsys, "--drones")


def test_cli_generate_help_points_to_the_distribution(capsys):
    with pytest.raises(SystemExit) as e:
        main(["scenario", "generate", "--help"])
    assert e.value.code == 0
    assert "twin/generator.py" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["scenario", "generate", "--n", "2", "--out", "x"])  # no --seed
    assert e.value.code == 2


def test_cli_generate_writes_nothing_when_a_draw_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("BORDERTWIN_MEMORY_LIMIT_GIB", "0.01")
    out = tmp_path / "new" / "gen"
    assert main(["scenario", "generate", "--seed", "3", "--n", "2", "--out", str(out)]) == 2
    one_line_error(capsys, "gen-3-0.toml", "BORDERTWIN_MEMORY_LIMIT_GIB")
    assert list(tmp_path.iterdir()) == []


def test_a_river_lies_in_a_valley_not_under_a_cliff():
    """gen-2-5 (a river border, 171 m relief): its water is at elevation 0 and the ground rises from the water's
    edge no faster than the smoothstep bank allows, relief x smoothstep(d / RIVER_BANK_M). Before, the relief
    stood over the water as a wall (up to 157 m in one 20-m cell), and idleness lost 4 drones an episode into it."""
    from twin.terrain import RIVER_BANK_M, WATER, river_half_width_m

    sc = generate_scenario(2, 5)
    assert sc.map.border_shape == "river" and sc.map.terrain_relief_m > 100
    m = build_map(sc.map)
    cx, cy = m.grid.centers()
    off = np.abs(cy - m.border_y(cx)) - river_half_width_m(sc.map)
    assert np.all(m.elevation_m[m.land_cover == WATER] == 0.0)
    s = np.clip(off / RIVER_BANK_M, 0.0, 1.0)
    assert np.all(m.elevation_m <= sc.map.terrain_relief_m * s * s * (3 - 2 * s) + 1e-3)
    steps = np.abs(np.diff(m.elevation_m, axis=0))  # between cells 20 m apart across the border
    assert steps.max() < 20.0  # 18.9 m now; 157.0 m before, at the water's edge
