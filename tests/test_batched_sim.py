"""The batched simulator (issue 12) against stock highway-env: every episode of a batch equals its own
gymnasium env stepped alone with the stock ``Road`` (``fast_simulation=False``), over whole episodes
with crashes and resets: observations, rewards, terminated/truncated, the whole info dict, and the
state of every vehicle (position, speed, heading, IDM timer, applied action, lane, target lane, crash
flag), after every decision step.  Compared with ``==`` (bit for bit) for the discrete data and
1e-9 for the floats; the floats are in fact checked bit for bit too (``EXACT``)."""
from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from highway_env.road.road import Road

import dsmop_torchrl  # noqa: F401  (registers the env ids)
from dsmop_torchrl.envs import DENSITY_LEVELS, ENV_ID_V0, ENV_ID_V1
from dsmop_torchrl.envs.batched_sim import BatchedMergeSim
from test_fast_sim import ATOL, _assert_close  # the same comparison as FastRoad's exactness tests


def _vehicle_state(v) -> tuple:
    action = v.action if isinstance(v.action, dict) else {}
    return (
        (float(v.position[0]), float(v.position[1]), float(v.speed), float(v.heading),
         float(getattr(v, "timer", 0.0)), float(action.get("steering", 0.0)), float(action.get("acceleration", 0.0))),
        (tuple(v.lane_index), tuple(getattr(v, "target_lane_index", ()) or ()), bool(v.crashed),
         v.impact is None),
    )


def _record(env, obs, reward, terminated, truncated, info) -> dict:
    return {
        "obs": np.array(obs, dtype=np.float64),
        "reward": reward,
        "flags": (bool(terminated), bool(truncated)),
        "info": copy.deepcopy(info),
        "vehicles": [_vehicle_state(v) for v in env.road.vehicles],
        "frames": (list(env._frame_accel), list(env._frame_steer)),
    }


def assert_same_record(a: dict, b: dict, where: str) -> None:
    np.testing.assert_allclose(a["obs"], b["obs"], rtol=0, atol=ATOL, err_msg=f"obs {where}")
    _assert_close(a["reward"], b["reward"], f"reward {where}")
    assert a["flags"] == b["flags"], f"terminated/truncated {where}"
    _assert_close(a["info"], b["info"], f"info {where}")
    np.testing.assert_allclose(a["frames"], b["frames"], rtol=0, atol=ATOL, err_msg=f"ego frames {where}")
    assert len(a["vehicles"]) == len(b["vehicles"]), f"vehicle count {where}"
    for k, ((fa, da), (fb, db)) in enumerate(zip(a["vehicles"], b["vehicles"])):
        np.testing.assert_allclose(fa, fb, rtol=0, atol=ATOL, err_msg=f"vehicle {k} {where}")
        assert da == db, f"vehicle {k} lane/target/crash {where}: {da} != {db}"


def _bits(record: dict) -> tuple:
    """The floats of a record as exact bytes (for the bit-for-bit check)."""
    floats = [record["obs"].tobytes(), np.float64(record["reward"]).tobytes()]
    floats += [np.array(f, dtype=np.float64).tobytes() for f, _ in record["vehicles"]]
    floats.append(np.array(record["frames"], dtype=np.float64).tobytes())
    return tuple(floats)


def run_pair(env_id: str, config: dict, seeds: list[int], steps: int, action_seed: int = 0, exact: bool = True):
    """Steps N stock envs one by one and N envs through one BatchedMergeSim with the same seeds and
    actions (resetting each episode when it ends), comparing after every step.  Returns the number
    of episode ends seen (terminated or truncated) and of crashes."""
    n = len(seeds)
    stock = [gym.make(env_id, config={**config, "fast_simulation": False}).unwrapped for _ in seeds]
    batch = [gym.make(env_id, config=config).unwrapped for _ in seeds]
    for a, b, seed in zip(stock, batch, seeds):
        a.reset(seed=seed)
        b.reset(seed=seed)
    assert all(type(env.road) is Road for env in stock)
    sim = BatchedMergeSim(batch)
    rng = np.random.default_rng(action_seed)
    ends = crashes = 0
    for t in range(steps):
        actions = [int(a) for a in rng.integers(0, 5, n)]
        results = sim.step(actions)
        for i in range(n):
            expected = stock[i].step(actions[i])
            ra = _record(stock[i], *expected)
            rb = _record(batch[i], *results[i])
            assert_same_record(ra, rb, f"episode slot {i} step {t}")
            if exact:
                assert _bits(ra) == _bits(rb), f"not bit for bit: slot {i} step {t}"
            if expected[2] or expected[3]:
                ends += 1
                crashes += bool(expected[4]["crashed"])
                stock[i].reset()
                batch[i].reset()
    return ends, crashes


