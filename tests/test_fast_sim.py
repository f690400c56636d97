"""FastRoad simulates exactly what highway-env's stock Road does (issue 3).

Every episode test runs the same env twice, ``fast_simulation`` False then True, with the same seed
and the same actions, and compares after every decision step: the state of every vehicle
(position, speed, heading, lane, target lane, crash flag, IDM timer, applied action), the
observation, reward, terminated/truncated and the whole info dict, to 1e-9 (they are in fact bit
identical).  With culling on, the comparison covers every vehicle still simulated by the fast road,
and always the ego.
"""
from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.objects import Landmark, Obstacle

import dsmop_torchrl  # noqa: F401  (registers the env id)
from dsmop_torchrl.envs import DENSITY_LEVELS, ENV_ID_V0
from dsmop_torchrl.envs.fast_road import FastRoad
from dsmop_torchrl.envs.fast_sim.collisions import _surely_apart
from dsmop_torchrl.envs.fast_sim.frame import _Frame
from dsmop_torchrl.envs.fast_sim.kinds import _CONTROLLED, _IDM, _UNKNOWN, _vehicle_kind
from dsmop_torchrl.envs.sim import numerics
from dsmop_torchrl.envs.sim.lanes import LaneTable

ATOL = 1e-9

#: the scenario these tests run on (tests/test_scenario_v1.py reruns some of them on v1)
ENV_ID = ENV_ID_V0


# --------------------------------------------------------------------------------- helpers
def _vehicle_state(v) -> tuple:
    action = v.action if isinstance(v.action, dict) else {}
    return (
        (float(v.position[0]), float(v.position[1]), float(v.speed), float(v.heading),
         float(getattr(v, "timer", 0.0)), float(action.get("steering", 0.0)), float(action.get("acceleration", 0.0))),
        (tuple(v.lane_index), tuple(getattr(v, "target_lane_index", ()) or ()), bool(v.crashed)),
    )


class Recorder:
    """Runs one episode and records, per decision step, obs/reward/flags/info and vehicle states
    keyed by the vehicle's index in ``road.vehicles`` right after reset."""

    def __init__(self, config: dict, seed: int, policy, steps: int, setup=None, render_mode=None):
        self.env = gym.make(ENV_ID, config=config, render_mode=render_mode)
        obs, info = self.env.reset(seed=seed)
        env = self.env.unwrapped
        if setup is not None:
            setup(env)
        self.ids = {id(v): k for k, v in enumerate(env.road.vehicles)}
        self.ego_key = self.ids[id(env.vehicle)]
        self.records = [self._record(obs, None, False, False, info)]
        for t in range(steps):
            obs, reward, terminated, truncated, info = self.env.step(policy(env, t))
            self.records.append(self._record(obs, reward, terminated, truncated, info))
            if terminated or truncated:
                break

    def _record(self, obs, reward, terminated, truncated, info) -> dict:
        road = self.env.unwrapped.road
        return {
            "obs": np.array(obs, dtype=np.float64),
            "reward": reward,
            "flags": (terminated, truncated),
            "info": copy.deepcopy(info),
            "vehicles": {self.ids.setdefault(id(v), len(self.ids)): _vehicle_state(v) for v in road.vehicles},
        }


def _assert_close(a, b, where: str) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            _assert_close(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (bool, str, tuple, type(None), np.bool_)) or isinstance(b, (bool, str, tuple, type(None))):
        assert a == b, f"{where}: {a!r} != {b!r}"
    else:
        np.testing.assert_allclose(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64),
                                   rtol=0, atol=ATOL, err_msg=where)


def assert_same_episode(stock: Recorder, fast: Recorder, all_vehicles: bool = True) -> None:
    """The fast episode equals the stock one; ``all_vehicles=False``: only the vehicles the fast
    road still simulates (culling), which must include the ego."""
    assert len(stock.records) == len(fast.records), "episode lengths differ"
    for t, (a, b) in enumerate(zip(stock.records, fast.records)):
        np.testing.assert_allclose(a["obs"], b["obs"], rtol=0, atol=ATOL, err_msg=f"obs at step {t}")
        _assert_close(a["reward"], b["reward"], f"reward at step {t}")
        assert a["flags"] == b["flags"], f"terminated/truncated at step {t}"
        _assert_close(a["info"], b["info"], f"info at step {t}")
        assert stock.ego_key in b["vehicles"], f"ego not simulated at step {t}"
        if all_vehicles:
            assert a["vehicles"].keys() == b["vehicles"].keys(), f"vehicle set at step {t}"
        for key, (floats, discrete) in b["vehicles"].items():
            stock_floats, stock_discrete = a["vehicles"][key]
            np.testing.assert_allclose(floats, stock_floats, rtol=0, atol=ATOL, err_msg=f"vehicle {key} at step {t}")
            assert discrete == stock_discrete, f"vehicle {key} lane/crash at step {t}"


