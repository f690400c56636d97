"""FastKinematicObservation must reproduce highway-env's KinematicObservation exactly.

Both observation types are built on the same env and called on the same state each
step, over random-action rollouts of highway-env's own ``merge-v0`` and
``highway-v0`` (several seeds, many configs).
"""

from __future__ import annotations

import math

import gymnasium as gym
import highway_env  # noqa: F401  (registers merge-v0 / highway-v0)
import numpy as np
import pytest
from highway_env.envs.common.observation import (
    KinematicObservation,
    TimeToCollisionObservation,
)
from highway_env.vehicle.objects import Obstacle

from dsmop_torchrl.envs.observation import (
    FAST_KINEMATICS,
    KINEMATIC_FEATURES,
    FastKinematicObservation,
    make_observation,
)

ATOL = 1e-6
ALL = list(KINEMATIC_FEATURES)
HEADING = ["presence", "x", "y", "vx", "vy", "heading", "cos_h", "sin_h"]

# name -> KinematicObservation kwargs
CONFIGS: dict[str, dict] = {
    "default": {},
    "absolute_see_behind_padding": {
        "absolute": True,
        "see_behind": True,
        "vehicles_count": 15,
        "features": ALL,
    },
    "no_normalize_intentions": {
        "normalize": False,
        "features": ALL,
        "observe_intentions": True,
        "vehicles_count": 7,
    },
    "no_clip_custom_range": {
        "clip": False,
        "features": HEADING + ["long_off", "lat_off", "ang_off"],
        "features_range": {
            "x": [-60, 60],
            "y": [-8, 8],
            "vx": [-10, 10],
            "vy": [-5, 5],
            "heading": [-math.pi / 8, math.pi / 8],
            "presence": [0, 2],
            "not_a_column": [0, 1],
        },
    },
    "shuffled_heading": {"order": "shuffled", "vehicles_count": 8, "features": HEADING},
    "no_obstacles_see_behind": {
        "include_obstacles": False,
        "see_behind": True,
        "vehicles_count": 3,
        "features": HEADING,
    },
    "single_row": {"vehicles_count": 1, "features": ["x", "vx", "cos_h", "presence"]},
}

# one config is the env's own observation, so env.step()'s output is also checked
ENV_OBS = {
    "merge-v0": {"type": "Kinematics"},
    "highway-v0": {
        "type": "Kinematics",
        "vehicles_count": 10,
        "see_behind": True,
        "features": ["presence", "x", "y", "vx", "vy", "cos_h", "sin_h"],
    },
}


def _pair(env, kwargs):
    return KinematicObservation(env, **kwargs), FastKinematicObservation(env, **kwargs)


def _observe_both(env, stock, fast):
    """Observe the same state with both; for 'shuffled', replay the same RNG state."""
    bitgen = env.np_random.bit_generator
    state = bitgen.state
    expected = stock.observe()
    after_stock = bitgen.state
    bitgen.state = state
    got = fast.observe()
    assert bitgen.state == after_stock, "fast observe consumed the RNG differently"
    return expected, got


def _check(expected, got, where):
    assert got.dtype == expected.dtype == np.float32, where
    assert got.shape == expected.shape, where
    np.testing.assert_allclose(got, expected, rtol=0, atol=ATOL, err_msg=where)


def _plan_routes(env):
    """Give every vehicle a route so that cos_d/sin_d (intentions) are non-trivial."""
    last_node = list(env.road.network.graph)[-1]
    for v in env.road.vehicles:
        if hasattr(v, "plan_route_to"):
            v.plan_route_to(last_node)


