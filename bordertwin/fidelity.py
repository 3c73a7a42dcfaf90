"""The fidelity table: the twin's aircraft, air and radio measured by flying them, beside
the published figure each should match.

Every row is measured through the twin itself (``twin.make_env`` and its world: drones
placed, commanded and timed), never read off the code's own formulas, and compared with a
cited number: the DJI Mavic 3 Enterprise spec sheet (as cited in ``twin.config``), the
DJI Dock 2 spec, Zeng et al. 2019 (the rotor power model's paper), WMO (2010) gust
factors, ITU-R P.526 (knife-edge diffraction) and the radio's design range. The
scenario's own airframe and radio are measured (default ``normal``), so a user who edits
the drone can see what it flies like. ``bordertwin fidelity`` prints the table;
``tests/test_fidelity.py`` pins every row.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

import twin
from twin.config import Scenario, apply_overrides, load_scenario

CALM = {"wind.mean_speed_mps": 0.0, "wind.gust_std_mps": 0.0, "intruders.rate_per_h": 0.0,
        "intruders.initial_count": 0, "map.obstacles": [], "map.no_fly": [], "map.jamming": [],
        "decoys.count": 0, "decoys.emitters": 0, "failures.scheduled": [], "failures.random_rate_per_h": 0.0,
        "map.terrain_relief_m": 0.0, "sensor.kind": "analytic"}
NO_FAILSAFE = {"failsafe.low_battery_action": "warn", "failsafe.critical_action": "warn"}
WMO_GUST_FACTOR_INLAND = 1.66  # WMO (2010) TD-1555, Harper et al.: 3-s gust / 10-min mean, in-land exposure
SPEC_HOVER_MIN = 42.0  # Mavic 3E spec sheet, max hover time (twin.config.DroneConfig)
SPEC_TOP_SPEED_MPS = 21.0  # Mavic 3E spec sheet, max horizontal speed (sport)
SPEC_WIND_RESISTANCE_MPS = 12.0  # Mavic 3E spec sheet, max wind speed resistance
ZENG_MIN_POWER_SPEED_MPS = 10.2  # Zeng et al. 2019, Fig. 3: minimum-power speed of its rotary-wing UAV
ZENG_MIN_POWER_RATIO = 0.748  # Zeng et al. 2019: minimum power / hover power
DOCK2_CHARGE_MIN = 32.0  # DJI Dock 2 spec: battery charging time 20 % -> 90 %, about 32 min
ITU_GRAZING_LOSS_DB = 6.0  # ITU-R P.526: single knife-edge loss J(0) at grazing incidence
FOOTPRINT_HFOV_DEG = 71.5  # Mavic 3E wide camera: 84 deg diagonal FOV on a 4:3 sensor -> 71.5 deg across


@dataclass(frozen=True)
class Row:
    quantity: str
    twin: float  # measured
    twin_text: str
    reference: float  # the spec or model figure
    reference_text: str
    source: str
    tolerance: float  # relative (or absolute, see ``absolute``)
    absolute: bool = False
    command: str = ""

    @property
    def error(self) -> float:
        return self.twin - self.reference if self.absolute else self.twin / self.reference - 1.0

    @property
    def ok(self) -> bool:
        return math.isfinite(self.twin) and abs(self.error) <= self.tolerance + 1e-12


def _env(sc: Scenario, n: int = 1, **over):
    return twin.make_env(sc, n_drones=n, **{**CALM, **over})


def _fly(env, action, steps: int, until: Callable | None = None) -> int:
    a = {ag: np.asarray(action, dtype=np.float32) for ag in env.possible_agents}
    for k in range(steps):
        if not env.agents:
            return k
        env.step({ag: a[ag] for ag in env.agents})
        if until is not None and until(env):
            return k + 1
    return steps


def _middle(env) -> tuple[float, float]:
    m = env.world.map
    x0, y0, x1, y1 = m.bounds
    return (0.5 * (x0 + x1), float(m.border_y(0.5 * (x0 + x1)) + 0.5 * m.depth_m))


def hover_endurance_min(sc: Scenario) -> float:
    """Hover from a full battery until it is flat (failsafes set to warn), camera and radio off."""
    env = _env(sc, max_steps=100_000, control_dt_s=5.0, physics_substeps=5, **NO_FAILSAFE,
               **{"battery.initial_fraction": 1.0})
    env.reset(seed=0)
    env.world.place(0, _middle(env), 80.0)
    steps = _fly(env, [0, 0, 0, -1, -1], 100_000, until=lambda e: not e.agents)
    return steps * env.world.dt_s / 60.0


def level_power_w(sc: Scenario, speed_mps: float, seconds: int = 20) -> float:
    """Mean battery power in level flight at ``speed_mps`` (after 20 s to settle)."""
    env = _env(sc, max_steps=1000, **{"map.length_m": 20_000.0})
    env.reset(seed=0)
    env.world.place(0, (200.0, _middle(env)[1]), 80.0)
    a = [speed_mps / sc.drone.max_speed_mps, 0, 0, -1, -1]
    _fly(env, a, 20)
    b0 = env.world.battery_wh[0]
    _fly(env, a, seconds)
    return (b0 - env.world.battery_wh[0]) * 3600.0 / (seconds * env.world.dt_s)


def min_power_speed(sc: Scenario) -> tuple[float, float]:
    """(speed, power / hover power) of the cheapest level flight: flights at 1 m/s steps from 3 to 15 m/s,
    a parabola through the three cheapest."""
    speeds = np.arange(3.0, 16.0, 1.0)
    p = np.array([level_power_w(sc, float(v)) for v in speeds])
    hover = level_power_w(sc, 0.0)
    k = int(np.clip(np.argmin(p), 1, len(p) - 2))
    y0, y1, y2 = p[k - 1 : k + 2]
    shift = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    return float(speeds[k] + shift), float((y1 - 0.25 * (y0 - y2) * shift) / hover)


def top_speed_mps(sc: Scenario) -> float:
    """Ground speed after 60 s at full command in still air."""
    env = _env(sc, max_steps=200, **{"map.length_m": 20_000.0})
    env.reset(seed=0)
    env.world.place(0, (200.0, _middle(env)[1]), 80.0)
    _fly(env, [1, 0, 0, -1, -1], 60)
    return float(np.linalg.norm(env.world.vel[0]))


def holds_position(sc: Scenario, wind_mps: float) -> bool:
    """Whether a hovering drone (zero command) keeps within 0.1 m/s drift of its spot in a
    steady wind (no gusts, no shear, uniform)."""
    env = _env(sc, max_steps=200, **{"wind.mean_speed_mps": wind_mps, "wind.direction_deg": 270.0,
                                     "wind.spatial_variation": 0.0, "wind.shear_exponent": 0.0})
    env.reset(seed=0)
    env.world.place(0, _middle(env), 80.0)
    _fly(env, [0, 0, 0, -1, -1], 20)
    p0 = env.world.pos[0].copy()
    _fly(env, [0, 0, 0, -1, -1], 30)
    return bool(np.linalg.norm(env.world.pos[0] - p0) / 30.0 < 0.1)


def max_held_wind_mps(sc: Scenario) -> float:
    """The strongest steady wind a hovering drone holds its position in (bisection to 0.05 m/s)."""
    lo, hi = 0.0, 40.0
    while hi - lo > 0.05:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if holds_position(sc, mid) else (lo, mid)
    return lo


def speed_time_constant_s(sc: Scenario) -> float:
    """Time to 63 % of a small (0 -> 1 m/s) step in commanded speed, below the tilt limit."""
    env = _env(sc, max_steps=200, control_dt_s=0.05, physics_substeps=1, **{"map.length_m": 20_000.0})
    env.reset(seed=0)
    env.world.place(0, (200.0, _middle(env)[1]), 80.0)
    target = 1.0
    k = _fly(env, [target / sc.drone.max_speed_mps, 0, 0, -1, -1], 200,
             until=lambda e: e.world.vel[0, 0] >= (1 - math.exp(-1)) * target)
    return k * env.world.dt_s


def climb_energy_wh(sc: Scenario, climb_m: float = 100.0) -> float:
    """Battery energy of a climb beyond hovering for the same time."""
    env = _env(sc, max_steps=400)
    env.reset(seed=0)
    env.world.place(0, _middle(env), 30.0)
    rate = sc.drone.max_climb_mps
    steps = int(round(climb_m / rate / env.world.dt_s))
    b0 = env.world.battery_wh[0]
    _fly(env, [0, 0, 1, -1, -1], steps)
    climbed = env.world.agl[0] - 30.0
    used = b0 - env.world.battery_wh[0]
    hover = env.world.power.hover_power_w * steps * env.world.dt_s / 3600.0
    return (used - hover) * climb_m / climbed


def climb_reference_wh(sc: Scenario, climb_m: float = 100.0) -> float:
    """Potential energy m g h through the powertrain efficiency (Zeng 2019's climb term)."""
    return sc.drone.mass_kg * 9.80665 * climb_m / sc.drone.powertrain_efficiency / 3600.0


def recharge_min(sc: Scenario) -> float:
    """Minutes on a pad from 20 % to 90 %."""
    env = _env(sc, max_steps=100_000, control_dt_s=5.0, physics_substeps=5, **NO_FAILSAFE)
    env.reset(seed=0)
    w = env.world
    env.world.place(0, tuple(w.map.base_xy[0]), 0.0)
    cap = sc.battery.capacity_wh
    w.battery_wh[0] = 0.2 * cap
    steps = _fly(env, [0, 0, -1, -1, -1], 100_000, until=lambda e: e.world.battery_wh[0] >= 0.9 * cap)
    return steps * w.dt_s / 60.0


def _pairs_success(env, agl_m: float, dist_m: float, rng: np.random.Generator, n: int = 300) -> float:
    """Mean drone-to-drone success probability (no shadowing) over random pairs in the corridor."""
    m = env.world.map
    x = rng.uniform(0.0, m.length_m, n)  # the far end may leave the map: its ground is the edge's
    y = m.border_y(x) + rng.uniform(0.0, m.depth_m, n)
    ang = rng.uniform(0.0, 2 * np.pi, n)
    a_xy = np.stack([x, y], 1)
    b_xy = a_xy + dist_m * np.stack([np.cos(ang), np.sin(ang)], 1)
    a = np.column_stack([a_xy, m.elevation_at(a_xy) + agl_m])
    b = np.column_stack([b_xy, m.elevation_at(b_xy) + agl_m])
    return float(env.world.comms.success_prob(a, b).mean())


def median_link_range_m(sc: Scenario, agl_m: float) -> float:
    """Distance at which half the links between drones at ``agl_m`` get through, over the scenario's own
    terrain (same random pairs at every distance; bisection to 5 m)."""
    env = twin.make_env(sc, n_drones=2)
    env.reset(seed=0)
    lo, hi = 10.0, 4.0 * sc.comms.radio_range_m
    while hi - lo > 5.0:
        mid = 0.5 * (lo + hi)
        ok = _pairs_success(env, agl_m, mid, np.random.default_rng(0)) >= 0.5
        lo, hi = (mid, hi) if ok else (lo, mid)
    return lo


def grazing_ridge_loss_db(sc: Scenario) -> tuple[float, float, float]:
    """(obstruction loss at a ridge whose top just touches the line between two drones 600 m apart at
    40 m AGL, link success clear, link success with the ridge 20 m higher)."""
    out = []
    for ridge_m in (None, 40.0, 60.0):
        obstacles = [] if ridge_m is None else [{"kind": "ridge", "points": [[2500.0, 0.0], [2500.0, 1100.0]],
                                                 "radius_m": 2.0, "height_m": ridge_m}]
        env = twin.make_env(sc, n_drones=2, **{**CALM, "map.obstacles": obstacles})
        env.reset(seed=0)
        y = _middle(env)[1]
        a = np.array([[2200.0, y, 40.0]])
        b = np.array([[2800.0, y, 40.0]])
        comms = env.world.comms
        out.append((float(comms.obstruction_loss_db(a, b)[0]), float(comms.success_prob(a, b)[0])))
    return out[1][0], out[0][1], out[2][1]


def footprint_m(sc: Scenario, agl_m: float = 80.0) -> float:
    """Side of the camera's ground footprint at ``agl_m`` (the one copy: twin.footprint)."""
    from twin.footprint import half_width_m

    return float(2 * half_width_m(agl_m, sc.sensor.fov_deg))


def _flight_rows(sc: Scenario) -> list[Row]:
    hover, (v_min, ratio), top = hover_endurance_min(sc), min_power_speed(sc), top_speed_mps(sc)
    held, tau, recharge = max_held_wind_mps(sc), speed_time_constant_s(sc), recharge_min(sc)
    climb, climb_ref = climb_energy_wh(sc), climb_reference_wh(sc)
    return [
        Row("hover endurance (min)", hover, f"{hover:.1f}", SPEC_HOVER_MIN, f"{SPEC_HOVER_MIN:g}",
            "Mavic 3E spec sheet", 0.10),
        Row("minimum-power speed (m/s)", v_min, f"{v_min:.2f}", ZENG_MIN_POWER_SPEED_MPS,
            f"{ZENG_MIN_POWER_SPEED_MPS:g}", "Zeng et al. 2019 (its 2 kg UAV)", 0.20),
        Row("minimum power / hover power", ratio, f"{ratio:.3f}", ZENG_MIN_POWER_RATIO, f"{ZENG_MIN_POWER_RATIO:g}",
            "Zeng et al. 2019", 0.05),
        Row("top speed, still air (m/s)", top, f"{top:.2f}", SPEC_TOP_SPEED_MPS, f"{SPEC_TOP_SPEED_MPS:g}",
            "Mavic 3E spec sheet (sport)", 0.05),
        Row("wind resistance (m/s): steady wind held / WMO gust factor", held / WMO_GUST_FACTOR_INLAND,
            f"{held / WMO_GUST_FACTOR_INLAND:.2f} (holds {held:.2f} steady)", SPEC_WIND_RESISTANCE_MPS,
            f"{SPEC_WIND_RESISTANCE_MPS:g}", "Mavic 3E spec sheet; WMO 2010 gust factor 1.66", 0.20),
        Row("speed-loop time constant (s)", tau, f"{tau:.2f}", sc.drone.velocity_time_constant_s,
            f"{sc.drone.velocity_time_constant_s:g} (first-order loop)", "model (assumed; no published figure)", 0.10),
        Row("climb 100 m, energy above hover (Wh)", climb, f"{climb:.3f}", climb_ref, f"{climb_ref:.3f} (m g h / eta)",
            "Zeng et al. 2019 climb term", 0.05),
        Row("dock recharge 20 -> 90 % (min)", recharge, f"{recharge:.1f}", DOCK2_CHARGE_MIN, f"{DOCK2_CHARGE_MIN:g}",
            "DJI Dock 2 spec", 0.10),
    ]


def _radio_camera_rows(sc: Scenario) -> list[Row]:
    graze, clear, blocked = grazing_ridge_loss_db(sc)
    ranges = [median_link_range_m(sc, h) for h in (30.0, 80.0, 150.0)]
    flat = median_link_range_m(apply_overrides(sc, **{"map.terrain_relief_m": 0.0, "map.obstacles": []}), 80.0)
    fp = footprint_m(sc)
    fp_ref = 2 * 80.0 * math.tan(math.radians(FOOTPRINT_HFOV_DEG / 2))
    design = sc.comms.radio_range_m
    return [
        Row("median link range, flat ground, 80 m AGL (m)", flat, f"{flat:.0f}", design, f"{design:g}",
            "design range (comms.radio_range_m)", 0.05),
        Row(f"median link range over {sc.name}'s terrain at 30 / 80 / 150 m AGL (m)", ranges[2],
            " / ".join(f"{r:.0f}" for r in ranges), design, f"{design:g} in clear line of sight",
            "design range; terrain blocks low links", 0.10),
        Row("link past a ridge at grazing (dB)", graze, f"{graze:.2f} (success {clear:.2f} clear, "
            f"{blocked:.2f} with the ridge 20 m above the line)", ITU_GRAZING_LOSS_DB, "6.0", "ITU-R P.526 J(0)",
            0.5, absolute=True),
        Row("camera footprint at 80 m AGL (m)", fp, f"{fp:.1f} (GSD {fp / sc.sensor.resolution_px:.2f} m/px at "
            f"{sc.sensor.resolution_px} px)", fp_ref, f"{fp_ref:.1f} (native GSD 2.2 cm/px)",
            "Mavic 3E wide camera, 84 deg DFOV 4:3", 0.05),
    ]


def measure(scenario: str | Scenario = "normal") -> list[Row]:
    """Every row of the fidelity table, measured on ``scenario``'s airframe, battery and radio."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    sc = apply_overrides(sc, **{"swarm.n_drones": 1})
    cmd = f"bordertwin fidelity --scenario {sc.name}"
    return [dataclasses.replace(r, command=cmd) for r in _flight_rows(sc) + _radio_camera_rows(sc)]


def format_table(rows: list[Row]) -> str:
    """The table as Markdown: quantity | twin | spec or model | source | within tolerance?"""
    out = ["| quantity | twin (measured) | spec or model | source | within tolerance? |",
           "| --- | --- | --- | --- | --- |"]
    for r in rows:
        tol = f"±{r.tolerance:g}" if r.absolute else f"±{100 * r.tolerance:g} %"
        err = f"{r.error:+.2f}" if r.absolute else f"{100 * r.error:+.1f} %"
        out.append(f"| {r.quantity} | {r.twin_text} | {r.reference_text} | {r.source} | "
                   f"{'yes' if r.ok else '**no**'} ({err}, {tol}) |")
    return "\n".join(out)
