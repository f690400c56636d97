"""The stock behaviours reproduced over all vehicles of a frame at once.

``IDMVehicle.act`` (follow_road, the MOBIL lane-change policy, IDM acceleration) and
``ControlledVehicle.act``'s low level (steering and speed control) on the frame's lane coordinates,
with the stock operation order (see ``numerics`` for why that is exact).  Class constants such as
``DELTA`` are read from each instance, so ``randomize_behavior`` is honoured.
"""
from __future__ import annotations

from operator import attrgetter

import numpy as np
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from dsmop_torchrl.envs.fast_sim.frame import _Frame
from dsmop_torchrl.envs.fast_sim.kinds import _IDM, _PLAIN
from dsmop_torchrl.envs.fast_sim.lanes import _LaneTable
from dsmop_torchrl.envs.fast_sim.numerics import _QUARTER_PI, _clip, _not_zero_scalar, _rowwise_dot, _wrap_to_pi

# Class constants read from each instance (so per-instance overrides such as
# IDMVehicle.randomize_behavior's DELTA are honoured), in one C call.
_STEER_CONSTS = attrgetter("TAU_PURSUIT", "KP_LATERAL", "KP_HEADING", "LENGTH", "MAX_STEERING_ANGLE")
_IDM_CONSTS = attrgetter("COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DELTA", "DISTANCE_WANTED", "TIME_WANTED")


