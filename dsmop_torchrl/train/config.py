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
