"""``FastRoad``: a drop-in for highway-env's ``Road`` that simulates the same trajectories, faster.

Same constructor as :class:`highway_env.road.road.Road` (plus optional keyword-only culling
parameters); an env only has to pick the class.  For the same seed and actions it produces the
same positions, speeds, headings, lane indices, targets, timers, actions and crash flags as the
stock road, bit for bit (the tests check 1e-9 over whole episodes).

Where the time goes in the stock simulation, and what replaces it here:

* ``Road.neighbour_vehicles`` projects every object on the query lane for every query (O(n^2)
  per frame).  Here, once per ``act()``, the coordinates of every object on every lane are computed
  in one numpy pass and each lane's on-lane objects are sorted once; a query is then a bisection.
* ``Road.step`` runs ``handle_collisions`` on every pair.  Here a vectorized bounding-circle broad
  phase (a strictly conservative version of the stock pre-check) and then a separating-axis check
  with a 1 micrometre margin on the rectangles' own edge normals (the axes the stock polygon test
  uses) drop the pairs for which the stock call is provably a no-op; the others call the stock
  ``handle_collisions`` in the stock order, so ``impact``/``crashed``/``hit`` are unchanged.
* ``IDMVehicle.act`` / ``ControlledVehicle.act`` (low level) / ``Vehicle.step`` /
  ``get_closest_lane_index`` are re-implemented over all vehicles at once with numpy arrays, with
  the stock operation order.  This is exact because (checked on this platform by the tests):
  numpy's ufuncs give the same result on arrays as on scalars, and the stock code only ever uses
  numpy ufuncs (``math.tan``/``atan``/``asin``/``pow`` would *not* be identical to numpy's SIMD
  versions, so they are never substituted).  2-vector ``np.dot`` (BLAS, fused multiply-add) is
  reproduced with a batched matmul that calls the same dot kernel (verified at import; a per-pair
  ``np.dot`` loop is used otherwise).  Lane coordinates are vectorized only for axis-aligned
  ``StraightLane``/``SineLane`` lanes (direction components in {-1, 0, 1}), for which the dot
  product is exact in any evaluation order.

The fast vehicle path is used when every vehicle's class is one of the stock behaviours it
reproduces (``IDMVehicle``, ``ControlledVehicle``/``MDPVehicle``, plain ``Vehicle``, or subclasses
that override none of the methods involved; class constants such as ``DELTA`` are read from each
instance, so ``randomize_behavior`` is honoured).  With any other vehicle class the frame falls back
to the stock per-vehicle ``act``/``step`` (still with the cached neighbour search and the collision
broad phase); with any other lane geometry the road behaves exactly like ``Road``.

Assumptions (true for highway-env's envs): vehicle positions change only in ``step()`` (no vehicle
moves during ``act()``); neighbour queries made outside ``act()`` use the stock implementation.

Inactive vehicles ("culling", only when ``time_limit`` is set)
----------------------------------------------------------------
Once per simulated second, vehicles that provably cannot matter any more until the episode's time
limit are removed from ``road.vehicles`` (and kept in ``road.culled_vehicles``).  With
``T = time_limit - elapsed + 1 s`` and ``e`` the (common) lane direction:

1. *Free driver*: V is a stock ``IDMVehicle``, not crashed, no pending impact, no route,
   ``lane_index == target_lane_index``, within 0.25 m of its lane centre and 0.02 rad of its
   heading, speed and desired speed (target clipped to the speed limit) >= 10 m/s; every lane of
   the network is parallel to ``e``; V's lane has no successor; V is more than 1 m ahead (along
   ``e``) of every lane's on-lane region (margin 1 m, sine amplitude included) and its own lane is
   the closest by more than 1 m.  Then no neighbour search can see V again (it only moves further
   ahead), V cannot change lane or target, is never counted by IDM's lane-change abort (that needs
   ``lane_index != target_lane_index``), and drives free-road IDM: its speed relaxes monotonically
   towards the desired speed, so it stays in ``[low, high] = [min(v, desired) - 0.05,
   max(v, desired) + 0.05]`` and its progress along ``e`` is at least ``0.995 * low`` per second,
   as long as nothing collides with it.
2. *Out of reach*: for every vehicle or object W that stays simulated, with ``g = e.(x_V - x_W)``
   (W must be behind V) and ``u_W`` a bound on W's speed until the time limit (IDM:
   ``max(|v|, min(|target|, max lane speed limit)) + 0.1``; MDPVehicle: ``max(|v|, max target
   speed) + 0.5``; other vehicles: ``max(|v|, MAX_SPEED) + 1``; objects: ``|v|``):
   ``g - reach - 25 m > max(0, u_W - 0.995 low) * T`` where ``reach`` is the collision
   pre-check distance; the 25 m absorb impact displacements of W in its own collisions.
3. *Unseen*: for every vehicle that is not an ``IDMVehicle`` (the ego is one), additionally
   ``g - perception_distance - 25 m > max(0, u_W - 0.995 low) * T``.
4. *Group*: the culled set is the largest group of the k front-most free drivers such that 2-3
   hold for each member against everything outside the group, and no two members can meet
   (same-lane pairs: ``gap - reach > max(0, high_back - 0.995 low_front) * T``; members on lanes
   more than 3.5 m apart can never touch).  Vehicles culled earlier were guaranteed out of reach of
   all then-simulated vehicles, so they need no new check.

So, until the time limit, in the stock simulation a culled vehicle would never be observed, never
crash, never be any vehicle's neighbour and never take part in a collision or lane-change decision:
removing it changes no other vehicle's trajectory and nothing the ego observes or is rewarded for
(also sums over *all* vehicles, e.g. a crash count, since culled vehicles never crash).  Culling
stops for good when a vehicle joins the road after it started (it was not part of the guarantee);
past ``time_limit`` culled vehicles stay culled.  The renderer does not draw culled vehicles.  In
the merge-ramp env it culls vehicles that left the end of the road far ahead of the ego, which
happens in long episodes (an ego that stalls to the time limit); regular episodes end first.
"""
from __future__ import annotations

