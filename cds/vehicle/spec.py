"""The vehicle domain's fixed vocabulary: the observation, the meta-actions, the road geometry
and the shield's thresholds.

A leaf module: it imports nothing else from cds, so that the config, the environment and the
safety shield can all read it without importing each other.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

KINEMATIC_FEATURES = ("presence", "x", "y", "vx", "vy")
VEHICLES_COUNT = 5  # observed vehicles: the ego vehicle first, then the 4 nearest

# The observation, set explicitly (highway-env's own defaults would depend on the road):
# rows are vehicles (ego first, then the nearest, sorted by distance), columns
# KINEMATIC_FEATURES; x, y, vx, vy relative to the ego vehicle (its own row absolute),
# mapped linearly from features_range to [-1, 1] and clipped.
OBSERVATION = {
    "type": "Kinematics",
    "vehicles_count": VEHICLES_COUNT,
    "features": list(KINEMATIC_FEATURES),
    "features_range": {"x": [-100.0, 100.0], "y": [-12.0, 12.0], "vx": [-40.0, 40.0], "vy": [-40.0, 40.0]},
    "absolute": False,
    "normalize": True,
    "clip": True,
    "order": "sorted",
    "see_behind": False,
    "observe_intentions": False,
}
ACTION_LABELS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")  # DiscreteMetaAction
VEHICLE_LENGTH = 5.0  # m, highway-env's Vehicle.LENGTH
LANE_WIDTH = 4.0  # m, highway-env's AbstractLane.DEFAULT_WIDTH
NO_VEHICLE_GAP = 100.0  # m: the gap reported when no vehicle is observed ahead (the x range)


@dataclass(frozen=True)
class ShieldSettings:
    """The thresholds of the shield's rules (``cds.vehicle.safety``): headways and times in s, gaps in m."""

    faster_headway_s: float = 2.0
    faster_ttc_s: float = 6.0
    keep_headway_s: float = 1.0
    keep_ttc_s: float = 3.0
    change_gap_m: float = 5.0
    change_ttc_s: float = 3.0
    change_behind_m: float = 5.0

    def to_dict(self) -> dict:
        return asdict(self)


DEFAULT_SETTINGS = ShieldSettings()


def denormalise(kin: np.ndarray, config_obs: dict) -> dict[str, np.ndarray]:
    """Physical units of normalised kinematics (..., V, 5): one array per ``KINEMATIC_FEATURES`` name."""
    rng = config_obs["features_range"]
    out = {}
    for j, f in enumerate(KINEMATIC_FEATURES):
        col = kin[..., j].astype(np.float64)
        if f in rng:
            lo, hi = rng[f]
            col = lo + (col + 1.0) * (hi - lo) / 2.0  # inverse of the linear map to [-1, 1]
        out[f] = col
    return out
