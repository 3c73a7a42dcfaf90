"""Random scenarios (``bordertwin scenario generate``): the distribution they are drawn from.

Scenario ``gen-<seed>-<index>`` is drawn from ``numpy.random.default_rng([seed, index])`` alone, key by key in
the order below, so one (seed, index) always gives the same file, however many others are drawn with it. Only
the keys listed are set; every other key keeps its default (twin/config.py, ``bordertwin scenario keys``): the
episode (1200 steps of 1 s), drone, battery, failsafes, comms, sensor (the camera), tracking and observation are
those of the built-in scenarios, so generated scenarios of one swarm size can share a ``twin.vector.BatchEnv``.
Every draw is a valid scenario (``scenario check`` passes), and the ranges bracket the built-in scenarios
(normal, storm, adversarial, agent_loss, intrusion_heavy). ``GENERATOR_VERSION`` changes whenever the
distribution does: a new version draws different scenarios from the same seeds.

Notation: U(a, b) uniform on [a, b]; U{a..b} a uniform integer, both ends included; LogU(a, b) log-uniform;
"p" a probability. Positions and lengths are rounded to 1 m (map size to 10 m, obstacle radii to 0.1 m).
Positions follow ``twin.terrain``: x east along the border from its west end, y north into the protected
side; "d behind the border" means y = b(x) + d, where b is the border line the map builder draws from
``map.terrain_seed`` (the generator draws that seed first and computes the same line, so everything placed
"in the corridor" is in it exactly).

Map
    map.terrain_seed ~ U{0..2^31 - 1}
    map.length_m ~ U(3000, 8000) m, to 10 m
    map.depth_m ~ U(600, 1500) m, to 10 m
    map.border_shape: straight p 0.25, curved p 0.45, river p 0.30
    map.border_amplitude_m: straight 0; curved ~ U(50, 250) m; river ~ U(40, 150) m; at most 0.2 depth_m
    map.terrain_relief_m ~ U(0, 200) m
    map.forest_fraction ~ U(0, 0.6)
    map.settlement_count ~ U{0..4};  map.road_count ~ U{0..4}
    map.entry_points: U{1..4} hot-spots, x_m ~ U(0.05, 0.95) length_m, weight ~ U(0.5, 4)
    map.n_random_entry_points ~ U{0..8} (more hot-spots, drawn by the map builder)
    map.bases: U{1..3} bases; of n, base k at x = (k + 0.5 + U(-0.15, 0.15)) length_m / n,
        U(0.65, 0.85) depth_m behind the border; radius_m ~ U(30, 60) m
    map.no_fly: U{0..3} zones, each a rectangle (p 0.5) or else a convex quadrilateral (four points on the
        ellipse inscribed in that rectangle, at angles 45 + 90 k +- U(0, 22.5) deg, turned by U(-30, 30) deg);
        U(150, 500) m along the border by U(100, 0.35 depth_m) m, centred at x ~ U(0, 1) length_m,
        U(0.15, 0.85) depth_m behind the border
    map.obstacles: U{0..3} masts (one point at x ~ U(0, 1) length_m, U(0.05, 0.95) depth_m behind the border;
        radius_m ~ U(3, 8) m, height_m ~ U(40, 120) m), then U{0..2} ridges (a polyline of U{2..3} points
        U(150, 300) m apart, from x ~ U(0, 1) length_m, U(0.1, 0.9) depth_m behind the border, heading
        U(0, 360) deg and turning U(-40, 40) deg at the middle point; radius_m ~ U(8, 20) m,
        height_m ~ U(20, 60) m)
    map.jamming: none p 0.5, one p 0.3, two p 0.2; centred over an explicit hot-spot's x (p 0.5) or at
        x ~ U(0.05, 0.95) length_m, U(0.2, 0.6) depth_m behind the border; radius_m ~ U(250, 500) m;
        strength ~ U(0.5, 0.9); eirp_dbm = 4 + 20.1 log10(radius_m / 300 m) + U(-1, 1) (a 300-m link keeps
        about half its packets at the zone's edge, as in ``adversarial``)

    A no-fly zone or obstacle is kept only where all of it (its edges, sampled every <= 25 m) lies in the
    corridor with a 20 m margin and at least ``BASE_CLEARANCE_M`` (200 m, more than the 150-m
    swarm.launch_spread_m) beyond every base's radius, and a no-fly zone only where its box misses the
    other zones' boxes; else it is redrawn, up to 30 times, then left out.

Weather and wind
    regime: clear p 0.6, haze p 0.15, fog p 0.1, rain p 0.15
    weather.visibility_m: clear ~ U(8000, 20000) m; haze ~ U(2000, 8000) m; fog ~ U(300, 1500) m;
        rain ~ U(500, 6000) m
    weather.rain_mm_per_h: rain ~ U(1, 15) mm/h, else 0
    wind.mean_speed_mps: strong with p 0.15 (rain: p 0.5, fog: never) ~ U(6, 12) m/s, else ~ U(0, 6) m/s
        (fog: U(0, 4) m/s)
    wind.direction_deg ~ U{0..359} deg (where it blows from)
    wind.gust_std_mps = mean_speed_mps x U(0.2, 0.4)
    wind.gust_time_constant_s ~ U(5, 10) s
    wind.spatial_variation ~ U(0.2, 0.4)

Intruders, decoys, failures, swarm
    intruders.rate_per_h ~ LogU(5, 100) /h
    intruders.vehicle_fraction ~ U(0, 0.4);  intruders.evasive_fraction ~ U(0, 0.6)
    intruders.initial_count ~ U{0..6};  intruders.waypoints ~ U{1..3}
    decoys.count: 0 p 0.6, else U{5..30}
    decoys.emitters: 0 p 0.7, else U{1..4}, with decoys.emitter_rate_per_h ~ U(10, 40) /h and
        decoys.emitter_range_m ~ U(300, 500) m
    failures.scheduled: none p 0.6, one p 0.3, two p 0.1; time_s ~ U(0.25, 0.75) of the episode, to 10 s,
        in order; fraction ~ U(0.1, 0.3)
    failures.random_rate_per_h: 0 p 0.7, else ~ U(0.005, 0.03) /h per drone
    swarm.n_drones ~ U{10..50} (drawn even where ``n_drones`` is given, which then replaces it)

Size: at most an 8 km x 2.1 km map box, whose camera ground raster (1 m/px), grids and 50 drones' frames take
at most about 0.75 GiB by ``twin.config.estimate_memory_bytes`` (its default limit: 2 GiB).
"""

