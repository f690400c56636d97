"""The DSMOP-Drive on-ramp merge scenario (paper Sec. III-A reward design, Sec. IV-A setup).

``MergeRampEnv`` keeps highway-env's merge road (two main-road lanes, an on-ramp ``j -> k -> b -> c``
with an acceleration lane ``("b","c",2)`` closed by an obstacle at x = 310 m) and changes what the
paper's task needs:

* the ego starts on the on-ramp lane ``("j","k",0)`` and must merge into main-road traffic;
* main-road traffic density ``rho ~ U(density_range)`` per episode, vehicles placed with highway-env's
  ``Vehicle.create_random`` spacing rule scaled by ``1/rho`` (higher density, smaller gaps);
* termination on crash, off-road or success, truncation at ``time_limit`` seconds;
* ``info`` carries every raw quantity of Eq. 11-14 for one decision step (see ``INFO_KEYS``);
* ``ContinuousAction`` works (stock merge-v0 raises in ``_rewards``);
* the default observation is the numpy ``FastKinematics`` (identical to highway-env's Kinematics).

Restricted zones and prohibited actions (the ``C_action`` term of Eq. 14) are defined in
:func:`MergeRampEnv.zone` and :func:`MergeRampEnv.is_prohibited`; ``docs/environment.md`` has the table.
"""
from __future__ import annotations

import math

import numpy as np
from highway_env import utils
from highway_env.envs.common.action import ContinuousAction, DiscreteMetaAction, action_factory
from highway_env.envs.merge_env import MergeEnv
from highway_env.road.lane import LineType, SineLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.objects import Obstacle

from dsmop_torchrl import rewards
from dsmop_torchrl.envs.geometry import (
    ACCEL_LANE, ACCEL_LANE_END_X, ACCEL_LANE_START_X, MAIN_LANES_Y, MAIN_ROAD_EDGES, RAMP_AMPLITUDE, RAMP_EDGES,
    RAMP_Y, ROAD_END_X, SECTION_LENGTHS, main_road_edge,
)
from dsmop_torchrl.envs.observation import make_observation
from dsmop_torchrl.envs.registry import DENSITY_LEVELS
from dsmop_torchrl.info import INFO_KEYS  # noqa: F401  (part of this module's interface)

#: Restricted zones S_zone (Eq. 14).  "ramp": the on-ramp before the merge section (barriers on both
#: sides); "accel_lane": the acceleration lane (barrier on its right); "accel_lane_end": the last
#: ``end_zone_length`` metres of the acceleration lane before the obstacle.
ZONES = ("none", "ramp", "accel_lane", "accel_lane_end")
#: [m/s] the highest initial speed a config may give (highway-env's vehicles drive at most 40 m/s)
MAX_SCENE_SPEED = 100.0
#: [s] the longest episode a config may ask for
MAX_TIME_LIMIT = 3600.0

# INFO_KEYS (the info keys of every step, Eq. 11-14 inputs) live in dsmop_torchrl.info, which the
# transforms import without importing the env (and highway-env).


