"""The parts of :class:`dsmop_torchrl.envs.fast_road.FastRoad`, one job a module.

``kinds`` (which vehicle classes the fast path reproduces), ``frame`` (``_Frame``, the per-frame
snapshot, and the neighbour queries), ``behaviour`` (IDM, MOBIL and the controllers for every vehicle
of a frame), ``kinematics`` (vehicle stepping), ``collisions`` (the collision loop with its broad
phase) and ``culling`` (removing vehicles that provably cannot interact any more).  The arithmetic
of the vehicle model is :mod:`dsmop_torchrl.envs.sim`'s; ``FastRoad`` itself, which ties the parts
together, is in :mod:`dsmop_torchrl.envs.fast_road`.
"""
