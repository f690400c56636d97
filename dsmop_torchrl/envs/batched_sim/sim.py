"""``BatchedMergeSim``: the frames of N merge-ramp episodes in one numpy pass.

Representation.  Between env steps each episode's highway-env ``Vehicle`` objects are the state
(so every env-level rule runs unchanged on them).  At the start of a step the vehicles and objects
of all N episodes are loaded into flat arrays of ``N * K`` slots (episode ``e``'s item ``k`` in slot
``e * K + k``, ``K`` the largest item count, items in ``road.vehicles + road.objects`` order, unused
slots masked); the simulation frames run on the arrays; the state is written back into the objects
once at the end of the step.

One frame, as stock ``Road.act()`` then ``Road.step(dt)`` (no culling):

* lane coordinates of every item on every lane (the network is the same for every episode) and the
  on-lane masks, once per frame;
* ``follow_road``: the lane-end test vectorized; ``network.next_lane`` in Python for the few vehicles
  at a lane end whose lane has a successor (stock returns the same index otherwise);
* MOBIL (``change_lane_policy``): the candidates (IDM vehicles on their target lane whose timer
  exceeds ``LANE_CHANGE_DELAY``) and their side lanes vectorized, the 6 IDM accelerations of each
  (candidate, side lane) pair too; the lane-change abort test (a vehicle changing lane gives up when
  another one moves into the same lane just ahead) vectorized, with stock list order kept: a vehicle
  sees the final target of the vehicles before it in the list and the frame-start target of those
  after it, solved by iterating to the (unique) fixed point;
* neighbour queries dense per episode: each query compares against the K slots of its episode with
  stock's tie rules (front: the last in list order of the smallest ``s >= s_q``; rear: the first of
  the largest ``s < s_q``; the querying vehicle skipped);
* steering control, IDM acceleration / speed control, ``clip_actions``, the kinematic step, impacts,
  ``get_closest_lane_index``: the vehicle model's kernels (:mod:`dsmop_torchrl.envs.sim`, shared with
  ``FastRoad``) on the E x K slots;
* collisions: the kernels' conservative broad phase (``sim.collisions``) over all pairs of an
  episode; the pairs left call the stock ``handle_collisions`` on the objects (state synced first),
  in stock pair order, and impacts/crash flags are read back.

The ego's meta-action (``action_type.act``) runs on the objects before the load, as in stock at the
first frame of the step.
"""
from __future__ import annotations

import math
from operator import attrgetter

import numpy as np
from highway_env import utils
from highway_env.envs.common.action import DiscreteMetaAction
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

from dsmop_torchrl.envs.sim.collisions import boxes_apart, may_touch
from dsmop_torchrl.envs.sim.lanes import LaneTable
from dsmop_torchrl.envs.sim.vehicle import (
    clip_actions,
    desired_gap,
    idm_acceleration,
    idm_longitudinal,
    mobil_accepts,
    speed_control,
    steering_control,
    vehicle_step,
)

__all__ = ["BatchedMergeSim", "check_supported"]

_IDM, _CTRL, _OBJ = 0, 1, 2
# Class constants the simulator reads from the class; an instance override (randomize_behavior) is refused.
_IDM_CONST_NAMES = frozenset((
    "ACC_MAX", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DISTANCE_WANTED", "TIME_WANTED", "DELTA", "POLITENESS",
    "LANE_CHANGE_MIN_ACC_GAIN", "LANE_CHANGE_MAX_BRAKING_IMPOSED", "LANE_CHANGE_DELAY",
))
_CTRL_CONST_NAMES = frozenset((
    "TAU_PURSUIT", "KP_LATERAL", "KP_HEADING", "KP_A", "MAX_STEERING_ANGLE", "LENGTH", "WIDTH", "MAX_SPEED",
    "MIN_SPEED",
))
_ALL_CONST_NAMES = _IDM_CONST_NAMES | _CTRL_CONST_NAMES
_VEHICLE_STATE = attrgetter("position", "heading", "speed", "crashed", "impact", "lane_index", "target_lane_index",
                            "target_speed", "LENGTH", "WIDTH", "diagonal")


