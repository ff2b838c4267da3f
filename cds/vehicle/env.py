"""The highway-env environment, its observation, the rule features and the safety measures.

``make_env(config)`` builds the gymnasium environment with the observation set explicitly
(``cds.vehicle.spec.OBSERVATION``): a (vehicles x features) Kinematics matrix, ego first.
highway-env builds that matrix through pandas, about a quarter of a step here (profiled:
41 ms of 160 ms);
``FastKinematics`` computes the same numbers with numpy (tests/vehicle check it against
highway-env's ``KinematicObservation.observe`` called directly). The other hot spot is
``Road.neighbour_vehicles`` (every IDM vehicle looks for its leader and follower in its
lane and, for MOBIL, in the adjacent lanes: a Python loop over all vehicles per call,
about 40 % of a step); ``FastRoad`` does the same projection in numpy, with bit-identical
results (tests/vehicle replay whole episodes with both roads).

``rule_features(kin)`` turns a normalised kinematics matrix into the named, physical
features the distilled rule tree reads (``RULE_FEATURES``, units in ``RULE_UNITS``):
the ego speed and lane, the bumper-to-bumper gap to the nearest vehicle ahead in the ego
lane and its relative speed, and the gaps ahead in the left and right lanes.

``safety_measures(env)`` reads the simulator's true state (not the observation): time
headway and time to collision to the vehicle ahead in the ego lane (docs/vehicle.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from .config import VehicleConfig
from .spec import KINEMATIC_FEATURES, LANE_WIDTH, NO_VEHICLE_GAP, OBSERVATION, VEHICLE_LENGTH, denormalise

RULE_FEATURES = ("ego_speed", "lane", "front_gap", "front_rel_speed", "left_gap", "right_gap")
RULE_UNITS = ("m/s", "", "m", "m/s", "m", "m")
ERR_KIN_SHAPE = "kinematics: expected a ({n}, {f}) matrix (or a batch of them), got shape {shape}"


def vehicle_token_names(n: int) -> tuple[str, ...]:
    return ("ego",) + tuple(f"vehicle {i}" for i in range(1, n))


def input_feature_names(n: int) -> tuple[str, ...]:
    """Names of the flattened observation: ``ego.presence``, ``ego.x``, ... ``vehicle 4.vy``."""
    return tuple(f"{v}.{f}" for v in vehicle_token_names(n) for f in KINEMATIC_FEATURES)


# ----------------------------------------------------------------------------- the observation
def _fast_kinematics_class():
    # lazy: highway-env imports pygame and registers its environments; the rule features and the shield need neither
    from highway_env.envs.common.observation import KinematicObservation

    class FastKinematics(KinematicObservation):
        """``KinematicObservation`` with the pandas DataFrame replaced by numpy arrays.

        Same rows (ego, then the nearest vehicles), same relative coordinates, the same
        linear map to [-1, 1] and clipping, zero rows when fewer vehicles are near.
        Supports the settings ``OBSERVATION`` uses (explicit features_range, sorted order).
        """

        def observe(self) -> np.ndarray:
            if not self.env.road:
                return np.zeros(self.space().shape, dtype=np.float32)
            ego = self.observer_vehicle
            close = self.env.road.close_objects_to(
                ego, self.env.PERCEPTION_DISTANCE, count=self.vehicles_count - 1,
                see_behind=self.see_behind, sort=self.order == "sorted",
                vehicles_only=not self.include_obstacles)
            feats = self.features
            rows = np.zeros((self.vehicles_count, len(feats)), dtype=np.float64)
            ego_d = ego.to_dict()
            rows[0] = [ego_d[f] for f in feats]
            origin = None if self.absolute else ego_d
            for i, v in enumerate(close[-self.vehicles_count + 1:] if close else [], start=1):
                d = v.to_dict(None, observe_intentions=self.observe_intentions)
                if origin is not None:
                    for key in ("x", "y", "vx", "vy"):
                        d[key] -= origin[key]
                rows[i] = [d[f] for f in feats]
            n = 1 + (len(close[-self.vehicles_count + 1:]) if close else 0)
            if self.normalize:
                for j, f in enumerate(feats):
                    if f in self.features_range:
                        lo, hi = self.features_range[f]
                        col = -1.0 + 2.0 * (rows[:n, j] - lo) / (hi - lo)  # utils.lmap to [-1, 1]
                        rows[:n, j] = np.clip(col, -1, 1) if self.clip else col
            return rows.astype(np.float32)

    return FastKinematics


def _fast_road_class():
    # lazy: highway-env imports pygame and registers its environments; the rule features and the shield need neither
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import Road
    from highway_env.vehicle.objects import Landmark

    class FastRoad(Road):
        """``Road`` whose ``neighbour_vehicles`` projects the vehicles onto a straight lane with
        numpy instead of a Python loop over all vehicles per call (that loop was 40 % of a
        step here). While ``act`` runs (every vehicle picks its action; nobody moves) the
        projections of all vehicles onto each lane are computed once and shared.

        Bit-identical to highway-env's: the same calls as ``StraightLane.local_coordinates``
        (``np.dot`` of the 2-vectors, which a BLAS may compute with fused multiply-adds, so
        an elementwise x0 y0 + x1 y1 would differ in the last bit on such a machine), the
        same ``on_lane`` test (margin 1 m) and the same tie-breaking (the last of equal
        vehicles ahead, the first of equal vehicles behind, in ``vehicles + objects`` order).
        Other lane types and connected-lane search fall back to highway-env's loop.
        """

        _lane_cache: dict | None = None

        def act(self) -> None:
            self._lane_cache = {}
            try:
                super().act()
            finally:
                self._lane_cache = None

        def _projection(self, lane_index, lane):
            cache = self._lane_cache
            if cache is not None and lane_index in cache:
                return cache[lane_index]
            objs = [v for v in self.vehicles + self.objects if not isinstance(v, Landmark)]
            start, d, dl = lane.start, lane.direction, lane.direction_lateral
            s_v, lat_v = np.empty(len(objs)), np.empty(len(objs))
            for k, v in enumerate(objs):  # the very operations of StraightLane.local_coordinates
                delta = v.position - start
                s_v[k], lat_v[k] = np.dot(delta, d), np.dot(delta, dl)
            on = ((np.abs(lat_v) <= lane.width_at(0.0) / 2 + 1)
                  & (-lane.VEHICLE_LENGTH <= s_v) & (s_v < lane.length + lane.VEHICLE_LENGTH))
            entry = (objs, {id(v): i for i, v in enumerate(objs)}, s_v, on)
            if cache is not None:
                cache[lane_index] = entry
            return entry

        def neighbour_vehicles(self, vehicle, lane_index=None):
            lane_index = lane_index or vehicle.lane_index
            if not lane_index:
                return None, None
            lane = self.network.get_lane(lane_index)
            if type(lane) is not StraightLane or self.neighbour_vehicles_connected_lanes:
                return super().neighbour_vehicles(vehicle, lane_index)
            objs, index, s_v, on = self._projection(lane_index, lane)
            s = float(np.dot(vehicle.position - lane.start, lane.direction))
            on = on.copy()
            i = index.get(id(vehicle))
            if i is not None and objs[i] is vehicle:
                on[i] = False
            front = rear = None
            ahead = np.where(on & (s <= s_v), s_v, np.inf)
            j = int(ahead.argmin())
            if np.isfinite(ahead[j]):  # the loop keeps replacing on s_v <= s_front: the last of the nearest
                front = objs[int(np.flatnonzero(ahead == ahead[j])[-1])]
            behind = np.where(on & (s_v < s), s_v, -np.inf)
            j = int(behind.argmax())  # strict s_v > s_rear: the first of the nearest
            if np.isfinite(behind[j]):
                rear = objs[j]
            return front, rear

    return FastRoad


def make_env(config: VehicleConfig, *, render_mode: str | None = None, fast: bool = True):
    """The gymnasium environment of ``config`` with its observation set explicitly."""
    # lazy: highway-env imports pygame and registers its environments; the rule features and the shield need neither
    import highway_env  # noqa: F401  (registers the highway environments)

    env = gym.make(config.env_id, config=config.env_config, render_mode=render_mode)
    if fast:
        env = FastObservation(env)
    return env


class FastObservation(gym.Wrapper):
    """A gymnasium wrapper that swaps highway-env's Kinematics observer for
    ``FastKinematics`` and its ``Road`` for ``FastRoad`` after every reset (highway-env
    rebuilds both on reset); the simulation is unchanged (tests/vehicle)."""

    def __init__(self, env):
        super().__init__(env)
        self._cls = _fast_kinematics_class()
        self._road_cls = _fast_road_class()

    def _swap(self) -> np.ndarray:
        u = self.env.unwrapped
        if type(u.road) is self._road_cls.__mro__[1]:  # highway-env's own Road (not a subclass of it)
            u.road.__class__ = self._road_cls
        cfg = dict(u.config["observation"])
        cfg.pop("type", None)
        u.observation_type = self._cls(u, **cfg)
        return u.observation_type.observe()

    def reset(self, *, seed: int | None = None, options=None):
        _, info = self.env.reset(seed=seed, options=options)
        return self._swap(), info


def observe(env) -> np.ndarray:
    """The current Kinematics matrix of ``env`` (float32, vehicles x features)."""
    return env.unwrapped.observation_type.observe()


# ----------------------------------------------------------------------------- rule features
def rule_features(kin: np.ndarray, obs_config: dict | None = None) -> np.ndarray:
    """Named physical features (``RULE_FEATURES``) of kinematics matrices.

    ``kin``: (V, 5) or (N, V, 5), normalised as ``OBSERVATION`` says (ego row absolute,
    others relative to it). Returns float64 (N, 6) (or (6,)):

    * ego_speed: the ego's vx (m/s); lane: round(ego y / 4 m) (0 = leftmost);
    * front_gap: x - 5 m (bumper to bumper) of the nearest present vehicle with x > 0 and
      |y| < 2 m (half a lane: the ego lane), or 100 m if there is none;
      front_rel_speed: that vehicle's vx relative to the ego (m/s; < 0: closing in), 0
      if there is none;
    * left_gap / right_gap: the same gap in the lane at y = -4 m / +4 m; 0 where that lane
      does not exist (the ego is in the leftmost / rightmost of ``lanes`` lanes).
    """
    obs_config = obs_config or OBSERVATION
    kin = np.asarray(kin)
    single = kin.ndim == 2
    if single:
        kin = kin[None]
    V, nf = obs_config["vehicles_count"], len(KINEMATIC_FEATURES)
    if kin.ndim != 3 or kin.shape[1:] != (V, nf):
        raise ValueError(ERR_KIN_SHAPE.format(n=V, f=nf, shape=kin.shape if not single else kin.shape[1:]))
    d = denormalise(kin, obs_config)
    lanes = int(round((obs_config["features_range"]["y"][1]) / LANE_WIDTH))  # y range = lanes x 4 m
    ego_speed = d["vx"][:, 0]
    lane = np.rint(d["y"][:, 0] / LANE_WIDTH)
    present = kin[:, 1:, 0] > 0.5
    x, y, vx = d["x"][:, 1:], d["y"][:, 1:], d["vx"][:, 1:]

    def ahead(offset: float) -> tuple[np.ndarray, np.ndarray]:
        ok = present & (x > 0) & (np.abs(y - offset) < LANE_WIDTH / 2)
        dist = np.where(ok, x, np.inf)
        j = dist.argmin(axis=1)
        rows = np.arange(len(kin))
        has = np.isfinite(dist[rows, j])
        gap = np.where(has, dist[rows, j] - VEHICLE_LENGTH, NO_VEHICLE_GAP)
        rel = np.where(has, vx[rows, j], 0.0)
        return gap, rel

    front_gap, front_rel = ahead(0.0)
    left_gap, _ = ahead(-LANE_WIDTH)
    right_gap, _ = ahead(LANE_WIDTH)
    left_gap = np.where(lane <= 0, 0.0, left_gap)
    right_gap = np.where(lane >= lanes - 1, 0.0, right_gap)
    out = np.stack([ego_speed, lane, front_gap, front_rel, left_gap, right_gap], axis=1)
    return out[0] if single else out


# ----------------------------------------------------------------------------- safety measures
@dataclass(frozen=True)
class SafetyThresholds:
    """A step is safe when the time headway is at least ``thw_s`` AND the time to collision
    at least ``ttc_s`` (docs/vehicle.md); a crashed step is never safe."""

    thw_s: float = 1.0
    ttc_s: float = 3.0


def headway_ttc(gap_m: float, ego_speed: float, lead_speed: float) -> tuple[float, float]:
    """(time headway, time to collision) in s: gap / ego speed, and gap / closing speed
    when the ego is closing in (ego faster than the lead), else +inf."""
    thw = gap_m / ego_speed if ego_speed > 0 else math.inf
    closing = ego_speed - lead_speed
    ttc = gap_m / closing if closing > 0 else math.inf
    return max(thw, 0.0), max(ttc, 0.0)


def safety_measures(env) -> tuple[float, float, float]:
    """(gap m, THW s, TTC s) to the vehicle ahead in the ego lane, from the simulator's true
    state; (inf, inf, inf) when there is none."""
    u = env.unwrapped
    ego = u.vehicle
    front, _ = u.road.neighbour_vehicles(ego, ego.lane_index)
    if front is None:
        return math.inf, math.inf, math.inf
    gap = ego.lane_distance_to(front) - VEHICLE_LENGTH
    thw, ttc = headway_ttc(gap, float(ego.speed), float(front.speed))
    return float(gap), thw, ttc


def add_sensor_noise(kin: np.ndarray, level: float, rng: np.random.Generator) -> np.ndarray:
    """Multiplicative sensor noise: each x, y, vx, vy of a present vehicle becomes
    value * (1 + level * N(0, 1)) (relative error ``level``, e.g. 0.05 = 5 %), clipped
    to [-1, 1]; presence and empty rows unchanged."""
    if level <= 0:
        return kin
    out = np.array(kin, dtype=np.float32, copy=True)
    present = out[:, 0] > 0.5
    noise = 1.0 + level * rng.standard_normal((out.shape[0], out.shape[1] - 1))
    out[present, 1:] = np.clip(out[present, 1:] * noise[present], -1.0, 1.0)
    return out


def drive_ego_by_idm(env) -> None:
    """Replace the ego vehicle by highway-env's ``IDMVehicle`` at the same state (IDM
    longitudinal control, MOBIL lane changes; it ignores the actions passed to ``step``)."""
    # lazy: highway-env imports pygame and registers its environments; the rule features and the shield need neither
    from highway_env.vehicle.behavior import IDMVehicle

    u = env.unwrapped
    ego = u.vehicle
    idm = IDMVehicle.create_from(ego)
    idm.target_speed = float(u.config["reward_speed_range"][1])  # aim for the top rewarded speed
    u.road.vehicles[u.road.vehicles.index(ego)] = idm
    u.controlled_vehicles = [idm]  # env.vehicle, the observer and the rewards follow it
