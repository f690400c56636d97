"""``LaneTable``: every lane of a road network, with its geometry vectorized over (lane, point).

Lane coordinates are vectorized only for axis-aligned ``StraightLane``/``SineLane`` lanes (direction
components in {-1, 0, 1}), for which the dot product is exact in any evaluation order; with any
other geometry ``LaneTable.supported`` is False (``FastRoad`` then behaves exactly like ``Road``; the
batched simulator refuses the network).  Per-point methods take ``rows`` (one lane row per point).
"""
from __future__ import annotations

import numpy as np
from highway_env.road.lane import SineLane, StraightLane

from dsmop_torchrl.envs.sim.numerics import wrap_to_pi


class LaneTable:
    """Every lane of a network in ``get_closest_lane_index`` order, with vectorized geometry."""

    def __init__(self, network) -> None:
        self.lanes, self.indexes = [], []
        for _from, to_dict in network.graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    self.lanes.append(lane)
                    self.indexes.append((_from, _to, _id))
        self.count = len(self.lanes)
        self.row_of_lane = {id(lane): k for k, lane in enumerate(self.lanes)}
        self.row_of_index = {index: k for k, index in enumerate(self.indexes)}
        self.network = network
        self.supported = self.count > 0 and all(self._supported(lane) for lane in self.lanes)
        if not self.supported:
            return
        f = lambda attr: np.array([getattr(lane, attr) for lane in self.lanes], dtype=np.float64)  # noqa: E731
        self.sx = np.array([lane.start[0] for lane in self.lanes], dtype=np.float64)[:, None]
        self.sy = np.array([lane.start[1] for lane in self.lanes], dtype=np.float64)[:, None]
        self.ux = np.array([lane.direction[0] for lane in self.lanes], dtype=np.float64)[:, None]
        self.uy = np.array([lane.direction[1] for lane in self.lanes], dtype=np.float64)[:, None]
        self.wx = np.array([lane.direction_lateral[0] for lane in self.lanes], dtype=np.float64)[:, None]
        self.wy = np.array([lane.direction_lateral[1] for lane in self.lanes], dtype=np.float64)[:, None]
        # All lanes along +x (the merge road): s = x - x0 and r = y - y0 exactly, since the stock
        # dot products reduce to dx*1 + dy*0 and dx*(-0) + dy*1.
        self.along_x = bool(
            np.all(self.ux == 1.0) and np.all(self.uy == 0.0) and np.all(self.wx == 0.0) and np.all(self.wy == 1.0)
        )
        self.length = f("length")[:, None]
        self.heading = f("heading")[:, None]
        self.half_width = (f("width") / 2)[:, None]
        self.vehicle_length = np.array([lane.VEHICLE_LENGTH for lane in self.lanes], dtype=np.float64)[:, None]
        self.sine_rows = np.array([type(lane) is SineLane for lane in self.lanes])
        self.has_sine = bool(self.sine_rows.any())
        sines = [lane for lane in self.lanes if type(lane) is SineLane]
        self.amp = np.array([lane.amplitude for lane in sines], dtype=np.float64)[:, None]
        self.puls = np.array([lane.pulsation for lane in sines], dtype=np.float64)[:, None]
        self.phase = np.array([lane.phase for lane in sines], dtype=np.float64)[:, None]
        # SineLane.heading_at computes ``amplitude * pulsation * cos(...)`` left to right.
        self.amp_puls = self.amp * self.puls
        # Per row (1-D), for the per-point methods.
        self.heading_row = self.heading[:, 0].copy()
        self.amp_puls_row = np.zeros(self.count)
        self.puls_row = np.zeros(self.count)
        self.phase_row = np.zeros(self.count)
        self.amp_puls_row[self.sine_rows] = self.amp_puls[:, 0]
        self.puls_row[self.sine_rows] = self.puls[:, 0]
        self.phase_row[self.sine_rows] = self.phase[:, 0]
        self.width_row = f("width")
        self.forbidden_row = np.array([bool(lane.forbidden) for lane in self.lanes])
        # the end of is_reachable_from's range, and AbstractLane.after_end's threshold
        self.reach_end_row = self.length[:, 0] + self.vehicle_length[:, 0]
        self.after_end_list = [float(lane.length - lane.VEHICLE_LENGTH / 2) for lane in self.lanes]
        self.after_end_row = np.array(self.after_end_list)
        limits = [lane.speed_limit for lane in self.lanes]
        # IDM's desired-speed clip np.clip(target, 0, limit) as bounds: (-inf, inf) for a lane without a limit
        self.speed_floor_row = np.array([-np.inf if v is None else 0.0 for v in limits], dtype=np.float64)
        self.speed_limit_row = np.array([np.inf if v is None else v for v in limits], dtype=np.float64)
        # Culling needs every lane parallel (see culling.Culling._free_driver).
        self.parallel = len({(float(lane.direction[0]), float(lane.direction[1])) for lane in self.lanes}) == 1
        self.max_speed_limit = None if any(v is None for v in limits) else float(max(limits))
        # Extent of each lane's on-lane region (margin 1), for the culling rule.
        self.corners = []
        for lane in self.lanes:
            half = lane.width / 2 + 1 + (abs(lane.amplitude) if type(lane) is SineLane else 0.0)
            for s in (-lane.VEHICLE_LENGTH, lane.length + lane.VEHICLE_LENGTH):
                for r in (-half, half):
                    self.corners.append(lane.start + s * lane.direction + r * lane.direction_lateral)
        self.corners = np.array(self.corners)

    @staticmethod
    def _supported(lane) -> bool:
        if type(lane) not in (StraightLane, SineLane):
            return False
        comps = (*np.asarray(lane.direction).tolist(), *np.asarray(lane.direction_lateral).tolist())
        return len(comps) == 4 and all(c in (-1.0, 0.0, 1.0) for c in comps)

    def coordinates(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(longitudinal, lateral) of points (x, y) on every lane: two (lanes, points) arrays,
        equal to ``lane.local_coordinates(position)`` for each pair."""
        dx = x[None, :] - self.sx
        dy = y[None, :] - self.sy
        if self.along_x:
            s, r = dx, dy
        else:
            # Exact: each product is by -1, 0 or 1 (see _supported), so np.dot's FMA changes nothing.
            s = dx * self.ux + dy * self.uy
            r = dx * self.wx + dy * self.wy
        if self.has_sine:
            rows = self.sine_rows
            r[rows] = r[rows] - self.amp * np.sin(self.puls * s[rows] + self.phase)
        return s, r

    def row(self, lane_index) -> int:
        """Row of ``network.get_lane(lane_index)``."""
        try:
            row = self.row_of_index.get(lane_index)
        except TypeError:  # an unhashable (list) index
            row = None
        if row is None:
            row = self.row_of_lane[id(self.network.get_lane(lane_index))]
        return row

    def headings_at(self, s: np.ndarray) -> np.ndarray:
        """``lane.heading_at(s)`` for every (lane, point)."""
        h = np.repeat(self.heading, s.shape[1], axis=1)
        if self.has_sine:
            rows = self.sine_rows
            h[rows] = h[rows] + np.arctan(self.amp_puls * np.cos(self.puls * s[rows] + self.phase))
        return h

    def heading_at(self, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
        """``lanes[rows[k]].heading_at(s[k])`` for every point k."""
        h = self.heading_row[rows]
        if not self.has_sine:
            return h
        # SineLane.heading_at, computed for every point and kept for those on a sine lane
        sine = h + np.arctan(self.amp_puls_row[rows] * np.cos(self.puls_row[rows] * s + self.phase_row[rows]))
        return np.where(self.sine_rows[rows], sine, h)

    def reachable(self, rows: np.ndarray, s: np.ndarray, r: np.ndarray) -> np.ndarray:
        """``lanes[rows[k]].is_reachable_from(position k)``, from the point's coordinates on that lane."""
        return (~self.forbidden_row[rows]) & (np.abs(r) <= 2 * self.width_row[rows]) & (0 <= s) & (
            s < self.reach_end_row[rows])

    def on_lane(self, s: np.ndarray, r: np.ndarray, margin: float) -> np.ndarray:
        return (np.abs(r) <= self.half_width + margin) & (-self.vehicle_length <= s) & (
            s < self.length + self.vehicle_length
        )

    def closest(self, x: np.ndarray, y: np.ndarray, h: np.ndarray):
        """``network.get_closest_lane_index(position, heading)`` for every point; also returns the
        coordinate arrays it computed."""
        s, r = self.coordinates(x, y)
        angle = np.abs(wrap_to_pi(h[None, :] - self.headings_at(s)))
        distance = np.abs(r) + np.maximum(s - self.length, 0.0) + np.maximum(0 - s, 0.0) + angle
        return np.argmin(distance, axis=0), s, r
