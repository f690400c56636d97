"""Scenario v1 (``dsmop/MergeRamp-v1``, issue 10): v0 unchanged, v1's differences, the expert ceiling.

Every v0 -> v1 difference of docs/environment.md has a test here; FastRoad's exactness on v1 reuses
the stock-vs-fast episode comparison of test_fast_sim.py.
"""
from __future__ import annotations

import hashlib

import gymnasium as gym
import numpy as np
import pytest

import dsmop_torchrl  # noqa: F401  (registers the env ids)
import test_fast_sim
from dsmop_torchrl.envs import DENSITY_LEVELS, ENV_ID_V0, ENV_ID_V1, env_id_of_config, make_merge_env
from dsmop_torchrl.envs.merge_ramp import V1_TARGET_SPEEDS
from dsmop_torchrl.eval import evaluate, make_eval_env, run_episode
from dsmop_torchrl.eval.expert import GapAcceptanceExpert

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)


def _v0_digest(seed: int, level: str) -> str:
    """sha256 of a fixed-seed v0 episode under a fixed action sequence: observations, rewards,
    costs and the event flags, rounded to 1e-6 so that a last-bit rounding difference between CPUs
    (numpy's dot vs scalar paths) does not change it, while any change of the scenario does."""
    env = gym.make(ENV_ID_V0, config={"density_range": DENSITY_LEVELS[level]})
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    h = hashlib.sha256()
    h.update(np.round(np.asarray(obs, dtype=np.float64), 6).tobytes())
    for _ in range(150):
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(0, 5)))
        r = info["rewards"]
        h.update(np.round(np.asarray(obs, dtype=np.float64), 6).tobytes())
        h.update(np.round([reward, r["efficiency"], r["flow"], r["comfort"], r["cost"], info["ego_x"]], 6).tobytes())
        h.update(bytes([info["crashed"], info["is_success"], info["invalid_action"], terminated, truncated]))
        if terminated or truncated:
            break
    return h.hexdigest()


# Computed on the commit before v1 was added (0f7ec5f), with this same function.
V0_DIGESTS = {
    (0, "medium"): "c962367bdcbae8479115a17d45d9ae2109b36ed0f7e5d8c2d5c0dc98ed747a01",
    (3, "high"): "befb6a9509776b075f8c551d39e6ed3477ae5e16e37c5b9f938d6926af803a44",
}


@pytest.mark.parametrize("seed, level", sorted(V0_DIGESTS))
def test_v0_is_unchanged(seed, level):
    assert _v0_digest(seed, level) == V0_DIGESTS[(seed, level)]


# ----------------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    "config, message",
    [
        ({"prohibited_maneuvers": "labels"}, "prohibited_maneuvers"),
        ({"barrier_margin": -1.0}, "barrier_margin"),
        ({"barrier_margin": float("nan")}, "barrier_margin"),
        ({"end_zone_brake": 0.0}, "end_zone_brake"),
        ({"stopped_speed": "slow"}, "stopped_speed"),
        ({"lane_change_lock": "yes"}, "lane_change_lock"),
        ({"action": {"type": "DiscreteMetaAction", "target_speeds": [30, 20, 10]}}, "target_speeds"),
        ({"action": {"type": "DiscreteMetaAction", "target_speeds": [0, 5, 20]}}, "evenly spaced"),
        ({"action": {"type": "DiscreteMetaAction", "target_speeds": [-5, 0, 5]}}, "target_speeds"),
        ({"observation": {"type": "MergeKinematics", "features": ["presence", "x", "y"]}}, "context row"),
    ],
)
def test_v1_config_is_validated(config, message):
    with pytest.raises(ValueError, match=message):
        gym.make(ENV_ID_V1, config=config).reset(seed=0)


def test_env_id_is_checked_and_recorded():
    with pytest.raises(ValueError, match="env id must be one of"):
        make_merge_env("low", env_id="dsmop/MergeRamp-v9")
    with pytest.raises(ValueError, match="env id must be one of"):
        env_id_of_config({"env": {"id": "highway-v0"}})
    assert env_id_of_config({"env": {"density": "low"}}) == ENV_ID_V0  # checkpoints from before v1
    assert env_id_of_config({"env": {"id": ENV_ID_V1}}) == ENV_ID_V1
    from dsmop_torchrl.checkpoint import env_id_from_checkpoint

    spec = {"id": ENV_ID_V1, "config": {}, "discrete": True, "obs_key": "observation"}
    assert env_id_from_checkpoint({"env": spec}) == ENV_ID_V1
    with pytest.raises(ValueError, match="env id must be one of"):
        env_id_from_checkpoint({"env": {**spec, "id": "dsmop/MergeRamp-v9"}})
    td = make_merge_env("high", env_id=ENV_ID_V1, seed=0).rollout(3)
    assert td["observation"].shape[-2:] == (9, 5)