from __future__ import annotations

import errno
import json
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin.config import EpisodeConfig, MapConfig, Scenario, _finish
from twin.terrain import border_polyline, points_in_polygon

__all__ = ["GENERATOR_VERSION", "draw_scenario_data", "generate_scenario", "scenario_toml", "write_scenarios",
           "scenario_file_name"]

GENERATOR_VERSION = 1
BASE_CLEARANCE_M = 200.0  # beyond a base's radius: its launch disc (swarm.launch_spread_m = 150 m) and some air
EDGE_MARGIN_M = 20.0  # zones and obstacles stay this far inside the corridor
TRIES = 30
EPISODE_S = EpisodeConfig().max_steps * EpisodeConfig().control_dt_s
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


@dataclass(frozen=True)
class _Corridor:
    """The corridor the map builder will draw: b(x) <= y <= b(x) + depth_m for 0 <= x <= length_m."""

    length_m: float
    depth_m: float
    border_xy: np.ndarray

    def y(self, x_m: float, behind_m: float = 0.0) -> float:
        """The point ``behind_m`` behind the border at ``x_m``."""
        return float(np.interp(x_m, self.border_xy[:, 0], self.border_xy[:, 1])) + behind_m

    def holds(self, pts: np.ndarray, margin_m: float = EDGE_MARGIN_M) -> bool:
        b = np.interp(pts[:, 0], self.border_xy[:, 0], self.border_xy[:, 1])
        return bool(np.all((pts[:, 0] >= margin_m) & (pts[:, 0] <= self.length_m - margin_m)
                           & (pts[:, 1] >= b + margin_m) & (pts[:, 1] <= b + self.depth_m - margin_m)))


