"""``FastRoad``: a drop-in for highway-env's ``Road`` that simulates the same trajectories, faster.

Same constructor as :class:`highway_env.road.road.Road` (plus optional keyword-only culling
parameters); an env only has to pick the class.  For the same seed and actions it produces the
same positions, speeds, headings, lane indices, targets, timers, actions and crash flags as the
stock road, bit for bit (the tests check 1e-9 over whole episodes).

Where the time goes in the stock simulation, and what replaces it (each job in its own module of
:mod:`dsmop_torchrl.envs.fast_sim`, whose docstrings give the details; the vehicle model's arithmetic
is the array kernels of :mod:`dsmop_torchrl.envs.sim`, which the batched simulator calls too):

* ``Road.neighbour_vehicles`` (O(n^2) per frame): one numpy pass over every (lane, object) per
  ``act()`` (``sim.lanes``: the vectorized lane geometry) and a bisection per query
  (``fast_sim.frame``: the per-frame snapshot and the neighbour queries).
* ``IDMVehicle.act`` / ``ControlledVehicle.act`` (low level): computed over all vehicles at once on
  the kernels of ``sim.vehicle``, gathered in the stock order (``fast_sim.behaviour``), and likewise
  ``Vehicle.step`` / ``get_closest_lane_index`` (``fast_sim.kinematics``).  Why this is exact:
  ``sim.numerics``.
* ``Road.step``'s ``handle_collisions`` on every pair: a broad phase (``sim.collisions``) drops the
  pairs for which the stock call is provably a no-op (``fast_sim.collisions``).
* Vehicles that provably cannot interact any more until the time limit are culled
  (``fast_sim.culling``, which states and justifies the rule).

The fast vehicle path is used when every vehicle's class is one of the stock behaviours it
reproduces (``IDMVehicle``, ``ControlledVehicle``/``MDPVehicle``, plain ``Vehicle``, or subclasses
that override none of the methods involved, ``fast_sim.kinds``; class constants such as ``DELTA``
are read from each instance, so ``randomize_behavior`` is honoured).  With any other vehicle class
the frame falls back to the stock per-vehicle ``act``/``step`` (still with the cached neighbour
search and the collision broad phase); with any other lane geometry the road behaves exactly like
``Road``.

Assumptions (true for highway-env's envs): vehicle positions change only in ``step()`` (no vehicle
moves during ``act()``); neighbour queries made outside ``act()`` use the stock implementation.
"""
from __future__ import annotations

from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.road import Road

from dsmop_torchrl.envs.fast_sim.behaviour import StockBehaviour
from dsmop_torchrl.envs.fast_sim.collisions import CollisionBroadPhase
from dsmop_torchrl.envs.fast_sim.culling import Culling
from dsmop_torchrl.envs.fast_sim.frame import NeighbourQueries, _Frame
from dsmop_torchrl.envs.fast_sim.kinds import _UNKNOWN, _stock_object_motion, _vehicle_kinds
from dsmop_torchrl.envs.fast_sim.kinematics import VectorizedKinematics
from dsmop_torchrl.envs.sim.lanes import LaneTable

__all__ = ["FastRoad"]


class FastRoad(NeighbourQueries, StockBehaviour, VectorizedKinematics, CollisionBroadPhase, Culling, Road):
    """``highway_env.road.road.Road`` with the same trajectories, computed faster.

    See the module docstring for what is reproduced and the assumptions, and
    :mod:`dsmop_torchrl.envs.fast_sim.culling` for the culling rule (its margins are the
    ``CULL_*`` class constants).

    :param time_limit: simulated seconds after which the episode ends (the env's truncation); enables
        culling of vehicles that can no longer interact with anything observed.  None: no culling.
    :param perception_distance: the observers' perception range [m] (``AbstractEnv.PERCEPTION_DISTANCE``).
    """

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
        self._lanes: LaneTable | None = None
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

    def _lane_table(self) -> LaneTable:
        count = sum(len(lanes) for to in self.network.graph.values() for lanes in to.values())
        if self._lanes is None or count != self._lane_count:
            self._lanes = LaneTable(self.network)
            self._lane_count = count
        return self._lanes

    def _kinds(self, lanes: LaneTable) -> list | None:
        """Per vehicle kind, or None when the fast vehicle path does not apply to this road."""
        kinds = _vehicle_kinds(self.vehicles)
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
