"""bench/learning_curves.py: several training runs' TensorBoard curves in one table and one plot."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

SPEC = importlib.util.spec_from_file_location("learning_curves", Path(__file__).parents[1] / "bench/learning_curves.py")
lc = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(lc)


def fake_run(folder: Path, coverage: list[float], evals: list[float]) -> Path:
    from torch.utils.tensorboard import SummaryWriter

    w = SummaryWriter(str(folder / "tb" / "mappo_x_s0"))
    for i, c in enumerate(coverage):
        step = 1000 * (i + 1)
        w.add_scalar("train/coverage_pct", c, step)
        w.add_scalar("train/episode_reward_per_drone", c / 10, step)
        w.add_scalar("charts/agent_steps_per_s", 500.0, step)
    for i, e in enumerate(evals):
        w.add_scalar("eval/coverage_pct", e, 5000 * (i + 1))
    w.close()
    return folder


def test_rolling_mean_over_the_last_window():
    np.testing.assert_allclose(lc.rolling([1.0, 2.0, 3.0, 4.0], 2), [1.0, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(lc.rolling([4.0, 0.0], 5), [4.0, 2.0])


def test_table_and_plot_of_two_runs(tmp_path, capsys, monkeypatch):
    a = fake_run(tmp_path / "a", [10.0, 20.0, 30.0, 40.0], [33.0])
    b = fake_run(tmp_path / "b", [5.0, 5.0, 5.0, 9.0], [])
    png = tmp_path / "out" / "curves.png"
    monkeypatch.setattr(sys, "argv", ["lc", str(a), str(b), "--labels", "A,B", "--window", "2", "--plot", str(png)])
    lc.main()
    out = capsys.readouterr().out
    assert "| A | 4,000 |" in out and "| 500 | 35.0 | 35.0 | 33.0 |" in out  # (30 + 40) / 2, best, last eval
    assert "| B | 4,000 |" in out and "| 7.0 | 7.0 | n/a |" in out
    assert png.stat().st_size > 1000


def test_bad_input_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["lc", str(tmp_path)])
    with pytest.raises(SystemExit, match="no TensorBoard run under tb/"):
        lc.main()
    run = fake_run(tmp_path / "a", [1.0], [])
    monkeypatch.setattr(sys, "argv", ["lc", str(run), "--labels", "A,B"])
    with pytest.raises(SystemExit, match="2 labels for 1 runs"):
        lc.main()
