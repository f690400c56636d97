"""The merge-ramp environment: gymnasium registration and the TorchRL factory."""
from dsmop_torchrl.envs.merge_ramp import DENSITY_LEVELS, INFO_KEYS, ZONES, MergeRampEnv

ENV_ID = "dsmop/MergeRamp-v0"


def register_envs() -> None:
    """Register ``dsmop/MergeRamp-v0`` with gymnasium (idempotent)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="dsmop_torchrl.envs.merge_ramp:MergeRampEnv")


def make_merge_env(*args, **kwargs):
    """See :func:`dsmop_torchrl.envs.factory.make_merge_env`."""
    from dsmop_torchrl.envs.factory import make_merge_env as _make

    return _make(*args, **kwargs)


__all__ = ["DENSITY_LEVELS", "ENV_ID", "INFO_KEYS", "ZONES", "MergeRampEnv", "make_merge_env", "register_envs"]
