"""The per-frame snapshot ``_Frame`` and the neighbour queries answered from it.

``Road.neighbour_vehicles`` projects every object on the query lane for every query (O(n^2) per
frame).  Here, once per ``act()``, the coordinates of every object on every lane are computed in one
numpy pass (``_Frame``) and each lane's on-lane objects are sorted once; a query is then a bisection
(``_neighbours_in``).  This assumes that no vehicle moves during ``act()``; queries made outside
``act()`` use the stock implementation.
"""
from __future__ import annotations

from bisect import bisect_left
import numpy as np
from highway_env.vehicle.objects import Landmark, RoadObject

from dsmop_torchrl.envs.fast_sim.kinds import _same_methods
from dsmop_torchrl.envs.sim.lanes import LaneTable

class _Frame:
    """The road's state at the start of ``act()``: positions do not change until ``step()``."""

    # road: the FastRoad whose frame this is (any highway-env Road: its vehicles and objects; not
    # imported, so that fast_road -> fast_sim stays one-way)
    def __init__(self, road, lanes: LaneTable, coordinates=None) -> None:
        items = road.vehicles + road.objects
        n = len(items)
        self.items = items
        self.n_vehicles = len(road.vehicles)
        self.index = {id(o): k for k, o in enumerate(items)}
        if coordinates is None:
            xy = np.array([o.position for o in items], dtype=np.float64).reshape(n, 2)
            s, r = lanes.coordinates(xy[:, 0].copy(), xy[:, 1].copy())
        else:
            s, r = coordinates
        self.s = s
        self.s_list = s.tolist()
        self.r_list = r.tolist()
        heading_speed = []  # flat: converts to an array faster than a list of tuples
        for o in items:
            heading_speed += (o.heading, o.speed)
        heading_speed = np.array(heading_speed, dtype=np.float64).reshape(n, 2)
        heading = heading_speed[:, 0].copy()  # contiguous, as the scalar ufunc calls see them
        direction = np.empty((n, 2))
        direction[:, 0] = np.cos(heading)
        direction[:, 1] = np.sin(heading)
        self.dir = direction  # RoadObject.direction, row by row
        self.vel = direction * heading_speed[:, 1:2]  # speed * direction
        self.speed = heading_speed[:, 1].copy()
        self.on_lane = lanes.on_lane(s, r, margin=1)
        landmarks = [k for k, o in enumerate(items) if isinstance(o, Landmark)]
        if landmarks:  # neighbour_vehicles skips landmarks
            self.on_lane[:, landmarks] = False
        self._sorted = None
        self._sorted_connected: dict = {}

    def sorted_rows(self):
        """Per lane: on-lane objects sorted by (longitudinal, list order) as Python lists."""
        if self._sorted is None:
            vals = np.where(self.on_lane, self.s, np.inf)
            order = np.argsort(vals, axis=1, kind="stable")
            self._sorted = (
                np.take_along_axis(vals, order, axis=1).tolist(),
                order.tolist(),
                self.on_lane.sum(axis=1).tolist(),
            )
        return self._sorted


def _neighbours_in(vals: list, order: list, count: int, vi: int, s: float) -> tuple[int, int]:
    """Stock ``neighbour_vehicles`` selection on a sorted candidate list: the front is the last
    (in list order) of the candidates with the smallest value >= s, the rear the first of those
    with the largest value < s; ``vi`` (the querying vehicle) is skipped.  -1 when none."""
    i = bisect_left(vals, s, 0, count)
    front = rear = -1
    j = i
    while j < count and order[j] == vi:
        j += 1
    if j < count:
        value = vals[j]
        front = order[j]
        k = j + 1
        while k < count and vals[k] == value:
            if order[k] != vi:
                front = order[k]
            k += 1
    j = i - 1
    while j >= 0 and order[j] == vi:
        j -= 1
    if j >= 0:
        value = vals[j]
        rear = order[j]
        k = j - 1
        while k >= 0 and vals[k] == value:
            if order[k] != vi:
                rear = order[k]
            k -= 1
    return front, rear


