"""Culling: removing the vehicles that provably cannot interact any more (only when ``time_limit`` is set).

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

import numpy as np
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

from dsmop_torchrl.envs.fast_sim.kinds import _CONTROLLED, _IDM, _vehicle_kind
from dsmop_torchrl.envs.sim.lanes import LaneTable
from dsmop_torchrl.envs.sim.numerics import wrap_to_pi
from dsmop_torchrl.envs.sim.vehicle import desired_speed

logger = logging.getLogger(__name__)


class Culling:
    """The culling rule of this module's docstring, for ``FastRoad`` (a mixin: it reads the road's
    ``vehicles``, ``objects``, ``network``, ``time_limit``, ``elapsed``, ``perception_distance``,
    ``_lanes`` and the culling bookkeeping that ``FastRoad.__init__`` sets up)."""

    # Conservative margins of the culling rule (see the module docstring).
    CULL_SLACK = 25.0  # [m]
    CULL_TIME_SLACK = 1.0  # [s]
    CULL_PROGRESS_FACTOR = 0.995  # cos(0.1 rad): heading + slip bound of a centred free driver
    CULL_CHECK_PERIOD = 1.0  # [s] of simulated time between two evaluations of the rule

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

    def _cull(self, dt: float, lanes: LaneTable) -> None:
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

    def _free_driver(self, v, lanes: LaneTable) -> dict | None:
        """Condition 1-2 of the rule: V is a centred stock IDM vehicle past the end of a dead-end
        lane and ahead of every lane's on-lane region, so it drives free-road IDM for good (unless
        something collides with it).  Returns its bounds, or None."""
        if _vehicle_kind(type(v)) != _IDM or v.crashed or v.impact is not None or v.route:
            return None
        if v.lane_index != v.target_lane_index or self.network.graph.get(v.lane_index[1]):
            return None
        lane = v.lane
        s, r = lane.local_coordinates(v.position)
        if abs(r) > 0.25 or abs(float(wrap_to_pi(np.float64(v.heading - lane.heading_at(s))))) > 0.02:
            return None
        floor, limit = (-np.inf, np.inf) if lane.speed_limit is None else (0.0, lane.speed_limit)
        desired = float(desired_speed(np.float64(v.target_speed), floor, limit))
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
        distance = [lane.distance_with_heading(v.position, v.heading) for lane in lanes.lanes]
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