def random_discrete(seed: int):
    rng = np.random.default_rng(seed)
    actions = [int(a) for a in rng.integers(0, 5, 400)]
    return lambda env, t: actions[t]


def random_continuous(seed: int):
    """Random throttle, small random steering (full-range steering leaves the road at once)."""
    rng = np.random.default_rng(seed)
    actions = [np.array([rng.uniform(-1, 1), rng.uniform(-0.06, 0.06)], dtype=np.float32) for _ in range(400)]
    return lambda env, t: actions[t]


def both(config: dict, seed: int, policy_factory, steps: int = 400, **kwargs) -> tuple[Recorder, Recorder]:
    stock = Recorder({**config, "fast_simulation": False}, seed, policy_factory(seed), steps, **kwargs)
    fast = Recorder({**config, "fast_simulation": True}, seed, policy_factory(seed), steps, **kwargs)
    assert type(stock.env.unwrapped.road) is Road
    assert type(fast.env.unwrapped.road) is FastRoad
    return stock, fast


# --------------------------------------------------------------------------------- episodes
@pytest.mark.parametrize("level", sorted(DENSITY_LEVELS))
@pytest.mark.parametrize("seed", [0, 1])
def test_discrete_episodes_identical(level, seed):
    stock, fast = both({"density_range": DENSITY_LEVELS[level]}, seed, random_discrete)
    assert len(stock.records) > 20
    assert_same_episode(stock, fast)


@pytest.mark.parametrize("seed", [2, 3])
def test_continuous_episodes_identical(seed):
    config = {"density_range": DENSITY_LEVELS["high"], "action": {"type": "ContinuousAction"}, "offroad_terminal": False}
    stock, fast = both(config, seed, random_continuous, steps=90)
    assert len(stock.records) > 20
    assert_same_episode(stock, fast)


def test_crashes_are_reproduced():
    """The ego keeps the ramp at top speed into the obstacle: the crash flags and the collision
    impacts must match too (and there must be a crash for this test to mean anything)."""
    faster = lambda env, t: 3  # noqa: E731  FASTER
    stock, fast = both({"density_range": DENSITY_LEVELS["high"]}, 4, lambda seed: faster)
    assert stock.records[-1]["info"]["crashed"]
    assert_same_episode(stock, fast)


@pytest.mark.parametrize(
    "extra",
    [
        {"neighbour_vehicles_connected_lanes": True},
        {"show_trajectories": True},  # record_history: Vehicle.create_from every frame
        {"other_vehicles_type": "highway_env.vehicle.behavior.LinearVehicle"},  # stock act/step fallback
    ],
    ids=["connected_lanes", "history", "linear_vehicles"],
)
def test_options_and_fallback_identical(extra):
    stock, fast = both({"density_range": DENSITY_LEVELS["high"], **extra}, 5, random_discrete, steps=45)
    assert_same_episode(stock, fast)


def test_randomized_behaviour_identical():
    """Per-instance class constants (IDMVehicle.randomize_behavior sets DELTA) are honoured."""

    def randomize(env):
        for v in env.road.vehicles:
            if isinstance(v, IDMVehicle):
                v.randomize_behavior()
        assert len({v.DELTA for v in env.road.vehicles if isinstance(v, IDMVehicle)}) > 1

    stock, fast = both({"density_range": DENSITY_LEVELS["high"]}, 6, random_discrete, steps=45, setup=randomize)
    assert_same_episode(stock, fast)


