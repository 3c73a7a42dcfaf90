"""The energy term of the reward (``reward.energy_form``) against the rotor power model."""

import numpy as np
import pytest

import twin
from tests.conftest import place
from twin.config import ScenarioError
from twin.energy import RotorPowerModel

CALM = {"wind.mean_speed_mps": 0.0, "wind.gust_std_mps": 0.0, "intruders.rate_per_h": 0.0,
        "intruders.initial_count": 0, "map.obstacles": [], "map.no_fly": [], "map.border_shape": "straight",
        "failures.random_rate_per_h": 0.0}
W_ENERGY = 0.2
STEPS = 30


def min_power_speed_mps(model: RotorPowerModel, top_mps: float) -> float:
    v = np.linspace(0.0, top_mps, 20001)
    return float(v[np.argmin(model.battery_power_w(v))])


def energy_terms(form: str) -> tuple[np.ndarray, twin.BorderEnv]:
    """(STEPS, 4) energy terms of four drones, camera and radio off: 0 hovers, 1 flies east at the
    minimum-power speed, 2 at full command, 3 lands on a base pad and stays docked."""
    env = twin.make_env("normal", n_drones=4, max_steps=100, **CALM,
                        **{"reward.w_energy": W_ENERGY, "reward.energy_form": form})
    env.reset(seed=0)
    d = env.scenario.drone
    for i, x in enumerate((1500.0, 600.0, 2000.0)):
        place(env, i, (x, 500.0), 80.0)
    place(env, 3, env.map.base_xy[0], 20.0)
    v_min = min_power_speed_mps(env.world.power, d.max_speed_mps)
    act = {"drone_0": [0.0, 0, 0, 0, 0], "drone_1": [v_min / d.max_speed_mps, 0, 0, 0, 0],
           "drone_2": [1.0, 0, 0, 0, 0], "drone_3": [0.0, 0, -1.0, 0, 0]}
    out = []
    for _ in range(STEPS):
        _, _, _, _, infos = env.step({a: np.array(v, np.float32) for a, v in act.items()})
        out.append([infos[a]["reward_terms"]["energy"] for a in env.possible_agents])
    assert env.agents == env.possible_agents and env.world.docked.tolist() == [False, False, False, True]
    return np.array(out), env


@pytest.fixture(scope="module")
def terms():
    return {form: energy_terms(form) for form in ("physical", "hover_relative", "above_hover")}


def test_physical_energy_term_prices_speed_by_the_rotor_model(terms):
    e, env = terms["physical"]
    m, d = env.world.power, env.scenario.drone
    last = e[-5:].mean(axis=0)  # speeds settled (speed-loop time constant 0.8 s)
    hover, slow, fast, docked = last
    assert slow > hover > fast  # the minimum-power speed pays least, full speed most
    assert hover == pytest.approx(-W_ENERGY, rel=1e-3)
    v_min = min_power_speed_mps(m, d.max_speed_mps)
    assert slow == pytest.approx(-W_ENERGY * float(m.battery_power_w(v_min)) / m.hover_power_w, rel=0.01)
    assert np.hypot(*env.world.vel[2]) == pytest.approx(d.max_speed_mps, rel=0.05)
    speed = np.hypot(*env.world.vel[2])
    assert fast == pytest.approx(-W_ENERGY * float(m.battery_power_w(speed)) / m.hover_power_w, rel=0.01)
    assert docked == 0.0 and (e[-20:, 3] == 0.0).all()


def test_hover_relative_is_physical_plus_w_energy_in_flight(terms):
    phys, rel = terms["physical"][0], terms["hover_relative"][0]
    airborne = phys != 0.0
    np.testing.assert_allclose(rel[airborne], phys[airborne] + W_ENERGY, rtol=0, atol=1e-12)
    assert (rel[-20:, 3] == 0.0).all()
    hover, slow, fast, _ = rel[-5:].mean(axis=0)
    assert slow > 0.0 and hover == pytest.approx(0.0, abs=1e-3) and fast < -W_ENERGY / 2


def test_above_hover_keeps_the_old_values(terms):
    phys, old = terms["physical"][0], terms["above_hover"][0]
    np.testing.assert_allclose(old, -W_ENERGY * np.maximum(0.0, phys / -W_ENERGY - 1.0), rtol=0, atol=1e-12)
    hover, slow, fast, docked = old[-5:].mean(axis=0)
    assert slow == 0.0 and docked == 0.0 and hover == pytest.approx(0.0, abs=1e-3)
    assert fast == pytest.approx(phys[-5:, 2].mean() + W_ENERGY, rel=1e-9)


def test_energy_form_is_a_validated_key():
    assert twin.load_scenario("normal").reward.energy_form == "hover_relative"
    with pytest.raises(ScenarioError, match="energy_form"):
        twin.load_scenario("normal", **{"reward.energy_form": "quadratic"})
