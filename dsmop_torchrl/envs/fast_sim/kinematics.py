"""``Vehicle.step`` (the kinematic bicycle model) and ``get_closest_lane_index`` for every vehicle at
once, with the stock operation order."""
from __future__ import annotations

import numpy as np

from dsmop_torchrl.envs.fast_sim.kinds import _IDM
from dsmop_torchrl.envs.fast_sim.lanes import _LaneTable


class VectorizedKinematics:
    """Vehicle stepping for ``FastRoad`` (a mixin: it reads the road's ``vehicles``, ``objects`` and
    ``record_history``, and leaves the new lane coordinates in ``_after_step`` for the next frame)."""

    def _fast_step(self, dt: float, lanes: _LaneTable, kinds: list) -> None:
        """``Vehicle.step`` (and ``IDMVehicle``'s timer) for every vehicle, vectorized."""
        vehicles = self.vehicles
        n = len(vehicles)
        if n == 0:
            return
        per_vehicle = []
        for k, v in enumerate(vehicles):
            if kinds[k] == _IDM:
                v.timer += dt
            # Vehicle.clip_actions (it rewrites the action dict in place, which callers may read).
            a = v.action
            if v.crashed:
                a["steering"] = 0
                a["acceleration"] = -1.0 * v.speed
            a["steering"] = steering = float(a["steering"])
            a["acceleration"] = acceleration = float(a["acceleration"])
            speed = v.speed
            if speed > v.MAX_SPEED:
                a["acceleration"] = acceleration = min(acceleration, 1.0 * (v.MAX_SPEED - speed))
            elif speed < v.MIN_SPEED:
                a["acceleration"] = acceleration = max(acceleration, 1.0 * (v.MIN_SPEED - speed))
            position = v.position
            per_vehicle.append((steering, acceleration, speed, v.heading, v.LENGTH, position[0], position[1]))
        steering, acceleration, speed, heading, length, x, y = np.array(per_vehicle, dtype=np.float64).T.copy()
        beta = np.arctan(1 / 2 * np.tan(steering))
        course = heading + beta
        x = x + (speed * np.cos(course)) * dt
        y = y + (speed * np.sin(course)) * dt
        new_heading = heading + speed * np.sin(beta) / (length / 2) * dt
        new_speed = (speed + acceleration * dt).tolist()
        for k, v in enumerate(vehicles):
            if v.impact is not None:
                x[k] = x[k] + v.impact[0]
                y[k] = y[k] + v.impact[1]
                v.crashed = True
                v.impact = None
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
        x_list, y_list, heading_list = x.tolist(), y.tolist(), new_heading.tolist()
        self._after_step = (vehicles + objects, x_all.tolist(), y_all.tolist(), s_all, r_all)
        indexes, lane_objs = lanes.indexes, lanes.lanes
        record = self.record_history
        for k, v in enumerate(vehicles):
            position = v.position  # updated in place, as ``self.position += ...`` does
            position[0] = x_list[k]
            position[1] = y_list[k]
            v.heading = heading_list[k]
            v.speed = new_speed[k]
            row = lane_rows[k]
            v.lane_index = indexes[row]
            v.lane = lane_objs[row]
            if record:
                v.history.appendleft(v.create_from(v))