def check_supported(env) -> None:
    """Raise a ValueError naming the config key (or argument) if the batched simulator does not
    reproduce ``env`` (an unwrapped ``MergeRampEnv``)."""
    from dsmop_torchrl.envs.merge_ramp import MergeRampEnv

    if not isinstance(env, MergeRampEnv):
        raise ValueError(f"the batched simulator runs MergeRampEnv episodes, got {type(env).__name__}")
    cfg = env.config
    if cfg["action"].get("type") != "DiscreteMetaAction" or not isinstance(env.action_type, DiscreteMetaAction):
        raise ValueError(f"the batched simulator supports action.type='DiscreteMetaAction' only, "
                         f"got {cfg['action'].get('type')!r}; use simulator='serial'")
    if utils.class_from_path(cfg["other_vehicles_type"]) is not IDMVehicle:
        raise ValueError(f"the batched simulator supports other_vehicles_type="
                         f"'highway_env.vehicle.behavior.IDMVehicle' only, got {cfg['other_vehicles_type']!r}")
    for key in ("neighbour_vehicles_connected_lanes", "show_trajectories", "manual_control"):
        if cfg[key]:
            raise ValueError(f"the batched simulator does not support {key}=True; use simulator='serial'")
    if env.render_mode is not None:
        raise ValueError("the batched simulator does not render (render_mode must be None)")
    if int(cfg["simulation_frequency"] // cfg["policy_frequency"]) < 1:
        raise ValueError("simulation_frequency must be >= policy_frequency")


class _Network:
    """Per-network data: the lane objects of one episode's network in the lane table's row order."""

    __slots__ = ("network", "lanes")

    def __init__(self, network, table: LaneTable) -> None:
        self.network = network
        self.lanes = [network.get_lane(index) for index in table.indexes]
        for mine, ref in zip(self.lanes, table.lanes):
            if not _same_geometry(mine, ref):
                raise ValueError("the batched simulator needs the same road network in every episode")


def _same_geometry(a, b) -> bool:
    if type(a) is not type(b):
        return False
    keys = ("start", "end", "width", "forbidden", "speed_limit", "amplitude", "pulsation", "phase")
    for key in keys:
        va, vb = getattr(a, key, None), getattr(b, key, None)
        if not np.array_equal(np.asarray(va, dtype=object), np.asarray(vb, dtype=object)):
            return False
    return True


class BatchedMergeSim:
    """Advances N merge-ramp episodes (unwrapped ``MergeRampEnv``) by one decision step each.

    :meth:`step` takes one action per episode and returns per episode what ``env.step`` returns
    (``obs, reward, terminated, truncated, info``), exactly: the same as each env stepped alone with
    the stock ``Road`` (``fast_simulation=False``), which ``tests/test_batched_sim.py`` checks.
    """

    def __init__(self, envs) -> None:
        self.envs = list(envs)
        if not self.envs:
            raise ValueError("the batched simulator needs at least one episode")
        for env in self.envs:
            check_supported(env)
        sim_f = {env.config["simulation_frequency"] for env in self.envs}
        pol_f = {env.config["policy_frequency"] for env in self.envs}
        if len(sim_f) != 1 or len(pol_f) != 1:
            raise ValueError("the batched simulator needs the same simulation_frequency/policy_frequency "
                             "in every episode")
        self.frames = int(next(iter(sim_f)) // next(iter(pol_f)))
        self.dt = 1 / next(iter(sim_f))
        self._table: LaneTable | None = None
        self._items = None
        self._networks: dict[int, _Network] = {}

    # ------------------------------------------------------------------------------ lane table
    def _setup_table(self, network) -> None:
        t = LaneTable(network)
        if not t.supported:
            raise ValueError("the batched simulator needs axis-aligned StraightLane/SineLane lanes")
        self._table = t
        graph = network.graph
        edges = sorted({index[:2] for index in t.indexes})
        self.edge_row = np.array([edges.index(index[:2]) for index in t.indexes])
        self.has_next_row = np.array([index[1] in graph for index in t.indexes])
        left, right = [], []
        for index in t.indexes:
            _from, _to, _id = index
            n = len(graph[_from][_to])
            left.append(t.row_of_index[(_from, _to, _id - 1)] if _id > 0 else -1)
            right.append(t.row_of_index[(_from, _to, _id + 1)] if _id < n - 1 else -1)
        self.left_row, self.right_row = np.array(left), np.array(right)

    def _network(self, network) -> _Network:
        net = self._networks.get(id(network))
        if net is None or net.network is not network:
            if len(self._networks) > 4 * len(self.envs):
                live = {id(env.road.network) for env in self.envs if env.road is not None}
                self._networks = {k: v for k, v in self._networks.items() if k in live}
            net = self._networks[id(network)] = _Network(network, self._table)
        return net

    # ------------------------------------------------------------------------------ step
    def step(self, actions) -> list[tuple]:
        """One decision step of every episode; ``actions[i]`` is episode i's action (as ``env.step``)."""
        from dsmop_torchrl.envs.batched_sim.env_step import after_frames, before_frames

        envs = self.envs
        if len(actions) != len(envs):
            raise ValueError(f"expected {len(envs)} actions, got {len(actions)}")
        contexts = [before_frames(env, a, self.frames) for env, a in zip(envs, actions)]
        self._load()
        for _ in range(self.frames):
            self._act()
            self._step_kinematics()
            self._collide()
        self._write_back()
        from dsmop_torchrl.envs.batched_sim import observe

        batched = [e for e, env in enumerate(envs) if observe.supported(env.observation_type)]
        observations = observe.observe_all(self, batched)
        return [after_frames(env, a, ctx, self.frames, observations.get(e))
                for e, (env, a, ctx) in enumerate(zip(envs, actions, contexts))]

    # ------------------------------------------------------------------------------ load
    def _load(self) -> None:
        """Bring the arrays up to date with the episodes' objects.

        The arrays persist from one step to the next: an episode is (re)loaded when it is new or
        changed (another road, after a reset; other vehicles or objects; or a vehicle whose position,
        speed, heading, crash flag or target lane is not the one this simulator wrote back, see
        ``_intact``), otherwise only its ego's targets are read again (the meta-action changed them).  The arrays are reallocated when an episode
        needs more slots."""
        envs = self.envs
        if self._table is None:
            self._setup_table(envs[0].road.network)
        need = max(len(env.road.vehicles) + len(env.road.objects) for env in envs)
        if getattr(self, "_items", None) is None or need > self.K:
            self._allocate(need)
            dirty = list(range(self.E))
        else:
            dirty = [e for e in range(self.E) if not self._intact(e)]
        for e in dirty:
            self._fill_episode(e)
        if dirty:
            kind = self.kind
            self.is_veh = (kind == _IDM) | (kind == _CTRL)
            self.is_idm = kind == _IDM
            self.is_ctrl = kind == _CTRL
            self.veh = np.nonzero(self.is_veh)[0]
            self.idm_veh = self.is_idm[self.veh]
            self._pairs = None
        clean = set(range(self.E)).difference(dirty)
        row_of = self._table.row
        for e in clean:  # the meta-action may have changed the ego's targets
            i = int(self.ego_slot[e])
            ego = self.objs[i]
            target = ego.target_lane_index
            self.target_index[i] = target
            self.target_row[i] = row_of(target)
            self.tspeed[i] = ego.target_speed
        self.ego_acc = [[] for _ in range(self.E)]
        self.ego_steer = [[] for _ in range(self.E)]

    def _allocate(self, K: int) -> None:
        E = len(self.envs)
        EK = E * K
        self.E, self.K, self.EK = E, K, EK
        self._arK = np.arange(K)
        self.kind = np.full(EK, -1, dtype=np.int64)
        self.valid = np.zeros(EK, dtype=bool)
        for name in ("x", "y", "heading", "speed", "ix", "iy", "tspeed", "timer", "length", "width", "diag", "steer",
                     "acc"):
            setattr(self, name, np.zeros(EK))
        for name in ("crashed", "has_impact", "lane_change"):
            setattr(self, name, np.zeros(EK, dtype=bool))
        self.lane_row = np.zeros(EK, dtype=np.int64)
        self.target_row = np.zeros(EK, dtype=np.int64)
        self.objs = [None] * EK
        self.target_index = [None] * EK
        self.ego_slot = np.zeros(E, dtype=np.int64)
        self.nets = [None] * E
        self._items = [None] * E  # per episode: (road, vehicles list copy, objects list copy)

    def _intact(self, e: int) -> bool:
        """Whether episode e's objects are what the last write-back left: the same road, vehicles
        and objects, and every vehicle with the position, speed, heading, crash flag and (but the
        ego, whose meta-action changes it) target lane written back."""
        env = self.envs[e]
        road = env.road
        items = self._items[e]
        if items is None or road is not items[0] or env.vehicle is not self.objs[int(self.ego_slot[e])]:
            return False
        vehicles, objects = road.vehicles, road.objects
        if len(vehicles) != len(items[1]) or len(objects) != len(items[2]):
            return False
        base = e * self.K
        x, y, speed, heading, crashed = self._wb_x, self._wb_y, self._wb_speed, self._wb_heading, self._wb_crashed
        target_index = self.target_index
        ego_i = int(self.ego_slot[e])
        for k, v in enumerate(vehicles):
            if v is not items[1][k]:
                return False
            position = v.position
            i = base + k
            if (position[0] != x[i] or position[1] != y[i] or v.speed != speed[i] or v.heading != heading[i]
                    or v.crashed != crashed[i] or (i != ego_i and v.target_lane_index is not target_index[i])):
                return False
        for k, o in enumerate(objects):
            if o is not items[2][k]:
                return False
        return True

    def _fill_episode(self, e: int) -> None:
        env = self.envs[e]
        road = env.road
        t = self._table
        row_of = t.row
        K = self.K
        base = e * K
        sl = slice(base, base + K)
        self.kind[sl] = -1
        self.valid[sl] = False
        for name in ("x", "y", "heading", "speed", "ix", "iy", "tspeed", "timer", "length", "width", "diag", "steer",
                     "acc"):
            getattr(self, name)[sl] = 0.0
        for name in ("crashed", "has_impact", "lane_change"):
            getattr(self, name)[sl] = False
        self.lane_row[sl] = 0
        self.target_row[sl] = 0
        objs, target_index = self.objs, self.target_index
        for i in range(base, base + K):
            objs[i] = None
            target_index[i] = None
        self.nets[e] = self._network(road.network)
        ego = env.vehicle
        ego_found = False
        vehicles = list(road.vehicles)
        objects = list(road.objects)
        states, slots, kinds, lanes, targets = [], [], [], [], []
        for k, v in enumerate(vehicles):
            i = base + k
            cls = type(v)
            if cls is IDMVehicle:
                kinds.append(_IDM)
                self.timer[i] = v.timer
                self.lane_change[i] = v.enable_lane_change
            elif cls is MDPVehicle:
                kinds.append(_CTRL)
            else:
                raise ValueError(f"the batched simulator supports IDMVehicle and MDPVehicle vehicles, "
                                 f"got {cls.__name__}")
            if not _ALL_CONST_NAMES.isdisjoint(v.__dict__):
                raise ValueError("the batched simulator does not support per-vehicle behaviour parameters "
                                 "(randomize_behavior)")
            if v.route:
                raise ValueError("the batched simulator does not support vehicle routes")
            if v is ego:
                self.ego_slot[e] = i
                ego_found = True
            objs[i] = v
            slots.append(i)
            (position, heading, speed, crashed, impact, lane_index, target, tspeed, length, width,
             diag) = _VEHICLE_STATE(v)
            states.append((position[0], position[1], heading, speed, tspeed, length, width, diag, crashed))
            if impact is not None:
                self.has_impact[i] = True
                self.ix[i] = impact[0]
                self.iy[i] = impact[1]
            lanes.append(row_of(lane_index))
            targets.append(row_of(target))
            target_index[i] = target
        if not ego_found:
            raise ValueError("the ego (env.vehicle) must be one of road.vehicles")
        n_veh = len(vehicles)
        for k, o in enumerate(objects):
            i = base + n_veh + k
            if type(o) is not Obstacle:
                raise ValueError(f"the batched simulator supports Obstacle road objects, got {type(o).__name__}")
            objs[i] = o
            slots.append(i)
            kinds.append(_OBJ)
            states.append((o.position[0], o.position[1], o.heading, o.speed, 0.0, o.LENGTH, o.WIDTH, o.diagonal, False))
        if slots:
            cols = np.array(states, dtype=np.float64).T.copy()
            for name, values in zip(("x", "y", "heading", "speed", "tspeed", "length", "width", "diag"), cols[:8]):
                getattr(self, name)[slots] = values
            self.crashed[slots] = cols[8] != 0
            self.kind[slots] = kinds
        if n_veh:
            self.lane_row[slots[:n_veh]] = lanes
            self.target_row[slots[:n_veh]] = targets
        self.valid[base:base + n_veh + len(objects)] = True
        self._items[e] = (road, vehicles, objects)

    # ------------------------------------------------------------------------------ act
    def _coordinates(self) -> None:
        t = self._table
        s, r = t.coordinates(self.x, self.y)
        self.s, self.r = s, r
        self.s_flat = s.reshape(-1)
        self.r_flat = r.reshape(-1)
        self.on_flat = (t.on_lane(s, r, margin=1) & self.valid[None, :]).reshape(-1)
        direction = np.empty((self.EK, 2))
        direction[:, 0] = np.cos(self.heading)
        direction[:, 1] = np.sin(self.heading)
        self.dirv = direction
        self.vel = direction * self.speed[:, None]

    def _neighbours(self, q: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stock ``neighbour_vehicles(items[q], lane of row)``: front and rear slot, -1 for None."""
        K = self.K
        base = (q // K) * K
        cols = base[:, None] + self._arK[None, :]
        lin = rows[:, None] * self.EK + cols
        S = self.s_flat[lin]
        cand = self.on_flat[lin] & (cols != q[:, None])
        sq = self.s_flat[rows * self.EK + q]
        ge = S >= sq[:, None]
        fm = cand & ge
        rm = cand & ~ge
        Sf = np.where(fm, S, np.inf)
        fsel = fm & (Sf == Sf.min(axis=1)[:, None])
        front = np.where(fsel.any(axis=1), base + (K - 1 - np.argmax(fsel[:, ::-1], axis=1)), -1)
        Sr = np.where(rm, S, -np.inf)
        rsel = rm & (Sr == Sr.max(axis=1)[:, None])
        rear = np.where(rsel.any(axis=1), base + np.argmax(rsel, axis=1), -1)
        return front, rear

    def _idm(self, ego: np.ndarray, front: np.ndarray) -> np.ndarray:
        """``IDMVehicle.acceleration(ego_vehicle=items[ego], front_vehicle=items[front])`` (-1: None),
        with IDMVehicle's class constants."""
        C = IDMVehicle
        ok = ego >= 0
        e = np.where(ok, ego, 0)
        ok &= self.is_veh[e]
        lr = self.lane_row[e]
        has_front = ok & (front >= 0)
        f = np.where(has_front, front, e)
        base = lr * self.EK
        d = self.s_flat[base + f] - self.s_flat[base + e]
        t = self._table
        return idm_acceleration(self.speed[e], self.tspeed[e], t.speed_floor_row[lr], t.speed_limit_row[lr], d,
                                self.vel[e] - self.vel[f], self.dirv[e], has_front, ok, C.COMFORT_ACC_MAX,
                                C.COMFORT_ACC_MIN, float(C.DELTA), C.DISTANCE_WANTED, C.TIME_WANTED)

    def _act(self) -> None:
        self._coordinates()
        EK = self.EK
        lane_row = self.lane_row
        acting = self.is_ctrl | (self.is_idm & ~self.crashed)
        target_pre = self.target_row.copy()
        target = self.target_row
        # --- follow_road (ControlledVehicle.follow_road): AbstractLane.after_end on the frame coordinates
        act_idx = np.nonzero(acting)[0]
        tr = target[act_idx]
        s_t = self.s_flat[tr * EK + act_idx]
        at_end = (s_t > self._table.after_end_row[tr]) & self.has_next_row[tr]
        if at_end.any():
            t = self._table
            K = self.K
            for i in act_idx[at_end].tolist():
                v = self.objs[i]
                net = self.nets[i // K].network
                new = net.next_lane(self.target_index[i], route=v.route,
                                    position=np.array([self.x[i], self.y[i]]),
                                    np_random=self.envs[i // K].road.np_random)
                self.target_index[i] = new
                target[i] = t.row(new)
        # --- change_lane_policy (IDM vehicles with lane changes enabled)
        lc = acting & self.is_idm & self.lane_change
        # MOBIL, at the given frequency, for vehicles not changing lane
        # (each vehicle does one or the other: the masks are taken before either changes a target)
        cand = np.nonzero(lc & (lane_row == target) & (self.timer > IDMVehicle.LANE_CHANGE_DELAY))[0]
        changing = np.nonzero(lc & (lane_row != target) & (self.edge_row[lane_row] == self.edge_row[target]))[0]
        idm_act = act_idx[self.is_idm[act_idx]]
        n_a = len(idm_act)
        # All the neighbour queries and IDM accelerations of the frame in one pass each (they read
        # the frame-start positions only):
        #   own lane of every acting IDM vehicle (IDM's front; MOBIL's old preceding/following),
        #   target lane of those changing lane after follow_road (IDM's second front),
        #   side lanes of the MOBIL (candidate, lane) pairs.
        if len(cand):
            self.timer[cand] = 0.0
            pv, pside, pright = self._mobil_pairs(cand)
        else:
            pv = pside = np.zeros(0, dtype=np.int64)
            pright = np.zeros(0, dtype=bool)
        chg0 = lane_row[idm_act] != target[idm_act]
        sub0 = idm_act[chg0]
        n_s, n_p = len(sub0), len(pv)
        if n_a:
            front, rear = self._neighbours(np.concatenate([idm_act, sub0, pv]),
                                           np.concatenate([lane_row[idm_act], target[sub0], pside]))
            own_front, own_rear = front[:n_a], rear[:n_a]
            pos = np.searchsorted(idm_act, pv)  # the pairs' vehicles among idm_act (sorted slots)
            new_p, new_f = front[n_a + n_s:], rear[n_a + n_s:]
            old_p, old_f = own_front[pos], own_rear[pos]
            egos = np.concatenate([idm_act, sub0, new_f, new_f, pv, pv, old_f, old_f])
            fronts = np.concatenate([own_front, front[n_a:n_a + n_s], new_p, pv, new_p, old_p, pv, old_p])
            acc_all = self._idm(egos, fronts)
            a_own = acc_all[:n_a]
            target_acc = np.zeros(n_a)
            target_acc[chg0] = acc_all[n_a:n_a + n_s]
            if n_p:
                mobil = acc_all[n_a + n_s:].reshape(6, n_p)
                C = IDMVehicle
                go = mobil_accepts(*mobil, C.POLITENESS, C.LANE_CHANGE_MIN_ACC_GAIN,
                                   C.LANE_CHANGE_MAX_BRAKING_IMPOSED)
                if go.any():
                    self_pred = mobil[2]  # IDM with the new lane's front: the second front once changing
                    indexes = self._table.indexes
                    # stock order: the left lane, then the right lane (the last success wins)
                    for sel in (go & ~pright, go & pright):
                        for i, row in zip(pv[sel].tolist(), pside[sel].tolist()):
                            target[i] = row
                            self.target_index[i] = indexes[row]
                        target_acc[pos[sel]] = self_pred[sel]
        # abort a lane change when someone else moves into the same lane just ahead
        if len(changing):
            self._abort(changing, target_pre)
        # --- steering control (every acting vehicle) on the final target lane
        self._steering(act_idx)
        # --- longitudinal: IDM (own lane, and the target lane while changing) or speed control
        if n_a:
            self.acc[idm_act] = idm_longitudinal(a_own, target_acc, lane_row[idm_act] != target[idm_act],
                                                 IDMVehicle.ACC_MAX)
        ctrl_act = act_idx[self.is_ctrl[act_idx]]
        if len(ctrl_act):
            self.acc[ctrl_act] = speed_control(self.tspeed[ctrl_act], self.speed[ctrl_act], ControlledVehicle.KP_A)

    def _mobil_pairs(self, cand: np.ndarray):
        """``change_lane_policy``'s side-lane loop: the (candidate, side lane) pairs MOBIL evaluates
        (the lane reachable, the vehicle moving), left lanes first."""
        L = self.lane_row[cand]
        left, right = self.left_row[L], self.right_row[L]
        has_l, has_r = left >= 0, right >= 0
        v = np.concatenate([cand[has_l], cand[has_r]])
        side = np.concatenate([left[has_l], right[has_r]])
        is_right = np.zeros(len(v), dtype=bool)
        is_right[int(has_l.sum()):] = True
        lin = side * self.EK + v
        # the side lane reachable, and "only change lane when moving"
        ok = self._table.reachable(side, self.s_flat[lin], self.r_flat[lin]) & ~(np.abs(self.speed[v]) < 1)
        return v[ok], side[ok], is_right[ok]

    def _abort(self, changing: np.ndarray, target_pre: np.ndarray) -> None:
        """The lane-change abort of ``change_lane_policy``, in stock list order."""
        K, EK = self.K, self.EK
        target = self.target_row
        T = target[changing]
        L = self.lane_row[changing]
        base = (changing // K) * K
        W = base[:, None] + self._arK[None, :]  # (candidates, K)
        is_w = self.is_veh[W] & (W != changing[:, None]) & (self.lane_row[W] != T[:, None])
        lin = L[:, None] * EK
        d = self.s_flat[lin + W] - self.s_flat[L * EK + changing][:, None]
        n, k = W.shape
        vi = np.repeat(changing, k)
        C = IDMVehicle
        d_star = desired_gap(self.speed[vi], self.vel[vi] - self.vel[W.reshape(-1)], self.dirv[vi], C.DISTANCE_WANTED,
                             C.TIME_WANTED, C.COMFORT_ACC_MAX, C.COMFORT_ACC_MIN).reshape(n, k)
        close = is_w & (0 < d) & (d < d_star)
        if not close.any():
            return
        earlier = W < changing[:, None]
        pre_seen = target_pre[W]
        aborted = np.zeros(n, dtype=bool)
        final = target.copy()
        for _ in range(n + 1):
            seen = np.where(earlier, final[W], pre_seen)
            new = (close & (seen == T[:, None])).any(axis=1)
            if np.array_equal(new, aborted):
                break
            aborted = new
            final = target.copy()
            final[changing[aborted]] = L[aborted]
        if aborted.any():
            for i in changing[aborted].tolist():
                target[i] = self.lane_row[i]
                self.target_index[i] = self._table.indexes[self.lane_row[i]]

    def _steering(self, idx: np.ndarray) -> None:
        """``ControlledVehicle.steering_control`` (clipped) for the vehicles ``idx``."""
        C = ControlledVehicle
        tr = self.target_row[idx]
        lin = tr * self.EK + idx
        self.steer[idx] = steering_control(self._table, tr, self.s_flat[lin], self.r_flat[lin], self.speed[idx],
                                           self.heading[idx], C.TAU_PURSUIT, C.KP_LATERAL, C.KP_HEADING, C.LENGTH,
                                           C.MAX_STEERING_ANGLE)

    # ------------------------------------------------------------------------------ step
    def _step_kinematics(self) -> None:
        dt = self.dt
        veh = self.veh
        idm = veh[self.idm_veh]
        self.timer[idm] = self.timer[idm] + dt
        crashed = self.crashed[veh]
        speed = self.speed[veh]
        steering, acceleration = clip_actions(self.steer[veh], self.acc[veh], speed, crashed, Vehicle.MAX_SPEED,
                                              Vehicle.MIN_SPEED)
        self.steer[veh] = steering
        self.acc[veh] = acceleration
        ego = self.ego_slot.tolist()
        ego_a, ego_s = self.acc[ego].tolist(), self.steer[ego].tolist()
        for e in range(self.E):
            self.ego_acc[e].append(ego_a[e])
            self.ego_steer[e].append(ego_s[e])
        hit = self.has_impact[veh]
        x, y, heading, self.speed[veh] = vehicle_step(self.x[veh], self.y[veh], self.heading[veh], speed, steering,
                                                      acceleration, self.length[veh], dt, hit, self.ix[veh],
                                                      self.iy[veh])
        if hit.any():
            self.crashed[veh] = crashed | hit
            self.has_impact[veh] = False
        self.x[veh] = x
        self.y[veh] = y
        self.heading[veh] = heading
        # on_state_update: get_closest_lane_index
        rows, _, _ = self._table.closest(x, y, heading)
        self.lane_row[veh] = rows

    def _collide(self) -> None:
        """Stock collision loop (pairs i < j of an episode, then the objects), on the pairs the broad
        phase keeps."""
        dt = self.dt
        if self._pairs is None:
            self._make_pairs()
        pa, pb = self._pairs
        if not len(pa):
            return
        x, y, diag = self.x, self.y, self.diag
        near = np.nonzero(may_touch(x[pa], y[pa], diag[pa], self.speed[pa], x[pb], y[pb], diag[pb], dt))[0]
        if not len(near):
            return
        a, b = pa[near], pb[near]  # in stock order: episode, then i, then j
        if len(a) <= 24:  # few pairs: the scalar test is cheaper than the numpy calls
            a, b = a.tolist(), b.tolist()
            keep = [k for k in range(len(a)) if not self._surely_apart_scalar(a[k], b[k])]
            if not keep:
                return
            a, b = [a[k] for k in keep], [b[k] for k in keep]
        else:
            keep = ~self._surely_apart(a, b)
            if not keep.any():
                return
            a, b = a[keep].tolist(), b[keep].tolist()
        objs = self.objs
        touched = sorted(set(a) | set(b))
        for k in touched:
            o = objs[k]
            position = o.position
            position[0] = self.x[k]
            position[1] = self.y[k]
            o.heading = float(self.heading[k])
            o.speed = float(self.speed[k])
            if self.kind[k] != _OBJ:
                o.impact = None  # every impact was consumed by this frame's step
        for ia, ib in zip(a, b):
            objs[ia].handle_collisions(objs[ib], dt)
        for k in touched:
            if self.kind[k] == _OBJ:
                continue
            o = objs[k]
            if o.crashed:  # handle_collisions only ever sets the flag (the object's own flag may be stale)
                self.crashed[k] = True
            if o.impact is not None:
                self.has_impact[k] = True
                self.ix[k] = o.impact[0]
                self.iy[k] = o.impact[1]

    def _make_pairs(self) -> None:
        """The pairs stock ``Road.step`` tests, in its order: per episode, vehicle i with every later
        vehicle j, then with the objects (which follow the vehicles in the slots)."""
        K, E = self.K, self.E
        iv = self.is_veh.reshape(E, K)
        val = self.valid.reshape(E, K)
        mask = iv[:, :, None] & val[:, None, :] & np.triu(np.ones((K, K), dtype=bool), 1)[None]
        e, i, j = np.nonzero(mask)
        self._pairs = (e * K + i, e * K + j)

    def _surely_apart_scalar(self, a: int, b: int) -> bool:
        """``sim.collisions.boxes_apart`` for the slots a and b, on Python floats."""
        x, y, heading, length, width, speed = self.x, self.y, self.heading, self.length, self.width, self.speed
        ha, hb = float(heading[a]), float(heading[b])
        return boxes_apart(float(x[a]), float(y[a]), math.cos(ha), math.sin(ha), float(length[a]), float(width[a]),
                           float(speed[a]), float(x[b]), float(y[b]), math.cos(hb), math.sin(hb), float(length[b]),
                           float(width[b]), float(speed[b]), self.dt)

    def _surely_apart(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``sim.collisions.boxes_apart`` for pairs of slots, vectorized."""
        ha, hb = self.heading[a], self.heading[b]
        return boxes_apart(self.x[a], self.y[a], np.cos(ha), np.sin(ha), self.length[a], self.width[a], self.speed[a],
                           self.x[b], self.y[b], np.cos(hb), np.sin(hb), self.length[b], self.width[b], self.speed[b],
                           self.dt)

    # ------------------------------------------------------------------------------ write back
    def _write_back(self) -> None:
        t = self._table
        indexes = t.indexes
        K = self.K
        veh = self.veh.tolist()
        x, y = self.x.tolist(), self.y.tolist()
        heading, speed = self.heading.tolist(), self.speed.tolist()
        lane_row = self.lane_row.tolist()
        timer, crashed = self.timer.tolist(), self.crashed.tolist()
        has_impact = self.has_impact.tolist()
        steer, acc = self.steer.tolist(), self.acc.tolist()
        is_idm = self.is_idm.tolist()
        objs, target_index = self.objs, self.target_index
        nets = self.nets
        for i in veh:
            v = objs[i]
            position = v.position  # in place, as ``self.position += ...``
            position[0] = x[i]
            position[1] = y[i]
            v.heading = heading[i]
            v.speed = speed[i]
            row = lane_row[i]
            v.lane_index = indexes[row]
            v.lane = nets[i // K].lanes[row]
            v.target_lane_index = target_index[i]
            if is_idm[i]:
                v.timer = timer[i]
            v.crashed = crashed[i]
            v.impact = np.array([self.ix[i], self.iy[i]]) if has_impact[i] else None
            v.action = {"steering": steer[i], "acceleration": acc[i]}
        self._wb_x, self._wb_y, self._wb_speed, self._wb_heading, self._wb_crashed = x, y, speed, heading, crashed
        for e, env in enumerate(self.envs):
            env._frame_accel = self.ego_acc[e]
            env._frame_steer = self.ego_steer[e]
