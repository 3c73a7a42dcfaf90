"""The square nadir camera footprint, shared by coverage (:mod:`twin.sensing`), the camera
(:mod:`twin.camera`) and the planners' lane spacing (:mod:`agents.baselines`)."""

from __future__ import annotations

import numpy as np


def half_width_m(agl_m, fov_deg: float):
    """Half the side of the square nadir footprint at ``agl_m`` with a ``fov_deg`` field of view."""
    return np.maximum(agl_m, 0.0) * np.tan(np.deg2rad(fov_deg) / 2)