class NeighbourQueries:
    """``Road.neighbour_vehicles`` and ``Road.close_objects_to`` answered from the lane table and the
    current ``_Frame`` (same results).  A mixin for ``FastRoad``: it reads the road's ``_frame``,
    ``_lanes`` and ``_lane_table()``, and falls back to the stock ``Road`` methods through ``super()``."""

    def neighbour_vehicles(self, vehicle, lane_index=None):
        frame = self._frame
        if frame is None:
            return super().neighbour_vehicles(vehicle, lane_index)
        vi = frame.index.get(id(vehicle), -1)
        front, rear = self._neighbours(frame, vi, vehicle, lane_index or vehicle.lane_index)
        items = frame.items
        return (items[front] if front >= 0 else None), (items[rear] if rear >= 0 else None)

    def _neighbours(self, frame: _Frame, vi: int, vehicle, lane_index) -> tuple[int, int]:
        """Indices (in ``frame.items``) of the front and rear neighbours of ``vehicle`` (item ``vi``,
        -1 if not on the road) on ``lane_index``; -1 when none."""
        if not lane_index:
            return -1, -1
        row = self._lanes.row(lane_index)
        if vi >= 0:
            s = frame.s_list[row][vi]
        else:
            s = self._lanes.lanes[row].local_coordinates(vehicle.position)[0]
        if not self.neighbour_vehicles_connected_lanes:
            vals, order, counts = frame.sorted_rows()
            return _neighbours_in(vals[row], order[row], counts[row], vi, s)
        vals, order = self._connected_rows(frame, lane_index, self._lanes.lanes[row])
        return _neighbours_in(vals, order, len(vals), vi, s)

    def _connected_rows(self, frame: _Frame, lane_index, lane):
        """Sorted candidates over the lane and its connected lanes (stock search order/offsets)."""
        _from, _to, _id = lane_index
        key = (_from, _to, int(_id))
        cached = frame._sorted_connected.get(key)
        if cached is not None:
            return cached
        lanes = self._lanes
        graph = self.network.graph
        offsets = [(lane, 0)]
        for next_lanes in graph.get(_to, {}).values():
            if _id < len(next_lanes):
                offsets.append((next_lanes[_id], lane.length))
            elif next_lanes:
                offsets.append((next_lanes[0], lane.length))
        for to_dict in graph.values():
            if _from in to_dict:
                prev_lanes = to_dict[_from]
                if _id < len(prev_lanes):
                    prev_lane = prev_lanes[_id]
                elif prev_lanes:
                    prev_lane = prev_lanes[0]
                else:
                    continue
                offsets.append((prev_lane, -prev_lane.length))
        rows = [lanes.row_of_lane[id(search_lane)] for search_lane, _ in offsets]
        masks = frame.on_lane[rows]  # (search lanes, items)
        matched = masks.any(axis=0)
        first = np.argmax(masks, axis=0)  # the first search lane the object is on
        n = masks.shape[1]
        # ``s_v += offset``: an int 0 offset is the identity, as 0.0 is here.
        offset = np.array([off for _, off in offsets], dtype=np.float64)
        values = frame.s[rows][first, np.arange(n)] + offset[first]
        idx = np.nonzero(matched)[0]
        vals = values[idx]
        perm = np.argsort(vals, kind="stable")
        cached = (vals[perm].tolist(), idx[perm].tolist())
        frame._sorted_connected[key] = cached
        return cached

    def close_objects_to(self, vehicle, distance, count=None, see_behind=True, sort=True, vehicles_only=False):
        """``Road.close_objects_to`` with vectorized distances and lane projections (same result)."""
        lanes = self._lane_table()
        lane = vehicle.lane
        if not lanes.supported or lane is None or id(lane) not in lanes.row_of_lane or not (
            isinstance(distance, (int, float)) and _same_methods(type(vehicle), RoadObject, ("lane_distance_to",))
        ):
            return super().close_objects_to(vehicle, distance, count, see_behind, sort, vehicles_only)
        vehicles, objects = self.vehicles, self.objects
        items = vehicles if vehicles_only else vehicles + objects
        if not items:
            return []
        xy = np.array([o.position for o in items], dtype=np.float64).reshape(len(items), 2)
        px, py = float(vehicle.position[0]), float(vehicle.position[1])
        dx, dy = xy[:, 0] - px, xy[:, 1] - py
        d2 = dx * dx + dy * dy
        row = lanes.row_of_lane[id(lane)]
        s_all, _ = lanes.coordinates(np.append(xy[:, 0], px), np.append(xy[:, 1], py))
        s_row = s_all[row]
        lane_dist = (s_row[:-1] - s_row[-1]).tolist()
        # norm < distance, decided on d2 with a 1e-9 relative margin; the exact stock norm when close.
        inside = (d2 < (distance * (1 - 1e-9)) ** 2).tolist()
        unsure = ((d2 >= (distance * (1 - 1e-9)) ** 2) & (d2 <= (distance * (1 + 1e-9)) ** 2)).tolist()
        min_lane_dist = -2 * vehicle.LENGTH
        n_veh = len(vehicles)
        selected = []
        for k, o in enumerate(items):
            if unsure[k]:
                close = np.linalg.norm(o.position - vehicle.position) < distance
            else:
                close = inside[k]
            if not close or o is vehicle:
                continue
            if (k < n_veh and see_behind) or min_lane_dist < lane_dist[k]:
                selected.append(k)
        if sort:
            selected = sorted(selected, key=lambda k: abs(lane_dist[k]))
        if count is not None:
            selected = selected[:count]
        return [items[k] for k in selected]
