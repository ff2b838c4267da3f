import math

import numpy as np
import pytest

from cds.vehicle.config import VehicleConfig, vehicle_preset
from cds.vehicle.env import (
    NO_VEHICLE_GAP,
    RULE_FEATURES,
    add_sensor_noise,
    headway_ttc,
    input_feature_names,
    make_env,
    rule_features,
)
from cds.vehicle.spec import OBSERVATION


def _row(x=0.0, y=0.0, vx=0.0, vy=0.0, present=1.0):
    """One kinematics row in physical units, normalised as OBSERVATION says."""
    return [present, x / 100.0, y / 12.0, vx / 40.0, vy / 40.0]


def test_rule_features_by_hand():
    kin = np.array([
        [1.0, 1.0, 4.0 / 12.0, 25.0 / 40.0, 0.0],  # ego: lane 1 (y = 4 m), 25 m/s (x clipped at 1)
        _row(x=30.0, y=0.0, vx=-5.0),  # ahead, same lane: gap 30 - 5 = 25 m, 5 m/s slower
        _row(x=50.0, y=0.5, vx=2.0),  # same lane (|y| < 2 m) but farther
        _row(x=20.0, y=-4.0),  # ahead in the left lane: gap 15 m
        _row(x=-10.0, y=4.0),  # behind in the right lane: not ahead
    ], dtype=np.float32)
    f = dict(zip(RULE_FEATURES, rule_features(kin)))
    assert f["ego_speed"] == pytest.approx(25.0, abs=1e-5)
    assert f["lane"] == 1
    assert f["front_gap"] == pytest.approx(25.0, abs=1e-4)
    assert f["front_rel_speed"] == pytest.approx(-5.0, abs=1e-5)
    assert f["left_gap"] == pytest.approx(15.0, abs=1e-4)
    assert f["right_gap"] == NO_VEHICLE_GAP


def test_rule_features_edges_absent_rows_and_lane_borders():
    kin = np.array([
        [1.0, 1.0, 0.0, 20.0 / 40.0, 0.0],  # ego in lane 0 (leftmost): no left lane
        _row(x=12.0, y=0.0, vx=1.0, present=0.0),  # absent row: ignored even though "ahead"
        _row(x=40.0, y=4.0),  # right lane: gap 35 m
        [0.0] * 5,
        [0.0] * 5,
    ], dtype=np.float32)
    f = dict(zip(RULE_FEATURES, rule_features(kin)))
    assert f["lane"] == 0 and f["left_gap"] == 0.0
    assert f["front_gap"] == NO_VEHICLE_GAP and f["front_rel_speed"] == 0.0
    assert f["right_gap"] == pytest.approx(35.0, abs=1e-4)
    batch = rule_features(np.stack([kin, kin]))
    assert batch.shape == (2, len(RULE_FEATURES))
    with pytest.raises(ValueError, match="kinematics: expected a"):
        rule_features(np.zeros((4, 5)))


def test_feature_names():
    names = input_feature_names(5)
    assert len(names) == 25 and names[0] == "ego.presence" and names[-1] == "vehicle 4.vy"


def test_headway_and_ttc_by_hand():
    assert headway_ttc(20.0, 20.0, 15.0) == (1.0, 4.0)  # 20 m at 20 m/s; closing at 5 m/s
    thw, ttc = headway_ttc(20.0, 20.0, 25.0)  # the lead pulls away: no collision course
    assert thw == 1.0 and math.isinf(ttc)


def test_sensor_noise_is_relative_and_spares_presence_and_empty_rows():
    kin = np.array([_row(x=10, y=4, vx=20), _row(x=30, vx=-2), [0.0] * 5], dtype=np.float32)
    assert add_sensor_noise(kin, 0.0, np.random.default_rng(0)) is kin
    noisy = add_sensor_noise(kin, 0.1, np.random.default_rng(0))
    eps = np.random.default_rng(0).standard_normal((3, 4))
    np.testing.assert_allclose(noisy[:2, 1:], kin[:2, 1:] * (1 + 0.1 * eps[:2]), rtol=1e-6)
    np.testing.assert_array_equal(noisy[:, 0], kin[:, 0])
    np.testing.assert_array_equal(noisy[2], 0.0)


