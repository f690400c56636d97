"""The collision broad phase: which pairs the stock ``handle_collisions`` call is provably a no-op for.

``Road.step`` runs ``handle_collisions`` on every pair.  Here a vectorized bounding-circle broad
phase (a strictly conservative version of the stock pre-check) and then a separating-axis check with
a 1 micrometre margin on the rectangles' own edge normals (the axes the stock polygon test uses,
``_surely_apart``) drop the pairs for which the stock call is provably a no-op; the others call the
stock ``handle_collisions`` in the stock order, so ``impact``/``crashed``/``hit`` are unchanged.
"""
from __future__ import annotations

import math

import numpy as np
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from dsmop_torchrl.envs.fast_sim.kinds import _same_methods

_stock_collision_cache: dict[type, bool] = {}
_stock_box_cache: dict[type, bool] = {}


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


def _surely_apart(a, b, dt: float) -> bool:
    """True only if ``a.handle_collisions(b, dt)`` is provably a no-op: on one of the rectangles'
    edge normals (the axes ``utils.are_polygons_intersecting`` tests), the projections stay more
    than 1 micrometre apart even with ``a``'s projection swept by the relative displacement over
    ``dt``.  Stock then returns (False, False, None) on that axis; its own rounding errors are
    ~1e-13 m, so the margin makes the decision safe.  Rectangles of half sizes (L/2, W/2)."""
    return _boxes_surely_apart(float(a.position[0]), float(a.position[1]), a.heading, a.LENGTH, a.WIDTH, a.speed,
                               float(b.position[0]), float(b.position[1]), b.heading, b.LENGTH, b.WIDTH, b.speed, dt)


def _boxes_surely_apart(ax, ay, ha, length_a, width_a, va, bx, by, hb, length_b, width_b, vb, dt: float) -> bool:
    """:func:`_surely_apart` on the two boxes' values (position, heading, length, width, speed); the
    batched simulator calls it on its array slots."""
    ca, sa = math.cos(ha), math.sin(ha)
    cb, sb = math.cos(hb), math.sin(hb)
    la, wa, lb, wb = length_a / 2, width_a / 2, length_b / 2, width_b / 2
    # relative displacement of a w.r.t. b over dt
    rx = (va * ca - vb * cb) * dt
    ry = (va * sa - vb * sb) * dt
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


class CollisionBroadPhase:
    """The stock collision loop of ``Road.step`` for ``FastRoad`` (a mixin: it reads the road's
    ``vehicles`` and ``objects``)."""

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