def _m(x: float) -> float:
    """A length to the metre, as a float."""
    return float(round(x))


def _u(rng: np.random.Generator, lo: float, hi: float, digits: int = 3) -> float:
    return float(round(rng.uniform(lo, hi), digits))


def _densify(pts: np.ndarray, closed: bool, step_m: float = 25.0) -> np.ndarray:
    """The polyline (or polygon, ``closed``) through ``pts``, sampled at most ``step_m`` apart."""
    ring = np.vstack([pts, pts[:1]]) if closed else pts
    out = [ring[:1]]
    for a, b in zip(ring[:-1], ring[1:], strict=True):
        n = max(1, math.ceil(float(np.hypot(*(b - a))) / step_m))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.vstack(out)


def _clear_of_bases(pts: np.ndarray, closed: bool, bases: list[dict]) -> bool:
    """Whether the shape through ``pts`` stays BASE_CLEARANCE_M beyond every base's radius (and, closed, holds none)."""
    dense = _densify(pts, closed)
    for b in bases:
        c = np.asarray(b["position"])
        if np.hypot(*(dense - c).T).min() < b["radius_m"] + BASE_CLEARANCE_M:
            return False
        if closed and points_in_polygon(np.array([c[0]]), np.array([c[1]]), pts)[0]:
            return False
    return True


def _draw_geometry(rng: np.random.Generator) -> tuple[dict, _Corridor]:
    """The [map] keys that fix the ground, and the corridor they make."""
    seed = int(rng.integers(0, 2**31))
    length, depth = float(round(rng.uniform(3000, 8000), -1)), float(round(rng.uniform(600, 1500), -1))
    shape = str(rng.choice(["straight", "curved", "river"], p=[0.25, 0.45, 0.30]))
    amp = {"straight": 0.0, "curved": rng.uniform(50, 250), "river": rng.uniform(40, 150)}[shape]
    amp = _m(min(amp, 0.2 * depth))
    m = {
        "terrain_seed": seed, "length_m": length, "depth_m": depth, "border_shape": shape,
        "border_amplitude_m": amp, "terrain_relief_m": _m(rng.uniform(0, 200)),
        "forest_fraction": _u(rng, 0.0, 0.6), "settlement_count": int(rng.integers(0, 5)),
        "road_count": int(rng.integers(0, 5)),
    }
    cfg = MapConfig(length_m=length, depth_m=depth, border_shape=shape, border_amplitude_m=amp, terrain_seed=seed)
    border = border_polyline(cfg, np.random.default_rng(seed))  # twin.terrain.build_map's first draw
    return m, _Corridor(length, depth, border)


def _draw_entry_and_bases(rng: np.random.Generator, c: _Corridor) -> tuple[list[dict], int, list[dict]]:
    entries = [{"x_m": _m(rng.uniform(0.05, 0.95) * c.length_m), "weight": _u(rng, 0.5, 4.0, 2)}
               for _ in range(int(rng.integers(1, 5)))]
    n_random = int(rng.integers(0, 9))
    n = int(rng.integers(1, 4))
    bases = []
    for k in range(n):
        x = (k + 0.5 + rng.uniform(-0.15, 0.15)) * c.length_m / n
        y = c.y(x, rng.uniform(0.65, 0.85) * c.depth_m)
        bases.append({"position": [_m(x), _m(y)], "radius_m": _m(rng.uniform(30, 60))})
    return entries, n_random, bases


