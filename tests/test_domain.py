"""Domain randomization: training over a folder of scenario files (``agents.curriculum``), env copies
that each fly their own scenario (``agents.vec.VecEnv``), and ``bordertwin eval`` over a folder."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agents import checkpoint, mappo
from agents.curriculum import Schedule
from agents.experiment import ExperimentConfig, split_config
from agents.scaffold import train
from agents.vec import VecEnv
from bordertwin.commands.eval import scenario_list
from twin import EnvUsageError, ScenarioError, scenario_files

TINY = {"map.entry_points": [], "map.no_fly": [], "map.obstacles": [], "intruders.rate_per_h": 0.0,
        "intruders.initial_count": 0, "sensor.kind": "analytic", "sensor.clutter_per_frame": 0.0}
LENGTHS_M = (800.0, 1000.0, 1200.0)


def write_folder(path, lengths=LENGTHS_M, drones=None):
    path.mkdir()
    for k, length in enumerate(lengths):
        swarm = "" if drones is None else f"\n[swarm]\nn_drones = {drones[k]}\n"
        (path / f"m{k}.toml").write_text(
            f'extends = "normal"\nname = "m{k}"\n[map]\nlength_m = {length}\ndepth_m = 600.0\nentry_points = []\n'
            f"no_fly = []\nobstacles = []\n[wind]\nmean_speed_mps = {2.0 * k}\n{swarm}")
    (path / "notes.txt").write_text("not a scenario")
    return path


def test_scenario_files_lists_the_toml_files_in_name_order(tmp_path):
    folder = write_folder(tmp_path / "maps")
    assert [f.name for f in scenario_files(folder)] == ["m0.toml", "m1.toml", "m2.toml"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ScenarioError, match="no scenario files"):
        scenario_files(tmp_path / "empty")
    with pytest.raises(ScenarioError, match="no such folder"):
        scenario_files(tmp_path / "missing")


def test_a_folder_is_one_stage_over_its_files(tmp_path):
    sched = Schedule.from_arg(str(write_folder(tmp_path / "maps")), seed=3, n_drones=3, **TINY)
    assert len(sched.stages) == 1 and sched.stage.name == "maps"
    assert [sc.map.length_m for sc in sched.stage.pool] == list(LENGTHS_M)
    assert sched.stage.scenario is sched.stage.pool[0]  # evaluation flies the first file
    assert all(sc.swarm.n_drones == 3 and sc.sensor.kind == "analytic" for sc in sched.stage.pool)


def test_draws_are_seeded_without_replacement_and_resumable(tmp_path):
    folder = str(write_folder(tmp_path / "maps"))
    a, b = (Schedule.from_arg(folder, seed=3, n_drones=3) for _ in range(2))
    first = [[sc.name for sc in a.rollout_scenarios(3)] for _ in range(4)]
    assert first == [[sc.name for sc in b.rollout_scenarios(3)] for _ in range(4)]
    assert all(sorted(d) == ["m0", "m1", "m2"] for d in first)  # a pool as large as the copies: each once
    assert len({tuple(d) for d in first}) > 1  # the order changes from draw to draw
    assert len(a.rollout_scenarios(5)) == 5  # more copies than files: drawn with replacement
    c = Schedule.from_arg(folder, seed=3, n_drones=3)
    c.load_state_dict(a.state_dict())
    assert [sc.name for sc in c.rollout_scenarios(3)] == [sc.name for sc in a.rollout_scenarios(3)]
    other = Schedule.from_arg(str(write_folder(tmp_path / "two", lengths=(800.0, 900.0))), seed=3, n_drones=3)
    other.stages[0].name = "maps"
    with pytest.raises(ScenarioError, match="other scenario files"):
        other.load_state_dict(a.state_dict())


def test_draw_due_counts_finished_episodes_only_on_a_pool(tmp_path):
    sched = Schedule.from_arg(str(write_folder(tmp_path / "maps")), seed=0, n_drones=3)
    sched.rollout_scenarios(2)
    sched.record({})
    assert not sched.draw_due(2)
    sched.record({})
    assert sched.draw_due(2)
    single = Schedule.from_arg("normal", n_drones=3)
    single.record({})
    assert not single.draw_due(1) and single.rollout_scenarios(2) is single.stage.scenario


def test_files_that_cannot_share_a_batch_are_one_error_naming_the_key(tmp_path):
    folder = str(write_folder(tmp_path / "maps", drones=(3, 4, 3)))
    with pytest.raises(ScenarioError, match=r"swarm.n_drones.*--drones N"):
        Schedule.from_arg(folder)
    assert Schedule.from_arg(folder, n_drones=5).stage.scenario.swarm.n_drones == 5


def test_each_copy_flies_its_own_scenario_as_alone(tmp_path):
    pool = Schedule.from_arg(str(write_folder(tmp_path / "maps")), n_drones=3, **TINY).stage.pool
    mixed = [pool[2], pool[0]]
    act = np.random.default_rng(0).uniform(-1, 1, (2, 3, 5))
    runs = []
    for vec in (VecEnv(mixed, 2, seed=7), VecEnv(mixed, 2, seed=7, subprocess=True),
                VecEnv(pool[2], 2, seed=7), VecEnv(pool[0], 2, seed=7)):
        try:
            first = vec.reset()
            st = vec.step(act)
            runs.append((first[0], first[2], st.reward, st.next_obs))
        finally:
            vec.close()
    for k in range(4):
        np.testing.assert_array_equal(runs[0][k], runs[1][k])  # inline and worker processes: the same data
        np.testing.assert_array_equal(runs[0][k][0], runs[2][k][0])  # copy 0: pool[2] alone, same seed
        np.testing.assert_array_equal(runs[0][k][1], runs[3][k][1])  # copy 1: pool[0] alone
    assert not np.array_equal(runs[0][1][0], runs[0][1][1])
    with pytest.raises(EnvUsageError, match="3 scenarios for 2 env copies"):
        VecEnv(list(pool), 2, seed=0)


def test_training_on_a_folder_redraws_and_resumes(tmp_path):
    folder = str(write_folder(tmp_path / "maps"))
    exp = ExperimentConfig(scenario=folder, n_drones=3, episode_steps=20, overrides=dict(TINY), n_envs=2,
                           subprocess=False, eval_every=0, checkpoint_every=0, seed=1, total_steps=3 * 128 * 2 * 3)
    cfg = mappo.MAPPOConfig(rollout_steps=128, update_epochs=1)
    train(mappo.Learner, exp, cfg, tmp_path / "run", progress=False)
    data = checkpoint.load(tmp_path / "run" / "checkpoints" / "last.pt")
    assert data["extra"]["schedule"]["draws"] == 3  # one at the start, one after each iterate but the last
    assert data["extra"]["schedule"]["pools"] == [["m0", "m1", "m2"]]
    saved, _ = split_config(data["config"], mappo.MAPPOConfig)
    assert saved.scenario == folder and saved.domain_episodes == 1
    longer = dataclasses.replace(exp, total_steps=exp.total_steps + 128 * 2 * 3)
    train(mappo.Learner, longer, cfg, tmp_path / "run", resume=True, progress=False)
    data = checkpoint.load(tmp_path / "run" / "checkpoints" / "last.pt")
    assert data["extra"]["schedule"]["draws"] == 4  # the resumed run draws anew at its start


def test_eval_expands_a_folder_into_its_files(tmp_path):
    folder = write_folder(tmp_path / "maps")
    assert scenario_list(f"normal,{folder}") == ["normal"] + [str(folder / f"m{k}.toml") for k in range(3)]