def test_a_tiny_difference_is_detected():
    """The comparison can fail: 1e-7 m/s on one vehicle's speed is caught within the episode."""

    def nudge(env):
        env.road.vehicles[3].speed += 1e-7

    stock = Recorder({"density_range": DENSITY_LEVELS["high"]}, 7, random_discrete(7), 60)
    nudged = Recorder({"density_range": DENSITY_LEVELS["high"], "fast_simulation": True}, 7, random_discrete(7), 60, setup=nudge)
    with pytest.raises(AssertionError):
        assert_same_episode(stock, nudged)


# --------------------------------------------------------------------------------- culling
def _stall(env, t):
    """Brake to a stop on the ramp and wait: the episode runs to the time limit."""
    return np.array([-0.8 if env.vehicle.speed > 0.5 else 0.0, 0.0], dtype=np.float32)


@pytest.mark.parametrize("level", ["low", "high"])
def test_culling_keeps_the_ego_world_identical(level):
    config = {"density_range": DENSITY_LEVELS[level], "action": {"type": "ContinuousAction"}, "time_limit": 30.0}

    def enable(env):
        env.road.time_limit = env.config["time_limit"]

    stock = Recorder({**config, "fast_simulation": False}, 8, _stall, 400)
    culled = Recorder({**config, "fast_simulation": True}, 8, _stall, 400, setup=enable)
    road = culled.env.unwrapped.road
    assert stock.records[-1]["flags"] == (False, True), "the stalled episode must run to the time limit"
    assert len(road.culled_vehicles) >= 3, "culling must happen in this scenario"
    assert culled.env.unwrapped.vehicle not in road.culled_vehicles
    assert all(v.position[0] > 466 for v in road.culled_vehicles)  # past the end of the road
    assert_same_episode(stock, culled, all_vehicles=False)


def test_culling_off_without_time_limit_and_when_vehicles_join():
    config = {"density_range": DENSITY_LEVELS["high"], "action": {"type": "ContinuousAction"}, "fast_simulation": True}
    def disable(env):
        env.road.time_limit = None

    free = Recorder(config, 8, _stall, 400, setup=disable)
    assert free.env.unwrapped.road.culled_vehicles == []  # no time_limit on the road: no culling
    default = Recorder(config, 8, _stall, 400)
    assert default.env.unwrapped.road.culled_vehicles  # MergeRampEnv hands its time limit to the road

    def enable(env):
        env.road.time_limit = 30.0

    def join_later(env, t):
        if t == 120:  # after culling started, a vehicle joins: the guarantee no longer holds
            road = env.road
            assert road.culled_vehicles
            road.vehicles.append(IDMVehicle.make_on_lane(road, ("a", "b", 0), 0.0, speed=20.0))
        return _stall(env, t)

    joined = Recorder(config, 8, join_later, 400, setup=enable)
    road = joined.env.unwrapped.road
    records = joined.records
    changes = [t for t in range(1, len(records)) if len(records[t]["vehicles"]) != len(records[t - 1]["vehicles"])]
    assert road._culling_disabled and road.culled_vehicles
    # the vehicle set changed last when the vehicle joined (recorded at step 121): no culling after
    assert changes[-1] == 121 and len(records[121]["vehicles"]) > len(records[120]["vehicles"])


# --------------------------------------------------------------------------------- components
def _merge_road(road_cls, connected=False):
    env = gym.make(ENV_ID).unwrapped
    env.reset(seed=0)
    road = road_cls(network=env.road.network, np_random=np.random.default_rng(0),
                    neighbour_vehicles_connected_lanes=connected)
    return road


def test_lane_geometry_matches_stock():
    road = _merge_road(FastRoad)
    lanes = LaneTable(road.network)
    assert lanes.supported and lanes.has_sine
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-50, 520, 400), rng.uniform(-6, 20, 400)
    h = rng.uniform(-4, 4, 400)
    rows, s, r = lanes.closest(x, y, h)
    for k in range(400):
        p = np.array([x[k], y[k]])
        assert lanes.indexes[rows[k]] == road.network.get_closest_lane_index(p, h[k])
        for row, lane in enumerate(lanes.lanes):
            assert (s[row, k], r[row, k]) == lane.local_coordinates(p)