@pytest.mark.parametrize("env_id", [ENV_ID_V1, ENV_ID_V0])
@pytest.mark.parametrize("level", sorted(DENSITY_LEVELS))
def test_one_episode_equals_stock(env_id, level):
    ends, _ = run_pair(env_id, {"density_range": DENSITY_LEVELS[level]}, [3], steps=200, action_seed=1)
    assert ends >= 1  # whole episodes, resets included


@pytest.mark.slow
@pytest.mark.parametrize("env_id", [ENV_ID_V1, ENV_ID_V0])
@pytest.mark.parametrize("level", sorted(DENSITY_LEVELS))
def test_each_episode_of_a_batch_equals_its_stock_env(env_id, level):
    ends, crashes = run_pair(env_id, {"density_range": DENSITY_LEVELS[level]}, list(range(10, 14)), steps=160,
                             action_seed=2)
    assert ends >= 4 and crashes >= 1


@pytest.mark.parametrize("env_id", [ENV_ID_V1, ENV_ID_V0])
def test_a_road_with_fewer_items_than_observed_rows_equals_stock(env_id):
    """No traffic (``vehicles_count=0``): an episode holds fewer vehicles and objects than the
    observation has rows, so the observation pads with absent rows (this once failed to broadcast)."""
    ends, _ = run_pair(env_id, {"vehicles_count": 0}, [5, 6], steps=200, action_seed=3)
    assert ends >= 2  # whole episodes, resets included


@pytest.mark.slow  # 10-18 s each
def test_crashes_and_impacts_are_reproduced():
    """Full density, the ego forcing its way in: it crashes into main-road vehicles (which counts as
    their crash too, ``other_crashes``), with impacts pending across decision steps; the stock
    impacts, crash flags and resets are reproduced."""
    config = {"density_range": (1.0, 1.0)}
    n = 4
    stock = [gym.make(ENV_ID_V0, config={**config, "fast_simulation": False}).unwrapped for _ in range(n)]
    batch = [gym.make(ENV_ID_V0, config=config).unwrapped for _ in range(n)]
    for k, (a, b) in enumerate(zip(stock, batch)):
        a.reset(seed=100 + k)
        b.reset(seed=100 + k)
    sim = BatchedMergeSim(batch)
    other_crashes = impacts = ends = 0
    for t in range(150):
        actions = [0 if t % 2 else 3, 3, 0, 1]  # LANE_LEFT/FASTER, FASTER, LANE_LEFT, IDLE
        results = sim.step(actions)
        for i in range(n):
            expected = stock[i].step(actions[i])
            ra, rb = _record(stock[i], *expected), _record(batch[i], *results[i])
            assert_same_record(ra, rb, f"slot {i} step {t}")
            assert _bits(ra) == _bits(rb), f"not bit for bit: slot {i} step {t}"
            other_crashes += expected[4]["other_crashes"]
            impacts += sum(v.impact is not None for v in stock[i].road.vehicles)
            if expected[2] or expected[3]:
                ends += 1
                stock[i].reset()
                batch[i].reset()
    assert other_crashes >= 2 and impacts >= 5 and ends >= 5


def test_a_tiny_difference_is_detected():
    """The comparison is not vacuous: a 1e-9 change of the IDM exponent, seen by the batched
    simulation only, is detected."""
    from highway_env.vehicle.behavior import IDMVehicle

    _run_with_delta(IDMVehicle.DELTA)  # unchanged: passes
    with pytest.raises(AssertionError):
        _run_with_delta(IDMVehicle.DELTA + 1e-9)