def _check_finite_numbers(node, path: str = "") -> None:
    """No nan or inf anywhere in the config (nested sections and lists included), named by its path:
    a nan goal or speed would not fail, it would make every episode silently impossible."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, (list, tuple)) else ()
    for key, value in items:
        where = f"{path}.{key}" if isinstance(node, dict) and path else f"{path}[{key}]" if path else str(key)
        if isinstance(value, (dict, list, tuple)):
            _check_finite_numbers(value, where)
        elif isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and not math.isfinite(value):
            raise ValueError(f"{where} must be finite, got {value!r}")


def _number(config: dict, key: str, low: float, high: float, open_low: bool = False) -> float:
    value = config[key]
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not (
            (low < value if open_low else low <= value) and value <= high):
        raise ValueError(f"{key} must be a number in {'(' if open_low else '['}{low:g}, {high:g}], got {value!r}")
    return float(value)


def _check_scene(config: dict) -> None:
    """The scene's geometry and speeds where they can make the task impossible: the goal on the road,
    speeds a vehicle can drive, the traffic placed in order, an episode of at most an hour."""
    _number(config, "goal_x", 0.0, float(ROAD_END_X), open_low=True)
    _number(config, "ego_start", 0.0, float(ROAD_END_X))
    _number(config, "ego_speed", 0.0, MAX_SCENE_SPEED)
    speeds = config["main_road_speed"]
    if (not isinstance(speeds, (list, tuple)) or len(speeds) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in speeds)
            or not 0.0 <= speeds[0] <= speeds[1] <= MAX_SCENE_SPEED):
        raise ValueError(f"main_road_speed must be a pair (lo, hi) of speeds with 0 <= lo <= hi <= "
                         f"{MAX_SCENE_SPEED:g} m/s, got {speeds!r}")
    start = _number(config, "traffic_start", -10_000.0, 10_000.0)
    if _number(config, "traffic_end", -10_000.0, 10_000.0) < start:
        raise ValueError(f"traffic_end must be >= traffic_start ({start:g}), got {config['traffic_end']!r}")
    _number(config, "end_zone_length", 0.0, float(ACCEL_LANE_END_X - ACCEL_LANE_START_X))
    _number(config, "neighbour_range", 0.0, 10_000.0, open_low=True)


def _check_config(config: dict, env_cls: type | None = None) -> None:
    """Fail early, naming the field, on configurations that would otherwise break mid-episode.

    Top-level keys outside ``env_cls.default_config()`` (``MergeRampEnv`` by default; read at call
    time, so every key a default config holds is valid) are refused: highway-env would silently
    ignore them. The reward settings are checked by :func:`dsmop_torchrl.rewards.check_settings`.
    """
    valid = (env_cls or MergeRampEnv).default_config()
    unknown = sorted(str(key) for key in config if key not in valid)
    if unknown:
        raise ValueError(f"unknown config key(s) {unknown}; valid keys: {', '.join(sorted(map(str, valid)))}")
    rewards.check_settings(**{key: config[key] for key in ("w_steer", "lambda_c", "xi", "v_max", "flow_scale")
                              if key in config})
    _check_finite_numbers(config)
    _check_scene(config)
    lo_hi = config["density_range"]
    try:
        lo, hi = (float(v) for v in lo_hi)
    except (TypeError, ValueError):
        raise ValueError(f"density_range must be a pair (lo, hi), got {lo_hi!r}") from None
    if not (0.0 <= lo <= 1.0 and 0.0 <= hi <= 1.0):
        raise ValueError(f"density_range values must lie in [0, 1], got {lo_hi!r}")
    if lo > hi:
        raise ValueError(f"density_range must have lo <= hi, got {lo_hi!r}")
    if lo == 0.0:
        raise ValueError("density_range lo must be > 0 (spacing is proportional to 1/density)")
    time_limit = config["time_limit"]
    if not isinstance(time_limit, (int, float)) or not 0 < time_limit <= MAX_TIME_LIMIT:
        raise ValueError(f"time_limit must be a positive number of seconds (at most {MAX_TIME_LIMIT:g}), "
                         f"got {time_limit!r}")
    action_type = config["action"].get("type")
    if action_type not in ("DiscreteMetaAction", "ContinuousAction"):
        raise ValueError(
            f"action.type must be 'DiscreteMetaAction' or 'ContinuousAction', got {action_type!r}"
        )
    for key in ("simulation_frequency", "policy_frequency"):
        if not config[key] > 0:
            raise ValueError(f"{key} must be positive, got {config[key]!r}")
    if config["simulation_frequency"] % config["policy_frequency"]:
        raise ValueError("simulation_frequency must be a multiple of policy_frequency")
    if config["vehicles_count"] is not None and config["vehicles_count"] < 0:
        raise ValueError(f"vehicles_count must be >= 0 or None, got {config['vehicles_count']!r}")


_PROHIBITED_MANEUVERS = ("action_label", "behaviour")
#: [m/s^2] mean acceleration over a step above which the ego counts as gaining speed (the speed
#: controller settles on a target speed with residual accelerations of ~1e-3)
END_ZONE_ACCEL_TOL = 0.1
#: [m/s] the speed controller settles on a target speed from either side: below ramp_min_speed
#: means below it by more than this
SPEED_TOL = 0.5


def _check_scenario_keys(config: dict) -> None:
    """The keys that tell v0 from v1 (docs/environment.md): named errors for bad values."""
    mode = config["prohibited_maneuvers"]
    if mode not in _PROHIBITED_MANEUVERS:
        raise ValueError(f"prohibited_maneuvers must be one of {list(_PROHIBITED_MANEUVERS)}, got {mode!r}")
    for key, lo in (("barrier_margin", 0.0), ("stopped_speed", 0.0), ("end_zone_brake", 1e-6),
                    ("ramp_min_speed", 0.0)):
        value = config[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < lo:
            raise ValueError(f"{key} must be a finite number >= {lo}, got {value!r}")
    if not isinstance(config["lane_change_lock"], bool):
        raise ValueError(f"lane_change_lock must be true or false, got {config['lane_change_lock']!r}")
    speeds = config["action"].get("target_speeds")
    if speeds is not None:
        try:
            arr = np.asarray(speeds, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"action.target_speeds must be a list of speeds [m/s], got {speeds!r}") from None
        if arr.size < 2 or not np.all(np.isfinite(arr)) or np.any(arr < 0) or np.any(np.diff(arr) <= 0):
            raise ValueError(
                f"action.target_speeds must hold >= 2 finite, non-negative, increasing speeds, got {speeds!r}"
            )
        # MDPVehicle.speed_to_index assumes a uniform grid
        if not np.allclose(np.diff(arr), arr[1] - arr[0]):
            raise ValueError(f"action.target_speeds must be evenly spaced (MDPVehicle assumes it), got {speeds!r}")


class MergeRampEnv(MergeEnv):
    """On-ramp merge with traffic density levels, the DSMOP-Drive raw objectives in ``info``.

    Example:
        >>> import gymnasium as gym, dsmop_torchrl
        >>> env = gym.make("dsmop/MergeRamp-v0", config={"density_range": (0.8, 1.0)})
        >>> obs, info = env.reset(seed=0)
        >>> obs, r, terminated, truncated, info = env.step(1)
        >>> sorted(k for k in ("ego_x", "crashed", "density") if k in info)
        ['crashed', 'density', 'ego_x']
    """

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update(
            {
                "observation": {"type": "FastKinematics"},
                "action": {"type": "DiscreteMetaAction"},
                "simulation_frequency": 15,
                "policy_frequency": 5,
                "time_limit": 30.0,  # [s] truncation
                "density_range": DENSITY_LEVELS["medium"],
                "vehicles_count": None,  # None: fill the main road at the sampled density
                "traffic_start": -100.0,  # [m] first main-road vehicle (upstream of the road start)
                "traffic_end": 440.0,  # [m] no vehicle placed beyond this
                "main_road_speed": (21.0, 25.0),  # [m/s] initial speeds of main-road traffic
                "ego_start": 30.0,  # [m] along the on-ramp lane ("j","k",0)
                "ego_speed": 25.0,  # [m/s]
                "goal_x": 370.0,  # [m] success line on the main road (stock merge terminates there)
                "end_zone_length": 30.0,  # [m] of the acceleration lane before the obstacle
                "neighbour_range": 50.0,  # [m] longitudinal window defining "neighbours"
                "invalid_steering": 0.25,  # normalized steering towards a barrier that is prohibited
                "offroad_terminal": True,
                "fast_simulation": True,  # FastRoad: identical trajectories, ~7-8x stock (docs/performance.md, "The simulator")
                # Eq. 11-14 parameters used for the env's own scalar reward (the TorchRL transform
                # has its own copy of these settings).
                "w_steer": 0.5,
                "lambda_c": 1.0,
                "xi": (1.0, 1.0, 1.0),
                "v_max": 30.0,
                "flow_scale": 10.0,
                # How C_action's "prohibited maneuver" is judged (docs/environment.md):
                # "action_label" (v0): by the chosen action's name, before the step;
                # "behaviour" (v1): by what the ego did during the step (MergeRampEnv.prohibited_maneuver).
                "prohibited_maneuvers": "action_label",
                "barrier_margin": 1.0,  # [m] lateral offset towards a barrier beyond which drifting is prohibited
                "stopped_speed": 0.5,  # [m/s] below this the ego counts as stopped (not moving to the dead end)
                "ramp_min_speed": 0.0,  # [m/s] (v1: 10) slower, on the ramp or the acceleration lane before its end zone, is prohibited
                "end_zone_brake": 5.0,  # [m/s^2] the deceleration the ego must be able to stop at (IDM's comfortable -5)
                # v1: a lane-change command while a lane change is in progress is ignored (a driver
                # finishes one lane change before starting the next); v0 stacks them (stock highway-env).
                "lane_change_lock": False,
            }
        )
        return cfg

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        # Validate before highway-env builds spaces, so bad fields are named instead of failing deep.
        full = self.default_config()
        if config:
            full.update(config)
        _check_config(full)
        _check_scenario_keys(full)
        self._frame_accel: list[float] = []
        self._frame_steer: list[float] = []
        self.density = float(np.mean(full["density_range"]))
        super().__init__(config=config, render_mode=render_mode)

    def configure(self, config: dict) -> None:
        super().configure(config)
        if config:
            _check_config(self.config)
            _check_scenario_keys(self.config)

    # ----------------------------------------------------------------------------------- spaces
    def define_spaces(self) -> None:
        self.observation_type = make_observation(self, self.config["observation"])
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    # ------------------------------------------------------------------------------------- scene
    def _reset(self) -> None:
        lo, hi = self.config["density_range"]
        self.density = float(self.np_random.uniform(lo, hi))
        self._make_road()
        self._make_vehicles()
        self._last_info_x = float(self.vehicle.position[0])

    def _make_road(self) -> None:
        # Same network as MergeEnv._make_road (envs/geometry.py has its numbers); only the Road class
        # differs (fast_simulation).
        net = RoadNetwork()
        ends = list(SECTION_LENGTHS)
        c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
        y = list(MAIN_LANES_Y)
        line_type = [[c, s], [n, c]]
        line_type_merge = [[c, s], [n, s]]
        for i in range(2):
            net.add_lane("a", "b", StraightLane([0, y[i]], [sum(ends[:2]), y[i]], line_types=line_type[i]))
            net.add_lane(
                "b", "c",
                StraightLane([sum(ends[:2]), y[i]], [sum(ends[:3]), y[i]], line_types=line_type_merge[i]),
            )
            net.add_lane("c", "d", StraightLane([sum(ends[:3]), y[i]], [sum(ends), y[i]], line_types=line_type[i]))
        amplitude = RAMP_AMPLITUDE
        ljk = StraightLane([0, RAMP_Y], [ends[0], RAMP_Y], line_types=[c, c], forbidden=True)
        lkb = SineLane(
            ljk.position(ends[0], -amplitude), ljk.position(sum(ends[:2]), -amplitude), amplitude,
            2 * np.pi / (2 * ends[1]), np.pi / 2, line_types=[c, c], forbidden=True,
        )
        lbc = StraightLane(
            lkb.position(ends[1], 0), lkb.position(ends[1], 0) + [ends[2], 0], line_types=[n, c], forbidden=True
        )
        net.add_lane("j", "k", ljk)
        net.add_lane("k", "b", lkb)
        net.add_lane("b", "c", lbc)
        road_cls, extra = Road, {}
        if self.config["fast_simulation"]:
            from dsmop_torchrl.envs.fast_road import FastRoad

            # time_limit lets FastRoad drop vehicles that provably cannot interact any more
            road_cls, extra = FastRoad, {"time_limit": float(self.config["time_limit"])}
        road = road_cls(
            network=net,
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
            neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"],
            **extra,
        )
        road.objects.append(Obstacle(road, lbc.position(ends[2], 0)))
        self.road = road

    def _make_vehicles(self) -> None:
        road = self.road
        ramp = road.network.get_lane(("j", "k", 0))
        ego = self.action_type.vehicle_class(
            road, ramp.position(self.config["ego_start"], 0.0), ramp.heading_at(self.config["ego_start"]),
            self.config["ego_speed"],
        )
        road.vehicles.append(ego)
        self.vehicle = ego

        other_cls = utils.class_from_path(self.config["other_vehicles_type"])
        n_lanes = len(road.network.graph["a"]["b"])
        lo_v, hi_v = self.config["main_road_speed"]
        x = float(self.config["traffic_start"])
        count = 0
        limit = self.config["vehicles_count"]
        while limit is None or count < limit:
            # The spacing rule of highway-env's Vehicle.create_random, with spacing = 1 / density.
            lane_id = int(self.np_random.integers(n_lanes))
            speed = float(self.np_random.uniform(lo_v, hi_v))
            offset = (1.0 / self.density) * (12 + 1.0 * speed) * np.exp(-5 / 40 * n_lanes)
            x += offset * self.np_random.uniform(0.9, 1.1)
            if x > self.config["traffic_end"]:
                break
            lane = road.network.get_lane((*main_road_edge(x), lane_id))
            s = x - lane.start[0]
            vehicle = other_cls(road, lane.position(s, 0.0), lane.heading_at(s), speed)
            road.vehicles.append(vehicle)
            count += 1

    # ------------------------------------------------------------------------------- simulation
    def _simulate(self, action=None) -> None:
        """Stock frame loop, recording the ego's realized acceleration and steering every frame."""
        frames = int(self.config["simulation_frequency"] // self.config["policy_frequency"])
        self._frame_accel, self._frame_steer = [], []
        for frame in range(frames):
            if action is not None and not self.config["manual_control"] and self.steps % frames == 0:
                self.action_type.act(action)
            self.road.act()
            self.road.step(1 / self.config["simulation_frequency"])
            self.steps += 1
            # Vehicle.clip_actions rewrote ego.action in place during step(): this is what was applied.
            self._frame_accel.append(float(self.vehicle.action["acceleration"]))
            self._frame_steer.append(float(self.vehicle.action["steering"]))
            if frame < frames - 1:
                self._automatic_rendering()
        self.enable_auto_render = False

    def step(self, action):
        """AbstractEnv.step, with the pre-step quantities of Eq. 11-14 recorded and info built once."""
        applied, context = self._begin_step(action)
        self._simulate(applied)
        return self._end_step(action, context)

    # step() is _begin_step, the frames, _end_step: the batched simulator (envs/batched_sim) runs the
    # frames of N episodes together between the same two halves.
    def _begin_step(self, action) -> tuple:
        """What ``step`` does before the frames: the pre-step quantities (x, zone, the v0 prohibited
        action, the vehicles' crash flags), the clock, and the action the frames apply (v1's lane-change
        lock). Returns ``(applied action, context for _end_step)``."""
        if self.road is None or self.vehicle is None:
            raise RuntimeError("call reset() before step()")
        self._x_prev = float(self.vehicle.position[0])
        self._zone = self.zone()
        by_behaviour = self.config["prohibited_maneuvers"] == "behaviour"
        lane_before = lat_before = None
        if by_behaviour:
            lane_before, lat_before = self.vehicle.lane_index, self._lateral_offset()
        else:
            self._invalid = self.is_prohibited(self._zone, action)
        self._vehicles_before = list(self.road.vehicles)
        self._crashed_before = [v.crashed for v in self._vehicles_before]
        self.time += 1 / self.config["policy_frequency"]
        applied = self._locked_lane_change(action) if self.config["lane_change_lock"] else action
        return applied, (by_behaviour, lane_before, lat_before)

    def _end_step(self, action, context: tuple, obs=None) -> tuple:
        """What ``step`` does after the frames (v1's prohibited maneuver, observation unless given,
        info, reward, termination); returns ``step``'s tuple."""
        by_behaviour, lane_before, lat_before = context
        if by_behaviour:
            self._invalid = self.prohibited_maneuver(self._zone, lane_before, lat_before)
        if obs is None:
            obs = self.observation_type.observe()
        info = self._info(obs, action)
        reward = self._utility(info["rewards"])
        terminated = self._is_terminated()
        truncated = self._is_truncated() and not terminated
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def reset(self, *, seed=None, options=None):
        self._x_prev = None
        self._zone, self._invalid = "none", False
        self._vehicles_before, self._crashed_before = [], []
        self._frame_accel, self._frame_steer = [], []
        return super().reset(seed=seed, options=options)

    # --------------------------------------------------------------------------- v1 behaviour
    def _locked_lane_change(self, action):
        """IDLE in place of a lane-change command while a lane change is in progress (v1).

        Stock ``ControlledVehicle.act`` moves the *target* lane one further on every LANE_LEFT, so
        L, L from the acceleration lane sweeps across main lane 1 into lane 0 in one move.  In
        progress means: the target lane is another lane of the edge the ego is on."""
        if not isinstance(self.action_type, DiscreteMetaAction):
            return action
        name = self.action_type.actions[int(np.asarray(action).reshape(-1)[0])]
        if name not in ("LANE_LEFT", "LANE_RIGHT"):
            return action
        ego = self.vehicle
        current, target = ego.lane_index, ego.target_lane_index
        if target[:2] == current[:2] and target[2] != current[2]:
            return self.action_type.actions_indexes["IDLE"]
        return action

    def _lateral_offset(self) -> float:
        """The ego's lateral coordinate in its current lane [m] (+ is towards +y, the ramp side)."""
        lane = self.road.network.get_lane(self.vehicle.lane_index)
        return float(lane.local_coordinates(self.vehicle.position)[1])

    def prohibited_maneuver(self, zone: str, lane_before, lat_before: float) -> bool:
        """Whether the ego performed a prohibited maneuver during the step just simulated (v1).

        Judged by behaviour, whatever action label produced it:

        * ``ramp`` (barriers on both sides): the ego drifted towards a barrier and ends the step more
          than ``barrier_margin`` off its lane centre (judged when the step starts and ends on the
          same lane, so that a lane transition is never mistaken for a drift);
        * ``accel_lane`` (barrier on the right, +y): the same, towards the right barrier only (moving
          left is the merge);
        * ``ramp`` and ``accel_lane``: also driving slower than ``ramp_min_speed`` (less
          ``SPEED_TOL``) without speeding up again (mean acceleration <= ``END_ZONE_ACCEL_TOL``):
          stopping or crawling where the ramp must flow; the place to wait for a gap is the end of
          the acceleration lane;
        * ``accel_lane_end`` (the last ``end_zone_length`` m before the dead end), unless the ego is
          merging away (a lane change to the left in progress, or done): gaining speed towards the
          dead end (mean realized acceleration over the step > ``END_ZONE_ACCEL_TOL``), or ending the
          step too fast to stop before it at ``end_zone_brake`` (``v^2 > 2 b d``, ``d`` the distance
          from the ego's front to the obstacle).  Braking, creeping at a stoppable speed or standing
          still are allowed.
        """
        if zone == "none":
            return False
        ego = self.vehicle
        mean_accel = float(np.mean(self._frame_accel)) if self._frame_accel else 0.0
        if zone == "accel_lane_end":
            if ego.lane_index != ACCEL_LANE or getattr(ego, "target_lane_index", ACCEL_LANE) != ACCEL_LANE:
                return False  # merging away
            lane = self.road.network.get_lane(ACCEL_LANE)
            s_ego, _ = lane.local_coordinates(ego.position)
            room = max(0.0, lane.length - s_ego - 0.5 * ego.LENGTH)
            v = float(ego.speed)
            too_fast = v >= self.config["stopped_speed"] and v * v > 2.0 * self.config["end_zone_brake"] * room
            return bool(mean_accel > END_ZONE_ACCEL_TOL or too_fast)
        if float(ego.speed) < self.config["ramp_min_speed"] - SPEED_TOL and mean_accel <= END_ZONE_ACCEL_TOL:
            return True
        if ego.lane_index != lane_before:
            return False
        lat = self._lateral_offset()
        margin = self.config["barrier_margin"]
        towards_right = lat > margin and lat > lat_before
        towards_left = lat < -margin and lat < lat_before
        return bool(towards_right or (zone == "ramp" and towards_left))

    # ------------------------------------------------------------------------------------ zones
    def zone(self) -> str:
        """The restricted zone (one of ``ZONES``) the ego is in now."""
        lane_index = self.vehicle.lane_index
        edge = lane_index[:2]
        if edge in RAMP_EDGES:
            return "ramp"
        if lane_index == ACCEL_LANE:
            lane = self.road.network.get_lane(ACCEL_LANE)
            s, _ = lane.local_coordinates(self.vehicle.position)
            return "accel_lane_end" if s >= lane.length - self.config["end_zone_length"] else "accel_lane"
        return "none"

    def is_prohibited(self, zone: str, action) -> bool:
        """Whether ``action`` is a prohibited maneuver a_invalid in ``zone`` (Eq. 14), judged by the
        action's label before the step (v0, ``prohibited_maneuvers="action_label"``)."""
        if zone == "none":
            return False
        if isinstance(self.action_type, DiscreteMetaAction):
            name = self.action_type.actions[int(np.asarray(action).reshape(-1)[0])]
            if zone == "ramp":  # barriers on both sides: any lane change aims at one
                return name in ("LANE_LEFT", "LANE_RIGHT")
            if zone == "accel_lane":  # barrier on the right
                return name == "LANE_RIGHT"
            # accel_lane_end: holding or gaining speed towards the dead end, or turning into the barrier
            return name in ("IDLE", "FASTER", "LANE_RIGHT")
        if isinstance(self.action_type, ContinuousAction):
            a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
            accel = a[0] if self.action_type.longitudinal else 0.0
            steer = a[-1] if self.action_type.lateral else 0.0
            thr = self.config["invalid_steering"]
            if zone == "ramp":
                return bool(abs(steer) >= thr)
            if zone == "accel_lane":  # +steering turns towards +y, the right barrier
                return bool(steer >= thr)
            return bool(accel > 0.0 and steer > -thr or steer >= thr)
        return False

    # ------------------------------------------------------------------------------------- info
    def neighbour_mean_vx(self) -> tuple[float, int]:
        """Mean longitudinal speed of the neighbours: every other vehicle within ``neighbour_range``
        metres of the ego along x, whatever its lane (the traffic the ego merges into).  With no
        neighbour, the ego's own v_x (so r_flow = 0)."""
        ego = self.vehicle
        ex = ego.position[0]
        rng = self.config["neighbour_range"]
        vxs = [
            v.speed * math.cos(v.heading)
            for v in self.road.vehicles
            if v is not ego and abs(v.position[0] - ex) <= rng
        ]
        if not vxs:
            return float(ego.speed * math.cos(ego.heading)), 0
        return float(np.mean(vxs)), len(vxs)

    def _accel_steer_scales(self) -> tuple[float, float]:
        if isinstance(self.action_type, ContinuousAction):
            return float(max(map(abs, self.action_type.acceleration_range))), float(
                max(map(abs, self.action_type.steering_range))
            )
        # ControlledVehicle: steering clipped to MAX_STEERING_ANGLE; ContinuousAction's 5 m/s^2 scale.
        return float(ContinuousAction.ACCELERATION_RANGE[1]), float(self.vehicle.MAX_STEERING_ANGLE)

    def _raw_info(self) -> dict:
        ego = self.vehicle
        a_max, d_max = self._accel_steer_scales()
        if self._frame_accel:
            abs_accel = float(np.mean(np.minimum(np.abs(self._frame_accel) / a_max, 1.0)))
            abs_steer = float(np.mean(np.minimum(np.abs(self._frame_steer) / d_max, 1.0)))
        else:
            abs_accel = abs_steer = 0.0
        other_crashes = sum(
            1
            for v, was in zip(self._vehicles_before, self._crashed_before)
            if v is not ego and v.crashed and not was
        )
        neighbour_vx, n_neigh = self.neighbour_mean_vx()
        x = float(ego.position[0])
        return {
            "ego_x": x,
            "ego_x_prev": x if self._x_prev is None else self._x_prev,
            "ego_vx": float(ego.speed * math.cos(ego.heading)),
            "dt": 1.0 / self.config["policy_frequency"],
            "abs_accel": abs_accel,
            "abs_steering": abs_steer,
            "neighbour_vx": neighbour_vx,
            "n_neighbours": n_neigh,
            "crashed": bool(ego.crashed),
            "other_crashes": int(other_crashes),
            "in_zone": self._zone != "none",
            "invalid_action": bool(self._invalid),
            "offroad": not ego.on_road,
            "is_success": self._is_success(),
            "density": self.density,
            "speed": float(ego.speed),
        }

    def _info(self, obs, action=None) -> dict:
        info = self._raw_info()
        info["zone"] = self._zone
        info["rewards"] = self._objectives(info)
        return info

    def _objectives(self, info: dict) -> dict:
        eff, flow, comf = rewards.objectives(
            info["ego_x"], info["ego_x_prev"], info["dt"], info["ego_vx"], info["neighbour_vx"],
            info["abs_accel"], info["abs_steering"], self.config["w_steer"],
        )
        cost = rewards.safety_cost(
            info["crashed"], info["other_crashes"], info["in_zone"] and info["invalid_action"],
            self.config["lambda_c"],
        )
        return {"efficiency": eff, "flow": flow, "comfort": comf, "cost": cost}

    def _rewards(self, action) -> dict[str, float]:
        return self._objectives(self._raw_info())

    def _utility(self, objectives: dict) -> float:
        o = objectives
        return float(
            rewards.utility(
                np.array([o["efficiency"], o["flow"], o["comfort"]]), self.config["xi"],
                self.config["v_max"], self.config["flow_scale"], self.config["w_steer"],
            )
        )

    def _reward(self, action) -> float:
        """The xi-weighted [0, 1] utility (the paper's "average step reward"), same as the transform."""
        return self._utility(self._rewards(action))

    # ------------------------------------------------------------------------------ termination
    def _on_main_road(self) -> bool:
        return self.vehicle.lane_index[:2] in MAIN_ROAD_EDGES and self.vehicle.lane_index != ACCEL_LANE

    def _is_success(self) -> bool:
        ego = self.vehicle
        return bool(
            not ego.crashed
            and self._on_main_road()
            and ego.position[0] > self.config["goal_x"]
            and self.time <= self.config["time_limit"] + 1e-9
        )

    def _is_terminated(self) -> bool:
        ego = self.vehicle
        offroad = self.config["offroad_terminal"] and not ego.on_road
        return bool(ego.crashed or offroad or self._is_success())

    def _is_truncated(self) -> bool:
        return bool(self.time >= self.config["time_limit"] - 1e-9)


# ------------------------------------------------------------------------------------------ v1
#: MDPVehicle target speeds of v1: the ego can slow down to a stop (v0: highway-env's [20, 25, 30],
#: so it could never drive below 20 m/s while dense main-road traffic crawls at 13-18 m/s).
V1_TARGET_SPEEDS = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0)

