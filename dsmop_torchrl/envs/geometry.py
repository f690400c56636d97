"""The merge road's geometry, once: highway-env's merge network (``MergeEnv._make_road``) in numbers.

Two main-road lanes run along x from 0 to 460 m through the edges ``a -> b -> c -> d``; the on-ramp
``j -> k -> b`` is a straight part at y = 14.5 followed by an S-curve down to the acceleration lane
``("b", "c", 2)`` at y = 8, which an obstacle closes at x = 310 m. The values keep highway-env's
Python types (ints where it writes ints), so the road built from them is bit-identical to stock.

    >>> ACCEL_LANE_START_X, ACCEL_LANE_END_X, ROAD_END_X, ACCEL_LANE_Y
    (230, 310, 460, 8.0)
    >>> main_road_edge(250.0)
    ('b', 'c')
"""
from __future__ import annotations

#: the main road's edges, in driving order
MAIN_ROAD_EDGES = (("a", "b"), ("b", "c"), ("c", "d"))
#: the on-ramp's edges: its straight part, then its S-curve
RAMP_EDGES = (("j", "k"), ("k", "b"))
#: the acceleration lane: lane 2 of the merge section
ACCEL_LANE = ("b", "c", 2)

#: [m] lengths along x of: the ramp's straight part (j -> k), its S-curve (k -> b), the merge section
#: with the acceleration lane (b -> c) and the main road after it (c -> d)
SECTION_LENGTHS = (150, 80, 80, 150)
#: [m] highway-env's lane width (``StraightLane.DEFAULT_WIDTH``)
LANE_WIDTH = 4
#: [m] y of the main road's two lane centres
MAIN_LANES_Y = (0, LANE_WIDTH)
#: [m] y of the ramp's straight part, and the amplitude of its S-curve (highway-env's values)
RAMP_Y = 6.5 + 4 + 4
RAMP_AMPLITUDE = 3.25
#: [m] x where the merge section (and the acceleration lane) begins, where the obstacle closes the
#: acceleration lane, and where the main road ends
ACCEL_LANE_START_X = sum(SECTION_LENGTHS[:2])
ACCEL_LANE_END_X = sum(SECTION_LENGTHS[:3])
ROAD_END_X = sum(SECTION_LENGTHS)
#: [m] y of the acceleration lane's centre: the S-curve ends two amplitudes below the ramp
ACCEL_LANE_Y = RAMP_Y - 2 * RAMP_AMPLITUDE


def main_road_edge(x: float) -> tuple[str, str]:
    """The main-road edge that holds longitudinal position ``x`` [m]."""
    return ("a", "b") if x < ACCEL_LANE_START_X else ("b", "c") if x < ACCEL_LANE_END_X else ("c", "d")


__all__ = [
    "ACCEL_LANE", "ACCEL_LANE_END_X", "ACCEL_LANE_START_X", "ACCEL_LANE_Y", "LANE_WIDTH", "MAIN_LANES_Y",
    "MAIN_ROAD_EDGES", "RAMP_AMPLITUDE", "RAMP_EDGES", "RAMP_Y", "ROAD_END_X", "SECTION_LENGTHS", "main_road_edge",
]