def test_config_rejects_unknown_keys_and_round_trips():
    cfg = vehicle_preset("default", algo="ddqn", steps=500)
    assert VehicleConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="VehicleConfig: unknown key 'stepz'"):
        VehicleConfig.from_dict({**cfg.to_dict(), "stepz": 1})
    with pytest.raises(ValueError, match="Kinematics"):
        VehicleConfig(env_config={"observation": {"type": "GrayscaleObservation"}})
    assert cfg.epsilon(0) == 1.0 and cfg.epsilon(250) == pytest.approx(0.01) and cfg.epsilon(499) == pytest.approx(0.01)
    assert cfg.epsilon(125) == pytest.approx(1.0 + 0.5 * (0.01 - 1.0))
    assert cfg.learner.network.token_size == 5 and cfg.learner.network.query == "first"
    paper = vehicle_preset("paper", steps=100).learner
    assert (paper.lr, paper.network.d_model, paper.network.n_heads, paper.per_beta0) == (3e-5, 128, 12, 0.7)
    assert paper.network.token_size == 5


def test_fast_kinematics_matches_highway_env():
    from highway_env.envs.common.observation import KinematicObservation

    cfg = vehicle_preset("default")
    env = make_env(cfg)
    kwargs = {k: v for k, v in OBSERVATION.items() if k != "type"}
    try:
        for seed in (0, 1):
            obs, _ = env.reset(seed=seed)
            for t in range(4):
                ref = KinematicObservation(env.unwrapped, **kwargs).observe()
                np.testing.assert_allclose(obs, ref, atol=1e-6)
                assert obs.shape == (5, 5) and obs.dtype == np.float32
                obs, *_ = env.step(3 if t % 2 else 0)
    finally:
        env.close()


def test_fast_road_projections_are_bit_identical_to_local_coordinates():
    # the lane projections FastRoad shares between vehicles are highway-env's own numbers, to the last bit
    env = make_env(vehicle_preset("default"))
    try:
        env.reset(seed=5)
        for t in range(6):
            road = env.unwrapped.road
            assert type(road).__name__ == "FastRoad"
            for lane_index in road.network.lanes_dict():
                lane = road.network.get_lane(lane_index)
                objs, _, s_v, on = road._projection(lane_index, lane)
                for v, s, o in zip(objs, s_v, on):
                    lon, lat = lane.local_coordinates(v.position)
                    assert s == lon and o == lane.on_lane(v.position, margin=1)
            env.step(t % 5)
    finally:
        env.close()


def test_fast_road_projections_onto_a_slanted_lane_are_bit_identical():
    # off the axes the products round: FastRoad must make highway-env's own calls, whatever the BLAS does
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    from cds.vehicle.env import _fast_road_class

    net = RoadNetwork()
    lane = StraightLane([3.7, -1.3], [517.3, 191.9], width=4.0)
    net.add_lane("a", "b", lane)
    road = _fast_road_class()(network=net)
    rng = np.random.default_rng(0)
    for x, y in rng.uniform([-50, -80], [600, 260], size=(300, 2)):
        road.vehicles.append(Vehicle(road, np.array([x, y]), heading=0.35, speed=20.0))
    objs, _, s_v, on = road._projection(("a", "b", 0), lane)
    for v, s, o in zip(objs, s_v, on):
        assert s == lane.local_coordinates(v.position)[0] and o == lane.on_lane(v.position, margin=1)


def test_fast_road_neighbours_equal_highway_env_on_every_lane():
    from highway_env.road.road import Road

    env = make_env(vehicle_preset("default"))
    try:
        env.reset(seed=3)
        road = env.unwrapped.road
        assert type(road).__name__ == "FastRoad"
        checked = 0
        for t in range(6):
            for v in road.vehicles:
                for lane_index in road.network.all_side_lanes(v.lane_index):
                    assert road.neighbour_vehicles(v, lane_index) == Road.neighbour_vehicles(road, v, lane_index)
                    checked += 1
            env.step(t % 5)
        assert checked > 100
    finally:
        env.close()


def test_fast_env_replays_highway_env_exactly():
    # the same actions from the same seed: the same positions, speeds, rewards and ends, step by step
    cfg = vehicle_preset("default")
    trajectories = []
    for fast in (False, True):
        env = make_env(cfg, fast=fast)
        rows = []
        try:
            env.reset(seed=100_001)
            for t in range(12):
                _, r, term, trunc, _ = env.step((3, 1, 0, 2, 4, 1)[t % 6])
                u = env.unwrapped
                rows.append((r, term, trunc, [tuple(v.position) + (v.speed, v.heading) for v in u.road.vehicles]))
                if term or trunc:
                    break
        finally:
            env.close()
        trajectories.append(rows)
    assert len(trajectories[0]) >= 5 and trajectories[0] == trajectories[1]
