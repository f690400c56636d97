"""The batched merge-ramp simulator (issue 12): N episodes' vehicles in one set of arrays.

:class:`BatchedMergeSim` advances N ``MergeRampEnv`` episodes by one decision step each with numpy
passes over the vehicles of all episodes at once, reproducing highway-env's stock ``Road`` (no
culling) exactly.  :func:`check_supported` says which configurations it reproduces.  The env-level
rules (zone, prohibited maneuvers, observation, info, termination) are the env's own methods, run
per episode around the batched frames (``batched_sim.env_step``).
"""
from dsmop_torchrl.envs.batched_sim.sim import BatchedMergeSim, check_supported

__all__ = ["BatchedMergeSim", "check_supported"]