import logging
import math
from bisect import bisect_left
from operator import attrgetter

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.lane import SineLane, StraightLane
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, RoadObject

__all__ = ["FastRoad"]

logger = logging.getLogger(__name__)

_PI = np.pi
_TWO_PI = 2 * np.pi
_QUARTER_PI = np.pi / 4

# ---------------------------------------------------------------------------------------------
# Numerical building blocks that reproduce the stock scalar code exactly.


def _batched_dot_is_np_dot() -> bool:
    """Whether ``(A[:, None, :] @ B[:, :, None])`` equals ``np.dot(A[k], B[k])`` bit for bit.

    Stock code computes 2-vector dot products with ``np.dot`` (BLAS ddot, fused multiply-add on
    most CPUs), which plain ``a0*b0 + a1*b1`` does not reproduce.  numpy's matmul on 1x2 @ 2x1
    operands calls the same dot kernel; this checks it on random data."""
    rng = np.random.default_rng(12345)
    for size in (1, 2, 3, 7, 16, 33, 200):
        a = rng.normal(scale=30.0, size=(size, 2))
        b = rng.normal(size=(size, 2))
        batched = (a[:, None, :] @ b[:, :, None]).reshape(-1)
        if not all(batched[k] == np.dot(a[k], b[k]) for k in range(size)):
            return False
    return True


_BATCHED_DOT_OK = _batched_dot_is_np_dot()


def _rowwise_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[np.dot(a[k], b[k]) for k]`` for (k, 2) float arrays, with np.dot's rounding."""
    if _BATCHED_DOT_OK:
        return (a[:, None, :] @ b[:, :, None]).reshape(-1)
    return np.array([np.dot(a[k], b[k]) for k in range(len(a))], dtype=np.float64)


def _not_zero_scalar(x, eps: float = 1e-2):
    """``highway_env.utils.not_zero``."""
    if abs(x) > eps:
        return x
    elif x >= 0:
        return eps
    else:
        return -eps


