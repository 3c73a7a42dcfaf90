"""Battery power of a rotary-wing drone.

Propulsion follows Zeng, Xu & Zhang, "Energy Minimization for Wireless
Communication With Rotary-Wing UAV", IEEE Trans. Wireless Commun. 18(4), 2019,
eq. (12): for forward airspeed V,

    P(V) = P0 (1 + 3 V^2 / U_tip^2)
         + Pi (sqrt(1 + V^4 / (4 v0^4)) - V^2 / (2 v0^2))^(1/2)
         + 1/2 d0 rho s A V^3,

with blade-profile power P0 = delta/8 rho s A Omega^3 R^3, induced hover power
Pi = (1 + k) W^(3/2) / sqrt(2 rho A), mean induced velocity v0 = sqrt(W / (2 rho A)),
and the fuselage term written with the equivalent flat-plate area S_FP = d0 s A.
A multirotor is treated as one equivalent rotor of the total disk area.
Shaft power is divided by a powertrain efficiency to get battery power; climbing
adds the potential-energy rate W * climb / efficiency (descent recovers nothing),
and camera, radio and avionics draw constant loads.

Defaults (``DroneConfig``) are a DJI Mavic 3 Enterprise; with them hover draws
about 113 W and 77 Wh last about 41 min against the spec sheet's 42 min.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from twin.config import DroneConfig

AIR_DENSITY_KGPM3 = 1.225  # ISA sea level
GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True)
class RotorPowerModel:
    blade_profile_w: float  # P0
    induced_w: float  # Pi
    tip_speed_mps: float  # U_tip
    induced_velocity_mps: float  # v0
    parasite_coeff: float  # 1/2 rho S_FP, so parasite power = coeff * V^3
    weight_n: float
    efficiency: float
    avionics_w: float
    camera_w: float
    radio_w: float

    @classmethod
    def from_config(cls, d: DroneConfig, rho: float = AIR_DENSITY_KGPM3) -> RotorPowerModel:
        area = d.rotor_count * np.pi * d.rotor_radius_m**2
        weight = d.mass_kg * GRAVITY_MPS2
        tip = d.rotor_angular_velocity_radps * d.rotor_radius_m
        return cls(
            blade_profile_w=d.profile_drag_coeff / 8 * rho * d.rotor_solidity * area * tip**3,
            induced_w=float((1 + d.induced_power_correction) * weight**1.5 / np.sqrt(2 * rho * area)),
            tip_speed_mps=tip,
            induced_velocity_mps=float(np.sqrt(weight / (2 * rho * area))),
            parasite_coeff=0.5 * rho * d.flat_plate_area_m2,
            weight_n=weight,
            efficiency=d.powertrain_efficiency,
            avionics_w=d.avionics_power_w,
            camera_w=d.camera_power_w,
            radio_w=d.radio_power_w,
        )

    def shaft_power_w(self, airspeed_mps):
        v = np.asarray(airspeed_mps, dtype=float)
        v0 = self.induced_velocity_mps
        blade = self.blade_profile_w * (1 + 3 * v**2 / self.tip_speed_mps**2)
        induced = self.induced_w * np.sqrt(np.maximum(np.sqrt(1 + v**4 / (4 * v0**4)) - v**2 / (2 * v0**2), 0.0))
        return blade + induced + self.parasite_coeff * v**3

    def battery_power_w(self, airspeed_mps, climb_mps=0.0, scanning=False, radio=False):
        """Electrical power drawn while airborne (vectorised over drones)."""
        climb = np.maximum(np.asarray(climb_mps, dtype=float), 0.0)
        mech = self.shaft_power_w(airspeed_mps) + self.weight_n * climb
        return (
            mech / self.efficiency
            + self.avionics_w
            + self.camera_w * np.asarray(scanning, dtype=float)
            + self.radio_w * np.asarray(radio, dtype=float)
        )

    @functools.cached_property
    def hover_power_w(self) -> float:
        """Battery power in a hover (W), computed once per model (the env's energy term reads it every step)."""
        return float(self.battery_power_w(0.0))

    def endurance_s(self, capacity_wh: float, airspeed_mps: float = 0.0) -> float:
        return capacity_wh * 3600.0 / float(self.battery_power_w(airspeed_mps))
