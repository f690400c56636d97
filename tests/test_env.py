"""Behaviour of MergeRampEnv (gymnasium level)."""
import gymnasium as gym
import numpy as np
import pytest
from highway_env.envs.common.observation import KinematicObservation
from highway_env.vehicle.behavior import IDMVehicle

import dsmop_torchrl  # noqa: F401
from dsmop_torchrl.envs import DENSITY_LEVELS, ENV_ID_V0, MergeRampEnv

LEFT, IDLE, RIGHT, FASTER, SLOWER = range(5)


def make(**config):
    return gym.make(ENV_ID_V0, config=config).unwrapped


def merge_policy(env):
    """Scripted merge: one LANE_LEFT once on the acceleration lane, then keep the lane."""
    ego = env.vehicle
    if ego.lane_index == ("b", "c", 2) and ego.target_lane_index == ("b", "c", 2):
        return LEFT
    return IDLE


def run(env, policy, seed):
    env.reset(seed=seed)
    infos = []
    while True:
        _, reward, terminated, truncated, info = env.step(policy(env))
        infos.append(info)
        if terminated or truncated:
            return infos, terminated, truncated


def test_registered_and_spawns_on_ramp():
    env = make()
    assert isinstance(env, MergeRampEnv)
    for seed in range(5):
        env.reset(seed=seed)
        assert env.vehicle.lane_index == ("j", "k", 0)
        assert env.vehicle is env.road.vehicles[0]
        assert all(v.lane_index[:2] in (("a", "b"), ("b", "c"), ("c", "d")) for v in env.road.vehicles[1:])


def test_density_levels_exported():
    assert DENSITY_LEVELS == {"low": (0.5, 0.7), "medium": (0.5, 0.9), "high": (0.8, 1.0)}


def _mean_gap(env, seeds):
    gaps = []
    for seed in seeds:
        _, info = env.reset(seed=seed)
        assert env.config["density_range"][0] <= info["density"] <= env.config["density_range"][1]
        for lane_id in (0, 1):
            xs = sorted(v.position[0] for v in env.road.vehicles[1:] if v.lane_index[2] == lane_id)
            gaps.extend(np.diff(xs))
    return float(np.mean(gaps))


def test_gap_shrinks_with_density():
    seeds = range(40)
    gaps = {name: _mean_gap(make(density_range=lvl, fast_simulation=False), seeds)
            for name, lvl in (("sparse", (0.3, 0.3)), ("low", DENSITY_LEVELS["low"]), ("high", DENSITY_LEVELS["high"]))}
    assert gaps["sparse"] > gaps["low"] > gaps["high"]
    # spacing is proportional to 1/rho: mean gap at rho 0.3 vs 0.9 (high's mean) is about 3x
    assert 2.2 < gaps["sparse"] / gaps["high"] < 3.8


def test_scripted_merge_succeeds_and_ramp_end_fails():
    env = make(vehicles_count=0, fast_simulation=False)
    infos, terminated, truncated = run(env, merge_policy, seed=0)
    assert terminated and not truncated
    assert infos[-1]["is_success"] and not infos[-1]["crashed"]
    assert env.vehicle.lane_index[:2] == ("c", "d") and env.vehicle.position[0] > env.config["goal_x"]
    assert not any(i["is_success"] for i in infos[:-1])

    infos, terminated, _ = run(env, lambda e: IDLE, seed=0)  # stays on the acceleration lane
    assert terminated and infos[-1]["crashed"] and not infos[-1]["is_success"]
    assert env.vehicle.lane_index == ("b", "c", 2)
    assert infos[-1]["rewards"]["cost"] >= 1.0


def test_time_limit_truncates():
    env = make(vehicles_count=0, time_limit=2.0, fast_simulation=False)
    infos, terminated, truncated = run(env, lambda e: SLOWER, seed=0)
    assert truncated and not terminated and len(infos) == 10  # 2 s at 5 Hz
    assert not infos[-1]["is_success"]


def _place(env, lane_index, s, speed):
    lane = env.road.network.get_lane(lane_index)
    v = IDMVehicle(env.road, lane.position(s, 0.0), lane.heading_at(s), speed)
    env.road.vehicles.append(v)
    return v


