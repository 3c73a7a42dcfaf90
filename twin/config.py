"""Scenario files: TOML parsed into frozen dataclasses, validated strictly.

A scenario file is data. Every table maps onto one dataclass below; every key
onto one field. Anything the file says that the dataclasses do not know, or a
value of the wrong type or outside its range, raises :class:`ScenarioError`
naming the file, the dotted key path and what was expected. Nothing is guessed.

A file may start from another scenario with ``extends = "normal"`` (a built-in
name or a path relative to the file) and override only what differs; tables
are merged key by key, arrays of tables are replaced whole.

Units are SI and carried in the key names (``_m``, ``_s``, ``_mps``, ``_w``,
``_wh``, ``_deg``, ``_per_h``). Each default below names its source.

Beyond each key's own range: a file must be UTF-8 TOML of at most ``MAX_FILE_BYTES``
and hold at least one key (an empty file is an error: say ``extends = "normal"``);
``name`` (and a curriculum stage's name) names output files, so it is ``NAME_RE``
(1-64 ASCII letters, digits, ``-``, ``_``, ``.``, not starting with ``.``); every
float is finite and within +-``FLOAT_LIMIT``; no-fly polygons are simple polygons
with an area; zones, hot-spots and bases lie on the map (``map_box``: exact checks
that depend on the border are ``twin.terrain``'s, when the map is built); and the
world must fit ``MEMORY_LIMIT_GIB`` (2 GiB; the environment variable
``BORDERTWIN_MEMORY_LIMIT_GIB`` changes it) by :func:`estimate_memory_bytes`,
refused before anything is allocated.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import re
import tomllib
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = [
    "ScenarioError",
    "IsCurriculumError",
    "Scenario",
    "Curriculum",
    "CurriculumStage",
    "load_scenario",
    "load_curriculum",
    "scenario_files",
    "builtin_scenarios",
    "apply_overrides",
    "estimate_memory_bytes",
    "memory_limit_bytes",
]

NAME_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,63}")
NAME_RULE = "1-64 ASCII letters, digits, '-', '_' or '.', not starting with '.'"
FLOAT_LIMIT = 1e9  # any float key, whatever its own range: beyond this a value is a typo or an attack
MAX_FILE_BYTES = 16 * 2**20
MAX_POLYGON_VERTICES = 1000
MAX_INTRUDER_SPEED_MPS = 100.0
MIN_DISC_LOADING_KGPM2 = 0.1  # kg per m^2 of rotor disc: the lightest real multirotors carry about 1
MEMORY_LIMIT_GIB = 2.0  # default; the environment variable BORDERTWIN_MEMORY_LIMIT_GIB overrides it


class ScenarioError(ValueError):
    """A scenario file (or override) is missing, malformed or out of range."""


class IsCurriculumError(ScenarioError):
    """``load_scenario`` was given a curriculum (a file with ``[[stages]]``): use ``load_curriculum``."""


def _f(default, *, lo=None, hi=None, choices=None, doc=""):
    """A dataclass field with validation metadata (range is inclusive)."""
    meta = {"lo": lo, "hi": hi, "choices": choices, "doc": doc}
    if isinstance(default, list | dict | tuple) and not isinstance(default, str):
        return field(default_factory=lambda d=default: copy.deepcopy(d), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class EpisodeConfig:
    max_steps: int = _f(1200, lo=1, hi=10_000_000, doc="control steps per episode")
    control_dt_s: float = _f(1.0, lo=0.01, hi=60.0, doc="seconds between agent actions")
    physics_substeps: int = _f(4, lo=1, hi=100, doc="pymunk steps per control step")


@dataclass(frozen=True)
class NoFlyZone:
    polygon: tuple[tuple[float, float], ...] = _f((), doc="vertices (x_m, y_m), >= 3")


@dataclass(frozen=True)
class JammingZone:
    center: tuple[float, float] = _f((0.0, 0.0))
    radius_m: float = _f(300.0, lo=1.0, hi=100_000.0)
    strength: float = _f(0.8, lo=0.0, hi=1.0, doc="camera video-link degradation at the centre (frame drops, noise)")
    eirp_dbm: float = _f(4.0, lo=-30.0, hi=80.0, doc="radiated power; raises the radio noise floor (twin.comms). "
                         "4 dBm halves a 300-m link at 300 m; ~4 + 20.1 log10(R / 300 m) puts that at radius R")


@dataclass(frozen=True)
class Base:
    position: tuple[float, float] = _f((0.0, 0.0))
    radius_m: float = _f(40.0, lo=1.0, hi=10_000.0, doc="drones inside it and low enough dock and recharge")


@dataclass(frozen=True)
class Obstacle:
    kind: str = _f("mast", choices=("mast", "ridge"))
    points: tuple[tuple[float, float], ...] = _f((), doc="mast: one point; ridge: a polyline")
    radius_m: float = _f(5.0, lo=0.1, hi=10_000.0)
    height_m: float = _f(60.0, lo=1.0, hi=10_000.0, doc="above ground; drones higher than this pass over")


@dataclass(frozen=True)
class EntryPoint:
    x_m: float = _f(0.0, doc="position along the border (metres from its west end)")
    weight: float = _f(1.0, lo=0.0, hi=1e6)


@dataclass(frozen=True)
class MapConfig:
    length_m: float = _f(5000.0, lo=200.0, hi=100_000.0, doc="corridor length along the border")
    depth_m: float = _f(1000.0, lo=100.0, hi=20_000.0, doc="corridor depth on the protected side")
    border_shape: str = _f("curved", choices=("straight", "curved", "river"))
    border_amplitude_m: float = _f(150.0, lo=0.0, hi=50_000.0, doc="lateral swing of a curved/river border")
    cell_m: float = _f(20.0, lo=1.0, hi=500.0, doc="coverage grid cell")
    terrain_relief_m: float = _f(60.0, lo=0.0, hi=2000.0, doc="peak-to-trough elevation")
    forest_fraction: float = _f(0.25, lo=0.0, hi=0.9)
    settlement_count: int = _f(2, lo=0, hi=50)
    road_count: int = _f(2, lo=0, hi=20)
    terrain_seed: int = _f(7, lo=0, hi=2**63 - 1, doc="terrain is fixed by this, not by the episode seed")
    n_random_entry_points: int = _f(6, lo=0, hi=200, doc="hot-spots drawn from terrain_seed")
    entry_points: tuple[EntryPoint, ...] = _f(())
    no_fly: tuple[NoFlyZone, ...] = _f(())
    jamming: tuple[JammingZone, ...] = _f(())
    bases: tuple[Base, ...] = _f((), doc="empty: one base at the corridor's centre rear")
    obstacles: tuple[Obstacle, ...] = _f(())


@dataclass(frozen=True)
class DroneConfig:
    """Airframe defaults: DJI Mavic 3 Enterprise spec sheet (enterprise.dji.com/mavic-3-enterprise/specs):
    915 g take-off mass, 77 Wh battery, 42 min max hover time, 21 m/s max speed (sport),
    6 m/s max ascent, 6 m/s max descent. Rotor figures: 9.4 in propellers, four rotors."""

    mass_kg: float = _f(0.915, lo=0.05, hi=50.0)
    radius_m: float = _f(0.4, lo=0.05, hi=5.0, doc="collision radius")
    max_speed_mps: float = _f(21.0, lo=0.5, hi=60.0, doc="commanded horizontal speed at |a| = 1")
    max_tilt_deg: float = _f(25.0, lo=5.0, hi=60.0, doc="limits horizontal thrust to m g tan(tilt)")
    velocity_time_constant_s: float = _f(0.8, lo=0.05, hi=10.0, doc="speed-loop response")
    max_climb_mps: float = _f(6.0, lo=0.1, hi=20.0)
    min_agl_m: float = _f(30.0, lo=0.0, hi=10_000.0, doc="autopilot floor away from bases")
    max_agl_m: float = _f(150.0, lo=1.0, hi=10_000.0, doc="autopilot ceiling (regulatory 120-150 m)")
    start_agl_m: float = _f(80.0, lo=0.0, hi=10_000.0)
    rotor_radius_m: float = _f(0.12, lo=0.01, hi=5.0)
    rotor_count: int = _f(4, lo=1, hi=16)
    rotor_solidity: float = _f(0.1, lo=0.01, hi=0.5)
    rotor_angular_velocity_radps: float = _f(690.0, lo=10.0, hi=10_000.0)
    profile_drag_coeff: float = _f(0.012, lo=0.0, hi=1.0, doc="Zeng 2019 delta")
    induced_power_correction: float = _f(0.1, lo=0.0, hi=1.0, doc="Zeng 2019 k")
    flat_plate_area_m2: float = _f(0.0151, lo=0.0, hi=10.0,
                                   doc="fuselage equivalent flat-plate area (Zeng 2019 Table I: d0 s A = 0.0151)")
    powertrain_efficiency: float = _f(0.58, lo=0.05, hi=1.0, doc="shaft power / battery power")
    camera_power_w: float = _f(5.0, lo=0.0, hi=10_000.0, doc="while scanning")
    radio_power_w: float = _f(2.0, lo=0.0, hi=10_000.0, doc="while broadcasting")
    avionics_power_w: float = _f(4.0, lo=0.0, hi=10_000.0, doc="always, while airborne")


@dataclass(frozen=True)
class BatteryConfig:
    """Defaults: the Mavic 3 Enterprise battery (77 Wh). DJI's flight and hover times run
    from 100 % to the pack's displayed 0 %, so ``capacity_wh`` is that usable energy
    (``usable_fraction`` 1); an aged pack is modelled with a lower fraction. The dock
    charges as the DJI Dock 2 does (20 % -> 90 % of its 77 Wh battery in about 32 min:
    0.7 x 77 Wh / 32 min = 101 W); ``swap_time_s`` > 0 models a battery-swap station
    instead (a docked drone gets a full pack after that many seconds on the pad)."""

    capacity_wh: float = _f(77.0, lo=0.1, hi=1e6, doc="Mavic 3E: 15.4 V x 5000 mAh")
    usable_fraction: float = _f(1.0, lo=0.05, hi=1.0, doc="share of capacity_wh above the cut-off (state of health)")
    initial_fraction: float = _f(1.0, lo=0.0, hi=1.0)
    initial_spread: float = _f(0.0, lo=0.0, hi=1.0, doc="uniform spread below initial_fraction")
    charge_w: float = _f(101.0, lo=0.0, hi=1e6, doc="recharge power on a pad (DJI Dock 2: 20->90 % in 32 min)")
    swap_time_s: float = _f(0.0, lo=0.0, hi=1e6, doc="> 0: swap to a full pack after this long docked, not charge")


@dataclass(frozen=True)
class SwarmConfig:
    n_drones: int = _f(20, lo=1, hi=5000)
    launch_spread_m: float = _f(150.0, lo=0.0, hi=100_000.0, doc="drones start this close to their base")


@dataclass(frozen=True)
class WindConfig:
    """Defaults: a light breeze (Beaufort 2, 1.6-3.3 m/s) measured as meteorologists do,
    the 10-min mean at 10 m above ground (WMO), growing with height by the 1/7 power law
    (neutral air over open ground); gusts a shared random field with a 1 m/s std, an 8 s
    time constant and a 250 m correlation length (the Dryden low-altitude scale
    L_u = h / (0.177 + 0.000823 h)^1.2, h in ft, MIL-F-8785C, is about 245 m at 80 m).
    See twin/wind.py."""

    mean_speed_mps: float = _f(3.0, lo=0.0, hi=40.0, doc="10-min mean at reference_height_m above ground")
    direction_deg: float = _f(270.0, lo=0.0, hi=360.0, doc="where the wind blows from, compass")
    spatial_variation: float = _f(0.3, lo=0.0, hi=1.0, doc="relative speed change across the map")
    gust_std_mps: float = _f(1.0, lo=0.0, hi=20.0, doc="Ornstein-Uhlenbeck stationary std")
    gust_time_constant_s: float = _f(8.0, lo=0.1, hi=600.0)
    gust_length_m: float = _f(250.0, lo=1.0, hi=100_000.0, doc="spatial correlation length of the gust field")
    reference_height_m: float = _f(10.0, lo=0.1, hi=1000.0, doc="height of mean_speed_mps (WMO: 10 m)")
    shear_exponent: float = _f(0.143, lo=0.0, hi=1.0, doc="power law u(z) = u_ref (z / z_ref)^alpha (1/7)")


@dataclass(frozen=True)
class WeatherConfig:
    visibility_m: float = _f(10_000.0, lo=10.0, hi=1e6, doc="meteorological visibility")
    rain_mm_per_h: float = _f(0.0, lo=0.0, hi=200.0)


@dataclass(frozen=True)
class IntruderConfig:
    """Defaults: walking 1.0-2.0 m/s (human gait, ~1.4 m/s preferred speed), off-road
    vehicles 5-15 m/s (18-54 km/h); arrival rates are scenario assumptions."""

    rate_per_h: float = _f(20.0, lo=0.0, hi=10_000.0, doc="Poisson arrival rate")
    vehicle_fraction: float = _f(0.2, lo=0.0, hi=1.0)
    foot_speed_mps: tuple[float, float] = _f((1.0, 2.0))
    vehicle_speed_mps: tuple[float, float] = _f((5.0, 15.0))
    evasive_fraction: float = _f(0.3, lo=0.0, hi=1.0, doc="prefer forest, freeze near drones")
    evasive_freeze_m: float = _f(120.0, lo=0.0, hi=100_000.0, doc="horizontal distance that makes them freeze")
    waypoints: int = _f(2, lo=0, hi=10, doc="intermediate waypoints per route")
    initial_count: int = _f(0, lo=0, hi=1000, doc="intruders already crossing at t = 0")


@dataclass(frozen=True)
class DecoyConfig:
    count: int = _f(0, lo=0, hi=10_000, doc="ground objects that look like intruders")
    emitters: int = _f(0, lo=0, hi=1000, doc="false radio emitters that inject fake alerts")
    emitter_rate_per_h: float = _f(30.0, lo=0.0, hi=10_000.0, doc="fake alerts per emitter per hour")
    emitter_range_m: float = _f(400.0, lo=1.0, hi=100_000.0)


@dataclass(frozen=True)
class FailureEvent:
    time_s: float = _f(0.0, lo=0.0, hi=1e9)
    fraction: float = _f(0.2, lo=0.0, hi=1.0, doc="of the drones alive at that time")


@dataclass(frozen=True)
class FailureConfig:
    scheduled: tuple[FailureEvent, ...] = _f(())
    random_rate_per_h: float = _f(0.0, lo=0.0, hi=10_000.0, doc="per-drone hazard of sudden failure")


@dataclass(frozen=True)
class FailsafeConfig:
    """The autopilot's failsafes (twin/autopilot.py); they override the policy's commands.
    Defaults as autopilots ship: PX4's battery levels (BAT_LOW_THR 15 %, BAT_CRIT_THR 7 %),
    DJI's smart return-to-home (return when the energy to reach home, with a margin, is
    all that is left above the critical level), PX4's data-link timeout (COM_DL_LOSS_T
    10 s; NAV_DLL_ACT disabled: continue) and geofence hold (GF_ACTION loiter). The wind
    warning fires when the 10-min mean wind at the drone times the gust factor exceeds the
    drone's top airspeed (the tilt-limited thrust against drag); the factor is the WMO
    (2010) 3-s-gust-to-10-min-mean ratio for in-land exposure, 1.66."""

    low_battery_action: str = _f("return", choices=("return", "land", "warn"),
                                 doc="when the energy left is what it takes to get home")
    return_margin: float = _f(0.2, lo=0.0, hi=10.0, doc="extra share on the estimated energy to reach a base")
    low_fraction: float = _f(0.15, lo=0.0, hi=1.0, doc="no take-off from a pad below this charge")
    critical_fraction: float = _f(0.07, lo=0.0, hi=1.0, doc="charge that is kept for landing")
    critical_action: str = _f("land", choices=("land", "warn"), doc="land in place at the critical charge")
    link_loss_timeout_s: float = _f(10.0, lo=0.1, hi=1e6, doc="no ground-station link this long is a loss")
    link_loss_action: str = _f("continue", choices=("continue", "hold", "return"))
    geofence_action: str = _f("hold", choices=("hold", "return"), doc="at the map's edge")
    gust_factor: float = _f(1.66, lo=1.0, hi=5.0, doc="peak gust / mean wind for the wind warning (WMO 2010)")
    traffic_radius_m: float = _f(50.0, lo=0.0, hi=10_000.0, doc="a drone flying home keeps clear vertically of "
                                 "airborne drones this close horizontally (0: off)")
    traffic_separation_m: float = _f(5.0, lo=0.1, hi=1000.0, doc="the vertical separation it keeps from them")


@dataclass(frozen=True)
class CommsConfig:
    """Defaults: 800 m median drone-to-drone range in clear line of sight, a conservative
    figure for a 2.4 GHz mesh radio between small UAVs at low altitude; 2 % baseline packet
    loss (collisions); 6 km to a ground station (an enterprise drone's OcuSync-class link
    reaches far more in clear line of sight). Links follow a link budget (twin/comms.py):
    the two ranges set the transmitters' power."""

    radio_range_m: float = _f(800.0, lo=1.0, hi=1e6, doc="median range, clear line of sight (sets the radio's EIRP)")
    base_drop_prob: float = _f(0.02, lo=0.0, hi=1.0, doc="packet loss that is not the channel's (collisions)")
    frequency_hz: float = _f(2.4e9, lo=1e7, hi=1e11)
    path_loss_exponent: float = _f(2.01, lo=1.5, hi=6.0, doc="log-distance n (Yanmaz et al.: 2.01, open field)")
    shadowing_std_db: float = _f(3.0, lo=0.0, hi=20.0, doc="log-normal shadowing per link and step")
    bandwidth_hz: float = _f(20e6, lo=1e3, hi=1e9, doc="receiver noise bandwidth")
    noise_figure_db: float = _f(7.0, lo=0.0, hi=30.0)
    packet_bytes: int = _f(256, lo=1, hi=65_536, doc="message length for the packet error rate")
    base_antenna_m: float = _f(2.0, lo=0.0, hi=1000.0, doc="ground station antenna above ground")
    max_messages_per_step: int = _f(6, lo=1, hi=64, doc="a drone hears at most this many peers")
    relay_hops: int = _f(1, lo=1, hi=8, doc="merge rounds per step (multi-hop relay)")
    knowledge_cell_m: float = _f(100.0, lo=1.0, hi=10_000.0, doc="resolution of shared coverage maps")
    alert_ttl_s: float = _f(300.0, lo=1.0, hi=1e7, doc="alerts older than this are forgotten")
    command_range_m: float = _f(6000.0, lo=1.0, hi=1e6, doc="base station to drone (central control)")


