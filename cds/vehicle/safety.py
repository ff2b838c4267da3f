"""The hybrid's safety shield in the vehicle domain: readable rules on what the car observes.

The clinical hybrid masks actions that break a written safety rule before its greedy
choice (``cds.simulator.safety.shield``); the vehicle hybrid does the same with driving
rules. Each rule reads the observed kinematics matrix (the model's own input, in physical
units) and says which meta-actions are unsafe in that state:

* ``faster_when_close``: no FASTER when the vehicle ahead in the ego lane is less than
  ``faster_headway_s`` ahead at the ego's speed (gap < faster_headway_s x v) or the time to
  collision with it is below ``faster_ttc_s``;
* ``keep_speed_when_closing``: no IDLE or FASTER (nor a lane change off the road, which
  highway-env executes as IDLE) when that gap is below ``keep_headway_s`` x v or the time
  to collision is below ``keep_ttc_s``: brake or change lanes;
* ``lane_change_into_traffic``: no change into a lane where an observed vehicle is
  alongside or up to ``change_behind_m`` behind, or ahead with a gap under ``change_gap_m``
  or a time to collision under ``change_ttc_s``.

SLOWER is never masked, so at least one action is always allowed. The gap is bumper to
bumper (centre distance along x minus one vehicle length); the time to collision is
gap / closing speed when the ego is closing in, else infinite (as ``env.headway_ttc``).
Vehicles further than ``change_behind_m`` behind are not observed (``see_behind=False``),
which is why the lane-change rule cannot look further back.

``shield(q, kin)`` is the greedy action over the allowed actions and whether that changed
the network's choice; ``violations(kin, action)`` names the rules an action breaks.
"""

from __future__ import annotations

import numpy as np

from .spec import (
    ACTION_LABELS,
    DEFAULT_SETTINGS,
    LANE_WIDTH,
    OBSERVATION,
    VEHICLE_LENGTH,
    ShieldSettings,
    denormalise,
)

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(len(ACTION_LABELS))


def rule_texts(s: ShieldSettings = DEFAULT_SETTINGS) -> dict[str, str]:
    """The rules as a driver would read them, with the thresholds of ``s``."""
    return {
        "faster_when_close": (f"No FASTER when the vehicle ahead in the lane is closer than {s.faster_headway_s:g} s "
                              f"at the ego's speed or the time to collision is under {s.faster_ttc_s:g} s."),
        "keep_speed_when_closing": (f"No IDLE or FASTER when the vehicle ahead in the lane is closer than "
                                    f"{s.keep_headway_s:g} s at the ego's speed or the time to collision is under "
                                    f"{s.keep_ttc_s:g} s: brake or change lanes."),
        "lane_change_into_traffic": (f"No lane change into a lane with a vehicle alongside or up to "
                                     f"{s.change_behind_m:g} m behind, or one ahead with a gap under "
                                     f"{s.change_gap_m:g} m or a time to collision under {s.change_ttc_s:g} s."),
    }


RULE_NAMES = tuple(rule_texts())


def _lanes(obs_config: dict) -> int:
    return int(round(obs_config["features_range"]["y"][1] / LANE_WIDTH))  # y range = lanes x 4 m (env.py)


def lane_traffic(kin: np.ndarray, obs_config: dict | None = None) -> dict[str, np.ndarray]:
    """Per state, for the lanes at offsets -1, 0, +1 (left, ego, right; columns 0..2):
    ``gap`` to the nearest observed vehicle ahead (m, inf if none), ``ttc`` to it (s, inf
    if not closing in), ``behind`` (the x of the nearest observed vehicle at x <= 0 in that lane, m, -inf if none:
    alongside or behind the ego), and
    ``speed`` / ``lane`` / ``exists`` (the target lane is on the road)."""
    obs_config = obs_config or OBSERVATION
    kin = np.asarray(kin, dtype=np.float64)
    if kin.ndim == 2:
        kin = kin[None]
    d = denormalise(kin, obs_config)
    v = d["vx"][:, 0]
    lane = np.rint(d["y"][:, 0] / LANE_WIDTH)
    present = kin[:, 1:, 0] > 0.5
    x, y, vx = d["x"][:, 1:], d["y"][:, 1:], d["vx"][:, 1:]
    n = len(kin)
    gap = np.full((n, 3), np.inf)
    ttc = np.full((n, 3), np.inf)
    behind = np.full((n, 3), -np.inf)  # x of the nearest observed vehicle at x <= 0 in the lane
    rows = np.arange(n)
    for col, off in enumerate((-LANE_WIDTH, 0.0, LANE_WIDTH)):
        in_lane = present & (np.abs(y - off) < LANE_WIDTH / 2)
        ahead = in_lane & (x > 0)
        dist = np.where(ahead, x, np.inf)
        j = dist.argmin(axis=1)
        has = np.isfinite(dist[rows, j])
        g = np.where(has, dist[rows, j] - VEHICLE_LENGTH, np.inf)
        closing = np.where(has, -vx[rows, j], 0.0)  # ego speed minus the lead's
        gap[:, col] = g
        with np.errstate(divide="ignore", invalid="ignore"):
            ttc[:, col] = np.where(has & (closing > 0), np.maximum(g, 0.0) / closing, np.inf)
        behind[:, col] = np.where(in_lane & (x <= 0), x, -np.inf).max(axis=1)
    lanes = _lanes(obs_config)
    exists = np.stack([lane > 0, np.ones(n, bool), lane < lanes - 1], axis=1)
    return {"gap": gap, "ttc": ttc, "behind": behind, "speed": v, "lane": lane, "exists": exists}