class StockBehaviour:
    """What ``vehicle.act()`` does for every IDM and controlled vehicle, computed for all at once.  A
    mixin for ``FastRoad``: it reads the road's ``vehicles``, ``network``, ``np_random``, ``_lanes``
    and its neighbour queries (``NeighbourQueries._neighbours``)."""

    def _fast_act(self, frame: _Frame, lanes: _LaneTable, kinds: list) -> None:
        network = self.network
        row_of = lanes.row
        s_list = frame.s_list
        lane_len = lanes.length_list
        lane_objs = lanes.lanes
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
            if s_list[row][vi] > lane_len[row] - lane_objs[row].VEHICLE_LENGTH / 2:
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
        lane_index, target = v.lane_index, v.target_lane_index
        if lane_index != target:
            if lane_index[:2] == target[:2]:
                s_row = frame.s_list[self._lanes.row_of_lane[id(v.lane)]]
                s_self = s_row[vi]
                index = frame.index
                for w in self.vehicles:
                    if (
                        w is not v
                        and w.lane_index != target
                        and isinstance(w, ControlledVehicle)
                        and w.target_lane_index == target
                    ):
                        wi = index[id(w)]
                        d = s_row[wi] - s_self
                        d_star = self._desired_gap(frame, v, vi, wi)
                        if 0 < d < d_star:
                            v.target_lane_index = lane_index
                            break
            return
        if not v.LANE_CHANGE_DELAY < v.timer:
            return
        v.timer = 0
        network = self.network
        lanes = self._lanes
        for side in network.side_lanes(lane_index):
            row = lanes.row(side)
            side_lane = lanes.lanes[row]
            # AbstractLane.is_reachable_from
            if side_lane.forbidden:
                continue
            s, r = frame.s_list[row][vi], frame.r_list[row][vi]
            if not (abs(r) <= 2 * side_lane.width_at(s) and 0 <= s < side_lane.length + side_lane.VEHICLE_LENGTH):
                continue
            if abs(v.speed) < 1:
                continue
            if self._mobil(frame, v, vi, side):
                v.target_lane_index = side

    def _mobil(self, frame: _Frame, v, vi: int, lane_index) -> bool:
        """``IDMVehicle.mobil`` with frame neighbours (scalar, same operations)."""
        new_preceding, new_following = self._neighbours(frame, vi, v, lane_index)
        new_following_a = self._acceleration(frame, v, new_following, new_preceding)
        new_following_pred_a = self._acceleration(frame, v, new_following, vi)
        if new_following_pred_a < -v.LANE_CHANGE_MAX_BRAKING_IMPOSED:
            return False
        old_preceding, old_following = self._neighbours(frame, vi, v, v.lane_index)
        self_pred_a = self._acceleration(frame, v, vi, new_preceding)
        if v.route and v.route[0][2] is not None:
            if np.sign(lane_index[2] - v.target_lane_index[2]) != np.sign(v.route[0][2] - v.target_lane_index[2]):
                return False
            elif self_pred_a < -v.LANE_CHANGE_MAX_BRAKING_IMPOSED:
                return False
        else:
            self_a = self._acceleration(frame, v, vi, old_preceding)
            old_following_a = self._acceleration(frame, v, old_following, vi)
            old_following_pred_a = self._acceleration(frame, v, old_following, old_preceding)
            jerk = self_pred_a - self_a + v.POLITENESS * (
                new_following_pred_a - new_following_a + old_following_pred_a - old_following_a
            )
            if jerk < v.LANE_CHANGE_MIN_ACC_GAIN:
                return False
        return True

    def _desired_gap(self, frame: _Frame, idm, ei: int, fi: int) -> float:
        """``idm.desired_gap(items[ei], items[fi])`` (projected)."""
        ego = frame.items[ei]
        ab = -idm.COMFORT_ACC_MAX * idm.COMFORT_ACC_MIN
        dv = np.dot(frame.vel[ei] - frame.vel[fi], frame.dir[ei])
        return idm.DISTANCE_WANTED + ego.speed * idm.TIME_WANTED + ego.speed * dv / (2 * np.sqrt(ab))

    def _acceleration(self, frame: _Frame, idm, ei: int, fi: int) -> float:
        """``idm.acceleration(ego_vehicle=items[ei], front_vehicle=items[fi])``; -1 means None."""
        if ei < 0:
            return 0
        ego = frame.items[ei]
        if not isinstance(ego, Vehicle):
            return 0
        target_speed = getattr(ego, "target_speed", 0)
        if ego.lane and ego.lane.speed_limit is not None:
            target_speed = _clip(target_speed, 0, ego.lane.speed_limit)
        acceleration = idm.COMFORT_ACC_MAX * (
            1 - np.power(max(ego.speed, 0) / abs(_not_zero_scalar(target_speed)), idm.DELTA)
        )
        if fi >= 0:
            s_row = frame.s_list[self._lanes.row_of_lane[id(ego.lane)]]
            d = s_row[fi] - s_row[ei]
            gap = self._desired_gap(frame, idm, ei, fi)
            acceleration -= idm.COMFORT_ACC_MAX * np.power(gap / _not_zero_scalar(d), 2)
        return acceleration

    def _steer_and_accelerate(self, frame: _Frame, lanes: _LaneTable, acting: list) -> None:
        """Pass 2, vectorized: ``steering_control`` for every acting vehicle, then IDM's
        longitudinal acceleration (IDM vehicles) or ``speed_control`` (controlled vehicles).
        Each vehicle's result depends only on the frame and its own (final) target lane."""
        row_of = lanes.row
        s_list, r_list = frame.s_list, frame.r_list
        heading_list, is_sine = lanes.heading_list, lanes.is_sine_list
        per_vehicle = []
        sine = []  # (k, lane) for targets on a SineLane
        for k, (v, vi, _) in enumerate(acting):
            row = row_of(v.target_lane_index)
            if is_sine[row]:
                sine.append((k, lanes.lanes[row]))
            speed = v.speed
            per_vehicle.append(
                (s_list[row][vi], r_list[row][vi], heading_list[row], speed, _not_zero_scalar(speed), v.heading)
                + _STEER_CONSTS(v)
            )
        cols = np.array(per_vehicle, dtype=np.float64).T.copy()
        s_t, r_t, lane_heading, speed, nz_speed, heading, tau, kp_lat, kp_head, length, max_steer = cols
        # ControlledVehicle.steering_control, operation by operation.
        lane_next = s_t + speed * tau
        future_heading = lane_heading
        if sine:
            ks = np.array([k for k, _ in sine])
            amp_puls = np.array([lane.amplitude * lane.pulsation for _, lane in sine])
            puls = np.array([lane.pulsation for _, lane in sine])
            phase = np.array([lane.phase for _, lane in sine])
            future_heading = lane_heading.copy()
            future_heading[ks] = lane_heading[ks] + np.arctan(amp_puls * np.cos(puls * lane_next[ks] + phase))
        lateral_speed_command = -kp_lat * r_t
        heading_command = np.arcsin(np.minimum(np.maximum(lateral_speed_command / nz_speed, -1), 1))
        heading_ref = future_heading + np.minimum(np.maximum(heading_command, -_QUARTER_PI), _QUARTER_PI)
        heading_rate_command = kp_head * _wrap_to_pi(heading_ref - heading)
        slip_angle = np.arcsin(np.minimum(np.maximum(length / 2 / nz_speed * heading_rate_command, -1), 1))
        steering = np.arctan(2 * np.tan(slip_angle))
        steering = np.minimum(np.maximum(steering, -max_steer), max_steer).tolist()

        # IDM longitudinal queries: own lane, and the target lane while changing lane.
        queries = []  # (k, vehicle, item index, front item index)
        for k, (v, vi, kind) in enumerate(acting):
            if kind == _IDM:
                queries.append((k, v, vi, self._neighbours(frame, vi, v, v.lane_index)[0]))
                if v.lane_index != v.target_lane_index:
                    queries.append((k, v, vi, self._neighbours(frame, vi, v, v.target_lane_index)[0]))
        accelerations = self._idm_accelerations(frame, queries, speed) if queries else []
        q = 0
        for k, (v, vi, kind) in enumerate(acting):
            if kind == _IDM:
                a = accelerations[q]
                q += 1
                if v.lane_index != v.target_lane_index:
                    a = min(a, accelerations[q])
                    q += 1
                a = _clip(a, -v.ACC_MAX, v.ACC_MAX)
            else:
                a = v.KP_A * (v.target_speed - v.speed)  # ControlledVehicle.speed_control
            v.action = {"steering": steering[k], "acceleration": a}

    def _idm_accelerations(self, frame: _Frame, queries: list, speed: np.ndarray) -> list:
        """``v.acceleration(ego_vehicle=v, front_vehicle=front)`` for each query, vectorized."""
        row_of_lane = self._lanes.row_of_lane
        s_list = frame.s_list
        per_query = []
        for k, v, vi, fi in queries:
            target_speed = v.target_speed
            lane = v.lane
            if lane and lane.speed_limit is not None:
                target_speed = _clip(target_speed, 0, lane.speed_limit)
            if fi >= 0:
                s_row = s_list[row_of_lane[id(lane)]]
                d = _not_zero_scalar(s_row[fi] - s_row[vi])
            else:
                fi, d = vi, 1.0  # no front vehicle: a placeholder, masked out below
            per_query.append((_not_zero_scalar(target_speed), d, vi, fi) + _IDM_CONSTS(v))
        cols = np.array(per_query, dtype=np.float64).T.copy()
        nz_target, nz_d, ei, fi, cam, cam_min, delta, d0, time_wanted = cols
        ei, fi = ei.astype(np.intp), fi.astype(np.intp)
        has_front = ei != fi
        ego_speed = speed[[k for k, _, _, _ in queries]]
        acc = cam * (1 - np.power(np.maximum(ego_speed, 0) / np.abs(nz_target), delta))
        if has_front.any():
            ab = -cam * cam_min
            dv = _rowwise_dot(frame.vel[ei] - frame.vel[fi], frame.dir[ei])
            gap = d0 + ego_speed * time_wanted + ego_speed * dv / (2 * np.sqrt(ab))  # desired_gap
            acc = np.where(has_front, acc - cam * np.power(gap / nz_d, 2), acc)
        return acc.tolist()
