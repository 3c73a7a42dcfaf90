"""Wind: the mean grows with height by the power law, gusts are one field that neighbours share."""

import numpy as np
import pytest

from twin.config import apply_overrides, load_scenario
from twin.terrain import build_map
from twin.wind import WindField


def field(**over):
    sc = apply_overrides(load_scenario("normal"), **{"wind.spatial_variation": 0.0, **over})
    return WindField(sc.wind, build_map(sc.map), sc.map.terrain_seed), sc


def test_mean_wind_follows_the_one_seventh_power_law():
    w, sc = field(**{"wind.mean_speed_mps": 5.0})
    xy = np.array([[1000.0, 500.0]] * 3)
    speed = np.linalg.norm(w.mean_at(xy, np.array([10.0, 80.0, 0.2])), axis=1)
    assert speed[0] == pytest.approx(5.0)  # the 10 m reference height
    assert speed[1] == pytest.approx(5.0 * 8.0 ** (1 / 7), rel=2e-3)  # 6.73 m/s at 80 m
    assert speed[2] == pytest.approx(5.0 * 0.1 ** (1 / 7), rel=2e-3)  # floored at 1 m


def gust_samples(w, xy, n_episodes=40, steps=30):
    """(samples, points, 2) gusts at ``xy`` over episodes and time."""
    out = []
    for s in range(n_episodes):
        rng = np.random.default_rng(s)
        w.reset(rng)
        for _ in range(steps):
            w.step(1.0, rng)
            out.append(w.gust_at(xy))
    return np.array(out)


def test_gusts_are_stationary_with_the_configured_std_and_correlate_over_the_length_scale():
    w, sc = field(**{"wind.gust_std_mps": 2.0, "wind.gust_length_m": 250.0})
    xy = np.array([[1000.0, 500.0], [1005.0, 500.0], [1250.0, 500.0], [3000.0, 500.0]])
    g = gust_samples(w, xy)[..., 0]
    assert g[:, 0].std() == pytest.approx(2.0, rel=0.1)
    corr = [np.corrcoef(g[:, 0], g[:, j])[0, 1] for j in (1, 2, 3)]
    assert corr[0] > 0.95  # 5 m apart: the same gust (the per-drone process gave -0.05)
    assert corr[1] == pytest.approx(np.exp(-1.0), abs=0.15)  # one length scale: Dryden's exp(-r / L)
    assert abs(corr[2]) < 0.2  # 2 km apart: independent


def test_gust_time_correlation_is_the_ou_decay():
    w, sc = field(**{"wind.gust_std_mps": 1.0, "wind.gust_time_constant_s": 8.0})
    xy = np.array([[1000.0, 500.0]])
    rng = np.random.default_rng(3)
    w.reset(rng)
    series = []
    for _ in range(4000):
        w.step(1.0, rng)
        series.append(w.gust_at(xy)[0, 0])
    s = np.array(series)
    lag8 = np.corrcoef(s[:-8], s[8:])[0, 1]
    assert lag8 == pytest.approx(np.exp(-1.0), abs=0.1)


def test_gust_draws_do_not_depend_on_the_number_of_drones():
    w, sc = field(**{"wind.gust_std_mps": 1.5})
    a = np.random.default_rng(5)
    w.reset(a)
    w.step(0.25, a)
    few = w.gust_at(np.array([[800.0, 400.0]]))
    b = np.random.default_rng(5)
    w.reset(b)
    w.step(0.25, b)
    many = w.gust_at(np.vstack([[[800.0, 400.0]], np.random.default_rng(9).uniform(0, 4000, (99, 2))]))
    assert np.array_equal(few[0], many[0])
