"""Config checks that run before any training starts."""
from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path


class ConfigError(ValueError):
    """An invalid recipe configuration; the message names the offending key."""


def check_unknown_keys(cfg: Mapping, reference: Mapping, prefix: str = "", open_keys: tuple = ()) -> None:
    """Raise ``ConfigError`` for any key of ``cfg`` absent from ``reference`` (recursively).

    ``open_keys`` are dotted paths whose content is free-form (checked elsewhere), e.g. ``env.config``.
    """
    for key, value in cfg.items():
        path = f"{prefix}{key}"
        if path in open_keys:
            continue
        if key not in reference:
            valid = ", ".join(sorted(str(k) for k in reference))
            raise ConfigError(f"unknown config key {path!r}; valid keys here: {valid}")
        ref = reference[key]
        if isinstance(value, Mapping) and isinstance(ref, Mapping):
            check_unknown_keys(value, ref, prefix=f"{path}.", open_keys=open_keys)


def check_env_config(env_config: Mapping) -> None:
    """Unknown ``env.config`` keys would be silently ignored by highway-env: refuse them."""
    from dsmop_torchrl.envs.merge_ramp import MergeRampEnv

    valid = MergeRampEnv.default_config()
    for key in env_config:
        if key not in valid:
            raise ConfigError(f"unknown config key 'env.config.{key}'; valid keys: {', '.join(sorted(valid))}")


def check_output_dir(path: str | os.PathLike) -> Path:
    """Create ``path`` if needed and prove it writable now, not after an hour of training."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_probe"
        probe.write_text("ok")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"output_dir {str(out)!r} is not writable: {err}") from None
    return out


def resolve_workers(value) -> int:
    """``"auto"``: one collector worker per core (at least 1); an int >= 1 as given."""
    if value in (None, "auto"):
        return max(1, os.cpu_count() or 1)
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise ConfigError(f"collector.workers must be 'auto' or an integer >= 1, got {value!r}") from None
    if n < 1:
        raise ConfigError(f"collector.workers must be >= 1, got {n}")
    return n


#: training seeds stay below this: epoch seeds are seed * 1e6 + epoch * 100 < 1e9 (the evaluation seeds' base)
MAX_TRAIN_SEED = 1000


def check_run_config(c: Mapping, reference: Mapping, algos: tuple[str, ...]) -> None:
    """The checks every training recipe shares: unknown keys (against the recipe's own YAML
    ``reference``), ``algo``, ``seed``, ``epochs``, the env and reward settings, the collector,
    the constraint and the checkpoint interval. Raises ``ConfigError`` naming the key."""
    from dsmop_torchrl.envs.factory import resolve_density
    from dsmop_torchrl.transforms import MultiObjectiveReward

    reference = {k: v for k, v in reference.items() if k != "defaults"}
    check_unknown_keys(c, reference, open_keys=("env.config",))
    if c["algo"] not in algos:
        raise ConfigError(f"unknown algo {c['algo']!r}; valid: {', '.join(algos)}")
    if not (isinstance(c["seed"], int) and 0 <= c["seed"] < MAX_TRAIN_SEED):
        raise ConfigError(f"seed must be an integer in [0, {MAX_TRAIN_SEED}), got {c['seed']!r}")
    if not (isinstance(c["epochs"], int) and c["epochs"] >= 1):
        raise ConfigError(f"epochs must be an integer >= 1, got {c['epochs']!r}")
    check_env_config(c["env"]["config"])
    try:
        resolve_density(c["env"]["density"])
        MultiObjectiveReward(**c["reward"])
    except (TypeError, ValueError) as err:
        raise ConfigError(f"env.density / reward: {err}") from None
    workers = resolve_workers(c["collector"]["workers"])
    if c["collector"]["frames_per_epoch"] < 2 * workers:
        raise ConfigError(f"collector.frames_per_epoch must be >= 2 per worker ({workers} workers)")
    if c["constraint"]["cost_limit"] < 0 or c["constraint"]["tolerance"] < 0:
        raise ConfigError("constraint.cost_limit and constraint.tolerance must be >= 0")
    if c["checkpoint"]["every"] < 1:
        raise ConfigError(f"checkpoint.every must be >= 1, got {c['checkpoint']['every']!r}")