# -------------------------------------------------------------------------- v1 differences
def _empty_v1(**config):
    env = gym.make(ENV_ID_V1, config={"vehicles_count": 0, **config})
    env.reset(seed=0)
    return env


def _drive_to(env, x: float, action: int = IDLE):
    u = env.unwrapped
    while u.vehicle.position[0] < x:
        obs, r, terminated, truncated, info = env.step(action)
        assert not (terminated or truncated), "episode ended before reaching x"
    return info


def test_target_speeds_let_the_ego_slow_below_20():
    env = _empty_v1()
    for _ in range(30):
        _, _, _, _, info = env.step(SLOWER)
    assert info["speed"] < 1.0  # v0's floor was 20 m/s
    assert list(env.unwrapped.vehicle.target_speeds) == list(V1_TARGET_SPEEDS)


def test_lane_changes_on_the_single_lane_ramp_cost_nothing():
    """v0 charged LANE_LEFT / LANE_RIGHT on the ramp though they change nothing physically."""
    env = _empty_v1()
    for action in (LANE_LEFT, LANE_RIGHT, IDLE, LANE_LEFT):
        _, _, _, _, info = env.step(action)
        assert info["zone"] == "ramp" and not info["invalid_action"] and info["rewards"]["cost"] == 0.0


def test_end_zone_cost_follows_behaviour_not_labels():
    env = _empty_v1()
    u = env.unwrapped
    info = _drive_to(env, 283.0)  # end zone starts 30 m before the obstacle at 310 m
    # holding 25 m/s 25 m before the dead end: not braking, and too fast to stop at 5 m/s^2
    _, _, _, _, info = env.step(IDLE)
    assert info["zone"] == "accel_lane_end" and info["invalid_action"] and info["rewards"]["cost"] == 1.0
    # stopped at the lowest target speed, SLOWER and IDLE do the same thing and cost the same (0)
    env = _empty_v1()
    for _ in range(45):
        env.step(SLOWER)
    u = env.unwrapped
    x_end = u.road.network.get_lane(("b", "c", 2)).end[0]
    while u.vehicle.position[0] < x_end - 29:  # creep into the end zone at 5 m/s
        env.step(FASTER if u.vehicle.speed < 4 and u.vehicle.target_speed < 5 else IDLE)
    for _ in range(20):  # then stop
        env.step(SLOWER)
    assert u.vehicle.speed < 0.5 and u.zone() == "accel_lane_end"
    for action in (IDLE, SLOWER, IDLE):
        _, _, _, _, info = env.step(action)
        assert info["zone"] == "accel_lane_end" and not info["invalid_action"]


def test_stopping_on_the_ramp_is_prohibited_but_driving_at_ramp_min_speed_is_not():
    """v1 (ramp_min_speed 10 m/s): the place to wait for a gap is the end of the acceleration lane;
    a policy that stops on the ramp pays C_action instead of timing out for free."""
    env = _empty_v1()
    u = env.unwrapped
    flags = []
    for _ in range(25):
        _, _, _, _, info = env.step(SLOWER)
        flags.append((info["speed"], info["invalid_action"]))
    assert all(not bad for v, bad in flags if v >= 9.5)
    assert flags[-1][0] < 1.0 and flags[-1][1] and info["rewards"]["cost"] == 1.0
    env = _empty_v1()
    u = env.unwrapped
    while u.vehicle.target_speed > 10.0:  # SLOWER steps from the current speed: one per settled speed
        env.step(SLOWER if u.vehicle.speed < u.vehicle.target_speed + 0.5 else IDLE)
    for _ in range(20):
        _, _, _, _, info = env.step(IDLE)
        assert not info["invalid_action"]
    assert abs(info["speed"] - 10.0) < 0.5 and u.zone() == "ramp"


def test_accelerating_in_the_end_zone_is_prohibited():
    env = _empty_v1()
    u = env.unwrapped
    for _ in range(45):
        env.step(SLOWER)
    x_end = u.road.network.get_lane(("b", "c", 2)).end[0]
    while u.vehicle.position[0] < x_end - 28:
        env.step(FASTER if u.vehicle.target_speed < 5 else IDLE)
    _, _, _, _, info = env.step(FASTER)  # 5 -> 10 m/s towards the dead end
    assert info["zone"] == "accel_lane_end" and info["invalid_action"]


def test_repeated_lane_left_changes_one_lane():
    """v0: L, L from the acceleration lane sweeps across lane 1 into lane 0 in one move."""
    for env_id, final_lane in ((ENV_ID_V0, 0), (ENV_ID_V1, 1)):
        env = gym.make(env_id, config={"vehicles_count": 0})
        env.reset(seed=0)
        _drive_to(env, 240.0)
        env.step(LANE_LEFT)
        env.step(LANE_LEFT)
        for _ in range(8):
            env.step(IDLE)
        assert env.unwrapped.vehicle.lane_index[2] == final_lane, env_id