def rule_masks(kin: np.ndarray, settings: ShieldSettings = DEFAULT_SETTINGS,
               obs_config: dict | None = None) -> dict[str, np.ndarray]:
    """For each rule, bool (N, 5): True where the action breaks it in that state."""
    s = settings
    t = lane_traffic(kin, obs_config)
    v = np.maximum(t["speed"], 0.0)
    gap, ttc, behind, exists = t["gap"], t["ttc"], t["behind"], t["exists"]
    n = len(v)
    close_faster = (gap[:, 1] < s.faster_headway_s * v) | (ttc[:, 1] < s.faster_ttc_s)
    close_keep = (gap[:, 1] < s.keep_headway_s * v) | (ttc[:, 1] < s.keep_ttc_s)
    blocked = (behind >= -s.change_behind_m) | (gap < s.change_gap_m) | (ttc < s.change_ttc_s)  # (N, 3)
    out = {name: np.zeros((n, len(ACTION_LABELS)), bool) for name in RULE_NAMES}
    out["faster_when_close"][:, FASTER] = close_faster
    keep = out["keep_speed_when_closing"]
    keep[:, IDLE] = keep[:, FASTER] = close_keep
    keep[:, LANE_LEFT] = close_keep & ~exists[:, 0]  # off the road: executed as IDLE
    keep[:, LANE_RIGHT] = close_keep & ~exists[:, 2]
    change = out["lane_change_into_traffic"]
    change[:, LANE_LEFT] = exists[:, 0] & blocked[:, 0]
    change[:, LANE_RIGHT] = exists[:, 2] & blocked[:, 2]
    return out


def unsafe_mask(kin: np.ndarray, settings: ShieldSettings = DEFAULT_SETTINGS,
                obs_config: dict | None = None, *, masks: dict | None = None) -> np.ndarray:
    """Bool (N, 5): True where the action breaks any rule (SLOWER never does). ``masks``:
    ``rule_masks`` already computed for ``kin`` (the rules are then not evaluated again)."""
    masks = rule_masks(kin, settings, obs_config) if masks is None else masks
    return np.logical_or.reduce(list(masks.values()))


def shield(q_values: np.ndarray, kin: np.ndarray, settings: ShieldSettings = DEFAULT_SETTINGS,
           obs_config: dict | None = None, *, masks: dict | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(actions, overridden, unsafe): the greedy action over the allowed actions, whether it
    differs from the plain greedy one, and the (N, 5) unsafe mask (``masks`` as in ``unsafe_mask``)."""
    q = np.asarray(q_values, dtype=np.float64)
    unsafe = unsafe_mask(kin, settings, obs_config, masks=masks)
    greedy = q.argmax(axis=1)
    actions = np.where(unsafe, -np.inf, q).argmax(axis=1)
    return actions, actions != greedy, unsafe


def violations(kin: np.ndarray, actions: np.ndarray, settings: ShieldSettings = DEFAULT_SETTINGS,
               obs_config: dict | None = None, *, masks: dict | None = None) -> list[tuple[str, ...]]:
    """The rules each state's action breaks (one tuple of rule names per state; ``masks`` as
    in ``unsafe_mask``)."""
    masks = rule_masks(kin, settings, obs_config) if masks is None else masks
    a = np.asarray(actions, dtype=np.int64)
    return [tuple(name for name in RULE_NAMES if masks[name][i, a[i]]) for i in range(len(a))]