def _rollout(env_id, env_config, seeds, steps, configs_per_step):
    """Random-action rollouts; each step checks the env's own observation and
    ``configs_per_step`` of CONFIGS (round-robin) against stock on the same state."""
    env = gym.make(env_id, config={**env_config, "observation": ENV_OBS[env_id]})
    u = env.unwrapped
    env_fast_kwargs = {k: v for k, v in ENV_OBS[env_id].items() if k != "type"}
    names = list(CONFIGS)
    stats = dict.fromkeys(
        ["steps", "checks", "padded", "obstacle_rows", "shuffled_moved", "intentions",
         "max_vehicles", "episodes"],
        0,
    )

    def new_episode(seed):
        obs, _ = env.reset(seed=seed)
        _plan_routes(u)
        obs = u.observation_type.observe()  # observation after the routes were set
        pairs = {name: _pair(u, kw) for name, kw in CONFIGS.items()}
        stats["episodes"] += 1
        return obs, pairs, FastKinematicObservation(u, **env_fast_kwargs)

    for seed in seeds:
        obs, pairs, env_fast = new_episode(seed)
        env.action_space.seed(seed)
        for step in range(steps):
            where = f"{env_id} seed={seed} step={step}"
            _check(obs, env_fast.observe(), f"{where} env observation")
            k = stats["steps"] * configs_per_step
            for name in [names[(k + i) % len(names)] for i in range(configs_per_step)]:
                stock, fast = pairs[name]
                expected, got = _observe_both(u, stock, fast)
                _check(expected, got, f"{where} config={name}")
                stats["checks"] += 1
                if name == "absolute_see_behind_padding":
                    stats["padded"] += int((got[:, 0] == 0).any())
                    stats["obstacle_rows"] += int(np.isnan(got[:, 5]).sum())
                    # observe_intentions=False: only the ego row has cos_d/sin_d
                    assert not got[1:, 8:10].any(), where
                if name == "no_normalize_intentions":
                    stats["intentions"] += int(got[1:, 8:10].any())
                if name == "shuffled_heading":
                    # sorted order puts all padding rows last; shuffled does not
                    stats["shuffled_moved"] += int((np.diff(got[1:, 0]) > 0).any())
            stats["max_vehicles"] = max(stats["max_vehicles"], len(u.road.vehicles))
            # the cached default features_range is the same (computed on first call)
            s, f = pairs["default"]
            assert f.features_range == s.features_range
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            stats["steps"] += 1
            if terminated or truncated:
                obs, pairs, env_fast = new_episode(seed * 1000 + step)
    env.close()
    return stats


@pytest.mark.slow
def test_merge_v0_matches_stock():
    stats = _rollout(
        "merge-v0",
        {"simulation_frequency": 5, "policy_frequency": 1},
        seeds=[0, 1, 2, 3],
        steps=250,
        configs_per_step=3,
    )
    assert stats["steps"] == 1000 and stats["checks"] == 3000
    assert stats["episodes"] > 10
    # the scenarios exercised what they are meant to exercise
    assert stats["padded"] > 0, "merge-v0 never produced padding rows"
    assert stats["obstacle_rows"] > 0, "the merge-v0 Obstacle was never observed"
    assert stats["shuffled_moved"] > 0, "shuffle never moved padding before a vehicle"
    assert stats["intentions"] > 0, "observe_intentions never produced cos_d/sin_d"


@pytest.mark.slow
def test_highway_v0_dense_matches_stock():
    stats = _rollout(
        "highway-v0",
        {"simulation_frequency": 5, "policy_frequency": 1, "vehicles_count": 40},
        seeds=[4, 5],
        steps=80,
        configs_per_step=len(CONFIGS),
    )
    assert stats["steps"] == 160 and stats["checks"] == 160 * len(CONFIGS)
    assert stats["max_vehicles"] >= 25
    assert stats["intentions"] > 0


@pytest.fixture()
def merge_env():
    env = gym.make("merge-v0", config={"simulation_frequency": 5})
    env.reset(seed=7)
    yield env.unwrapped
    env.close()