def test_v1_observation_separates_lanes_and_shows_followers_and_the_dead_end():
    env = gym.make(ENV_ID_V1, config={"density_range": DENSITY_LEVELS["high"]})
    obs, _ = env.reset(seed=1)
    assert obs.shape == (9, 5)
    # y of the ego row: the ramp, the acceleration lane and main lane 1 read differently (v0: the
    # y range came from the ramp's single lane, so all three saturated alike)
    empty = _empty_v1()
    ego_y = {"ramp": empty.unwrapped.observation_type.observe()[0, 2]}
    _drive_to(empty, 240.0)
    ego_y["accel"] = empty.unwrapped.observation_type.observe()[0, 2]
    empty.step(LANE_LEFT)
    for _ in range(8):
        obs, *_ = empty.step(IDLE)
    ego_y["main1"] = obs[0, 2]
    assert ego_y["ramp"] > ego_y["accel"] + 0.2 > ego_y["main1"] + 0.4, ego_y
    # followers: the nearest vehicles behind the ego appear (v0's see_behind=False hid them)
    obs, _ = env.reset(seed=1)
    assert (obs[1:-1, 1] < -0.1).any() and (obs[1:-1, 0] == 1).all()
    # context row: distance to the dead end decreases as the ego drives, time left counts down
    d0, t0 = obs[-1, 1], obs[-1, 3]
    obs, *_ = env.step(IDLE)
    assert obs[-1, 1] < d0 and obs[-1, 3] < t0 and obs[-1, 2] == 1.0  # on the ramp
    assert obs[-1, 4] == pytest.approx(25.0 / 30.0)  # the MDP target speed: what IDLE holds


# ------------------------------------------------------------------------- FastRoad exact
@pytest.mark.parametrize("level", ["low", "high"])
def test_fast_road_is_exact_on_v1(level, monkeypatch):
    monkeypatch.setattr(test_fast_sim, "ENV_ID", ENV_ID_V1)
    stock, fast = test_fast_sim.both({"density_range": DENSITY_LEVELS[level]}, 0, test_fast_sim.random_discrete)
    assert len(stock.records) > 20
    test_fast_sim.assert_same_episode(stock, fast)


def test_fast_road_is_exact_on_v1_continuous(monkeypatch):
    monkeypatch.setattr(test_fast_sim, "ENV_ID", ENV_ID_V1)
    config = {"density_range": DENSITY_LEVELS["high"], "action": {"type": "ContinuousAction"}, "offroad_terminal": False}
    stock, fast = test_fast_sim.both(config, 2, test_fast_sim.random_continuous, steps=90)
    assert len(stock.records) > 20
    test_fast_sim.assert_same_episode(stock, fast)


def test_fast_road_is_exact_on_v1_expert_episodes(monkeypatch):
    """The expert merges, so this covers lane changes into dense traffic, unlike random actions."""
    monkeypatch.setattr(test_fast_sim, "ENV_ID", ENV_ID_V1)

    def expert(seed):
        policy = GapAcceptanceExpert()()

        def act(env, t):
            if t == 0:
                policy.bind_env(env)
            return policy(None)

        return act

    stock, fast = test_fast_sim.both({"density_range": DENSITY_LEVELS["high"]}, 5, expert, steps=150)
    assert stock.records[-1]["info"]["is_success"]
    # FastRoad drops vehicles that provably cannot interact any more (culling, test_fast_sim.py):
    # every vehicle it still simulates, and the ego, match stock
    test_fast_sim.assert_same_episode(stock, fast, all_vehicles=False)


# --------------------------------------------------------------------------------- expert
def test_expert_succeeds_on_v1_high_density():
    result = evaluate(GapAcceptanceExpert(), env_id=ENV_ID_V1, levels=["high"], episodes=10)
    m = result["levels"]["high"]
    assert result["protocol"]["env_id"] == ENV_ID_V1
    assert m["success_rate"] >= 0.9 and m["avg_cost"] <= 0.2


def test_expert_is_privileged_and_refuses_an_unbound_or_continuous_env():
    policy = GapAcceptanceExpert()()
    with pytest.raises(RuntimeError, match="bind_env"):
        policy(np.zeros((9, 5)))
    env = make_eval_env({"action": {"type": "ContinuousAction"}}, "low", ENV_ID_V1)
    with pytest.raises(ValueError, match="DiscreteMetaAction"):
        run_episode(env, policy, seed=0)
    with pytest.raises(ValueError, match="headway"):
        GapAcceptanceExpert(headway=-1.0)
