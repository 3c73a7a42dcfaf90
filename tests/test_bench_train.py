"""bench/train.py --run: time-to-baseline read off a run's training and evaluation episodes."""

import dataclasses
import importlib.util
from pathlib import Path

SPEC = importlib.util.spec_from_file_location("bench_train", Path(__file__).parents[1] / "bench/train.py")
bt = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(bt)


def fake_log(folder: Path, coverage: list[float], evals: list[float], ckpt: dict) -> "bt.RunLog":
    """A run's TensorBoard scalars, one training episode a minute from t = 1000 s, as ``read_run`` sees them."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter

    w = SummaryWriter(str(folder / "tb" / "mappo_normal_s0"))
    w.add_scalar("charts/agent_steps_per_s", 500.0, 0, walltime=1000.0)
    for i, c in enumerate(coverage):
        w.add_scalar("train/coverage_pct", c, 1000 * (i + 1), walltime=1000.0 + 60 * (i + 1))
        w.add_scalar("charts/agent_steps_per_s", 500.0, 1000 * (i + 1), walltime=1000.0 + 60 * (i + 1))
    for i, e in enumerate(evals):
        w.add_scalar("eval/coverage_pct", e, 2000 * (i + 1), walltime=1000.0 + 120 * (i + 1) + 5)
    w.close()
    ea = EventAccumulator(str(folder / "tb" / "mappo_normal_s0"), size_guidance={"scalars": 0})
    ea.Reload()
    return bt.RunLog(ea, 1000.0, 1000.0 + 60 * len(coverage), "mappo_normal_s0", ckpt)


def test_time_to_target_is_the_first_4_episode_mean_above_the_bar(tmp_path):
    ckpt = {"extra": {"schedule": {"stage_names": ["normal"]}}}
    log = fake_log(tmp_path, [80.0, 84.0, 88.0, 92.0, 96.0, 90.0], [70.0, 91.0], ckpt)
    hit, best, wall = bt.time_to_target(log, 88.0)
    assert hit == 5 * 60  # means 86, 90, 91.5: the second ends with the fifth episode
    assert best == 91.5 and wall == 6 * 60
    assert bt.time_to_target(log, 95.0)[0] is None
    assert bt.eval_curve(log) == [(125.0, 2000, 70.0), (245.0, 4000, 91.0)]
    assert bt.eval_curve(fake_log(tmp_path / "b", [1.0], [], ckpt)) == []


def test_the_bar_flies_with_the_runs_settings_and_its_evaluation_seed():
    from agents import mappo
    from agents.experiment import EVAL_SEED_OFFSET, TRAIN_SENSOR, flat_config

    exp = dataclasses.replace(mappo.EXPERIMENT, scenario="normal", n_drones=12, seed=3,
                              overrides={"reward.w_energy": 0.2})
    log = bt.RunLog(None, 0.0, 0.0, "x", {"algo": "mappo", "config": flat_config(exp, mappo.MAPPOConfig())})
    overrides, seed = bt.run_settings(log)
    assert overrides == {"sensor.kind": TRAIN_SENSOR, "reward.w_energy": 0.2, "n_drones": 12}
    assert seed == 3 + EVAL_SEED_OFFSET
