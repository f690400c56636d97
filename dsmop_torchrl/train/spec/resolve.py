"""What a run's ``auto`` values resolve to, and the probes of the machine and the env that a config
check needs (the env's own config checks, the batched simulator's support, Ray, a writable directory).

Each resolution checks its value with the key's :class:`~dsmop_torchrl.train.spec.schema.Range`, so
that a bad count reads the same here as in the run's config check.
"""
from __future__ import annotations

import importlib.util
import os
from collections.abc import Mapping
from pathlib import Path

import gymnasium
import torch

from dsmop_torchrl.envs import env_id_of_config, register_envs
from dsmop_torchrl.envs.batched_sim import check_supported
from dsmop_torchrl.envs.registry import resolve_density
from dsmop_torchrl.envs.merge_ramp import MergeRampEnv, _check_config
from dsmop_torchrl.train.spec.schema import ConfigError, DSMOPRun, ranges

_RANGES = ranges(DSMOPRun)


def _count(value, key: str, range_key: str) -> int:
    """``value`` as a count >= 1 (``ConfigError`` naming ``key`` if it is not); ``"auto"`` is the caller's."""
    _RANGES[range_key].check(key, value)
    return value


def resolve_workers(value, key: str = "collector.workers") -> int:
    """``"auto"`` (or absent: ``None``): one worker process per core (at least 1); an int >= 1 as given.
    ``key`` is the setting named in the error (``collector.workers`` or ``eval.workers``)."""
    if value is None or value == "auto":
        return max(1, os.cpu_count() or 1)
    return _count(value, key, "collector.workers")


def resolve_threads(value, key: str = "threads") -> int:
    """The torch threads of the training process (the update). ``"auto"`` (or ``None``): torch's own
    count as this process has it before any collector changes it (the cores, ``OMP_NUM_THREADS``, or a
    grid trial's CPUs); an int >= 1 as given."""
    if value is None or value == "auto":
        return max(1, torch.get_num_threads())
    return _count(value, key, "threads")


def resolve_crash_penalty(value, constrained: bool) -> float:
    """``reward.crash_penalty``: ``"auto"`` is 0 for a constrained method (it sees crashes through the
    cost) and 1 for an unconstrained one (which would otherwise learn nothing from a crash but the lost
    future utility); a number as given (the schema checks it)."""
    if value == "auto":
        return 0.0 if constrained else 1.0
    return value


#: the episode slot length ``collector.envs_per_worker=auto`` keeps: every slot (one of the N episodes a
#: worker steps together) runs at least this many steps per epoch. An episode cut at an epoch's end goes
#: on in the next epoch, so the slot length censors the batch's episodes only in the epochs where all
#: episodes restart (one in ``checkpoint.every``); 128 steps keep those as long as a 2048-frame epoch on
#: 16 slots (benchmarks/envs_per_worker.py, docs/performance.md)
AUTO_SLOT_STEPS = 128
#: the most episodes ``auto`` steps together in one worker (2048 frames on one worker)
AUTO_MAX_ENVS = 16


def auto_slot_steps(collector: Mapping) -> int:
    """The slot length ``envs_per_worker=auto`` keeps (:data:`AUTO_SLOT_STEPS`)."""
    return AUTO_SLOT_STEPS


def resolve_envs_per_worker(collector: Mapping) -> int:
    """``collector.envs_per_worker`` as a count. ``"auto"``: the largest N in 1..:data:`AUTO_MAX_ENVS`
    whose episode slots keep ``S = auto_slot_steps(collector)`` = 128 steps per epoch
    (``frames_per_epoch >= workers x N x S``) and split the epoch evenly (``frames_per_epoch`` a multiple
    of ``2 x workers x N``): 2048 frames give N = 16 on 1 worker, 8 on 2, 1 from 16 workers on. An int
    >= 1 as given."""
    value = collector.get("envs_per_worker", 1)
    if value == "auto":
        workers = resolve_workers(collector.get("workers", "auto"))
        frames = collector["frames_per_epoch"]
        n = min(max(1, frames // (workers * auto_slot_steps(collector))), AUTO_MAX_ENVS)
        while n > 1 and frames % (2 * workers * n):
            n -= 1
        return n
    return _count(value, "collector.envs_per_worker", "collector.envs_per_worker")


# --- probes ------------------------------------------------------------------------------------------------

def check_env_config(env_config: Mapping) -> None:
    """Unknown ``env.config`` keys would be silently ignored by highway-env: refuse them; then the
    env's own field checks on the merged config, as ``ConfigError``s naming ``env.config``."""
    if not isinstance(env_config, Mapping):
        raise ConfigError(f"env.config must be a mapping of MergeRampEnv settings, got {env_config!r}")
    valid = MergeRampEnv.default_config()
    for key in env_config:
        if key not in valid:
            raise ConfigError(f"unknown config key 'env.config.{key}'; valid keys: {', '.join(sorted(valid))}")
    try:
        _check_config({**valid, **env_config})
    except (TypeError, ValueError, KeyError) as err:
        raise ConfigError(f"env.config: {err}") from None


def check_batched_simulator(c: Mapping) -> None:
    """``collector.simulator=batched``: the batched simulator runs the env config (it supports the
    discrete meta-actions and highway-env's IDM traffic only), else a ConfigError before training.
    ``auto`` needs no check: it falls back to the serial path."""
    register_envs()
    config = {"density_range": resolve_density(c["env"]["density"]), **dict(c["env"]["config"])}
    env = gymnasium.make(env_id_of_config(c), config=config)
    try:
        check_supported(env.unwrapped)
    except ValueError as err:
        raise ConfigError(f"collector.simulator=batched: {err} (collector.simulator=auto falls back to serial)") from None
    finally:
        env.close()


def check_ray_installed() -> None:
    """``collector.backend=ray`` needs Ray."""
    if importlib.util.find_spec("ray") is None:
        raise ConfigError("collector.backend=ray needs Ray, which is not installed: pip install dsmop-torchrl[ray]")


def check_ray_reachable(address: str | None) -> None:
    """``collector.ray_address``: a cluster that answers within seconds, not a ``ray.init`` that hangs
    for minutes once training starts (null: a local instance, nothing to reach)."""
    if address is None:
        return
    from dsmop_torchrl.local_ray import check_reachable

    try:
        check_reachable(address)
    except (ConnectionError, ValueError) as err:
        raise ConfigError(f"collector.ray_address: {err}") from None


def check_output_dir(path: str | os.PathLike, name: str = "output_dir") -> Path:
    """Create ``path`` if needed and prove it writable now, not after an hour of training (``name``:
    the setting or option the error names)."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_probe"
        probe.write_text("ok")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"{name} {str(out)!r} is not writable: {err}") from None
    return out