@dataclass(frozen=True)
class SensorConfig:
    """Detection: ``kind = "camera"`` (the default) renders frames and runs a detector
    (twin.camera, twin.detector; fields from resolution_px to obs_mode); ``kind =
    "analytic"`` is the fast Bernoulli model below (8-9x cheaper per agent-step; what the
    trainers use unless told otherwise), calibrated to the CNN (docs/detector.md).

    P(detect per frame) = p_max * a(agl) * cover[land cover] * exp(-fog_extinction * agl /
    visibility) * 1/(1 + rain/10), with a(agl) = exp(-((agl - best_agl)/agl_scale)^2) above
    best_agl, 1 below. A decoy in view is reported with P(detect) * decoy_confusion *
    (1.5 - a(agl)): the higher the drone, the more a decoy looks like an intruder. Clutter
    alerts per frame: Poisson(clutter_per_frame * (1 - a(agl)) * the same fog and rain
    factors), likewise worst high up, and hidden by fog as people are.
    The defaults are the values ``bordertwin detector calibrate`` fitted to the shipped CNN."""

    kind: str = _f("camera", choices=("camera", "analytic"),
                   doc="camera: rendered frames + detector (twin.camera, twin.detector); analytic: this model")
    fov_deg: float = _f(70.0, lo=1.0, hi=170.0, doc="square nadir field of view")
    resolution_px: int = _f(128, lo=16, hi=1024, doc="camera frame side (a gimbal camera downscaled)")
    texture_m_per_px: float = _f(1.0, lo=0.1, hi=20.0, doc="resolution of the rendered ground raster")
    psf_px: float = _f(0.5, lo=0.0, hi=5.0, doc="optics blur, Gaussian sigma in pixels")
    exposure_s: float = _f(0.02, lo=0.0, hi=1.0, doc="integration time: motion blur = speed * exposure")
    noise_std: float = _f(1.0, lo=0.0, hi=100.0, doc="sensor noise, grey levels (x (1 + rain/10))")
    jam_drop_factor: float = _f(0.5, lo=0.0, hi=1.0, doc="P(frame dropped) / jamming level; others get noise bands")
    detector: str = _f("cnn", choices=("cnn", "classical"), doc="twin.detector implementation")
    weights: str = _f("", doc="CNN weights file; empty: the weights shipped in twin/weights")
    threshold: float = _f(
        0.5, lo=0.0, hi=1.0, doc="detector score that makes a detection (CNN: calibrated probability)"
    )
    confirm_k: int = _f(1, lo=1, hi=100, doc="detections near one spot within the window to raise an alert")
    confirm_window_s: float = _f(10.0, lo=0.0, hi=1e5, doc="confirmation window")
    obs_mode: str = _f("vector", choices=("vector", "pixels"), doc="pixels: add each drone's latest frame")
    p_max: float = _f(0.9817, lo=0.0, hi=1.0, doc="per-frame detection probability at best_agl")
    best_agl_m: float = _f(56.92, lo=1.0, hi=10_000.0)
    agl_scale_m: float = _f(76.09, lo=1.0, hi=10_000.0)
    forest_factor: float = _f(0.6087, lo=0.0, hi=1.0)
    settlement_factor: float = _f(0.9222, lo=0.0, hi=1.0)
    decoy_confusion: float = _f(0.2944, lo=0.0, hi=1.0, doc="decoy alert prob. / intruder det. prob. at low AGL")
    clutter_per_frame: float = _f(0.1467, lo=0.0, hi=1.0, doc="spurious alerts per scanned frame, x (1 - a(agl))")
    fog_extinction: float = _f(3.53, lo=0.0, hi=20.0, doc="k in exp(-k agl / visibility)")
    position_noise_m: float = _f(2.1, lo=0.0, hi=10_000.0, doc="std of alert ground position error per 100 m of "
                                 "AGL: 1.7 m at 80 m, the camera detection error the tracker models for a real drone "
                                 "(twin.tracking.detection_covariance; it was 8, 20x the CNN's 0.29 m, and hid "
                                 "walkers' motion from the tracker)")
    match_radius_m: float = _f(50.0, lo=1.0, hi=10_000.0, doc="an alert this close to an intruder is a TP")
    alert_merge_s: float = _f(60.0, lo=0.0, hi=1e5, doc="a detection within match_radius_m of an alert this recent "
                              "updates it (no new alert, no new false alarm); 0: every detection alerts")


