"""Scenario files: every kind of bad input is a ScenarioError naming the file and key."""

import dataclasses

import pytest

import twin
from twin.config import IsCurriculumError, ScenarioError

GOOD = """
extends = "normal"
name = "mine"
[swarm]
n_drones = 5
"""

BAD = [
    ("unknown_top", 'bogus = 1', "bogus"),
    ("unknown_nested", '[wind]\nspead = 3.0', "wind.spead"),
    ("wrong_type", '[swarm]\nn_drones = "many"', "swarm.n_drones"),
    ("float_for_int", '[swarm]\nn_drones = 2.5', "swarm.n_drones"),
    ("bool_for_number", '[wind]\nmean_speed_mps = true', "wind.mean_speed_mps"),
    ("below_range", '[swarm]\nn_drones = 0', "swarm.n_drones"),
    ("above_range", '[weather]\nrain_mm_per_h = 900.0', "weather.rain_mm_per_h"),
    ("bad_choice", '[map]\nborder_shape = "zigzag"', "map.border_shape"),
    ("table_expected", 'wind = 3', "wind"),
    ("array_expected", '[intruders]\nfoot_speed_mps = 1.5', "intruders.foot_speed_mps"),
    ("array_length", '[intruders]\nfoot_speed_mps = [1.0]', "intruders.foot_speed_mps"),
    ("min_gt_max", '[intruders]\nfoot_speed_mps = [2.0, 1.0]', "intruders.foot_speed_mps"),
    ("polygon_too_short", '[[map.no_fly]]\npolygon = [[0.0, 0.0], [1.0, 1.0]]', "map.no_fly[0].polygon"),
    ("unknown_in_array_table", '[[map.jamming]]\ncentre = [1.0, 2.0]', "map.jamming[0].centre"),
    ("agl_order", '[drone]\nmin_agl_m = 200.0', "drone.min_agl_m"),
    ("even_patch", '[observation]\npatch_cells = 6', "observation.patch_cells"),
    ("not_toml", 'this is = = not toml', "not valid TOML"),
    ("extends_missing", 'extends = "no_such_scenario"', "no_such_scenario"),
    ("substeps_zero", '[episode]\nphysics_substeps = 0', "episode.physics_substeps"),
    ("name_with_slash", 'name = "runs/x"', "name"),
    ("huge_float", '[map]\nborder_amplitude_m = 1e300', "map.border_amplitude_m"),
    ("nan_float", '[wind]\nmean_speed_mps = nan', "wind.mean_speed_mps"),
    ("polygon_crossing", '[[map.no_fly]]\npolygon = [[0.0, 0.0], [100.0, 100.0], [100.0, 0.0], [0.0, 100.0]]',
     "map.no_fly[0].polygon"),
    ("entry_off_border", '[[map.entry_points]]\nx_m = -1.0', "map.entry_points[0].x_m"),
    ("empty_file", '', "empty scenario file"),
]


@pytest.mark.parametrize("text,key", [(t, k) for _, t, k in BAD], ids=[i for i, _, _ in BAD])
def test_bad_file_names_file_and_key(tmp_path, text, key):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ScenarioError) as e:
        twin.load_scenario(f)
    assert str(f) in str(e.value) and key in str(e.value)
    assert isinstance(e.value, ValueError)


def test_point_outside_map_is_reported_when_loading(tmp_path):
    f = tmp_path / "far.toml"
    f.write_text('extends = "normal"\n[[map.entry_points]]\nx_m = 9000.0\nweight = 1.0\n')
    with pytest.raises(ScenarioError, match=r"map.entry_points\[0\].x_m"):
        twin.load_scenario(f)


def test_obstacles_outside_the_map_are_reported_when_building_the_env(tmp_path):
    f = tmp_path / "near.toml"  # checked against the exact grid, which depends on the border drawn from terrain_seed
    f.write_text('extends = "normal"\n[[map.obstacles]]\nkind = "mast"\npoints = [[10.0, 1195.0]]\n')
    twin.load_scenario(f)
    with pytest.raises(ScenarioError, match=r"map.obstacles\[0\].points.*outside the map"):
        twin.make_env(f)


def test_missing_file_and_unknown_name():
    with pytest.raises(ScenarioError, match="no such scenario file"):
        twin.load_scenario("/nonexistent/x.toml")
    with pytest.raises(ScenarioError, match="unknown scenario.*normal"):
        twin.load_scenario("nonexistent_name")


def test_extends_and_overrides(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text(GOOD)
    sc = twin.load_scenario(f)
    base = twin.load_scenario("normal")
    assert sc.name == "mine" and sc.swarm.n_drones == 5
    assert sc.wind == base.wind and sc.map == base.map
    sc2 = twin.apply_overrides(sc, n_drones=7, **{"wind.mean_speed_mps": 9.0})
    assert sc2.swarm.n_drones == 7 and sc2.wind.mean_speed_mps == 9.0
    with pytest.raises(ScenarioError, match="wind.speed"):
        twin.apply_overrides(sc, **{"wind.speed": 1.0})
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.swarm.n_drones = 3


def test_curriculum_loads_stages_in_order():
    cur = twin.load_curriculum("curriculum")
    assert [s.name for s in cur.stages] == ["coverage", "intrusions", "wind", "adversarial", "agent_loss"]
    assert cur.stages[0].scenario.swarm.n_drones == 8
    assert cur.stages[0].scenario.intruders.rate_per_h == 0.0
    assert cur.stages[3].scenario.map.jamming
    with pytest.raises(IsCurriculumError, match="curriculum"):
        twin.load_scenario("curriculum")
    with pytest.raises(ScenarioError) as e:
        twin.load_scenario("normal", **{"wind.no_such_key": 1})
    assert not isinstance(e.value, IsCurriculumError)


def test_physics_and_control_rates_are_separate():
    sc = twin.load_scenario("normal", control_dt_s=2.0, physics_substeps=8)
    assert sc.physics_dt_s == 0.25
