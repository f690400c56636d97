"""dsmop-torchrl: DSMOP-Drive (safe multi-objective RL for autonomous driving) as TorchRL components.

Importing the package registers the gymnasium environments ``dsmop/MergeRamp-v1`` (the recipes' and
``make_merge_env``'s default) and ``dsmop/MergeRamp-v0``.
"""
from dsmop_torchrl.envs import DENSITY_LEVELS, register_envs

register_envs()

__all__ = ["DENSITY_LEVELS", "register_envs"]
__version__ = "0.1.0"