@dataclass(frozen=True)
class TrackingConfig:
    """The multi-target tracker (twin/tracking.py): an alert is a confirmed track.

    Gates are chi-square quantiles: 13.82 is P = 0.999 at 2 degrees of freedom, 18.42 is
    P = 0.9999 at 2 and 18.47 is P = 0.999 at 4. The camera's detection noise models a real
    drone: ``gnss_std_m`` is the DJI Mavic 3 Enterprise's hovering accuracy without RTK
    (+-1.5 m horizontal, enterprise.dji.com/mavic-3-enterprise/specs), ``attitude_std_deg``
    a MEMS AHRS's roll and pitch error in flight (0.5-1 deg RMS); the twin's camera
    projects through the true pose, so 0 for both is its exact error. ``pixel_std_px`` is
    the shipped CNN's error per axis on people in clear air, measured on 200 frames per
    height (0.27 px = 0.30 m at 80 m; a point quantised to the pixel grid would be 1 / sqrt(12)
    = 0.29 px). New objects (clutter, decoys, intruders) appear at about 1 per km^2 per
    frame: the analytic model's clutter at the 80 m start height, 0.1467 x (1 - a(80 m))
    = 0.013 per 1.25 ha footprint, 1.0 per km^2 (0.8 with the CNN shipped until stop 29)."""

    enabled: bool = _f(True, doc="alerts are confirmed tracks; false: every detection is an alert, merged with "
                       "recent ones within sensor.match_radius_m and sensor.alert_merge_s (the old behaviour)")
    gate_chi2: float = _f(13.82, lo=1.0, hi=100.0, doc="a detection joins a track only within this squared "
                          "Mahalanobis distance of its prediction (2 dof; 13.82: P = 0.999)")
    new_track_density_per_km2: float = _f(1.0, lo=1e-6, hi=1e6, doc="density of new objects a detection may be "
                                          "instead of a known track; a track whose likelihood falls below it (a "
                                          "prediction too diffuse) loses the detection to a new track")
    accel_psd_m2ps3: float = _f(0.1, lo=0.0, hi=1000.0, doc="q, the white-noise acceleration spectral density of "
                                "the constant-velocity model (velocity random walk of sqrt(q) m/s per sqrt(s))")
    init_speed_std_mps: float = _f(5.0, lo=0.01, hi=100.0, doc="prior std of each velocity component of a new "
                                   "track (walkers 1-2 m/s, vehicles 5-15 m/s)")
    confirm_m: int = _f(4, lo=1, hi=62, doc="hits among the last confirm_n looks that confirm a track (4 of 5: "
                        "idleness, camera, adversarial, 10 seeds: 75.6 false alarms/h against 116.7 with 3 of 5, "
                        "detection not lower; docs/detector.md)")
    confirm_n: int = _f(5, lo=1, hi=62, doc="looks the confirmation counts over")
    confirm_max_agl_m: float = _f(10_000.0, lo=0.0, hi=10_000.0, doc="a track confirms only once a camera "
                                  "detection from at most this height above ground has hit it (a close look: "
                                  "decoys are told from people by their size at low height); 10000: any height")
    confirm_gap_s: float = _f(10.0, lo=0.0, hi=1e6, doc="looks further apart than this start the count again: a "
                              "track seen after a gap earns its confirm_m hits anew (one stray detection in its "
                              "grown gate cannot confirm it)")
    reject_static: bool = _f(False, doc="confirm only tracks that move beyond noise and reject static ones as "
                             "decoys; off by default: evasive intruders freeze while a drone watches and then look "
                             "static too (idleness, analytic, adversarial: detection 37.5 vs 75 %, docs/detector.md)")
    motion_gate_chi2: float = _f(18.42, lo=1.0, hi=100.0, doc="a track moves when its hits' constant-velocity fit "
                                 "beats the static fit by this likelihood-ratio statistic, with any one hit left "
                                 "out (2 dof; 18.42: P = 1e-4, as the test is repeated at every hit)")
    min_speed_mps: float = _f(1.0, lo=0.01, hi=100.0, doc="slowest target to tell from a static object: a track "
                              "whose speed is below this at motion_gate_chi2 confidence is static (walkers: 1-2 m/s)")
    static_window_s: float = _f(20.0, lo=0.0, hi=1e5, doc="a static track is rejected only once its hits span this "
                                "long (longer than one pass over it at patrol speed)")
    lost_misses: int = _f(10, lo=1, hi=10_000, doc="consecutive looks without a hit that lose a track")
    lost_after_s: float = _f(120.0, lo=0.1, hi=1e6, doc="no hit for this long loses a track")
    tentative_coast_s: float = _f(10.0, lo=0.0, hi=1e6, doc="a tentative track of fewer than confirm_m hits is "
                                  "dropped after this long without one (clutter: its growing gate would gather "
                                  "unrelated detections); one with more lasts lost_after_s")
    max_alerted_std_m: float = _f(50.0, lo=0.1, hi=1e7, doc="a confirmed or lost track whose predicted position is "
                                  "less certain than this (standard deviation, largest axis) takes no detections and "
                                  "fuses with no track: it has lost its object, and a detection there starts a new "
                                  "track that confirms (and alerts) on its own (50: sensor.match_radius_m's default, "
                                  "beyond which an alert no longer marks its intruder); 1e7: the density rule alone")
    retain_s: float = _f(600.0, lo=0.0, hi=1e7, doc="lost and rejected tracks are kept (and still take "
                         "detections, a lost one while narrower than max_alerted_std_m) this long after their "
                         "last hit or their loss, then dropped")
    fuse_gate_chi2: float = _f(18.47, lo=1.0, hi=100.0, doc="two tracks a drone knows fuse within this squared "
                               "Mahalanobis distance of their states (4 dof; 18.47: P = 0.999)")
    pixel_std_px: float = _f(0.27, lo=0.0, hi=100.0, doc="camera localisation error in pixels (the shipped CNN: "
                             "0.27 px at 80 m, 0.31 at 45 m, 0.20 at 145 m)")
    attitude_std_deg: float = _f(0.5, lo=0.0, hi=30.0, doc="camera pointing error (roll, pitch) in flight")
    gnss_std_m: float = _f(1.5, lo=0.0, hi=1000.0, doc="horizontal error of the drone's own position")