def _no_fly_polygon(rng: np.random.Generator, c: _Corridor) -> np.ndarray:
    w, h = rng.uniform(150, 500), rng.uniform(100, 0.35 * c.depth_m)
    cx = rng.uniform(0, 1) * c.length_m
    cy = c.y(cx, rng.uniform(0.15, 0.85) * c.depth_m)
    if rng.uniform() < 0.5:
        local = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2
    else:
        ang = np.deg2rad(45 + 90 * np.arange(4) + rng.uniform(-22.5, 22.5, 4))
        turn = np.deg2rad(rng.uniform(-30, 30))
        e = np.stack([w / 2 * np.cos(ang), h / 2 * np.sin(ang)], 1)
        rot = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
        local = e @ rot.T
    return np.round(local + [cx, cy])


def _draw_no_fly(rng: np.random.Generator, c: _Corridor, bases: list[dict]) -> list[dict]:
    zones, boxes = [], []
    for _ in range(int(rng.integers(0, 4))):
        for _ in range(TRIES):
            p = _no_fly_polygon(rng, c)
            box = (*p.min(0), *p.max(0))
            apart = all(box[2] < o[0] or o[2] < box[0] or box[3] < o[1] or o[3] < box[1] for o in boxes)
            if apart and c.holds(_densify(p, True)) and _clear_of_bases(p, True, bases):
                zones.append({"polygon": [[float(x), float(y)] for x, y in p]})
                boxes.append(box)
                break
    return zones


def _mast(rng: np.random.Generator, c: _Corridor) -> dict:
    x = rng.uniform(0, 1) * c.length_m
    pt = [_m(x), _m(c.y(x, rng.uniform(0.05, 0.95) * c.depth_m))]
    return {"kind": "mast", "points": [pt], "radius_m": _u(rng, 3, 8, 1), "height_m": _m(rng.uniform(40, 120))}


def _ridge(rng: np.random.Generator, c: _Corridor) -> dict:
    x = rng.uniform(0, 1) * c.length_m
    pts = [np.array([x, c.y(x, rng.uniform(0.1, 0.9) * c.depth_m)])]
    heading = rng.uniform(0, 2 * np.pi)
    for k in range(int(rng.integers(1, 3))):
        heading += np.deg2rad(rng.uniform(-40, 40)) if k else 0.0
        pts.append(pts[-1] + rng.uniform(150, 300) * np.array([np.cos(heading), np.sin(heading)]))
    return {"kind": "ridge", "points": [[_m(px), _m(py)] for px, py in pts], "radius_m": _u(rng, 8, 20, 1),
            "height_m": _m(rng.uniform(20, 60))}


def _draw_obstacles(rng: np.random.Generator, c: _Corridor, bases: list[dict]) -> list[dict]:
    out = []
    for draw in [_mast] * int(rng.integers(0, 4)) + [_ridge] * int(rng.integers(0, 3)):
        for _ in range(TRIES):
            o = draw(rng, c)
            pts = np.asarray(o["points"], dtype=float)
            if c.holds(_densify(pts, False)) and _clear_of_bases(pts, False, bases):
                out.append(o)
                break
    return out


def _draw_jamming(rng: np.random.Generator, c: _Corridor, entries: list[dict]) -> list[dict]:
    zones = []
    for _ in range(int(rng.choice(3, p=[0.5, 0.3, 0.2]))):
        if rng.uniform() < 0.5:
            x = entries[int(rng.integers(len(entries)))]["x_m"]
        else:
            x = rng.uniform(0.05, 0.95) * c.length_m
        radius = _m(rng.uniform(250, 500))
        zones.append({
            "center": [_m(x), _m(c.y(x, rng.uniform(0.2, 0.6) * c.depth_m))], "radius_m": radius,
            "strength": _u(rng, 0.5, 0.9, 2),
            "eirp_dbm": float(round(4 + 20.1 * math.log10(radius / 300) + rng.uniform(-1, 1), 1)),
        })
    return zones


