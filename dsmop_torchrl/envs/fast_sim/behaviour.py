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
_IDM_CONSTS = attrgetter("COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DELTA", "DISTANCE_WANTED", "TIME_WANTED", "ACC_MAX")


class StockBehaviour:
    """What ``vehicle.act()`` does for every IDM and controlled vehicle, computed for all at once.  A
    mixin for ``FastRoad``: it reads the road's ``vehicles``, ``network``, ``np_random``, ``_lanes``
    and its neighbour queries (``NeighbourQueries._neighbours``)."""

    def _fast_act(self, frame: _Frame, lanes: LaneTable, kinds: list) -> None:
        """``vehicle.act()`` for every vehicle, in phases over the whole frame.

        Stock runs, vehicle by vehicle in list order: ``follow_road``, the lane-change policy (MOBIL,
        or the abort of an ongoing change), then the low-level control.  A vehicle's follow_road and
        MOBIL read only the frame and its own target, and its control only the frame and its own
        final target, so each phase runs over all vehicles at once; only the abort reads other
        vehicles' targets, and sees, as in stock, the final targets of the vehicles before it in the
        list and the frame-start targets of those after it."""
        network = self.network
        row_of = lanes.row
        s_list = frame.s_list
        after_end = lanes.after_end_list
        acting = []  # (vehicle, item index, kind)
        idm = []  # (vehicle, item index) of the acting IDM vehicles
        changing = []  # per IDM vehicle: lane_index != target_lane_index after follow_road
        mobil = []  # (position in idm, vehicle, item index): the IDM vehicles that evaluate MOBIL
        aborting = []  # (vehicle, item index): the IDM vehicles that check the abort of their lane change
        frame_start_target = {}  # item index -> the target at the frame start, of the vehicles that change it
        for vi, v in enumerate(self.vehicles):
            kind = kinds[vi]
            if kind == _PLAIN:
                continue  # Vehicle.act() without an action does nothing.
            if kind == _IDM and v.crashed:
                continue  # IDMVehicle.act returns at once.
            target = v.target_lane_index
            # ControlledVehicle.follow_road: AbstractLane.after_end on the frame's coordinates (in list
            # order: next_lane may draw from the road's np_random).
            row = row_of(target)
            if s_list[row][vi] > after_end[row]:
                frame_start_target[vi] = target
                target = v.target_lane_index = network.next_lane(
                    target, route=v.route, position=v.position, np_random=self.np_random
                )
            acting.append((v, vi, kind))
            if kind == _IDM:
                lane_index = v.lane_index
                change = lane_index != target
                if v.enable_lane_change:  # IDMVehicle.change_lane_policy
                    if change:
                        if lane_index[:2] == target[:2]:
                            aborting.append((v, vi))
                    elif v.LANE_CHANGE_DELAY < v.timer:
                        v.timer = 0
                        mobil.append((len(idm), v, vi))
                idm.append((v, vi))
                changing.append(change)
        if not acting:
            return
        n = len(idm)
        if n:
            # Every IDM acceleration of the frame in one call: the front on the own lane and on the
            # target lane (while changing lane) of each IDM vehicle, then MOBIL's six per side lane.
            neighbours = self._neighbours
            queries = [(k, vi, neighbours(frame, vi, v, v.lane_index)[0]) for k, (v, vi) in enumerate(idm)]
            queries += [(k, vi, neighbours(frame, vi, v, v.target_lane_index)[0])
                        for k, (v, vi) in enumerate(idm) if changing[k]]
            pairs = self._mobil_pairs(frame, mobil, queries) if mobil else []
            consts = np.array([_IDM_CONSTS(v) for v, _ in idm], dtype=np.float64).T.copy()
            accelerations = self._accelerations(frame, queries, consts)
            own, target_acc = accelerations[:n], np.zeros(n)
            n_target = n + sum(changing)
            target_acc[np.array(changing, dtype=bool)] = accelerations[n:n_target]
            if pairs:
                self._apply_mobil(pairs, accelerations[n_target:], target_acc, frame_start_target)
            for v, vi in aborting:
                self._abort_lane_change(frame, v, vi, frame_start_target)
        else:
            own = target_acc = consts = None
        self._steer_and_accelerate(frame, lanes, acting, own, target_acc, consts)

    def _mobil_pairs(self, frame: _Frame, mobil: list, queries: list) -> list:
        """``change_lane_policy``'s side-lane loop for the MOBIL vehicles: the (vehicle, side lane)
        pairs MOBIL evaluates (the side lane reachable, the vehicle moving); appends each pair's six
        ``IDMVehicle.mobil`` accelerations to ``queries`` (see ``_accelerations``)."""
        lanes = self._lanes
        side_lanes = self.network.side_lanes
        candidates = []  # (position in idm, vehicle, item index, side lane, row)
        for k, v, vi in mobil:
            if abs(v.speed) < 1:  # only change lane when moving
                continue
            candidates += [(k, v, vi, side, lanes.row(side)) for side in side_lanes(v.lane_index)]
        if not candidates:
            return []
        s_list, r_list = frame.s_list, frame.r_list
        reachable = lanes.reachable(
            np.array([row for *_, row in candidates]),
            np.array([s_list[row][vi] for _, _, vi, _, row in candidates]),
            np.array([r_list[row][vi] for _, _, vi, _, row in candidates]),
        ).tolist()
        neighbours = self._neighbours
        pairs = []
        old = {}
        for (k, v, vi, side, _), ok in zip(candidates, reachable):
            if not ok:
                continue
            if vi not in old:
                old[vi] = neighbours(frame, vi, v, v.lane_index)
            old_preceding, old_following = old[vi]
            new_preceding, new_following = neighbours(frame, vi, v, side)
            queries += [
                (k, new_following, new_preceding), (k, new_following, vi), (k, vi, new_preceding),
                (k, vi, old_preceding), (k, old_following, vi), (k, old_following, old_preceding),
            ]
            pairs.append((k, v, vi, side))
        return pairs

    def _apply_mobil(self, pairs: list, accelerations: np.ndarray, target_acc: np.ndarray,
                     frame_start_target: dict) -> None:
        """``IDMVehicle.mobil`` for each (vehicle, side lane) pair; a recommended side lane becomes the
        vehicle's target (in the side-lane order, the last one wins) and its IDM acceleration on
        the target lane is MOBIL's own predicted one (the same query)."""
        routed = [bool(v.route and v.route[0][2] is not None) for _, v, _, _ in pairs]
        consts = np.array([(v.POLITENESS, v.LANE_CHANGE_MIN_ACC_GAIN, v.LANE_CHANGE_MAX_BRAKING_IMPOSED)
                           for _, v, _, _ in pairs], dtype=np.float64).T.copy()
        six = accelerations.reshape(len(pairs), 6).T
        accepted = mobil_accepts(*six, *consts, routed=np.array(routed) if any(routed) else None).tolist()
        self_pred = six[2].tolist()
        for (k, v, vi, side), ok, a, route in zip(pairs, accepted, self_pred, routed):
            # a routed vehicle also needs the side in its route's direction (from its current target)
            if ok and route and (
                np.sign(side[2] - v.target_lane_index[2]) != np.sign(v.route[0][2] - v.target_lane_index[2])
            ):
                ok = False
            if ok:
                frame_start_target.setdefault(vi, v.target_lane_index)
                v.target_lane_index = side
                target_acc[k] = a

    def _abort_lane_change(self, frame: _Frame, v, vi: int, frame_start_target: dict) -> None:
        """``change_lane_policy``'s abort: give the lane change up when another vehicle moving into the
        same lane is ahead, closer than the desired gap.  The other vehicles' targets as stock sees
        them: final for those before ``v`` in the list, as at the frame start for those after."""
        target = v.target_lane_index
        index = frame.index
        others = []
        for w in self.vehicles:
            if w is v or w.lane_index == target or not isinstance(w, ControlledVehicle):
                continue
            wi = index[id(w)]
            seen = w.target_lane_index if wi < vi else frame_start_target.get(wi, w.target_lane_index)
            if seen == target:
                others.append(wi)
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

    def _accelerations(self, frame: _Frame, queries: list, consts: np.ndarray) -> np.ndarray:
        """``idm.acceleration(ego_vehicle=items[ego], front_vehicle=items[front])`` for each query
        ``(k, ego, front)`` (item indices, -1 for None), ``idm`` the IDM vehicle whose constants are
        ``consts[:, k]`` (``_IDM_CONSTS`` rows)."""
        items = frame.items
        n_vehicles = frame.n_vehicles  # road.vehicles: all Vehicles on the fast path
        s_list = frame.s_list
        row_of_lane = self._lanes.row_of_lane
        per_query = []  # flat: a flat list converts to an array faster than a list of tuples
        all_vehicles = True
        for k, ei, fi in queries:
            if ei < 0 or (ei >= n_vehicles and not isinstance(items[ei], Vehicle)):
                per_query += (0.0, 1.0, 0.0, 0.0, 0, 0, 0, k)  # no acceleration: masked
                all_vehicles = False
                continue
            ego = items[ei]
            row = row_of_lane[id(ego.lane)]
            if fi >= 0:
                s_row = s_list[row]
                d, has_front = s_row[fi] - s_row[ei], 1.0  # ego.lane_distance_to(front)
            else:
                fi, d, has_front = ei, 1.0, 0.0  # no front vehicle: a placeholder, masked
            per_query += (getattr(ego, "target_speed", 0), d, has_front, 1.0, ei, fi, row, k)
        cols = np.array(per_query, dtype=np.float64).reshape(-1, 8).T.copy()
        target_speed, d, has_front, is_vehicle = cols[:4]
        ei, fi, row, k = cols[4:].astype(np.intp)
        lanes = self._lanes
        return idm_acceleration(frame.speed[ei], target_speed, lanes.speed_floor_row[row], lanes.speed_limit_row[row],
                                d, frame.vel[ei] - frame.vel[fi], frame.dir[ei], has_front != 0,
                                None if all_vehicles else is_vehicle != 0, *consts[:5, k])

    def _steer_and_accelerate(self, frame: _Frame, lanes: LaneTable, acting: list, own, target_acc, consts) -> None:
        """``steering_control`` for every acting vehicle (on its final target lane), then IDM's
        longitudinal acceleration (IDM vehicles, in ``acting`` order: ``own``/``target_acc`` are the
        IDM accelerations behind the front vehicles of the own and the target lane, ``consts`` their
        ``_IDM_CONSTS``) or ``speed_control`` (controlled vehicles)."""
        row_of = lanes.row
        s_list, r_list = frame.s_list, frame.r_list
        per_vehicle = []  # flat, as in _accelerations
        changing = []
        for v, vi, kind in acting:
            target = v.target_lane_index
            row = row_of(target)
            if kind == _IDM:
                changing.append(v.lane_index != target)
                control = (0.0, 0.0)
            else:
                control = (v.target_speed, v.KP_A)
            per_vehicle += (row, s_list[row][vi], r_list[row][vi], v.speed, v.heading)
            per_vehicle += _STEER_CONSTS(v)
            per_vehicle += control
        cols = np.array(per_vehicle, dtype=np.float64).reshape(-1, 12).T.copy()
        rows, s_t, r_t, speed, heading, tau, kp_lat, kp_head, length, max_steer, target_speed, kp_a = cols
        steering = steering_control(lanes, rows.astype(np.intp), s_t, r_t, speed, heading, tau, kp_lat, kp_head, length,
                                    max_steer).tolist()
        if changing:
            idm_acc = iter(idm_longitudinal(own, target_acc, np.array(changing), consts[5]).tolist())
        if len(changing) < len(acting):
            controlled_acc = speed_control(target_speed, speed, kp_a).tolist()  # (IDM vehicles' entries unused)
        for k, (v, _, kind) in enumerate(acting):
            a = next(idm_acc) if kind == _IDM else controlled_acc[k]
            v.action = {"steering": steering[k], "acceleration": a}