@dataclass(frozen=True)
class CoverageConfig:
    """tau = 300 s: a foot intruder at 1.5 m/s crosses 450 m of a 1 km corridor in that time,
    so a cell revisited within tau gives at least two looks at a crossing."""

    revisit_window_s: float = _f(300.0, lo=1.0, hi=1e7, doc="tau: a cell seen within it is covered")
    redundant_window_s: float = _f(150.0, lo=0.0, hi=1e7, doc="re-seeing a cell this fresh is redundant")


@dataclass(frozen=True)
class RewardConfig:
    """Paper terms (+1 new cell, +5 detection, -1 redundant cell, -2 energy) plus safety.

    Energy (``energy_form``), with E the battery energy a drone drew in the step (rotor model
    plus camera, radio and avionics, ``twin.energy``) and E_hover that of hovering for one step;
    docked and lost drones pay 0. ``physical``: -w_energy * E / E_hover (a hovering drone pays
    w_energy per step, one at the minimum-power speed 24 % less, one at top speed 83 % more);
    ``hover_relative``: -w_energy * (E / E_hover - 1), the same price of speed with hovering at 0;
    ``above_hover`` (the form before issue 16): -w_energy * max(0, E / E_hover - 1), free up to
    hover power (14.7 m/s with the default drone). docs/training.md, "Energy in the reward"."""

    w_coverage: float = _f(1.0, doc="per newly covered cell (coverage_credit = new) or per unit of refresh")
    coverage_credit: str = _f("new", choices=("new", "refresh", "detect"),
                              doc="new: per cell not seen for tau (the paper's); refresh: per cell seen, "
                              "min(age / tau, 1), which pays most for keeping every cell covered; detect: "
                              "refresh x the look's detectability (twin.sensing)")
    w_detection: float = _f(5.0, doc="per intrusion detected (first alert on it)")
    w_redundant: float = _f(1.0, doc="per redundant cell (subtracted)")
    w_energy: float = _f(2.0, doc="per hover-step of energy drawn (physical) or drawn beyond hover "
                         "(hover_relative, above_hover); subtracted, linear")
    energy_form: str = _f("hover_relative", choices=("physical", "hover_relative", "above_hover"),
                          doc="hover_relative (default): -w_energy x (E / E_hover - 1), speed at the price of "
                          "its physical power with hovering at 0 (docking and losses then save no energy cost); "
                          "physical: -w_energy x E / E_hover, the step's energy in hover-steps (a per-step "
                          "constant for being airborne that makes a pad pay, docs/training.md); "
                          "above_hover: -w_energy x max(0, E / E_hover - 1), only power above hover (the form "
                          "before issue 16, for reproducing old runs)")
    w_false_alarm: float = _f(1.0, doc="per false alert (subtracted)")
    w_crash: float = _f(50.0, doc="once, when a drone crashes or runs flat (subtracted)")
    w_no_fly: float = _f(2.0, doc="per step inside a no-fly zone (subtracted)")
    team_share: float = _f(0.5, lo=0.0, hi=1.0, doc="0: individual, 1: team mean")
    coverage_scale: float = _f(0.1, lo=0.0, hi=1e6, doc="multiplies the cell-count terms")


