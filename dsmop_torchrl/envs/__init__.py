"""The merge-ramp environment: gymnasium registration and the TorchRL factory."""
from dsmop_torchrl.envs.factory import make_merge_env
from dsmop_torchrl.envs.merge_ramp import INFO_KEYS, ZONES, MergeRampEnv, MergeRampV1Env
from dsmop_torchrl.envs.registry import (
    DENSITY_LEVELS, ENV_ID, ENV_ID_V0, ENV_ID_V1, ENV_IDS, check_env_id, env_id_of_config, register_envs,
    resolve_density,
)

__all__ = [
    "DENSITY_LEVELS", "ENV_ID", "ENV_IDS", "ENV_ID_V0", "ENV_ID_V1", "INFO_KEYS", "ZONES",
    "MergeRampEnv", "MergeRampV1Env", "check_env_id", "env_id_of_config", "make_merge_env", "register_envs",
    "resolve_density",
]