_NP_DOT = np.dot
#: stand-ins for the scalar np.dot that stock highway-env calls, one per way a platform may round:
#: as this machine does; plain arithmetic (no fused multiply-add); exactly as the batched matmul
#: (the fast path is valid); and one ulp off every product sum (the fast path can never be valid)
_DOTS = {
    "this_machine": _NP_DOT,
    "plain": lambda x, y: float(x[0] * y[0] + x[1] * y[1]),
    "as_batched": lambda x, y: float((np.asarray(x)[None, None, :] @ np.asarray(y)[None, :, None]).reshape(-1)[0]),
    "one_ulp_off": lambda x, y: float(np.nextafter(_NP_DOT(x, y), np.inf)),
}


@pytest.mark.parametrize("dot", sorted(_DOTS))
def test_rowwise_dot_is_np_dot(monkeypatch, dot):
    """The property the simulators rely on: ``rowwise_dot`` equals the stock scalar ``np.dot`` bit for bit,
    whichever way numpy rounds it (its detection picks the batched path only where that holds)."""
    monkeypatch.setattr(np, "dot", _DOTS[dot])
    # the switch is read where rowwise_dot lives, so it is patched there
    monkeypatch.setattr(numerics, "_BATCHED_DOT_OK", numerics.batched_dot_is_np_dot())
    if dot == "one_ulp_off":
        assert not numerics._BATCHED_DOT_OK  # the detection sees the disagreement
    rng = np.random.default_rng(1)
    a, b = rng.normal(scale=20, size=(300, 2)), rng.normal(size=(300, 2))
    got = numerics.rowwise_dot(a, b)
    assert got.dtype == np.float64 and got.shape == (300,)
    assert all(got[k] == np.dot(a[k], b[k]) for k in range(300))


def _populate(road, rng, n=30):
    lanes = [("a", "b", 0), ("a", "b", 1), ("b", "c", 0), ("b", "c", 1), ("b", "c", 2), ("c", "d", 0), ("j", "k", 0), ("k", "b", 0)]
    for k in range(n):
        lane_index = lanes[rng.integers(len(lanes))]
        lane = road.network.get_lane(lane_index)
        s = float(rng.uniform(-10, lane.length + 10)) if k % 7 else 40.0  # several exact ties at s = 40
        v = IDMVehicle(road, lane.position(s, float(rng.uniform(-2.5, 2.5))), lane.heading_at(s), float(rng.uniform(5, 25)))
        road.vehicles.append(v)
    road.objects.append(Obstacle(road, road.network.get_lane(("b", "c", 2)).position(80, 0)))
    road.objects.append(Landmark(road, road.network.get_lane(("a", "b", 0)).position(100, 0)))


@pytest.mark.parametrize("connected", [False, True])
def test_neighbour_queries_match_stock(connected):
    road = _merge_road(FastRoad, connected)
    _populate(road, np.random.default_rng(2))
    stock = Road(network=road.network, vehicles=road.vehicles, road_objects=road.objects,
                 neighbour_vehicles_connected_lanes=connected)
    road._frame = _Frame(road, road._lane_table())  # as during act()
    lane_indices = list(LaneTable(road.network).indexes)
    for v in road.vehicles:
        for lane_index in lane_indices + [None]:
            assert road.neighbour_vehicles(v, lane_index) == stock.neighbour_vehicles(v, lane_index)


def test_close_objects_to_matches_stock():
    road = _merge_road(FastRoad)
    _populate(road, np.random.default_rng(3), n=40)
    stock = Road(network=road.network, vehicles=road.vehicles, road_objects=road.objects)
    ego = road.vehicles[0]
    # a vehicle at exactly the perception distance (the stock test is a strict <)
    far = IDMVehicle(road, ego.position + np.array([200.0, 0.0]), 0.0, 20.0)
    road.vehicles.append(far)
    for v in road.vehicles[:10] + [far]:
        for see_behind in (True, False):
            for count in (None, 4):
                for vehicles_only in (False, True):
                    args = (v, 200.0, count, see_behind, True, vehicles_only)
                    assert road.close_objects_to(*args) == stock.close_objects_to(*args)
        assert road.close_objects_to(v, 60.0, sort=False) == stock.close_objects_to(v, 60.0, sort=False)