BEFORE_KEY = {"reward.energy_form": "above_hover"}
"""Keys added with a default that behaves differently from before they existed, and the value that
reproduces a scenario resolved before then (``replay.verify`` fills it into older recordings)."""


@dataclass(frozen=True)
class ObservationConfig:
    n_neighbors: int = _f(6, lo=0, hi=64)
    n_threats: int = _f(3, lo=0, hi=32)
    patch_cells: int = _f(7, lo=1, hi=31, doc="odd; egocentric knowledge patch side")
    summary_cols: int = _f(10, lo=1, hi=100, doc="coarse own-knowledge summary along the border")
    summary_rows: int = _f(2, lo=1, hi=20)
    state_cols: int = _f(25, lo=1, hi=200, doc="coarse truth coverage map in env.state()")
    state_rows: int = _f(5, lo=1, hi=50)


@dataclass(frozen=True)
class Scenario:
    name: str = _f("custom")
    description: str = _f("")
    episode: EpisodeConfig = _f(EpisodeConfig())
    map: MapConfig = _f(MapConfig())
    swarm: SwarmConfig = _f(SwarmConfig())
    drone: DroneConfig = _f(DroneConfig())
    battery: BatteryConfig = _f(BatteryConfig())
    wind: WindConfig = _f(WindConfig())
    weather: WeatherConfig = _f(WeatherConfig())
    intruders: IntruderConfig = _f(IntruderConfig())
    decoys: DecoyConfig = _f(DecoyConfig())
    failures: FailureConfig = _f(FailureConfig())
    failsafe: FailsafeConfig = _f(FailsafeConfig())
    comms: CommsConfig = _f(CommsConfig())
    sensor: SensorConfig = _f(SensorConfig())
    tracking: TrackingConfig = _f(TrackingConfig())
    coverage: CoverageConfig = _f(CoverageConfig())
    reward: RewardConfig = _f(RewardConfig())
    observation: ObservationConfig = _f(ObservationConfig())
    source_text: str = field(default="", compare=False, repr=False, metadata={"internal": True})
    source_path: str = field(default="", compare=False, repr=False, metadata={"internal": True})

    @property
    def physics_dt_s(self) -> float:
        return self.episode.control_dt_s / self.episode.physics_substeps


@dataclass(frozen=True)
class CurriculumStage:
    name: str
    scenario: Scenario
    promote_metric: str
    threshold: float
    min_episodes: int


@dataclass(frozen=True)
class Curriculum:
    name: str
    description: str
    stages: tuple[CurriculumStage, ...]


ALIASES = {
    "n_drones": "swarm.n_drones",
    "max_steps": "episode.max_steps",
    "physics_substeps": "episode.physics_substeps",
    "control_dt_s": "episode.control_dt_s",
}


def builtin_scenarios() -> dict[str, str]:
    """Built-in scenario names mapped to their one-line descriptions."""
    out = {}
    for entry in sorted(resources.files("twin.scenarios").iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text())
            out[entry.name[:-5]] = str(data.get("description", ""))
    return out


def _read_text(p: Path) -> str:
    """The text of a scenario file, or a ScenarioError saying why it cannot be one."""
    label = _label(p)
    try:
        if p.is_dir():
            raise ScenarioError(f"{label}: is a folder, not a scenario file")
        if not p.exists():
            raise ScenarioError(f"{label}: no such scenario file")
        if not p.is_file():
            raise ScenarioError(f"{label}: not a regular file (a scenario is a TOML text file)")
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ScenarioError(f"{label}: {size / 2**20:.1f} MiB is too large for a scenario file "
                                f"(at most {MAX_FILE_BYTES // 2**20} MiB)")
        raw = p.read_bytes()
    except OSError as e:
        raise ScenarioError(f"{label}: cannot read it ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ScenarioError(f"{label}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start}); "
                            "a scenario is a TOML text file") from None
    return text.replace("\r\n", "\n").replace("\r", "\n")


