"""The stock behaviours of every vehicle of a frame, on the vehicle model's kernels.

``IDMVehicle.act`` (follow_road, the MOBIL lane-change policy, IDM acceleration) and
``ControlledVehicle.act``'s low level (steering and speed control): this module gathers the frame's
items (which vehicle asks, which neighbour, which lane) in the stock order, and the arithmetic is
:mod:`dsmop_torchrl.envs.sim.vehicle`'s.  Class constants such as ``DELTA`` are read from each
instance, so ``randomize_behavior`` is honoured.
"""
from __future__ import annotations

from operator import attrgetter

import numpy as np
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from dsmop_torchrl.envs.fast_sim.frame import _Frame
from dsmop_torchrl.envs.fast_sim.kinds import _IDM, _PLAIN
from dsmop_torchrl.envs.sim.lanes import LaneTable
from dsmop_torchrl.envs.sim.vehicle import (
    desired_gap,
    idm_acceleration,
    idm_longitudinal,
    mobil_accepts,
    speed_control,
    steering_control,
)

# Class constants read from each instance (so per-instance overrides such as
# IDMVehicle.randomize_behavior's DELTA are honoured), in one C call.
_STEER_CONSTS = attrgetter("TAU_PURSUIT", "KP_LATERAL", "KP_HEADING", "LENGTH", "MAX_STEERING_ANGLE")
_IDM_CONSTS = attrgetter("COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DELTA", "DISTANCE_WANTED", "TIME_WANTED")
_NO_LIMIT = float("nan")


