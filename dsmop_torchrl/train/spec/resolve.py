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
#: worker steps together) runs at least this many steps per epoch. benchmarks/envs_per_worker.py measured
#: the batch's episode statistics (J included) unbiased at 256 steps per slot and J about 0.13 too high
#: at 128 (docs/performance.md); the 250-epoch learning check ran at 256 (docs/results.md)
AUTO_SLOT_STEPS = 256
#: the same with ``collector.carry_episodes``: an episode cut at an epoch's end goes on in the next epoch,
#: so the slot length no longer censors the batch's episodes, except in the epochs where all episodes
#: restart (one in ``checkpoint.every``); 128 steps keep those as long as a 2048-frame epoch on 16 slots
AUTO_SLOT_STEPS_CARRIED = 128  # RETIRING (collector.carry_episodes)
#: the most episodes ``auto`` steps together in one worker (with carried episodes; 2048 frames on one worker)
AUTO_MAX_ENVS = 16


def _carries(collector: Mapping) -> bool:  # RETIRING (collector.carry_episodes)
    return bool(collector.get("carry_episodes", False))  # RETIRING: absent (from before it existed): no


def carries_episodes(c: Mapping) -> bool:  # RETIRING (collector.carry_episodes)
    """``collector.carry_episodes`` of a run config: episodes go on across epochs (absent, from before
    it existed: no)."""
    return _carries(c["collector"])  # RETIRING


def auto_slot_steps(collector: Mapping) -> int:
    """The slot length ``envs_per_worker=auto`` keeps: :data:`AUTO_SLOT_STEPS`, or
    :data:`AUTO_SLOT_STEPS_CARRIED` with ``collector.carry_episodes``."""
    return AUTO_SLOT_STEPS_CARRIED if _carries(collector) else AUTO_SLOT_STEPS  # RETIRING (collector.carry_episodes)


def resolve_envs_per_worker(collector: Mapping) -> int:
    """``collector.envs_per_worker`` as a count. ``"auto"``: the largest N >= 1 whose episode slots keep
    ``S = auto_slot_steps(collector)`` steps per epoch (``frames_per_epoch >= workers x N x S``) and
    split the epoch evenly (``frames_per_epoch`` a multiple of ``2 x workers x N``). With fresh episodes
    every epoch S = 256 (2048 frames: N = 8 on 1 worker, 4 on 2, 1 from 8 workers on); with
    ``carry_episodes`` S = 128 and N at most :data:`AUTO_MAX_ENVS` (2048 frames: 16 on 1 worker, 8 on 2,
    1 from 16 on). An int >= 1 as given."""
    value = collector.get("envs_per_worker", 1)
    if value == "auto":
        workers = resolve_workers(collector.get("workers", "auto"))
        frames = collector["frames_per_epoch"]
        n = max(1, frames // (workers * auto_slot_steps(collector)))
        if _carries(collector):  # RETIRING
            n = min(n, AUTO_MAX_ENVS)  # RETIRING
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