def _is_path(name_or_path: str | Path) -> bool:
    """Whether a scenario argument names a file (else a built-in name)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or "/" in str(name_or_path):
        return True
    try:
        return p.exists()
    except OSError:
        return True


def _read(name_or_path: str | Path) -> tuple[dict, str, str, Path | None]:
    """Return (data, text, label, path) for a built-in name or a file path."""
    text: str
    p = Path(name_or_path)
    if _is_path(name_or_path):
        text, label, path = _read_text(p), _label(p), p
    else:
        res = resources.files("twin.scenarios").joinpath(f"{name_or_path}.toml")
        if not NAME_RE.fullmatch(str(name_or_path)) or not res.is_file():
            names = ", ".join(builtin_scenarios())
            raise ScenarioError(
                f"{_show(name_or_path)}: unknown scenario (built-ins: {names}; or give a .toml path)"
            )
        text, label, path = res.read_text(), f"{name_or_path}.toml", None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{label}: not valid TOML: {e}") from None
    except RecursionError:
        raise ScenarioError(f"{label}: not valid TOML here: arrays or tables nested too deeply") from None
    if not data:
        raise ScenarioError(f"{label}: empty scenario file (no keys); start from a built-in, e.g. extends = \"normal\"")
    return data, text, label, path


def _label(p: Path) -> str:
    """A file's path as error messages show it: itself, or escaped where it holds line breaks or controls."""
    return str(p) if str(p).isprintable() else _show(str(p), 300)


