"""The collision broad phase as kernels: which pairs the stock ``handle_collisions`` is provably a no-op for.

``Road.step`` runs ``a.handle_collisions(b, dt)`` on every pair.  ``may_touch`` is a strictly
conservative version of its bounding-circle pre-check; ``boxes_apart`` a separating-axis check with a
1 micrometre margin on the rectangles' own edge normals (the axes the stock polygon test uses).  A
pair either rejects is one for which the stock call does nothing; the callers run the stock
``handle_collisions`` on the others, in the stock order.  Both work elementwise on floats or on
(broadcast) arrays.
"""
from __future__ import annotations

import numpy as np

_MARGIN = 1e-6  # [m]; stock's own rounding errors are ~1e-13 m


def may_touch(ax, ay, diag_a, speed_a, bx, by, diag_b, dt: float):
    """False where stock rejects the pair up front: ``norm(b - a) > (diag_a + diag_b) / 2 +
    speed_a * dt``.  The squared distance here differs from ``np.linalg.norm``'s by a few ulps, so a
    1e-9 relative margin keeps every pair the stock test could accept."""
    radius = (diag_a + diag_b) / 2 + speed_a * dt
    dx = bx - ax
    dy = by - ay
    bound = np.where(radius > 0, (radius * (1 + 1e-9)) ** 2, -1.0)
    return dx * dx + dy * dy <= bound


def boxes_apart(ax, ay, cos_a, sin_a, length_a, width_a, speed_a, bx, by, cos_b, sin_b, length_b, width_b, speed_b,
                dt: float):
    """True only where ``a.handle_collisions(b, dt)`` is provably a no-op: on one of the rectangles'
    edge normals (the axes ``utils.are_polygons_intersecting`` tests), the projections stay more than
    1 micrometre apart even with ``a``'s projection swept by the relative displacement over ``dt``
    (stock then returns (False, False, None) on that axis).  Boxes of full sizes (length, width) at
    (x, y) with heading cosines/sines, moving at speed * direction."""
    la, wa, lb, wb = length_a / 2, width_a / 2, length_b / 2, width_b / 2
    # relative displacement of a w.r.t. b over dt
    rx = (speed_a * cos_a - speed_b * cos_b) * dt
    ry = (speed_a * sin_a - speed_b * sin_b) * dt
    apart = False
    for nx, ny in ((cos_a, sin_a), (-sin_a, cos_a), (cos_b, sin_b), (-sin_b, cos_b)):
        pa = ax * nx + ay * ny
        pb = bx * nx + by * ny
        ea = la * abs(cos_a * nx + sin_a * ny) + wa * abs(-sin_a * nx + cos_a * ny)
        eb = lb * abs(cos_b * nx + sin_b * ny) + wb * abs(-sin_b * nx + cos_b * ny)
        vp = rx * nx + ry * ny
        sweep = abs(vp)
        # (vp - |vp|) / 2 and (vp + |vp|) / 2 are min(vp, 0) and max(vp, 0) exactly, for floats and arrays
        lo_a = pa - ea + (vp - sweep) / 2
        hi_a = pa + ea + (vp + sweep) / 2
        apart = apart | (lo_a - (pb + eb) > _MARGIN) | ((pb - eb) - hi_a > _MARGIN)
        if apart is True:  # Python floats: the first separating axis decides
            return True
    return apart