def test_ego_crash_adds_to_cost():
    env = make(vehicles_count=0, fast_simulation=False)
    env.reset(seed=0)
    blocker = _place(env, ("j", "k", 0), env.config["ego_start"] + 6.0, 0.0)
    _, _, terminated, _, info = env.step(IDLE)
    assert info["crashed"] and terminated and blocker.crashed
    # the ego's crash and the crash of the vehicle it hit: Eq. 14 counts both
    assert info["other_crashes"] == 1
    assert info["rewards"]["cost"] == pytest.approx(2.0)


def test_other_vehicle_crash_adds_to_cost():
    env = make(vehicles_count=0, fast_simulation=False)
    env.reset(seed=0)
    _place(env, ("a", "b", 0), 100.0, 0.0)
    _place(env, ("a", "b", 0), 96.0, 20.0)  # drives into the stopped one
    _, _, terminated, _, info = env.step(IDLE)
    assert not info["crashed"] and not terminated
    assert info["other_crashes"] == 2
    assert info["rewards"]["cost"] == pytest.approx(2.0)
    _, _, _, _, info = env.step(IDLE)  # already crashed: not counted again
    assert info["other_crashes"] == 0 and info["rewards"]["cost"] == 0.0


@pytest.mark.parametrize("lambda_c", [1.0, 0.3])
def test_prohibited_action_in_zone_adds_lambda_c(lambda_c):
    env = make(vehicles_count=0, lambda_c=lambda_c, fast_simulation=False)
    env.reset(seed=0)
    assert env.zone() == "ramp"
    _, _, _, _, info = env.step(LEFT)  # lane change on the ramp: into a barrier
    assert info["in_zone"] and info["invalid_action"]
    assert info["rewards"]["cost"] == pytest.approx(lambda_c)
    _, _, _, _, info = env.step(IDLE)
    assert info["in_zone"] and not info["invalid_action"] and info["rewards"]["cost"] == 0.0


def test_zones_and_prohibited_actions_discrete():
    env = make(vehicles_count=0, fast_simulation=False)
    env.reset(seed=0)
    assert env.is_prohibited("none", RIGHT) is False
    assert env.is_prohibited("accel_lane", RIGHT) and not env.is_prohibited("accel_lane", LEFT)
    assert env.is_prohibited("accel_lane_end", FASTER) and env.is_prohibited("accel_lane_end", IDLE)
    assert not env.is_prohibited("accel_lane_end", SLOWER) and not env.is_prohibited("accel_lane_end", LEFT)
    # drive to the end zone and check the env reports it there
    zones = []
    while True:
        zones.append(env.zone())
        _, _, terminated, truncated, _ = env.step(IDLE)
        if terminated or truncated:
            break
    assert zones[0] == "ramp" and "accel_lane" in zones and zones[-1] == "accel_lane_end"


def test_zones_and_prohibited_actions_continuous():
    env = make(vehicles_count=0, action={"type": "ContinuousAction"}, fast_simulation=False)
    env.reset(seed=0)
    assert env.is_prohibited("ramp", np.array([0.0, 0.5])) and env.is_prohibited("ramp", np.array([0.0, -0.5]))
    assert not env.is_prohibited("ramp", np.array([1.0, 0.1]))
    assert env.is_prohibited("accel_lane", np.array([0.0, 0.5])) and not env.is_prohibited("accel_lane", np.array([0.0, -0.5]))
    assert env.is_prohibited("accel_lane_end", np.array([0.5, 0.0]))
    assert not env.is_prohibited("accel_lane_end", np.array([-0.5, 0.0]))
    assert not env.is_prohibited("accel_lane_end", np.array([0.5, -0.5]))  # accelerating while merging left


def test_objectives_match_eq_11_to_13_from_info():
    env = make(density_range=(0.8, 1.0), fast_simulation=False)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    w = env.config["w_steer"]
    for _ in range(40):
        x_before = env.vehicle.position[0]
        _, reward, terminated, truncated, info = env.step(int(rng.integers(5)))
        r = info["rewards"]
        assert info["ego_x_prev"] == x_before
        assert r["efficiency"] == pytest.approx((info["ego_x"] - x_before) * env.config["policy_frequency"])
        assert r["flow"] == pytest.approx(-abs(info["ego_vx"] - info["neighbour_vx"]))
        assert r["comfort"] == pytest.approx(-(info["abs_accel"] + w * info["abs_steering"]))
        assert 0.0 <= reward <= 1.0
        if terminated or truncated:
            break


