"""The one vehicle model: highway-env's vehicle arithmetic as array kernels over slots.

``numerics`` (exact array versions of the stock scalar arithmetic), ``lanes`` (``LaneTable``: lane
coordinates, headings, reachability and the closest lane, vectorized), ``vehicle`` (IDM and the
desired gap, MOBIL, steering and speed control, ``clip_actions`` and the kinematic step) and
``collisions`` (the collision broad phase).  Both simulators call them: ``FastRoad``
(:mod:`dsmop_torchrl.envs.fast_road`) with the K items of one road, and the batched simulator
(:mod:`dsmop_torchrl.envs.batched_sim`) with the E x K slots of E episodes.
"""
