"""``Road.step``'s collision loop for ``FastRoad``, on the broad-phase kernels of ``sim.collisions``.

The bounding-circle test (``may_touch``, on all pairs at once) and then the separating-axis test
(``boxes_apart``, per pair, for the objects that are stock rectangles) drop the pairs for which the
stock ``handle_collisions`` is provably a no-op; the others call it in the stock order, so
``impact``/``crashed``/``hit`` are unchanged.
"""
from __future__ import annotations

import math

import numpy as np
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from dsmop_torchrl.envs.fast_sim.kinds import _same_methods
from dsmop_torchrl.envs.sim.collisions import boxes_apart, may_touch

_stock_collision_cache: dict[type, bool] = {}
_stock_box_cache: dict[type, bool] = {}
_flags_cache: dict[type, tuple[bool, bool]] = {}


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
    return _stock_box_class(type(obj))


def _stock_box_class(cls: type) -> bool:
    ok = _stock_box_cache.get(cls)
    if ok is None:
        ok = (
            getattr(cls, "polygon") is RoadObject.polygon
            and getattr(cls, "velocity") in (RoadObject.velocity, Vehicle.velocity)
            and getattr(cls, "direction") is RoadObject.direction
        )
        _stock_box_cache[cls] = ok
    return ok


def _collision_flags(cls: type) -> tuple[bool, bool]:
    """(``_stock_collisions``, ``_stock_box``) of a vehicle class."""
    flags = _flags_cache.get(cls)
    if flags is None:
        flags = _flags_cache[cls] = (_stock_collisions(cls), _stock_box_class(cls))
    return flags


def _surely_apart(a, b, dt: float) -> bool:
    """``sim.collisions.boxes_apart`` for the objects ``a`` and ``b`` (both ``_stock_box``): True only
    if ``a.handle_collisions(b, dt)`` is provably a no-op."""
    ha, hb = float(a.heading), float(b.heading)
    return boxes_apart(float(a.position[0]), float(a.position[1]), math.cos(ha), math.sin(ha), a.LENGTH, a.WIDTH,
                       a.speed, float(b.position[0]), float(b.position[1]), math.cos(hb), math.sin(hb), b.LENGTH,
                       b.WIDTH, b.speed, dt)


class CollisionBroadPhase:
    """The stock collision loop of ``Road.step`` for ``FastRoad`` (a mixin: it reads the road's
    ``vehicles`` and ``objects``)."""

    def _collide(self, dt: float) -> None:
        """Stock collision loop restricted to the pairs the stock pre-check would not reject."""
        vehicles, objects = self.vehicles, self.objects
        n, m = len(vehicles), len(objects)
        if n == 0:
            return
        per_vehicle = []  # flat: converts to an array faster than a list of tuples
        for v in vehicles:
            per_vehicle += (v.position[0], v.position[1], v.diagonal, v.speed)
        per_vehicle = np.array(per_vehicle, dtype=np.float64).reshape(n, 4)
        x, y, diag, speed = per_vehicle.T
        get = _flags_cache.get
        flags = [get(cls) or _collision_flags(cls) for cls in map(type, vehicles)]

        def near(bx, by, b_diag):  # (vehicles, others)
            return may_touch(x[:, None], y[:, None], diag[:, None], speed[:, None], bx[None, :], by[None, :],
                             b_diag[None, :], dt)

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
            stock, box = flags[i]
            if stock:
                for j in pairs_v[i]:
                    other = vehicles[j]
                    if not (box and flags[j][1] and _surely_apart(vehicle, other, dt)):
                        vehicle.handle_collisions(other, dt)
                for j in pairs_o[i]:
                    other = objects[j]
                    if not (box and _stock_box(other) and _surely_apart(vehicle, other, dt)):
                        vehicle.handle_collisions(other, dt)
            else:
                for other in vehicles[i + 1 :]:
                    vehicle.handle_collisions(other, dt)
                for other in objects:
                    vehicle.handle_collisions(other, dt)