def _show(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters: an error message stays one short line."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _resolve_extends(data: dict, label: str, path: Path | None, depth: int = 0) -> dict:
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ScenarioError(f"{label}: key 'extends': expected a scenario name or path")
    if depth > 8:
        raise ScenarioError(f"{label}: key 'extends': chain deeper than 8 (a cycle?)")
    try:
        pdata, _, plabel, ppath = _read(_sibling(path, parent))
        pdata = _resolve_extends(pdata, plabel, ppath, depth + 1)
    except ScenarioError as e:
        raise ScenarioError(f"{label}: key 'extends': {e}") from None
    pdata.pop("name", None)
    pdata.pop("description", None)
    return _merge(pdata, data)


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


def _convert(value: Any, tp: Any, key: str, label: str, meta: dict) -> Any:
    def bad(expected: str):
        raise ScenarioError(f"{label}: key '{key}': expected {expected}, got {_show(value)}")

    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            bad(f"a table [{key}]")
        return _build(tp, value, key, label)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            bad("an array")
        if len(args) == 2 and args[1] is Ellipsis:
            items = [_convert(v, args[0], f"{key}[{i}]", label, {}) for i, v in enumerate(value)]
        else:
            if len(value) != len(args):
                bad(f"an array of {len(args)} values")
            items = [_convert(v, a, f"{key}[{i}]", label, {}) for i, (v, a) in enumerate(zip(value, args, strict=True))]
        return tuple(items)
    if tp is bool:
        if not isinstance(value, bool):
            bad("true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            bad("an integer")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            bad("a number")
        value = float(value)
        if value != value or value in (float("inf"), float("-inf")):
            bad("a finite number")
    elif tp is str:
        if not isinstance(value, str):
            bad("a string")
        if meta.get("choices") and value not in meta["choices"]:
            bad("one of " + ", ".join(repr(c) for c in meta["choices"]))
        return value
    else:  # pragma: no cover - programming error in the dataclasses
        raise TypeError(f"unsupported field type {_type_name(tp)} for {key}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and value < lo:
        bad(f"a value >= {lo}")
    if hi is not None and value > hi:
        bad(f"a value <= {hi}")
    if tp is float and abs(value) > max(FLOAT_LIMIT, hi or 0.0):  # a field may declare a larger bound (Hz)
        bad(f"a value in [{-FLOAT_LIMIT if lo is None else lo:g}, {FLOAT_LIMIT:g}]")
    return value


def _build(cls, data: dict, prefix: str, label: str):
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    kwargs = {}
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else k
        if k not in fields:
            known = ", ".join(sorted(fields))
            raise ScenarioError(f"{label}: unknown key {_show(key, 120)} (expected one of: {known})")
        kwargs[k] = _convert(v, hints[k], key, label, dict(fields[k].metadata))
    try:
        obj = cls(**kwargs)
    except TypeError as e:  # pragma: no cover
        raise ScenarioError(f"{label}: table '{prefix}': {e}") from None
    _check(obj, prefix, label)
    return obj


def _check(obj, prefix: str, label: str) -> None:
    """Cross-field rules that a single field's range cannot express (see ``_RULES``)."""
    def fail(key, msg):
        raise ScenarioError(f"{label}: key '{prefix + '.' if prefix else ''}{key}': {msg}")

    rule = _RULES.get(type(obj))
    if rule is not None:
        rule(obj, fail, label)


def _check_obstacle(o: Obstacle, fail, label: str) -> None:
    if o.kind == "mast" and len(o.points) != 1:
        fail("points", "expected exactly one point for a mast")
    if o.kind == "ridge" and len(o.points) < 2:
        fail("points", "expected at least 2 points for a ridge")


def _check_drone(d: DroneConfig, fail, label: str) -> None:
    if d.min_agl_m >= d.max_agl_m:
        fail("min_agl_m", f"expected less than max_agl_m ({d.max_agl_m})")
    if not d.min_agl_m <= d.start_agl_m <= d.max_agl_m:
        fail("start_agl_m", "expected within [min_agl_m, max_agl_m]")
    loading = d.mass_kg / (d.rotor_count * math.pi * d.rotor_radius_m**2)
    if loading < MIN_DISC_LOADING_KGPM2:
        fail("rotor_radius_m", f"expected rotors that carry the drone: mass_kg / (rotor_count pi rotor_radius_m^2) "
                               f"= {loading:.3g} kg/m^2 of disc, below {MIN_DISC_LOADING_KGPM2:g} (the Mavic 3: ~5); "
                               "the rotor power model breaks down")


def _check_failsafe(c: FailsafeConfig, fail, label: str) -> None:
    if c.critical_fraction >= c.low_fraction:
        fail("critical_fraction", f"expected below low_fraction ({c.low_fraction:g}): the reserve kept for landing "
                                  "must be less than the charge needed to take off")


def _check_intruders(c: IntruderConfig, fail, label: str) -> None:
    for k in ("foot_speed_mps", "vehicle_speed_mps"):
        lo, hi = getattr(c, k)
        if not 0 < lo <= hi <= MAX_INTRUDER_SPEED_MPS:
            fail(k, f"expected [min, max] with 0 < min <= max <= {MAX_INTRUDER_SPEED_MPS:g}")


def _check_observation(o: ObservationConfig, fail, label: str) -> None:
    if o.patch_cells % 2 == 0:
        fail("patch_cells", "expected an odd number")


def _check_coverage(c: CoverageConfig, fail, label: str) -> None:
    if c.redundant_window_s > c.revisit_window_s:
        fail("redundant_window_s", "expected <= revisit_window_s")


def _check_sensor(c: SensorConfig, fail, label: str) -> None:
    """The CNN's weights file must exist where the camera will load it (relative: from the current folder)."""
    if c.weights and c.kind == "camera" and c.detector == "cnn":
        try:
            found = Path(c.weights).is_file()
        except OSError:
            found = False
        if not found:
            fail("weights", f"no detector weights file at {_show(c.weights, 300)} (the camera's CNN loads it; "
                            "empty: the shipped weights)")


def _check_tracking(c: TrackingConfig, fail, label: str) -> None:
    if c.confirm_m > c.confirm_n:
        fail("confirm_m", f"expected <= confirm_n ({c.confirm_n}): hits are counted among the last confirm_n looks")


def _check_no_fly(z: NoFlyZone, fail, label: str) -> None:
    problem = polygon_problem(z.polygon)
    if problem:
        fail("polygon", problem)


def map_box(m: MapConfig) -> tuple[float, float, float, float]:
    """(x_lo, y_lo, x_hi, y_hi): a box that holds the map's grid whatever the border's phase
    (``twin.terrain`` computes the exact one, inside this)."""
    swing = 0.0 if m.border_shape == "straight" else m.border_amplitude_m
    return 0.0, -swing - 2 * m.cell_m, m.length_m, swing + m.depth_m + 2 * m.cell_m


def _boxes_meet(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def _check_map(m: MapConfig, fail, label: str) -> None:
    """Hot-spots on the border, zones and explicit bases on the map."""
    box = map_box(m)
    where = f"the map [{box[0]:.0f}, {box[2]:.0f}] x [{box[1]:.0f}, {box[3]:.0f}]"
    for i, e in enumerate(m.entry_points):
        if not 0.0 <= e.x_m <= m.length_m:
            fail(f"entry_points[{i}].x_m", f"expected within [0, {m.length_m}], got {e.x_m}")
    if m.entry_points and m.n_random_entry_points == 0 and sum(e.weight for e in m.entry_points) <= 0:
        fail("entry_points", "expected a positive total weight (all weights are 0 and n_random_entry_points = 0)")
    for i, z in enumerate(m.no_fly):
        xs, ys = [p[0] for p in z.polygon], [p[1] for p in z.polygon]
        if not _boxes_meet((min(xs), min(ys), max(xs), max(ys)), box):
            fail(f"no_fly[{i}].polygon", f"lies entirely outside {where}")
    for i, j in enumerate(m.jamming):
        (x, y), r = j.center, j.radius_m
        if not _boxes_meet((x - r, y - r, x + r, y + r), box):
            fail(f"jamming[{i}].center", f"the zone lies entirely outside {where}")
    for i, b in enumerate(m.bases):
        if not _boxes_meet((*b.position, *b.position), box):
            fail(f"bases[{i}].position", f"point {b.position} is outside {where}")


def polygon_problem(poly: tuple[tuple[float, float], ...]) -> str:
    """Why ``poly`` is no polygon ('' when it is one): too few distinct vertices, zero area, crossing edges.
    A vertex repeated next to itself (a closing vertex too) is ignored."""
    if len(poly) > MAX_POLYGON_VERTICES:
        return f"expected at most {MAX_POLYGON_VERTICES} vertices, got {len(poly)}"
    pts = [p for i, p in enumerate(poly) if p != poly[i - 1]]
    if len(set(pts)) < 3:
        return f"expected at least 3 distinct vertices, got {len(set(poly))}"
    edges = list(zip(pts, pts[1:] + pts[:1], strict=True))
    n = len(edges)
    for i in range(n):
        for j in range(i + 2, n - (i == 0)):
            if _segments_meet(*edges[i], *edges[j]):
                return f"expected a simple polygon, but its edges {i} and {j} cross or touch"
    xs, ys = [p[0] for p in pts], [p[1] for p in pts]
    area = 0.5 * abs(sum(x1 * y2 - x2 * y1 for (x1, y1), (x2, y2) in edges))
    span = max(max(xs) - min(xs), max(ys) - min(ys))
    if area <= 1e-9 * span * span:
        return "expected a polygon with an area (its vertices lie on one line)"
    return ""


def _orient(a, b, c) -> int:
    v = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    return (v > 0) - (v < 0)


def _segments_meet(a, b, c, d) -> bool:
    """Whether segments ab and cd share a point."""
    o1, o2, o3, o4 = _orient(a, b, c), _orient(a, b, d), _orient(c, d, a), _orient(c, d, b)
    if o1 != o2 and o3 != o4:
        return True

    def within(p, q, r):
        return min(p[0], q[0]) <= r[0] <= max(p[0], q[0]) and min(p[1], q[1]) <= r[1] <= max(p[1], q[1])

    return ((o1 == 0 and within(a, b, c)) or (o2 == 0 and within(a, b, d)) or (o3 == 0 and within(c, d, a))
            or (o4 == 0 and within(c, d, b)))


def estimate_memory_bytes(sc: Scenario) -> list[tuple[str, float, str]]:
    """Roughly what building and stepping the world allocates at its peak: (part, bytes, what sets it).
    Per-cell and per-pixel costs measured on the normal scenario (peak RSS after a reset and a step)."""
    m, o, n = sc.map, sc.observation, sc.swarm.n_drones
    x_lo, y_lo, x_hi, y_hi = map_box(m)
    rows, cols = math.ceil((y_hi - y_lo) / m.cell_m), math.ceil((x_hi - x_lo) / m.cell_m)
    kc = sc.comms.knowledge_cell_m
    kcells = math.ceil(rows * m.cell_m / kc) * math.ceil(cols * m.cell_m / kc)
    parts = [
        ("map grids", rows * cols * (8.0 * o.state_rows * o.state_cols + 100.0),
         f"{rows} x {cols} cells of map.cell_m = {m.cell_m:g} m: raise map.cell_m or reduce map.length_m, "
         "map.depth_m, map.border_amplitude_m"),
        ("knowledge maps", kcells * (8.0 * o.summary_rows * o.summary_cols + 32.0 * n + 16.0),
         f"{n} drones x {kcells} cells of comms.knowledge_cell_m = {kc:g} m: raise comms.knowledge_cell_m "
         "or lower swarm.n_drones"),
    ]
    if sc.sensor.kind == "camera":
        s, r = sc.sensor.texture_m_per_px, sc.sensor.resolution_px
        h, w = round(rows * m.cell_m / s), round(cols * m.cell_m / s)
        parts += [
            ("camera ground texture", 44.0 * h * w, f"{h} x {w} px of sensor.texture_m_per_px = {s:g} m: raise "
             "sensor.texture_m_per_px, reduce the map, or use sensor.kind = 'analytic'"),
            ("camera frames", 32.0 * n * r * r, f"{n} drones x {r} x {r} px: lower sensor.resolution_px or "
             "swarm.n_drones"),
        ]
    return parts


def memory_limit_bytes() -> float:
    """MEMORY_LIMIT_GIB, or the environment variable BORDERTWIN_MEMORY_LIMIT_GIB, in bytes."""
    text = os.environ.get("BORDERTWIN_MEMORY_LIMIT_GIB", "").strip()
    if not text:
        return MEMORY_LIMIT_GIB * 2**30
    try:
        gib = float(text)
    except ValueError:
        gib = math.nan
    if not (math.isfinite(gib) and gib > 0):
        raise ScenarioError(f"BORDERTWIN_MEMORY_LIMIT_GIB={_show(text)}: expected a number of GiB > 0")
    return gib * 2**30


def _check_scenario(sc: Scenario, fail, label: str) -> None:
    """A name that is safe in a file name, and a world that fits the memory limit (refused before allocating)."""
    if not NAME_RE.fullmatch(sc.name):
        fail("name", f"expected {NAME_RULE} (it names the output files), got {_show(sc.name)}")
    parts = estimate_memory_bytes(sc)
    total, limit = sum(b for _, b, _ in parts), memory_limit_bytes()
    if total > limit:
        part, size, hint = max(parts, key=lambda p: p[1])
        raise ScenarioError(
            f"{label}: the scenario needs about {total / 2**30:.1f} GiB of memory (limit {limit / 2**30:g} GiB, "
            f"BORDERTWIN_MEMORY_LIMIT_GIB), {size / 2**30:.1f} GiB of it for the {part}: {hint}"
        )


_RULES = {
    NoFlyZone: _check_no_fly,
    Obstacle: _check_obstacle,
    DroneConfig: _check_drone,
    IntruderConfig: _check_intruders,
    FailsafeConfig: _check_failsafe,
    ObservationConfig: _check_observation,
    CoverageConfig: _check_coverage,
    SensorConfig: _check_sensor,
    TrackingConfig: _check_tracking,
    MapConfig: _check_map,
    Scenario: _check_scenario,
}


def _finish(data: dict, text: str, label: str, path: Path | None) -> Scenario:
    sc = _build(Scenario, data, "", label)
    return dataclasses.replace(sc, source_text=text, source_path=str(path or label))


def load_scenario(name_or_path: str | Path, **overrides) -> Scenario:
    """Load a built-in scenario by name, or a TOML file by path, into a frozen Scenario.

    ``overrides`` take dotted keys (``**{"wind.mean_speed_mps": 8}``) or the
    aliases ``n_drones``, ``max_steps``, ``physics_substeps``, ``control_dt_s``.
    """
    data, text, label, path = _read(name_or_path)
    if "stages" in data:
        raise IsCurriculumError(f"{label}: is a curriculum (has [[stages]]); use twin.load_curriculum or a stage")
    data = _resolve_extends(data, label, path)
    data = _apply_dict_overrides(data, overrides, label)
    return _finish(data, text, label, path)


MAX_FOLDER_FILES = 10_000


def scenario_files(folder: str | Path) -> list[Path]:
    """The scenario files of a folder (its ``*.toml``, not its subfolders, sorted by name), such as
    ``bordertwin scenario generate --out DIR`` writes; a ScenarioError (one line) if there are none."""
    p = Path(folder)
    label = _label(p)
    if not p.is_dir():
        raise ScenarioError(f"{label}: no such folder")
    try:
        files = sorted(f for f in p.iterdir() if f.suffix == ".toml" and f.is_file())
    except OSError as e:
        raise ScenarioError(f"{label}: cannot list it ({e.strerror or e})") from None
    if not files:
        raise ScenarioError(f"{label}: a folder with no scenario files (*.toml) in it")
    if len(files) > MAX_FOLDER_FILES:
        raise ScenarioError(f"{label}: {len(files)} scenario files, at most {MAX_FOLDER_FILES} in one folder")
    return files


def _apply_dict_overrides(data: dict, overrides: dict, label: str) -> dict:
    data = copy.deepcopy(data)
    for key, value in overrides.items():
        dotted = ALIASES.get(key, key)
        parts = dotted.split(".")
        node = data
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ScenarioError(f"{label}: override {_show(key, 120)}: {_show(p)} is not a table")
        node[parts[-1]] = list(value) if isinstance(value, tuple) else value
    return data


def apply_overrides(scenario: Scenario, **overrides) -> Scenario:
    """Return a copy of ``scenario`` with dotted-key overrides applied and re-validated."""
    if not overrides:
        return scenario
    data = _to_dict(scenario)
    label = scenario.source_path or scenario.name
    data = _apply_dict_overrides(data, overrides, f"{label} (override)")
    sc = _build(Scenario, data, "", f"{label} (override)")
    return dataclasses.replace(sc, source_text=scenario.source_text, source_path=scenario.source_path)


def _to_dict(obj) -> Any:
    if dataclasses.is_dataclass(obj):
        return {
            f.name: _to_dict(getattr(obj, f.name))
            for f in dataclasses.fields(obj)
            if not f.metadata.get("internal")
        }
    if isinstance(obj, tuple):
        return [_to_dict(v) for v in obj]
    return obj


def scenario_to_dict(scenario: Scenario) -> dict:
    """The fully resolved scenario as plain data (what a recorder stores next to the file text)."""
    return _to_dict(scenario)


def load_curriculum(name_or_path: str | Path = "curriculum") -> Curriculum:
    """Load a curriculum file: ``[[stages]]`` each naming a ``scenario`` plus ``overrides``."""
    data, _text, label, path = _read(name_or_path)
    allowed = {"name", "description", "stages"}
    for k in data:
        if k not in allowed:
            raise ScenarioError(f"{label}: unknown key {_show(k, 120)} (expected one of: {', '.join(sorted(allowed))})")
    stages_raw = data.get("stages")
    if not isinstance(stages_raw, list) or not stages_raw:
        raise ScenarioError(f"{label}: key 'stages': expected a non-empty array of tables")
    stages = tuple(_stage(st, i, label, path) for i, st in enumerate(stages_raw))
    return Curriculum(str(data.get("name", label)), str(data.get("description", "")), stages)


STAGE_KEYS = ("min_episodes", "name", "overrides", "promote_metric", "scenario", "threshold")


def _stage(st: Any, i: int, label: str, path: Path | None) -> CurriculumStage:
    """One ``[[stages]]`` table of a curriculum file, its scenario loaded and validated."""
    key = f"stages[{i}]"

    def bad(k, expected, value):
        raise ScenarioError(f"{label}: key '{key}.{k}': expected {expected}, got {_show(value)}")

    if not isinstance(st, dict):
        raise ScenarioError(f"{label}: key '{key}': expected a table")
    for k in st:
        if k not in STAGE_KEYS:
            raise ScenarioError(
                f"{label}: unknown key {_show(f'{key}.{k}', 120)} (expected one of: {', '.join(STAGE_KEYS)})"
            )
    base, name, ov = st.get("scenario", "normal"), st.get("name", f"stage{i}"), st.get("overrides", {})
    thr, me, metric = st.get("threshold", 0.0), st.get("min_episodes", 1), st.get("promote_metric", "coverage_pct")
    if not isinstance(base, str):
        bad("scenario", "a scenario name or path", base)
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        bad("name", NAME_RULE, name)
    if not isinstance(ov, dict):
        bad("overrides", "a table of dotted keys", ov)
    if isinstance(thr, bool) or not isinstance(thr, int | float) or not math.isfinite(thr):
        bad("threshold", "a finite number", thr)
    if isinstance(me, bool) or not isinstance(me, int) or not 1 <= me <= 10**9:
        bad("min_episodes", "an integer in [1, 1e9]", me)
    if not isinstance(metric, str):
        bad("promote_metric", "a metric name", metric)
    try:
        sc = load_scenario(_sibling(path, base), **_flatten(ov))
    except ScenarioError as e:
        raise ScenarioError(f"{label}: key '{key}': {e}") from None
    sc = dataclasses.replace(sc, name=name)
    return CurriculumStage(name=name, scenario=sc, promote_metric=metric, threshold=float(thr), min_episodes=me)


def _sibling(path: Path | None, name: str) -> str:
    """A scenario named inside a file: a path (``.toml`` or with a ``/``) is taken relative to that file."""
    if path is not None and (name.endswith(".toml") or "/" in name) and "\x00" not in name:
        return str((path.parent / name).resolve())
    return name


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out