#: The v1 observation: explicit, sufficient features and ranges (docs/environment.md).
V1_OBSERVATION = {
    "type": "MergeKinematics",
    "features": ["presence", "x", "y", "vx", "vy"],
    "vehicles_count": 8,  # the ego and the 7 nearest objects, followers included
    "see_behind": True,
    "absolute": False,
    "normalize": True,
    "clip": True,
    "features_range": {
        "x": [-100.0, 100.0],  # [m] relative: +-100 m around the ego
        "y": [-16.0, 16.0],  # [m] main lanes y = 0, 4, acceleration lane 8, ramp up to 14.5: all distinct
        "vx": [-30.0, 30.0],  # [m/s]
        "vy": [-10.0, 10.0],
    },
}


class MergeRampV1Env(MergeRampEnv):
    """``dsmop/MergeRamp-v1``: the calibrated merge ramp (every v0 -> v1 difference and its reason
    is in ``docs/environment.md``).  Same road, traffic and rewards as v0; differs in

    * the ego's target speeds :data:`V1_TARGET_SPEEDS` (it can slow down behind a crawling leader);
    * prohibited maneuvers judged by behaviour (:meth:`MergeRampEnv.prohibited_maneuver`);
    * one lane change at a time (``lane_change_lock``);
    * the observation :data:`V1_OBSERVATION`: followers visible, lanes distinguishable, a context row.

    Example:
        >>> import gymnasium as gym, dsmop_torchrl
        >>> env = gym.make("dsmop/MergeRamp-v1")
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape
        (9, 5)
    """

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update(
            {
                "observation": {**V1_OBSERVATION, "features_range": dict(V1_OBSERVATION["features_range"])},
                "action": {"type": "DiscreteMetaAction", "target_speeds": list(V1_TARGET_SPEEDS)},
                "prohibited_maneuvers": "behaviour",
                "ramp_min_speed": 10.0,
                "lane_change_lock": True,
            }
        )
        return cfg