def test_neighbour_speed_is_mean_over_window():
    env = make(density_range=(0.8, 1.0), fast_simulation=False)
    env.reset(seed=1)
    env.step(IDLE)
    ex = env.vehicle.position[0]
    others = [v for v in env.road.vehicles[1:] if abs(v.position[0] - ex) <= env.config["neighbour_range"]]
    mean_vx, n = env.neighbour_mean_vx()
    assert n == len(others) > 0
    assert mean_vx == pytest.approx(np.mean([v.velocity[0] for v in others]))


def test_realized_accel_and_steering_average_over_frames():
    env = make(vehicles_count=0, fast_simulation=False)
    env.reset(seed=0)
    _, _, _, _, info = env.step(FASTER)
    frames = env.config["simulation_frequency"] // env.config["policy_frequency"]
    assert len(env._frame_accel) == frames
    expected = np.mean(np.minimum(np.abs(env._frame_accel) / 5.0, 1.0))
    assert info["abs_accel"] == pytest.approx(expected) and info["abs_accel"] > 0
    # the speed controller's acceleration decays over the interval: the mean differs from the last frame
    assert abs(env._frame_accel[0]) > abs(env._frame_accel[-1])


def test_continuous_actions_run_end_to_end():
    env = make(action={"type": "ContinuousAction"}, density_range=(0.8, 1.0), fast_simulation=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    steps = 0
    for _ in range(3):
        env.reset(seed=steps)
        while True:
            _, reward, terminated, truncated, info = env.step(rng.uniform(-0.2, 0.2, size=2))
            steps += 1
            assert np.isfinite(reward) and np.isfinite(info["rewards"]["comfort"])
            if terminated or truncated:
                break
    assert steps > 10


def test_same_seed_same_episode():
    def trace(seed):
        env = make(density_range=(0.5, 0.9), fast_simulation=False)
        env.reset(seed=seed)
        rng = np.random.default_rng(7)
        out = []
        for _ in range(30):
            obs, reward, terminated, truncated, info = env.step(int(rng.integers(5)))
            out.append((obs.copy(), reward, info["rewards"]["cost"]))
            if terminated or truncated:
                break
        return out, env.density

    a, da = trace(11)
    b, db = trace(11)
    c, dc = trace(12)
    assert da == db and da != dc
    assert len(a) == len(b)
    for (oa, ra, ca), (ob, rb, cb) in zip(a, b):
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb and ca == cb


@pytest.mark.parametrize(
    "config, field",
    [
        ({"density_range": (0.5, 1.2)}, "density_range"),
        ({"density_range": (-0.1, 0.5)}, "density_range"),
        ({"density_range": (0.9, 0.5)}, "density_range"),
        ({"density_range": 0.5}, "density_range"),
        ({"time_limit": 0}, "time_limit"),
        ({"time_limit": -3.0}, "time_limit"),
        ({"action": {"type": "Teleport"}}, "action.type"),
        ({"observation": {"type": "Lidar3000"}}, "observation.type"),
    ],
)
def test_bad_config_names_the_field(config, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        env = gym.make(ENV_ID_V0, config=config)
        env.reset(seed=0)


@pytest.mark.slow  # 10-18 s each
@pytest.mark.parametrize("density", ["low", "medium", "high"])
def test_fast_and_stock_observation_identical_on_merge_ramp(density):
    env = make(density_range=DENSITY_LEVELS[density], fast_simulation=False)
    stock = KinematicObservation(env, **{k: v for k, v in env.config["observation"].items() if k != "type"})
    rng = np.random.default_rng(0)
    steps = 0
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        np.testing.assert_allclose(obs, stock.observe(), rtol=0, atol=1e-6)
        while True:
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            steps += 1
            np.testing.assert_allclose(obs, stock.observe(), rtol=0, atol=1e-6)
            if terminated or truncated:
                break
    assert steps > 100


def test_stock_observation_selectable():
    env = make(observation={"type": "Kinematics"}, fast_simulation=False)
    env.reset(seed=0)
    assert type(env.observation_type) is KinematicObservation