def _draw_air(rng: np.random.Generator) -> tuple[dict, dict]:
    """The [weather] and [wind] tables: a weather regime, then a wind that suits it."""
    regime = str(rng.choice(["clear", "haze", "fog", "rain"], p=[0.6, 0.15, 0.1, 0.15]))
    vis = {"clear": (8000, 20000), "haze": (2000, 8000), "fog": (300, 1500), "rain": (500, 6000)}[regime]
    weather = {"visibility_m": float(round(rng.uniform(*vis), -1)),
               "rain_mm_per_h": _u(rng, 1, 15, 1) if regime == "rain" else 0.0}
    p_strong = {"rain": 0.5, "fog": 0.0}.get(regime, 0.15)
    if rng.uniform() < p_strong:
        mean = rng.uniform(6, 12)
    else:
        mean = rng.uniform(0, 4 if regime == "fog" else 6)
    wind = {
        "mean_speed_mps": float(round(mean, 2)), "direction_deg": float(rng.integers(0, 360)),
        "gust_std_mps": float(round(mean * rng.uniform(0.2, 0.4), 2)),
        "gust_time_constant_s": _u(rng, 5, 10, 1), "spatial_variation": _u(rng, 0.2, 0.4, 2),
    }
    return weather, wind


def _draw_threats(rng: np.random.Generator) -> tuple[dict, dict, dict]:
    """The [intruders], [decoys] and [failures] tables."""
    intruders = {
        "rate_per_h": float(round(math.exp(rng.uniform(math.log(5), math.log(100))), 1)),
        "vehicle_fraction": _u(rng, 0, 0.4, 2), "evasive_fraction": _u(rng, 0, 0.6, 2),
        "initial_count": int(rng.integers(0, 7)), "waypoints": int(rng.integers(1, 4)),
    }
    decoys = {"count": int(rng.integers(5, 31)) if rng.uniform() >= 0.6 else 0,
              "emitters": int(rng.integers(1, 5)) if rng.uniform() >= 0.7 else 0}
    if decoys["emitters"]:
        decoys |= {"emitter_rate_per_h": _u(rng, 10, 40, 1), "emitter_range_m": _m(rng.uniform(300, 500))}
    n_events = int(rng.choice(3, p=[0.6, 0.3, 0.1]))
    times = sorted(float(round(t, -1)) for t in rng.uniform(0.25, 0.75, n_events) * EPISODE_S)
    failures = {"scheduled": [{"time_s": t, "fraction": _u(rng, 0.1, 0.3, 2)} for t in times],
                "random_rate_per_h": _u(rng, 0.005, 0.03, 4) if rng.uniform() >= 0.7 else 0.0}
    return intruders, decoys, failures


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _describe(seed: int, index: int, d: dict) -> str:
    m, w, vis = d["map"], d["wind"], d["weather"]["visibility_m"]
    sky = ("rain" if d["weather"]["rain_mm_per_h"] > 0 else "fog" if vis < 2000 else "haze" if vis < 8000
           else "clear")
    extras = [f"{len(m['no_fly'])} no-fly", _count(len(m["obstacles"]), "obstacle")]
    if m["jamming"]:
        extras.append(_count(len(m["jamming"]), "jammer"))
    extras += [_count(d["decoys"][k], noun) for k, noun in (("count", "decoy"), ("emitters", "emitter"))
               if d["decoys"][k]]
    if d["failures"]["scheduled"] or d["failures"]["random_rate_per_h"]:
        extras.append("failures")
    return (f"Generated (v{GENERATOR_VERSION}, seed {seed} #{index}): {m['length_m'] / 1000:.1f} km "
            f"{m['border_shape']} border, {m['depth_m']:.0f} m deep, {_count(len(m['bases']), 'base')}, "
            f"{d['swarm']['n_drones']} drones, "
            f"{d['intruders']['rate_per_h']:g} intrusions/h, wind {w['mean_speed_mps']:.1f} m/s, {sky} "
            f"({vis / 1000:.1f} km), " + ", ".join(extras))