def _run_with_delta(delta):
    import highway_env.vehicle.behavior as behavior

    original = behavior.IDMVehicle.DELTA
    stock = gym.make(ENV_ID_V1, config={"density_range": DENSITY_LEVELS["high"], "fast_simulation": False}).unwrapped
    batch = gym.make(ENV_ID_V1, config={"density_range": DENSITY_LEVELS["high"]}).unwrapped
    stock.reset(seed=0)
    batch.reset(seed=0)
    sim = BatchedMergeSim([batch])
    try:
        for t in range(60):
            expected = stock.step(1)
            behavior.IDMVehicle.DELTA = delta  # only the batched simulation sees the change
            try:
                result = sim.step([1])[0]
            finally:
                behavior.IDMVehicle.DELTA = original
            ra, rb = _record(stock, *expected), _record(batch, *result)
            assert _bits(ra) == _bits(rb), f"step {t}"
            if expected[2] or expected[3]:
                break
    finally:
        behavior.IDMVehicle.DELTA = original


@pytest.mark.parametrize("config,key", [
    ({"action": {"type": "ContinuousAction"}}, "action.type"),
    ({"other_vehicles_type": "highway_env.vehicle.behavior.AggressiveVehicle"}, "other_vehicles_type"),
    ({"neighbour_vehicles_connected_lanes": True}, "neighbour_vehicles_connected_lanes"),
    ({"show_trajectories": True}, "show_trajectories"),
    ({"manual_control": True}, "manual_control"),
])
def test_unsupported_configs_are_refused_by_name(config, key):
    env = gym.make(ENV_ID_V1, config=config).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=key):
        BatchedMergeSim([env])


def test_randomized_behaviour_is_refused():
    env = gym.make(ENV_ID_V1).unwrapped
    env.reset(seed=0)
    env.road.vehicles[1].randomize_behavior()
    sim = BatchedMergeSim([env])
    with pytest.raises(ValueError, match="randomize_behavior"):
        sim.step([1])


def test_the_batched_observation_is_used_for_v0_and_v1():
    from dsmop_torchrl.envs.batched_sim import observe

    for env_id in (ENV_ID_V0, ENV_ID_V1):
        env = gym.make(env_id).unwrapped
        env.reset(seed=0)
        assert observe.supported(env.observation_type), env_id


@pytest.mark.parametrize("observation", [
    {"type": "Kinematics"},  # stock highway-env (pandas)
    {"type": "FastKinematics", "features": ["presence", "x", "y", "cos_h", "sin_h"], "order": "shuffled"},
])
def test_other_observations_use_the_env_s_own_observe_and_equal_stock(observation):
    from dsmop_torchrl.envs.batched_sim import observe

    config = {"density_range": DENSITY_LEVELS["high"], "observation": observation}
    env = gym.make(ENV_ID_V1, config=config).unwrapped
    env.reset(seed=0)
    assert not observe.supported(env.observation_type)
    run_pair(ENV_ID_V1, config, [4, 5], steps=60, action_seed=3)


def test_changes_made_between_steps_are_picked_up():
    """The arrays persist between steps; an episode whose vehicles were changed (position, speed,
    heading, target lane, crash flag) or which was reset since the last write-back is reloaded."""
    config = {"density_range": DENSITY_LEVELS["high"]}
    stock = gym.make(ENV_ID_V1, config={**config, "fast_simulation": False}).unwrapped
    batch = gym.make(ENV_ID_V1, config=config).unwrapped
    stock.reset(seed=8)
    batch.reset(seed=8)
    sim = BatchedMergeSim([batch])
    for t in range(30):
        for env in (stock, batch):
            v = env.road.vehicles[3]
            if t == 5:  # moved and slowed down
                v.position[0] += 7.5
                v.speed = 12.0
            if t == 9:  # turned
                v.heading += 0.05
            if t == 12:  # sent to lane 0 of its road
                v.target_lane_index = (*v.lane_index[:2], 0)
            if t == 15:
                v.crashed = True
        ra = _record(stock, *stock.step(1))
        rb = _record(batch, *sim.step([1])[0])
        assert _bits(ra) == _bits(rb), f"step {t}"
        if ra["flags"][0] or ra["flags"][1]:
            break
