"""``Vehicle.step`` and ``get_closest_lane_index`` for every vehicle at once, on the vehicle model's
kernels (``sim.vehicle.clip_actions`` / ``vehicle_step``, ``sim.lanes.LaneTable.closest``)."""
from __future__ import annotations

import numpy as np

from dsmop_torchrl.envs.fast_sim.kinds import _IDM
from dsmop_torchrl.envs.sim.lanes import LaneTable
from dsmop_torchrl.envs.sim.vehicle import clip_actions, vehicle_step


class VectorizedKinematics:
    """Vehicle stepping for ``FastRoad`` (a mixin: it reads the road's ``vehicles``, ``objects`` and
    ``record_history``, and leaves the new lane coordinates in ``_after_step`` for the next frame)."""

    def _fast_step(self, dt: float, lanes: LaneTable, kinds: list) -> None:
        """``Vehicle.step`` (and ``IDMVehicle``'s timer) for every vehicle, vectorized."""
        vehicles = self.vehicles
        n = len(vehicles)
        if n == 0:
            return
        per_vehicle = []
        hits = []
        for k, v in enumerate(vehicles):
            if kinds[k] == _IDM:
                v.timer += dt
            a = v.action
            position = v.position
            if v.impact is not None:
                hits.append(k)
            crashed = v.crashed
            steering, acceleration = (0.0, 0.0) if crashed else (float(a["steering"]), float(a["acceleration"]))
            per_vehicle += (steering, acceleration, v.speed, v.heading, v.LENGTH, position[0], position[1], crashed,
                            v.MAX_SPEED, v.MIN_SPEED)
        # (a flat list converts to an array faster than a list of tuples)
        steering, acceleration, speed, heading, length, x, y, crashed, max_speed, min_speed = np.array(
            per_vehicle, dtype=np.float64).reshape(n, 10).T.copy()
        steering, acceleration = clip_actions(steering, acceleration, speed, crashed != 0, max_speed, min_speed)
        hit = impact_x = impact_y = None
        if hits:
            hit = np.zeros(n, dtype=bool)
            hit[hits] = True
            impact_x, impact_y = np.zeros(n), np.zeros(n)
            impact_x[hits] = [vehicles[k].impact[0] for k in hits]
            impact_y[hits] = [vehicles[k].impact[1] for k in hits]
            for k in hits:
                vehicles[k].crashed = True
                vehicles[k].impact = None
        x, y, new_heading, new_speed = vehicle_step(x, y, heading, speed, steering, acceleration, length, dt, hit,
                                                    impact_x, impact_y)
        objects = self.objects
        if objects:
            # Objects do not move: their coordinates go along for the next frame's neighbour search.
            ox = [float(o.position[0]) for o in objects]
            oy = [float(o.position[1]) for o in objects]
            x_all, y_all = np.concatenate([x, ox]), np.concatenate([y, oy])
        else:
            x_all, y_all = x, y
        rows, s_all, r_all = lanes.closest(x_all, y_all, np.concatenate([new_heading, np.zeros(len(objects))]))
        lane_rows = rows[:n].tolist()
        x_list, y_list, heading_list, speed_list = x.tolist(), y.tolist(), new_heading.tolist(), new_speed.tolist()
        steering_list, acceleration_list = steering.tolist(), acceleration.tolist()
        self._after_step = (vehicles + objects, x_all.tolist(), y_all.tolist(), s_all, r_all)
        indexes, lane_objs = lanes.indexes, lanes.lanes
        record = self.record_history
        for k, v in enumerate(vehicles):
            # Vehicle.clip_actions rewrites the action dict in place, which callers may read.
            a = v.action
            a["steering"] = steering_list[k]
            a["acceleration"] = acceleration_list[k]
            position = v.position  # updated in place, as ``self.position += ...`` does
            position[0] = x_list[k]
            position[1] = y_list[k]
            v.heading = heading_list[k]
            v.speed = speed_list[k]
            row = lane_rows[k]
            v.lane_index = indexes[row]
            v.lane = lane_objs[row]
            if record:
                v.history.appendleft(v.create_from(v))
