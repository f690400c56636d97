"""The merge-ramp scenarios' names: the gymnasium ids (and their registration) and the density levels.

Nothing of the package is imported here, so the env, its factory and the batched env all read the
names from one place without importing each other.
"""
from __future__ import annotations

from collections.abc import Sequence

#: the first scenario, kept unchanged so that its checkpoints and results stay reproducible
ENV_ID_V0 = "dsmop/MergeRamp-v0"
#: the calibrated scenario (docs/environment.md): the default of every recipe
ENV_ID_V1 = "dsmop/MergeRamp-v1"
ENV_IDS = {
    ENV_ID_V0: "dsmop_torchrl.envs.merge_ramp:MergeRampEnv",
    ENV_ID_V1: "dsmop_torchrl.envs.merge_ramp:MergeRampV1Env",
}
#: the default id of make_merge_env and MergeRampBatchEnv: v1, the scenario every recipe trains on
#: (recipes/config/env/merge_ramp.yaml, env.id). A checkpoint's or config's id is read from it
#: (env_id_of_config: none written means v0), and the evaluation protocol takes it from the checkpoint
ENV_ID = ENV_ID_V1

#: main-road traffic density ranges ``(lo, hi)``: each episode draws ``rho ~ U(lo, hi)``
DENSITY_LEVELS: dict[str, tuple[float, float]] = {
    "low": (0.5, 0.7),
    "medium": (0.5, 0.9),
    "high": (0.8, 1.0),
}


def check_env_id(env_id: str) -> str:
    """``env_id`` if it is one of this package's merge-ramp ids, else a ValueError naming them."""
    if env_id not in ENV_IDS:
        raise ValueError(f"env id must be one of {sorted(ENV_IDS)}, got {env_id!r}")
    return env_id


def env_id_of_config(config) -> str:
    """The env id of a recipe config (a checkpoint's ``config``): ``config["env"]["id"]``; configs
    written before v1 existed have none and ran on ``dsmop/MergeRamp-v0``."""
    env = (config or {}).get("env") or {}
    env_id = env.get("id") if hasattr(env, "get") else None
    return check_env_id(ENV_ID_V0 if env_id is None else env_id)


def register_envs() -> None:
    """Register ``dsmop/MergeRamp-v0`` and ``dsmop/MergeRamp-v1`` with gymnasium (idempotent)."""
    import gymnasium

    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point)


def resolve_density(density: str | Sequence[float]) -> tuple[float, float]:
    """A density level name (``DENSITY_LEVELS``) or an explicit ``(lo, hi)`` pair."""
    if isinstance(density, str):
        try:
            return DENSITY_LEVELS[density]
        except KeyError:
            raise ValueError(
                f"unknown density level {density!r}; valid: {sorted(DENSITY_LEVELS)} or a (lo, hi) pair"
            ) from None
    try:
        lo, hi = (float(v) for v in density)
    except (TypeError, ValueError):  # a single number, a triple, a non-number
        raise ValueError(f"density must be a level name {sorted(DENSITY_LEVELS)} or a (lo, hi) pair of numbers, "
                         f"got {density!r}") from None
    return lo, hi


__all__ = ["DENSITY_LEVELS", "ENV_ID", "ENV_IDS", "ENV_ID_V0", "ENV_ID_V1", "check_env_id", "env_id_of_config",
           "register_envs", "resolve_density"]