def draw_scenario_data(seed: int, index: int = 0, n_drones: int | None = None) -> dict:
    """Scenario ``gen-<seed>-<index>`` as TOML-shaped data (the distribution: this module's docstring).

    ``n_drones`` replaces the drawn swarm size (and so the description) without changing any other key."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise ValueError(f"index: expected an integer >= 0, got {index!r}")
    rng = np.random.default_rng([seed, index])
    m, corridor = _draw_geometry(rng)
    entries, n_random, bases = _draw_entry_and_bases(rng, corridor)
    m |= {"entry_points": entries, "n_random_entry_points": n_random, "bases": bases}
    m["no_fly"] = _draw_no_fly(rng, corridor, bases)
    m["obstacles"] = _draw_obstacles(rng, corridor, bases)
    m["jamming"] = _draw_jamming(rng, corridor, entries)
    weather, wind = _draw_air(rng)
    intruders, decoys, failures = _draw_threats(rng)
    drawn = int(rng.integers(10, 51))
    data = {"name": f"gen-{seed}-{index}", "description": "", "map": m,
            "swarm": {"n_drones": drawn if n_drones is None else int(n_drones)}, "wind": wind, "weather": weather,
            "intruders": intruders, "decoys": decoys, "failures": failures}
    data["description"] = _describe(seed, index, data)
    return data


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"not a finite number: {v!r}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML value for {type(v).__name__}")


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.fullmatch(k) else json.dumps(k)


def _toml_table(d: dict, path: list[str], lines: list[str]) -> None:
    """Emit ``d``'s plain keys, then its sub-tables ``[path.k]`` and arrays of tables ``[[path.k]]``."""
    def is_tables(v) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    for k, v in d.items():
        if not isinstance(v, dict) and not is_tables(v):
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in d.items():
        sub = [*path, _toml_key(k)]
        if isinstance(v, dict):
            lines += ["", f"[{'.'.join(sub)}]"]
            _toml_table(v, sub, lines)
        elif is_tables(v):
            for item in v:
                lines += ["", f"[[{'.'.join(sub)}]]"]
                _toml_table(item, sub, lines)


def scenario_toml(data: dict) -> str:
    """TOML text for scenario data (tables, arrays of tables, numbers, strings, booleans, arrays);
    ``tomllib.loads`` gives ``data`` back (tuples as lists)."""
    lines = [f"# bordertwin scenario generate, generator version {GENERATOR_VERSION}: the distribution is "
             "documented in twin/generator.py"]
    _toml_table(data, [], lines)
    return "\n".join(lines) + "\n"


def generate_scenario(seed: int, index: int = 0, n_drones: int | None = None) -> Scenario:
    """Scenario ``gen-<seed>-<index>``, read back from its TOML text and validated as a user's file is."""
    text = scenario_toml(draw_scenario_data(seed, index, n_drones))
    name = f"gen-{seed}-{index}.toml"
    return _finish(tomllib.loads(text), text, name, None)


def scenario_file_name(seed: int, index: int) -> str:
    return f"gen-{seed}-{index}.toml"


def write_scenarios(seed: int, n: int, out_dir: str | Path, n_drones: int | None = None,
                    force: bool = False) -> list[Path]:
    """Write scenarios ``0 .. n-1`` of ``seed`` to ``out_dir/gen-<seed>-<i>.toml`` (the folder is created).

    Every scenario is drawn and validated, and every file checked, before any is written: an existing file
    without ``force`` raises FileExistsError, a bad ``n`` ValueError, an invalid draw ScenarioError, and then
    nothing is written."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n: expected an integer >= 1, got {n!r}")
    out = Path(out_dir)
    texts = []
    for i in range(n):
        sc = generate_scenario(seed, i, n_drones)
        texts.append((out / scenario_file_name(seed, i), sc.source_text))
    for path, _ in texts:
        if path.is_dir() or (path.exists() and not force):
            what = "is a folder" if path.is_dir() else "exists (use --force to overwrite)"
            raise FileExistsError(errno.EEXIST, what, str(path))
    out.mkdir(parents=True, exist_ok=True)
    for path, text in texts:
        path.write_text(text, encoding="utf-8")
    return [p for p, _ in texts]
