"""Checkpoints: round trip, safe loading, resume continuing a run, wrong-shape errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import twin
from agents import checkpoint, make_policy, mappo
from agents.experiment import ExperimentConfig, split_config
from agents.marl_policy import load_checkpoint
from agents.registry import PolicyError
from agents.scaffold import train as scaffold_train
from bordertwin.cli import main

TINY = {"map.length_m": 800.0, "map.depth_m": 600.0, "map.entry_points": [], "map.no_fly": [], "map.obstacles": [],
        "coverage.revisit_window_s": 60.0, "coverage.redundant_window_s": 30.0}


def tiny_cfg(**kw) -> tuple[ExperimentConfig, mappo.MAPPOConfig]:
    base = dict(scenario="normal", n_drones=3, episode_steps=40, overrides=dict(TINY), n_envs=1, subprocess=False,
                rollout_steps=20, minibatch_size=60, update_epochs=1, eval_every=0, checkpoint_every=60, seed=3)
    return split_config({**base, **kw}, mappo.MAPPOConfig)


def train(configs, out, resume: bool = False, progress: bool = False):
    return scaffold_train(mappo.Learner, *configs, out, resume=resume, progress=progress)


def tiny_env(**extra):
    sc = twin.apply_overrides(twin.load_scenario("normal"), n_drones=3, max_steps=40, **TINY, **extra)
    return twin.make_env(sc)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train(tiny_cfg(total_steps=120), out, progress=False)
    return out


def test_checkpoint_holds_everything_and_loads_weights_only(trained):
    raw = torch.load(trained / "checkpoints" / "last.pt", weights_only=True)
    assert raw["format"] == checkpoint.FORMAT and raw["algo"] == "mappo"
    assert set(raw["models"]) == {"actor", "critic"}
    assert raw["optim"]["opt"]["state"], "optimizer moments are saved"
    assert set(raw["extra"]["value_norm"]) == {"mean", "var", "count"} and raw["extra"]["value_norm"]["count"] > 1
    assert raw["extra"]["global_step"] == 120 and raw["extra"]["stage"] == "normal"
    assert isinstance(raw["rng"]["torch"], torch.Tensor)
    data = checkpoint.load(trained / "checkpoints" / "last.pt")
    assert data["config"]["seed"] == 3 and data["config"]["rollout_steps"] == 20


def test_policy_round_trip_gives_the_same_actions(trained):
    env = tiny_env()
    full = load_checkpoint(trained / "checkpoints" / "last.pt", env)
    small = make_policy(str(trained / "policy.pt"), env)
    obs, _ = env.reset(seed=0)
    a, b = full.act(obs, env), small.act(obs, env)
    assert set(a) == set(env.agents)
    for k in a:
        assert a[k].shape == (5,) and np.all(np.abs(a[k]) <= 1.0)
        np.testing.assert_array_equal(a[k], b[k])
    assert (trained / "policy.pt").stat().st_size < (trained / "checkpoints" / "last.pt").stat().st_size


def test_resume_continues_the_same_run(trained, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    before = checkpoint.load(run / "checkpoints" / "last.pt")
    train(tiny_cfg(total_steps=240), run, resume=True, progress=False)
    after = checkpoint.load(run / "checkpoints" / "last.pt")
    assert after["extra"]["global_step"] == 240
    assert after["extra"]["update"] == before["extra"]["update"] * 2
    step_before = before["optim"]["opt"]["state"][0]["step"]
    assert after["optim"]["opt"]["state"][0]["step"] == step_before * 2, "Adam continued, not restarted"
    assert after["extra"]["value_norm"]["count"] > before["extra"]["value_norm"]["count"]
    assert not torch.equal(after["models"]["actor"]["mean.0.weight"], before["models"]["actor"]["mean.0.weight"])
    assert len(list((run / "tb").iterdir())) == 1, "resume logs into the same TensorBoard run"


def test_training_is_deterministic_given_the_seed(tmp_path):
    a = train(tiny_cfg(total_steps=60, checkpoint_every=0), tmp_path / "a", progress=False)
    b = train(tiny_cfg(total_steps=60, checkpoint_every=0), tmp_path / "b", progress=False)
    wa, wb = checkpoint.load(a)["models"]["actor"], checkpoint.load(b)["models"]["actor"]
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def test_checkpoint_for_another_obs_shape_is_a_clear_error(trained, capsys):
    env = tiny_env(**{"observation.n_neighbors": 2})
    with pytest.raises(PolicyError, match="obs_dim=126.*obs_dim=106"):
        load_checkpoint(trained / "policy.pt", env)
    code = main(["simulate", "--policy", str(trained / "policy.pt"), "--no-record", "--steps", "5", "--drones", "3",
                 "--scenario", str(_write_scenario(trained.parent / "nb2.toml"))])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "obs_dim" in err[0]


def _write_scenario(path):
    path.write_text('name = "nb2"\n[observation]\nn_neighbors = 2\n')
    return path


def test_loading_refuses_pickled_objects_and_foreign_files(tmp_path):
    from fractions import Fraction

    bad = tmp_path / "evil.pt"
    torch.save({"format": checkpoint.FORMAT, "obj": Fraction(1, 3)}, bad)  # any non-allowlisted class
    with pytest.raises(checkpoint.CheckpointError, match="not a loadable"):
        checkpoint.load(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(PolicyError, match="not a bordertwin MARL checkpoint"):
        make_policy(str(other), tiny_env())
    with pytest.raises(PolicyError, match="no such checkpoint"):
        make_policy(str(tmp_path / "missing.pt"), tiny_env())


def test_warm_start_begins_from_the_given_actor_and_refuses_another_shape(trained, tmp_path):
    src = trained / "policy.pt"
    out = train(tiny_cfg(total_steps=0, init_actor=str(src), seed=11), tmp_path / "warm", progress=False)
    a, b = checkpoint.load(src)["models"]["actor"], checkpoint.load(out)["models"]["actor"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    fresh = checkpoint.load(train(tiny_cfg(total_steps=0, seed=11), tmp_path / "fresh", progress=False))
    assert not torch.equal(fresh["models"]["actor"]["mean.0.weight"], a["mean.0.weight"])
    with pytest.raises(checkpoint.CheckpointError, match="obs_dim"):
        train(tiny_cfg(total_steps=0, init_actor=str(src), overrides={**TINY, "observation.n_neighbors": 2}),
              tmp_path / "bad", progress=False)


def test_resume_refuses_settings_that_differ_and_applies_a_longer_run(trained, tmp_path, capsys):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    with pytest.raises(checkpoint.CheckpointError, match=r"lr: saved 0.0003, now 0.001.*n_envs: saved 1, now 2"):
        train(tiny_cfg(total_steps=240, lr=1e-3, n_envs=2), run, resume=True)
    assert checkpoint.load(run / "checkpoints" / "last.pt")["extra"]["global_step"] == 120, "nothing was written"
    train(tiny_cfg(total_steps=180, eval_every=60), run, resume=True)
    printed = capsys.readouterr().out
    assert "resume: total_steps 120 -> 180" in printed and "resume: eval_every 0 -> 60" in printed


def test_cli_resume_keeps_the_saved_settings_and_names_a_changed_one(trained, tmp_path, capsys):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    base = ["train", "--algo", "mappo", "--out", str(run), "--resume", "--no-progress", "--no-record"]
    assert main([*base, "--steps", "180"]) == 0
    data = checkpoint.load(run / "checkpoints" / "last.pt")
    assert data["extra"]["global_step"] == 180 and data["config"]["rollout_steps"] == 20
    capsys.readouterr()
    assert main([*base, "--steps", "240", "--set", "reward.w_crash=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "overrides" in err[0] and "start a new run" in err[0]