def _clip(x, lo, hi):
    """Scalar ``np.clip`` (min(max(x, lo), hi)) without the numpy call overhead."""
    if x < lo:
        x = lo
    if x > hi:
        x = hi
    return x


def _wrap_to_pi(x: np.ndarray) -> np.ndarray:
    """``highway_env.utils.wrap_to_pi`` on arrays (np.remainder == Python/np.float64 %)."""
    return ((x + _PI) % _TWO_PI) - _PI


# ---------------------------------------------------------------------------------------------
# Which vehicle classes the fast path reproduces.

_IDM, _CONTROLLED, _PLAIN, _UNKNOWN = 0, 1, 2, 3
_COMMON = ("step", "clip_actions", "on_state_update", "velocity", "direction", "lane_distance_to")
_IDM_METHODS = _COMMON + (
    "act", "follow_road", "change_lane_policy", "mobil", "acceleration", "desired_gap",
    "steering_control",
)
_CONTROLLED_METHODS = _COMMON + ("follow_road", "steering_control", "speed_control")
_kind_cache: dict[type, int] = {}
_stock_collision_cache: dict[type, bool] = {}
_stock_box_cache: dict[type, bool] = {}


def _same_methods(cls: type, base: type, names: tuple[str, ...]) -> bool:
    return all(getattr(cls, name, None) is getattr(base, name) for name in names)


def _vehicle_kind(cls: type) -> int:
    kind = _kind_cache.get(cls)
    if kind is None:
        if issubclass(cls, IDMVehicle) and _same_methods(cls, IDMVehicle, _IDM_METHODS):
            kind = _IDM
        elif (
            issubclass(cls, ControlledVehicle)
            and cls.act in (ControlledVehicle.act, MDPVehicle.act)
            and _same_methods(cls, ControlledVehicle, _CONTROLLED_METHODS)
        ):
            kind = _CONTROLLED
        elif issubclass(cls, Vehicle) and cls.act is Vehicle.act and _same_methods(cls, Vehicle, _COMMON):
            kind = _PLAIN
        else:
            kind = _UNKNOWN
        _kind_cache[cls] = kind
    return kind


def _stock_collisions(cls: type) -> bool:
    """Whether ``cls.handle_collisions`` is the stock one (so far pairs are provably no-ops)."""
    ok = _stock_collision_cache.get(cls)
    if ok is None:
        ok = _same_methods(cls, RoadObject, ("handle_collisions", "_is_colliding"))
        _stock_collision_cache[cls] = ok
    return ok


def _stock_box(obj) -> bool:
    """Whether ``obj`` is the stock rectangle moving at ``speed * direction`` (what
    ``_surely_apart`` assumes)."""
    cls = type(obj)
    ok = _stock_box_cache.get(cls)
    if ok is None:
        ok = (
            getattr(cls, "polygon") is RoadObject.polygon
            and getattr(cls, "velocity") in (RoadObject.velocity, Vehicle.velocity)
            and getattr(cls, "direction") is RoadObject.direction
        )
        _stock_box_cache[cls] = ok
    return ok


def _stock_object_motion(obj) -> bool:
    """Whether ``obj.velocity``/``obj.direction`` are the stock ``speed * [cos h, sin h]``."""
    cls = type(obj)
    return getattr(cls, "velocity") in (RoadObject.velocity, Vehicle.velocity) and (
        getattr(cls, "direction") is RoadObject.direction
    )