def test_obstacle_row_semantics(merge_env):
    """The merge-v0 Obstacle row: NaN heading/offsets, vx = -ego vx, as stock."""
    u = merge_env
    obstacle = next(o for o in u.road.objects if isinstance(o, Obstacle))
    ego = u.vehicle
    ego.position = obstacle.position - np.array([30.0, 0.0])  # obstacle just ahead
    obstacle.speed = 3.0  # RoadObject.to_dict reports vx = vy = 0 whatever its speed
    kwargs = {"features": ALL, "normalize": False, "vehicles_count": 10, "see_behind": True}
    stock, fast = _pair(u, kwargs)
    expected, got = stock.observe(), fast.observe()
    _check(expected, got, "obstacle ahead")
    rows = got[got[:, 0] == 1]
    obstacle_rows = rows[np.isnan(rows[:, ALL.index("heading")])]
    assert len(obstacle_rows) == 1
    row = dict(zip(ALL, obstacle_rows[0]))
    assert row["x"] == pytest.approx(30.0, abs=1e-4)
    assert row["vx"] == pytest.approx(-ego.velocity[0], abs=1e-4)
    assert row["cos_d"] == row["sin_d"] == 0
    assert np.isnan([row["long_off"], row["lat_off"], row["ang_off"]]).all()
    # include_obstacles=False drops it
    no_obs = FastKinematicObservation(u, **kwargs, include_obstacles=False).observe()
    assert not np.isnan(no_obs).any()


def test_ego_row_absolute_and_intentions_as_stock(merge_env):
    u = merge_env
    _plan_routes(u)
    stock, fast = _pair(u, {"features": ALL, "normalize": False, "observe_intentions": False})
    got = fast.observe()
    _check(stock.observe(), got, "ego row")
    # stock quirk: ego row is absolute and observes its own destination
    assert got[0, 1] == pytest.approx(u.vehicle.position[0], abs=1e-3)
    assert got[0, ALL.index("cos_d")] != 0
    assert (got[1:, ALL.index("cos_d")] == 0).all()


def test_space_and_no_road(merge_env):
    u = merge_env
    for kwargs in CONFIGS.values():
        stock, fast = _pair(u, kwargs)
        assert fast.space() == stock.space()
        assert fast.observe().shape == fast.space().shape
    stock, fast = _pair(u, {})
    road, u.road = u.road, None
    try:
        z_stock, z_fast = stock.observe(), fast.observe()
    finally:
        u.road = road
    assert z_fast.dtype == z_stock.dtype and z_fast.shape == z_stock.shape
    assert not z_fast.any()


def test_make_observation(merge_env):
    u = merge_env
    obs = make_observation(u, {"type": FAST_KINEMATICS, "vehicles_count": 4, "absolute": True})
    assert type(obs) is FastKinematicObservation
    assert obs.vehicles_count == 4 and obs.absolute
    assert FAST_KINEMATICS == "FastKinematics"
    stock = make_observation(u, {"type": "Kinematics", "vehicles_count": 4})
    assert type(stock) is KinematicObservation
    assert isinstance(make_observation(u, {"type": "TimeToCollision"}), TimeToCollisionObservation)
    with pytest.raises(ValueError, match=r"observation\.type.*'Bogus'.*FastKinematics.*Kinematics"):
        make_observation(u, {"type": "Bogus"})
    with pytest.raises(ValueError, match=r"observation\.type"):
        make_observation(u, {"vehicles_count": 3})
    with pytest.raises(ValueError, match=r"observation\.vehicle_count"):
        make_observation(u, {"type": FAST_KINEMATICS, "vehicle_count": 3})


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"features": ["x", "speed"]}, r"observation\.features.*speed"),
        ({"features": ["x", "x"]}, r"observation\.features"),
        ({"vehicles_count": 0}, r"observation\.vehicles_count"),
        ({"vehicles_count": 2.5}, r"observation\.vehicles_count"),
        ({"order": "random"}, r"observation\.order"),
        ({"features_range": {"x": [1.0]}}, r"observation\.features_range\.x"),
        ({"features_range": {"y": [2, 2]}}, r"observation\.features_range\.y"),
        ({"features_range": {"vx": "ab"}}, r"observation\.features_range\.vx"),
    ],
)
def test_bad_config_names_field(merge_env, kwargs, field):
    with pytest.raises(ValueError, match=field):
        FastKinematicObservation(merge_env, **kwargs)