def test_collision_broad_phase_keeps_stock_collisions():
    """Touching, nearly touching and overlapping pairs (vehicles and obstacle) crash exactly as in
    the stock road, including the impact displacement applied at the next step."""
    results = []
    for road_cls in (Road, FastRoad):
        road = _merge_road(road_cls)
        lane = road.network.get_lane(("a", "b", 0))
        gaps = [5.0, 5.2, 5.39, 5.41, 7.0, 4.0, 9.0]
        x = 20.0
        for k, gap in enumerate(gaps):
            road.vehicles.append(IDMVehicle(road, lane.position(x, 0.0), 0.0, 20.0 - k))
            x += gap
        road.vehicles.append(IDMVehicle(road, lane.position(x, 0.3), 0.02, 25.0))
        road.objects.append(Obstacle(road, lane.position(x + 3.0, 0.0)))
        for _ in range(4):
            road.act()
            road.step(1 / 15)
        results.append([(v.crashed, v.position.tolist(), v.speed) for v in road.vehicles])
    assert any(crashed for crashed, _, _ in results[0]) and not all(crashed for crashed, _, _ in results[0])
    assert results[0] == results[1]


def test_separating_axis_filter_never_hides_a_stock_collision():
    """Whenever the fast road skips a near pair as surely apart, the stock test agrees: neither
    intersecting nor will-intersect (so handle_collisions would have done nothing)."""
    road = _merge_road(Road)
    rng = np.random.default_rng(4)
    skipped = colliding = 0
    for _ in range(3000):
        a = IDMVehicle(road, rng.uniform(-3, 3, 2) + [100.0, 2.0], float(rng.normal(0, 0.3)), float(rng.uniform(-5, 40)))
        if rng.random() < 0.2:
            b = Obstacle(road, rng.uniform(-4, 4, 2) + [100.0, 2.0])
        else:
            b = IDMVehicle(road, rng.uniform(-7, 7, 2) + [100.0, 2.0], float(rng.normal(0, 0.3)), float(rng.uniform(-5, 40)))
        intersecting, will_intersect, _ = a._is_colliding(b, 1 / 15)
        colliding += bool(intersecting or will_intersect)
        if _surely_apart(a, b, 1 / 15):
            skipped += 1
            assert not intersecting and not will_intersect
    assert skipped > 500 and colliding > 500  # both outcomes well represented


def test_drop_in_constructor_and_copy():
    road = _merge_road(FastRoad)
    positional = FastRoad(road.network, [], [], np.random.default_rng(0), True, True)
    assert positional.record_history and positional.neighbour_vehicles_connected_lanes
    # deepcopy of a running env (AbstractEnv.simplify, MergeRampEnv.__deepcopy__) continues identically
    env = gym.make(ENV_ID, config={"fast_simulation": True, "density_range": DENSITY_LEVELS["high"]}).unwrapped
    env.reset(seed=9)
    for a in (1, 3, 1):
        env.step(a)
    twin = copy.deepcopy(env)
    for a in (0, 1, 4, 1, 2):
        assert np.array_equal(env.step(a)[0], twin.step(a)[0])
    assert [v.position.tolist() for v in env.road.vehicles] == [v.position.tolist() for v in twin.road.vehicles]


def test_rendering_with_fast_road():
    env = gym.make(ENV_ID, config={"fast_simulation": True}, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(1)
    image = env.render()
    assert image.shape == (150, 600, 3) and image.std() > 0
    env.close()


def test_vehicle_kinds():
    assert _vehicle_kind(IDMVehicle) == _IDM
    assert _vehicle_kind(MDPVehicle) == _CONTROLLED

    class Tweaked(IDMVehicle):
        def acceleration(self, *args, **kwargs):
            return 0.0

    assert _vehicle_kind(Tweaked) == _UNKNOWN


# --------------------------------------------------------------------------------- sweep
@pytest.mark.slow
@pytest.mark.parametrize("level", sorted(DENSITY_LEVELS))
@pytest.mark.parametrize("action", ["DiscreteMetaAction", "ContinuousAction"])
def test_sweep_identical(level, action):
    for seed in range(10, 16):
        config = {"density_range": DENSITY_LEVELS[level], "action": {"type": action}}
        policy = random_discrete
        if action == "ContinuousAction":
            config["offroad_terminal"] = False
            policy = random_continuous
        stock, fast = both(config, seed, policy, steps=120)
        assert_same_episode(stock, fast)