def _surely_apart(a, b, dt: float) -> bool:
    """True only if ``a.handle_collisions(b, dt)`` is provably a no-op: on one of the rectangles'
    edge normals (the axes ``utils.are_polygons_intersecting`` tests), the projections stay more
    than 1 micrometre apart even with ``a``'s projection swept by the relative displacement over
    ``dt``.  Stock then returns (False, False, None) on that axis; its own rounding errors are
    ~1e-13 m, so the margin makes the decision safe.  Rectangles of half sizes (L/2, W/2)."""
    ax, ay = float(a.position[0]), float(a.position[1])
    bx, by = float(b.position[0]), float(b.position[1])
    ca, sa = math.cos(a.heading), math.sin(a.heading)
    cb, sb = math.cos(b.heading), math.sin(b.heading)
    la, wa, lb, wb = a.LENGTH / 2, a.WIDTH / 2, b.LENGTH / 2, b.WIDTH / 2
    # relative displacement of a w.r.t. b over dt
    rx = (a.speed * ca - b.speed * cb) * dt
    ry = (a.speed * sa - b.speed * sb) * dt
    for nx, ny in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        pa = ax * nx + ay * ny
        pb = bx * nx + by * ny
        ea = la * abs(ca * nx + sa * ny) + wa * abs(-sa * nx + ca * ny)
        eb = lb * abs(cb * nx + sb * ny) + wb * abs(-sb * nx + cb * ny)
        vp = rx * nx + ry * ny
        lo_a, hi_a = pa - ea + min(vp, 0.0), pa + ea + max(vp, 0.0)
        if lo_a - (pb + eb) > 1e-6 or (pb - eb) - hi_a > 1e-6:
            return True
    return False


# ---------------------------------------------------------------------------------------------
# Lane geometry, vectorized over (lane, point).


class _LaneTable:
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
        # Per-lane scalars for Python-side loops.
        self.length_list = [float(lane.length) for lane in self.lanes]
        self.heading_list = [lane.heading for lane in self.lanes]
        self.is_sine_list = [type(lane) is SineLane for lane in self.lanes]
        # Culling needs every lane parallel (see FastRoad._free_driver).
        self.parallel = len({(float(lane.direction[0]), float(lane.direction[1])) for lane in self.lanes}) == 1
        limits = [lane.speed_limit for lane in self.lanes]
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

    def on_lane(self, s: np.ndarray, r: np.ndarray, margin: float) -> np.ndarray:
        return (np.abs(r) <= self.half_width + margin) & (-self.vehicle_length <= s) & (
            s < self.length + self.vehicle_length
        )

    def closest(self, x: np.ndarray, y: np.ndarray, h: np.ndarray):
        """``network.get_closest_lane_index(position, heading)`` for every point; also returns the
        coordinate arrays it computed."""
        s, r = self.coordinates(x, y)
        angle = np.abs(_wrap_to_pi(h[None, :] - self.headings_at(s)))
        distance = np.abs(r) + np.maximum(s - self.length, 0.0) + np.maximum(0 - s, 0.0) + angle
        return np.argmin(distance, axis=0), s, r


# ---------------------------------------------------------------------------------------------


class _Frame:
    """The road's state at the start of ``act()``: positions do not change until ``step()``."""

    def __init__(self, road: FastRoad, lanes: _LaneTable, coordinates=None) -> None:
        items = road.vehicles + road.objects
        n = len(items)
        self.items = items
        self.index = {id(o): k for k, o in enumerate(items)}
        if coordinates is None:
            xy = np.array([o.position for o in items], dtype=np.float64).reshape(n, 2)
            s, r = lanes.coordinates(xy[:, 0].copy(), xy[:, 1].copy())
        else:
            s, r = coordinates
        self.s = s
        self.s_list = s.tolist()
        self.r_list = r.tolist()
        heading_speed = np.array([(o.heading, o.speed) for o in items], dtype=np.float64).reshape(n, 2)
        heading = heading_speed[:, 0].copy()  # contiguous, as the scalar ufunc calls see them
        direction = np.empty((n, 2))
        direction[:, 0] = np.cos(heading)
        direction[:, 1] = np.sin(heading)
        self.dir = direction  # RoadObject.direction, row by row
        self.vel = direction * heading_speed[:, 1:2]  # speed * direction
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


