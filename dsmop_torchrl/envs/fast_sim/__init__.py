"""The parts of :class:`dsmop_torchrl.envs.fast_road.FastRoad`, one job a module.

``numerics`` (exact array versions of the stock scalar arithmetic), ``kinds`` (which vehicle classes
the fast path reproduces), ``lanes`` (``_LaneTable``, the vectorized lane geometry), ``frame``
(``_Frame``, the per-frame snapshot, and the neighbour queries), ``behaviour`` (IDM, MOBIL and the
controllers), ``kinematics`` (vehicle stepping), ``collisions`` (the collision broad phase) and
``culling`` (removing vehicles that provably cannot interact any more).  ``FastRoad`` itself, which
ties them together, is in :mod:`dsmop_torchrl.envs.fast_road`.
"""
