"""The one type through which recorders, metrics and replay see the twin.

Each env step emits one :class:`StepRecord`; :meth:`twin.env.BorderEnv.episode_header`
gives the :class:`EpisodeHeader` with everything static. Arrays are copies owned
by the record (safe to keep). Units are SI, times are simulation seconds since
the episode start.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Event kinds, shared by recorders, audit and metrics.
EVENT_KINDS = (
    "spawn",  # intruder entered the corridor
    "exit",  # intruder left the corridor (crossed or turned back)
    "detection",  # first true alert on an intruder
    "false_alarm",  # alert that matched no intruder
    "failure",  # drone lost to a hardware failure (scheduled or random)
    "battery_empty",
    "crash",  # drone-drone, obstacle or terrain collision
    "jam_enter",
    "jam_leave",
    "comms_loss",  # drone heard no peer although it broadcast and peers were in range
    "dock",
    "undock",
    "no_fly_enter",
    "landed_out",  # the autopilot landed the drone away from a base (critical battery): out, not crashed
    "wind_warning",  # mean wind at the drone x the gust factor above its top airspeed
    "failsafe_return",  # the autopilot flies the drone home (text: why)
    "failsafe_land",  # the autopilot lands the drone in place (text: why)
    "failsafe_hold",  # the autopilot hovers the drone in place (text: why)
    "link_lost",  # no ground-station link for longer than the failsafe timeout
    "geofence",  # the drone reached the map's edge
    "battery_low",  # low-battery warning (failsafe action "warn")
    "track_new",  # a tentative track started from a detection nobody's picture explained (track: its id)
    "track_confirmed",  # a track passed confirmation: it is an alert (intruder: the matched one, -1 false)
    "track_rejected",  # a track judged a static object (decoy) by its behaviour over time
    "track_lost",  # a track that was looked for and not found, or not seen for too long
)
TRACK_STATES = ("tentative", "confirmed", "lost", "rejected")  # values of StepRecord.track_state, by index

ACTIVE, FAILED, BATTERY_EMPTY, CRASHED, LANDED_OUT = 0, 1, 2, 3, 4  # values of StepRecord.status
DRONE_STATUS = ("active", "failed", "battery_empty", "crashed", "landed_out")  # their names, by value
LOSS_KINDS = ("failure", "crash", "battery_empty", "landed_out")  # events that end a drone's mission
FAILSAFE_KINDS = ("failsafe_return", "failsafe_land", "failsafe_hold", "link_lost", "geofence", "wind_warning",
                  "battery_low")  # the autopilot's interventions and warnings (audit lists them)
NEVER_S = -1e9  # last-seen time of a cell never seen (coverage grids and knowledge)


@dataclass(frozen=True)
class Event:
    t_s: float
    kind: str
    drone: int = -1
    intruder: int = -1
    x_m: float = float("nan")
    y_m: float = float("nan")
    text: str = ""
    track: int = -1  # track id (twin.tracking) for track_* events and alerts, -1 otherwise


@dataclass(frozen=True)
class EpisodeHeader:
    """Static facts of an episode: what a reader needs besides the steps."""

    scenario_name: str
    scenario_text: str
    scenario_path: str
    seed: int
    n_drones: int
    control_dt_s: float
    physics_substeps: int
    max_steps: int
    bounds_m: tuple[float, float, float, float]
    border_xy: np.ndarray
    corridor_cells: int
    cell_m: float
    corridor_area_km2: float
    base_xy: np.ndarray
    no_fly_polygons: tuple[np.ndarray, ...]
    jam_center: np.ndarray
    jam_radius_m: np.ndarray
    decoy_xy: np.ndarray
    emitter_xy: np.ndarray
    revisit_window_s: float
    hover_power_w: float
    battery_capacity_wh: float
    match_radius_m: float = float("nan")  # sensor.match_radius_m (NaN: a file from before it was recorded)
    fov_deg: float = float("nan")  # sensor.fov_deg, the camera footprint's (NaN: a file from before it was recorded)


@dataclass(frozen=True)
class StepRecord:
    """Everything that happened in one control step, after the step."""

    step: int  # 1-based index of the completed step
    t_s: float  # simulation time at the end of the step
    # drones, indexed 0..n_drones-1 for the whole episode
    pos_m: np.ndarray  # (N, 2)
    vel_mps: np.ndarray  # (N, 2)
    alt_msl_m: np.ndarray  # (N,)
    agl_m: np.ndarray  # (N,)
    battery_wh: np.ndarray  # (N,)
    energy_used_wh: np.ndarray  # (N,) drawn this step
    status: np.ndarray  # (N,) int8 index into DRONE_STATUS
    scanning: np.ndarray  # (N,) bool
    broadcasting: np.ndarray  # (N,) bool
    docked: np.ndarray  # (N,) bool
    jammed: np.ndarray  # (N,) float, link-drop probability from jamming
    actions: np.ndarray  # (N, 5) float32, the action applied (zeros for lost drones)
    rewards: np.ndarray  # (N,) float, final per-drone reward
    reward_terms: dict[str, np.ndarray]  # name -> (N,) component before team sharing
    # ground truth
    intruder_id: np.ndarray  # (I,) ids of intruders in the corridor now
    intruder_xy: np.ndarray  # (I, 2)
    intruder_kind: np.ndarray  # (I,) 0 foot, 1 vehicle
    intruder_detected: np.ndarray  # (I,) bool
    # alerts raised this step
    alert_xy: np.ndarray  # (A, 2)
    alert_drone: np.ndarray  # (A,)
    alert_intruder: np.ndarray  # (A,) matched intruder id or -1 (false alarm)
    alert_first: np.ndarray  # (A,) bool, first true alert on that intruder
    # coverage truth
    coverage_frac: float  # corridor cells seen within the revisit window
    new_cells: int
    idleness_mean_s: float  # mean over corridor cells of time since last seen
    idleness_max_s: float
    events: tuple[Event, ...] = field(default=())
    coverage_last_seen: np.ndarray | None = None  # (rows, cols) float32, only when asked for
    camera_frames: dict[int, np.ndarray] | None = None  # drone -> (H, W) uint8 frame, camera sensor, when asked for
    # tracks (twin.tracking) after this step: every live track, tentative or confirmed
    track_id: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (T,)
    track_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (T, 2) estimated ground position
    track_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))  # (T, 2, 2) its covariance, m^2
    track_state: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))  # (T,) index into TRACK_STATES
    track_intruder: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (T,) truth match or -1