# Class constants read from each instance (so per-instance overrides such as
# IDMVehicle.randomize_behavior's DELTA are honoured), in one C call.
_STEER_CONSTS = attrgetter("TAU_PURSUIT", "KP_LATERAL", "KP_HEADING", "LENGTH", "MAX_STEERING_ANGLE")
_IDM_CONSTS = attrgetter("COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DELTA", "DISTANCE_WANTED", "TIME_WANTED")


class FastRoad(Road):
    """``highway_env.road.road.Road`` with the same trajectories, computed faster.

    See the module docstring for what is reproduced, the assumptions, and the culling rule.

    :param time_limit: simulated seconds after which the episode ends (the env's truncation); enables
        culling of vehicles that can no longer interact with anything observed.  None: no culling.
    :param perception_distance: the observers' perception range [m] (``AbstractEnv.PERCEPTION_DISTANCE``).
    """

    # Conservative margins of the culling rule (see the module docstring).
    CULL_SLACK = 25.0  # [m]
    CULL_TIME_SLACK = 1.0  # [s]
    CULL_PROGRESS_FACTOR = 0.995  # cos(0.1 rad): heading + slip bound of a centred free driver
    CULL_CHECK_PERIOD = 1.0  # [s] of simulated time between two evaluations of the rule

    def __init__(
        self,
        network=None,
        vehicles=None,
        road_objects=None,
        np_random=None,
        record_history: bool = False,
        neighbour_vehicles_connected_lanes: bool = False,
        *,
        time_limit: float | None = None,
        perception_distance: float = AbstractEnv.PERCEPTION_DISTANCE,
    ) -> None:
        super().__init__(
            network=network,
            vehicles=vehicles,
            road_objects=road_objects,
            np_random=np_random,
            record_history=record_history,
            neighbour_vehicles_connected_lanes=neighbour_vehicles_connected_lanes,
        )
        self.time_limit = time_limit
        self.perception_distance = perception_distance
        self.elapsed = 0.0  # simulated time since construction [s]
        self.culled_vehicles: list = []
        self._lanes: _LaneTable | None = None
        self._lane_count = -1
        self._frame: _Frame | None = None
        self._known_vehicles: list = []  # every vehicle seen on the road (culling bookkeeping)
        self._known_ids: set[int] | None = None
        self._culling_disabled = False
        self._next_cull_check = 0.0
        self._after_step = None  # (items, x, y, lane coordinates) left by the last step

    # ------------------------------------------------------------------------------ plumbing
    def __getstate__(self) -> dict:
        # Caches hold references to the vehicles; rebuild them after a copy instead of copying.
        state = self.__dict__.copy()
        state["_lanes"] = None
        state["_lane_count"] = -1
        state["_frame"] = None
        state["_after_step"] = None
        state["_known_ids"] = None  # ids change in a copy; rebuilt from _known_vehicles
        return state

    def _lane_table(self) -> _LaneTable:
        count = sum(len(lanes) for to in self.network.graph.values() for lanes in to.values())
        if self._lanes is None or count != self._lane_count:
            self._lanes = _LaneTable(self.network)
            self._lane_count = count
        return self._lanes

    def _kinds(self, lanes: _LaneTable) -> list | None:
        """Per vehicle kind, or None when the fast vehicle path does not apply to this road."""
        kinds = [_vehicle_kind(type(v)) for v in self.vehicles]
        if _UNKNOWN in kinds or not all(_stock_object_motion(o) for o in self.objects):
            return None
        return kinds

    def _reusable_coordinates(self):
        """The lane coordinates computed at the end of the last ``step()``, if the road is still
        exactly as that step left it (same vehicles and objects, same positions)."""
        saved, self._after_step = self._after_step, None
        if saved is None:
            return None
        items, xs, ys, s, r = saved
        current = self.vehicles + self.objects
        if len(current) != len(items):
            return None
        for k, o in enumerate(current):
            position = o.position
            if o is not items[k] or position[0] != xs[k] or position[1] != ys[k]:
                return None
        return s, r

    # ------------------------------------------------------------------------------ neighbours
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

    # ------------------------------------------------------------------------------ act
    def act(self) -> None:
        lanes = self._lane_table()
        if not lanes.supported:
            super().act()
            return
        self._frame = frame = _Frame(self, lanes, self._reusable_coordinates())
        try:
            kinds = self._kinds(lanes)
            if kinds is not None:
                self._fast_act(frame, lanes, kinds)
            else:
                for vehicle in self.vehicles:
                    vehicle.act()
        finally:
            self._frame = None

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

    # ------------------------------------------------------------------------------ step
    def step(self, dt: float) -> None:
        lanes = self._lane_table()
        if not lanes.supported:
            super().step(dt)
            self.elapsed += dt
            return
        self._note_new_vehicles()
        kinds = self._kinds(lanes)
        if kinds is not None:
            self._fast_step(dt, lanes, kinds)
        else:
            for vehicle in self.vehicles:
                vehicle.step(dt)
        self._collide(dt)
        self.elapsed += dt
        if self.time_limit is not None and not self._culling_disabled and kinds is not None:
            self._cull(dt, lanes)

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

    def _collide(self, dt: float) -> None:
        """Stock collision loop restricted to the pairs the stock pre-check would not reject."""
        vehicles, objects = self.vehicles, self.objects
        n, m = len(vehicles), len(objects)
        if n == 0:
            return
        per_vehicle = np.array(
            [(v.position[0], v.position[1], v.diagonal, v.speed) for v in vehicles], dtype=np.float64
        ).reshape(n, 4)
        x, y, diag = per_vehicle[:, 0], per_vehicle[:, 1], per_vehicle[:, 2]
        reach = per_vehicle[:, 3] * dt
        stock = [_stock_collisions(type(v)) for v in vehicles]
        boxes = [_stock_box(v) for v in vehicles]

        def near(bx, by, b_diag):
            # Stock rejects when norm(b - a) > (diag_a + diag_b) / 2 + speed_a * dt.  The squared
            # distance here differs from np.linalg.norm's by a few ulps, so a 1e-9 relative margin
            # keeps every pair the stock test could accept; those get the exact stock test.
            radius = (diag[:, None] + b_diag[None, :]) / 2 + reach[:, None]
            dx = bx[None, :] - x[:, None]
            dy = by[None, :] - y[:, None]
            bound = np.where(radius > 0, (radius * (1 + 1e-9)) ** 2, -1.0)
            return dx * dx + dy * dy <= bound

        pairs_v = [[] for _ in range(n)]
        for i, j in zip(*np.nonzero(np.triu(near(x, y, diag), 1))):
            pairs_v[i].append(j)
        pairs_o = [[] for _ in range(n)]
        if m:
            per_object = np.array(
                [(o.position[0], o.position[1], o.diagonal) for o in objects], dtype=np.float64
            ).reshape(m, 3)
            for i, j in zip(*np.nonzero(near(per_object[:, 0], per_object[:, 1], per_object[:, 2]))):
                pairs_o[i].append(j)
        for i, vehicle in enumerate(vehicles):
            if stock[i]:
                for j in pairs_v[i]:
                    other = vehicles[j]
                    if not (boxes[i] and boxes[j] and _surely_apart(vehicle, other, dt)):
                        vehicle.handle_collisions(other, dt)
                for j in pairs_o[i]:
                    other = objects[j]
                    if not (boxes[i] and _stock_box(other) and _surely_apart(vehicle, other, dt)):
                        vehicle.handle_collisions(other, dt)
            else:
                for other in vehicles[i + 1 :]:
                    vehicle.handle_collisions(other, dt)
                for other in objects:
                    vehicle.handle_collisions(other, dt)

    # ------------------------------------------------------------------------------ observation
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

    # ------------------------------------------------------------------------------ culling
    def _note_new_vehicles(self) -> None:
        """Stop culling for good when a vehicle joins the road after culling started."""
        if self._known_ids is None:
            self._known_ids = {id(v) for v in self._known_vehicles}
        known = self._known_ids
        new = [v for v in self.vehicles if id(v) not in known]
        if new:
            if self.culled_vehicles and not self._culling_disabled:
                logger.info("FastRoad: a vehicle was added after culling started; culling stops.")
                self._culling_disabled = True
            self._known_vehicles.extend(new)
            known.update(id(v) for v in new)

    def _speed_bound(self, w) -> float:
        """Upper bound of |speed| of ``w`` until the end of the episode (see module docstring)."""
        speed = abs(float(w.speed))
        if not isinstance(w, Vehicle):
            return speed
        kind = _vehicle_kind(type(w))
        if kind == _IDM:
            # IDM accelerates only below its desired speed min(target, lane speed limit), and does not
            # overshoot it (dt * COMFORT_ACC_MAX * DELTA < desired speed; +0.5 covers the rest).
            desired = abs(float(w.target_speed))
            limit = self._lanes.max_speed_limit if self._lanes is not None else None
            if limit is not None:
                desired = min(desired, limit)
            return max(speed, desired) + 0.1
        if kind == _CONTROLLED and isinstance(w, MDPVehicle):
            return max(speed, float(np.max(np.abs(w.target_speeds))), abs(float(w.target_speed))) + 0.5
        return max(speed, float(w.MAX_SPEED)) + 1.0

    def _cull(self, dt: float, lanes: _LaneTable) -> None:
        """Remove the vehicles that satisfy the culling rule (module docstring), once per
        ``CULL_CHECK_PERIOD`` of simulated time."""
        if self.elapsed < self._next_cull_check - 1e-9:
            return
        self._next_cull_check = self.elapsed + self.CULL_CHECK_PERIOD
        horizon = self.time_limit - self.elapsed + self.CULL_TIME_SLACK
        if horizon <= self.CULL_TIME_SLACK:
            return
        vehicles = self.vehicles
        candidates = [c for c in (self._free_driver(v, lanes) for v in vehicles) if c is not None]
        if not candidates:
            return
        candidates.sort(key=lambda c: -c["progress"])  # front-most first
        cand_ids = {id(c["v"]) for c in candidates}
        outside = [w for w in vehicles + self.objects if id(w) not in cand_ids]
        bound_cache: dict[int, float] = {}

        def bound(w) -> float:
            if id(w) not in bound_cache:
                bound_cache[id(w)] = self._speed_bound(w)
            return bound_cache[id(w)]

        memo: dict[tuple, bool] = {}

        def safe_outside(i: int) -> bool:  # candidate i vs every non-candidate
            key = ("o", i)
            if key not in memo:
                c = candidates[i]
                memo[key] = all(self._safe_from(c, w, bound(w), horizon, dt) for w in outside)
            return memo[key]

        def safe_cross(i: int, j: int) -> bool:  # candidate j (behind i) stays simulated
            key = ("x", i, j)
            if key not in memo:
                w = candidates[j]["v"]
                memo[key] = self._safe_from(candidates[i], w, bound(w), horizon, dt)
            return memo[key]

        def never_meet(i: int, j: int) -> bool:  # both culled
            key = ("in", i, j)
            if key not in memo:
                memo[key] = self._never_meet(candidates[i], candidates[j], horizon, dt)
            return memo[key]

        n = len(candidates)
        # Every group contains the front-most candidate; k cannot exceed the first one blocked by a
        # non-candidate.
        k_max = next((i for i in range(n) if not safe_outside(i)), n)
        for k in range(k_max, 0, -1):  # the largest feasible group of the k front-most candidates
            if not all(safe_cross(i, j) for j in range(k, n) for i in range(k)):
                continue
            if not all(never_meet(i, j) for i in range(k) for j in range(i + 1, k)):
                continue
            gone = {id(candidates[i]["v"]) for i in range(k)}
            vehicles[:] = [v for v in vehicles if id(v) not in gone]  # in place: callers may hold the list
            self.culled_vehicles.extend(candidates[i]["v"] for i in range(k))
            return

    def _free_driver(self, v, lanes: _LaneTable) -> dict | None:
        """Condition 1-2 of the rule: V is a centred stock IDM vehicle past the end of a dead-end
        lane and ahead of every lane's on-lane region, so it drives free-road IDM for good (unless
        something collides with it).  Returns its bounds, or None."""
        if _vehicle_kind(type(v)) != _IDM or v.crashed or v.impact is not None or v.route:
            return None
        if v.lane_index != v.target_lane_index or self.network.graph.get(v.lane_index[1]):
            return None
        lane = v.lane
        s, r = lane.local_coordinates(v.position)
        if abs(r) > 0.25 or abs(float(_wrap_to_pi(np.float64(v.heading - lane.heading_at(s))))) > 0.02:
            return None
        desired = float(v.target_speed)
        if lane.speed_limit is not None:
            desired = _clip(desired, 0, lane.speed_limit)
        speed = float(v.speed)
        if speed < 10.0 or desired < 10.0:
            return None
        e = np.asarray(lane.direction, dtype=np.float64)
        if not lanes.parallel:
            return None
        progress = float(np.dot(v.position, e))
        if progress <= float(np.max(lanes.corners @ e)) + 1.0:
            return None
        # Its lane stays the closest one: past every lane end, moving along all of them, the
        # distances to all lanes grow alike; only the lateral terms (within 0.5 m) can change.
        distance = [l.distance_with_heading(v.position, v.heading) for l in lanes.lanes]
        own = distance[lanes.row_of_lane[id(lane)]]
        if sorted(distance)[1] - own <= 1.0 or min(distance) != own:
            return None
        return {
            "v": v,
            "e": e,
            "progress": progress,
            "lateral": float(np.dot(v.position, lane.direction_lateral)),
            # Free-road IDM relaxes monotonically towards ``desired`` (no over/undershoot for
            # desired > dt * COMFORT_ACC_MAX * DELTA); 0.05 m/s absorbs rounding.
            "low": self.CULL_PROGRESS_FACTOR * (min(speed, desired) - 0.05),
            "high": max(speed, desired) + 0.05,
        }

    def _safe_from(self, c: dict, w, u_w: float, horizon: float, dt: float) -> bool:
        """Conditions 3-4 for candidate ``c`` against a vehicle/object ``w`` that stays simulated."""
        v, e = c["v"], c["e"]
        g = c["progress"] - float(np.dot(w.position, e))
        if g <= 0:
            return False  # not ahead of everything that stays
        closing = max(0.0, u_w - c["low"]) * horizon
        # The collision pre-check distance.  (IDM's lane-change abort only counts vehicles with
        # lane_index != target_lane_index, which a candidate never is, so it needs no distance.)
        reach = (v.diagonal + w.diagonal) / 2 + max(u_w, c["high"]) * dt
        if g - reach - self.CULL_SLACK <= closing:
            return False
        if isinstance(w, Vehicle) and _vehicle_kind(type(w)) != _IDM:  # an observer (the ego)
            if g - self.perception_distance - self.CULL_SLACK <= closing:
                return False
        return True

    def _never_meet(self, front: dict, back: dict, horizon: float, dt: float) -> bool:
        """Two culled free drivers on parallel lanes can never come within collision range."""
        if not np.array_equal(front["e"], back["e"]):
            return False
        f, b = front["v"], back["v"]
        # Centred (|r| <= 0.25 m, heading within 0.1 rad) 5x2 m boxes reach at most
        # 1.25 m + 0.25 m sideways (+ 0.15 m of lateral displacement per frame): on lanes more than
        # 3.5 m apart they never intersect, whatever their longitudinal positions.
        half_widths = f.WIDTH / 2 + b.WIDTH / 2 + (f.LENGTH / 2 + b.LENGTH / 2) * 0.1
        if abs(front["lateral"] - back["lateral"]) > half_widths + 1.0:
            return True
        g = front["progress"] - back["progress"]
        reach = (f.diagonal + b.diagonal) / 2 + max(front["high"], back["high"]) * dt
        return g - reach > max(0.0, back["high"] - front["low"]) * horizon