class StockBehaviour:
    """What ``vehicle.act()`` does for every IDM and controlled vehicle, computed for all at once.  A
    mixin for ``FastRoad``: it reads the road's ``vehicles``, ``network``, ``np_random``, ``_lanes``
    and its neighbour queries (``NeighbourQueries._neighbours``)."""

    def _fast_act(self, frame: _Frame, lanes: LaneTable, kinds: list) -> None:
        network = self.network
        row_of = lanes.row
        s_list = frame.s_list
        after_end = lanes.after_end_list
        acting = []  # (vehicle, item index, kind)
        # Pass 1, sequential in list order as stock (a lane-change abort reads the targets other
        # vehicles set earlier in the same frame): follow_road and the lane-change policy.
        for vi, v in enumerate(self.vehicles):
            kind = kinds[vi]
            if kind == _PLAIN:
                continue  # Vehicle.act() without an action does nothing.
            if kind == _IDM and v.crashed:
                continue  # IDMVehicle.act returns at once.
            # ControlledVehicle.follow_road: AbstractLane.after_end on the frame's coordinates.
            row = row_of(v.target_lane_index)
            if s_list[row][vi] > after_end[row]:
                v.target_lane_index = network.next_lane(
                    v.target_lane_index, route=v.route, position=v.position, np_random=self.np_random
                )
            if kind == _IDM and v.enable_lane_change:
                self._change_lane_policy(frame, v, vi)
            acting.append((v, vi, kind))
        if acting:
            self._steer_and_accelerate(frame, lanes, acting)

    def _change_lane_policy(self, frame: _Frame, v, vi: int) -> None:
        """``IDMVehicle.change_lane_policy`` on the frame's coordinates."""
        lane_index = v.lane_index
        if lane_index != v.target_lane_index:
            if lane_index[:2] == v.target_lane_index[:2]:
                self._abort_lane_change(frame, v, vi)
            return
        if not v.LANE_CHANGE_DELAY < v.timer:
            return
        v.timer = 0
        # The side lanes that are reachable (and only while moving), then MOBIL for each.
        lanes = self._lanes
        sides = [(side, lanes.row(side)) for side in self.network.side_lanes(lane_index)]
        if not sides or abs(v.speed) < 1:
            return
        rows = [row for _, row in sides]
        s_list, r_list = frame.s_list, frame.r_list
        reachable = lanes.reachable(
            np.array(rows), np.array([s_list[row][vi] for row in rows]), np.array([r_list[row][vi] for row in rows])
        ).tolist()
        sides = [side for (side, _), ok in zip(sides, reachable) if ok]
        if not sides:
            return
        # IDMVehicle.mobil's six accelerations per side lane, all in one kernel call.
        old_preceding, old_following = self._neighbours(frame, vi, v, lane_index)
        queries = []
        for side in sides:
            new_preceding, new_following = self._neighbours(frame, vi, v, side)
            queries += [
                (v, new_following, new_preceding), (v, new_following, vi), (v, vi, new_preceding),
                (v, vi, old_preceding), (v, old_following, vi), (v, old_following, old_preceding),
            ]
        accelerations = self._accelerations(frame, queries).reshape(len(sides), 6).T
        routed = bool(v.route and v.route[0][2] is not None)
        accepted = mobil_accepts(
            *accelerations, v.POLITENESS, v.LANE_CHANGE_MIN_ACC_GAIN, v.LANE_CHANGE_MAX_BRAKING_IMPOSED,
            routed=np.full(len(sides), routed),
        ).tolist()
        for side, ok in zip(sides, accepted):
            # a routed vehicle also needs the side in its route's direction (from the current target)
            if ok and routed and (
                np.sign(side[2] - v.target_lane_index[2]) != np.sign(v.route[0][2] - v.target_lane_index[2])
            ):
                ok = False
            if ok:
                v.target_lane_index = side

    def _abort_lane_change(self, frame: _Frame, v, vi: int) -> None:
        """``change_lane_policy``'s abort: give the lane change up when another vehicle moving into the
        same lane is ahead, closer than the desired gap (``road.vehicles`` order: the targets the
        vehicles before ``v`` set in this frame)."""
        target = v.target_lane_index
        index = frame.index
        others = [
            index[id(w)]
            for w in self.vehicles
            if w is not v and w.lane_index != target and isinstance(w, ControlledVehicle)
            and w.target_lane_index == target
        ]
        if not others:
            return
        s_row = frame.s_list[self._lanes.row_of_lane[id(v.lane)]]
        s_self = s_row[vi]
        d = np.array([s_row[wi] - s_self for wi in others])  # v.lane_distance_to(w)
        ws = np.array(others)
        vs = np.full(len(others), vi)
        d_star = desired_gap(frame.speed[vs], frame.vel[vs] - frame.vel[ws], frame.dir[vs], v.DISTANCE_WANTED,
                             v.TIME_WANTED, v.COMFORT_ACC_MAX, v.COMFORT_ACC_MIN)
        if ((0 < d) & (d < d_star)).any():
            v.target_lane_index = v.lane_index

    def _accelerations(self, frame: _Frame, queries: list) -> np.ndarray:
        """``idm.acceleration(ego_vehicle=items[ego], front_vehicle=items[front])`` for each query
        ``(idm, ego, front)`` (item indices, -1 for None)."""
        items = frame.items
        s_list = frame.s_list
        row_of_lane = self._lanes.row_of_lane
        per_query = []
        for idm, ei, fi in queries:
            ego = items[ei] if ei >= 0 else None
            if not isinstance(ego, Vehicle):
                per_query.append((0.0, _NO_LIMIT, 1.0, 0, 0, 0.0, 0.0) + _IDM_CONSTS(idm))
                continue
            lane = ego.lane
            limit = lane.speed_limit if lane and lane.speed_limit is not None else _NO_LIMIT
            if fi >= 0:
                s_row = s_list[row_of_lane[id(lane)]]
                d, has_front = s_row[fi] - s_row[ei], 1.0
            else:
                fi, d, has_front = ei, 1.0, 0.0  # no front vehicle: a placeholder, masked out
            per_query.append((getattr(ego, "target_speed", 0), limit, d, ei, fi, has_front, 1.0) + _IDM_CONSTS(idm))
        cols = np.array(per_query, dtype=np.float64).T.copy()
        target_speed, limit, d, ei, fi, has_front, is_vehicle, acc_max, acc_min, delta, d0, time_wanted = cols
        ei, fi = ei.astype(np.intp), fi.astype(np.intp)
        return idm_acceleration(frame.speed[ei], target_speed, limit, d, frame.vel[ei] - frame.vel[fi], frame.dir[ei],
                                has_front != 0, is_vehicle != 0, acc_max, acc_min, delta, d0, time_wanted)

    def _steer_and_accelerate(self, frame: _Frame, lanes: LaneTable, acting: list) -> None:
        """Pass 2, vectorized: ``steering_control`` for every acting vehicle, then IDM's
        longitudinal acceleration (IDM vehicles) or ``speed_control`` (controlled vehicles).
        Each vehicle's result depends only on the frame and its own (final) target lane."""
        row_of = lanes.row
        s_list, r_list = frame.s_list, frame.r_list
        per_vehicle = []
        for v, vi, _ in acting:
            row = row_of(v.target_lane_index)
            per_vehicle.append((row, s_list[row][vi], r_list[row][vi], v.heading) + _STEER_CONSTS(v))
        cols = np.array(per_vehicle, dtype=np.float64).T.copy()
        rows, s_t, r_t, heading, tau, kp_lat, kp_head, length, max_steer = cols
        items = np.array([vi for _, vi, _ in acting])
        steering = steering_control(lanes, rows.astype(np.intp), s_t, r_t, frame.speed[items], heading, tau, kp_lat,
                                    kp_head, length, max_steer).tolist()

        # IDM: the front vehicle on the own lane, and on the target lane while changing lane.
        idm = [(v, vi) for v, vi, kind in acting if kind == _IDM]
        if idm:
            neighbours = self._neighbours
            changing = [v.lane_index != v.target_lane_index for v, _ in idm]
            queries = [(v, vi, neighbours(frame, vi, v, v.lane_index)[0]) for v, vi in idm]
            queries += [(v, vi, neighbours(frame, vi, v, v.target_lane_index)[0])
                        for (v, vi), c in zip(idm, changing) if c]
            accelerations = self._accelerations(frame, queries)
            n = len(idm)
            own, target = accelerations[:n], np.zeros(n)
            changing = np.array(changing)
            target[changing] = accelerations[n:]
            idm_acc = iter(idm_longitudinal(own, target, changing, np.array([v.ACC_MAX for v, _ in idm])).tolist())
        controlled = [v for v, _, kind in acting if kind != _IDM]
        if controlled:
            per_vehicle = np.array([(v.target_speed, v.speed, v.KP_A) for v in controlled], dtype=np.float64)
            controlled_acc = iter(speed_control(per_vehicle[:, 0], per_vehicle[:, 1], per_vehicle[:, 2]).tolist())
        for k, (v, _, kind) in enumerate(acting):
            a = next(idm_acc) if kind == _IDM else next(controlled_acc)
            v.action = {"steering": steering[k], "acceleration": a}
