"""Checkpoints of training runs: the format is :mod:`dsmop_torchrl.checkpoint`'s (re-exported here);
this module adds the rule for ``resume=``.

On resume the config wins or the run refuses: a resumed run rebuilds every object from the config
and restores only learned state (weights, optimizer moments, multipliers, running statistics, the
RNGs) from the checkpoint, so a setting that shaped the checkpoint's training (the algorithm, the
networks, the env, the reward, the constraint, learning rates, ...) must be the same as the
checkpoint's.  :func:`check_resume_compatible` refuses any difference outside
:data:`RESUME_FREE_KEYS`, naming every key that differs.

Two differences are no difference: an ``env.config`` entry that equals the env's own default
(``{}`` and ``{fast_simulation: true}`` build the same env), and a section the current config does
not have at all (since the per-algorithm config files, a PPO run's config has no ``sac`` section;
checkpoints written before carry every algorithm's sections, which their run never read either).
"""
from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from dsmop_torchrl.checkpoint import (  # noqa: F401  (the format's names, importable from here as before)
    ACTOR_FORMAT,
    CHECKPOINT_FORMAT,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    save_run_checkpoint,
    set_rng_state,
)

#: config keys (dotted prefixes) a resumed run may change: how long and where it runs and what it
#: logs, none of which the checkpoint's learned state depends on (collector.simulator: every simulator
#: gives the same episodes bit for bit; threads: the update's floats after the resume differ in their
#: last bits from another count's, as on another machine)
RESUME_FREE_KEYS = ("epochs", "output_dir", "resume", "overwrite", "progress", "device", "threads", "logger",
                    "eval", "checkpoint", "collector.workers", "collector.backend", "collector.ray_address",
                    "collector.simulator")
_MISSING = "<absent>"

#: keys added to the configs after checkpoints had been written, with the value their absence
#: means (the behaviour those checkpoints were trained with): resuming such a checkpoint with these
#: values is no difference; with others it is, and is named like any difference
KEYS_ADDED_LATER: dict[str, Any] = {
    "env.id": "dsmop/MergeRamp-v0",  # issue 10: checkpoints from before v1 ran on v0
    "constraint.window": 1,  # issue 11: the single-batch check
    "constraint.z": 0.0,
    "updater.entropy_coef": 0.0,  # issue 11: no entropy term
    "updater.rectify_max_kl": None,  # issue 11: rectification under max_kl
    "updater.cost_objective_xi": 0.0,  # issue 11: NCR-PG over the objective heads only
    "critic.cost_lmbda": None,  # issue 11: one GAE lambda for every head
    "updater.policy_steps": 1,  # issue 11: one policy step per batch
    "updater.max_total_kl": None,
    "updater.reuse_batches": 1,  # issue 11: the policy step on this epoch's batch only
    "critic.reuse_batches": 1,  # issue 11: stage A on this epoch's batch only
    "success_end": "terminal",  # issue 11: a baseline's success ended its return
    "overwrite": False,
    "collector.envs_per_worker": 1,  # issue 12: one episode per worker (a batched env of one is the same data)
    "collector.carry_episodes": False,  # issue 12: every epoch started fresh episodes
}


def with_keys_added_later(saved_config: Mapping) -> dict:
    """A copy of a checkpoint's config with every :data:`KEYS_ADDED_LATER` key it lacks set to the
    value its absence means (where the key's section exists), so that today's builders read it."""
    config = copy.deepcopy(dict(saved_config))
    for key, absent_means in KEYS_ADDED_LATER.items():
        *path, name = key.split(".")
        section = config
        for part in path:
            section = section.get(part) if isinstance(section, Mapping) else None
        if isinstance(section, dict):
            section.setdefault(name, absent_means)
    return config


def with_settings(c: Mapping, settings: Mapping[str, Any]) -> dict:
    """A copy of config ``c`` with ``{"section.key": value}`` set; refuses a key ``c`` does not have.

    For a checkpoint's config, only settings that leave the learned state's shapes alone make sense
    (the rebuilt objects then load the checkpoint's state): e.g. ``updater.max_kl``,
    ``collector.frames_per_epoch``, ``epochs``.
    """
    out = copy.deepcopy(dict(c))
    for key, value in settings.items():
        *path, name = key.split(".")
        section = out
        for part in path:
            section = section.get(part) if isinstance(section, Mapping) else None
        if not isinstance(section, dict) or name not in section:
            raise KeyError(f"unknown setting {key!r}: the checkpoint's config has no such key")
        if isinstance(section[name], Mapping):
            raise KeyError(f"setting {key!r} names a section: give one of its keys")
        section[name] = value
    return out


def parse_settings(items: Sequence[str]) -> dict[str, Any]:
    """``["a.b=0.1", "epochs=3"]`` -> ``{"a.b": 0.1, "epochs": 3}`` (values read as YAML, e.g. ``null``,
    ``[1, 2]``); ValueError naming an item that is not ``KEY=VALUE``."""
    from omegaconf import OmegaConf

    settings = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"a setting is KEY=VALUE, got {item!r}")
        settings[key] = OmegaConf.to_container(OmegaConf.create(f"v: {value}"))["v"]
    return settings


def state_differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    """The paths where two nested states (dicts, lists, tensors, plain values) differ.

    Used on the states of two freshly built objects, one per config: a path where they differ is a
    setting that also lives in the state (e.g. a loss's GAE lambda buffer, the optimizer's lr, the
    constraint check's limit), which loading a checkpoint's state would set back to the checkpoint's.
    """
    import torch

    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out = [f"{prefix}{k}" for k in a.keys() ^ b.keys()]
        for k in a.keys() & b.keys():
            out += state_differences(a[k], b[k], f"{prefix}{k}.")
        return sorted(out)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return [prefix.rstrip(".")]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in state_differences(x, y, f"{prefix}{i}.")]
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        same = (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.shape == b.shape
                and a.dtype == b.dtype and torch.equal(a, b))
        return [] if same else [prefix.rstrip(".")]
    try:
        same = bool(a == b) or (a != a and b != b)  # nan == nan here
    except (TypeError, ValueError):
        same = False
    return [] if same else [prefix.rstrip(".")]


def check_settings_outside_state(build: Callable[[Mapping], Any], before: Mapping, after: Mapping) -> None:
    """Refuse config ``after`` if it differs from ``before`` in a setting that also lives in the state.

    ``build(config)`` returns the state (e.g. ``{"actor": ..., "agent": ...}`` state dicts) of
    objects freshly built from ``config``; both are built from the same torch seed. Raises
    ValueError naming the state paths that differ: loading a checkpoint into objects built from
    ``after`` would silently set those back to the checkpoint's values.
    """
    import torch

    torch.manual_seed(0)
    state_before = build(before)
    torch.manual_seed(0)
    state_after = build(after)
    paths = state_differences(state_before, state_after)
    if paths:
        shown = ", ".join(paths[:6]) + (f" and {len(paths) - 6} more" if len(paths) > 6 else "")
        raise ValueError(f"these settings also live in the checkpoint's state ({shown}): loading the "
                         "checkpoint would set them back to its values, so they cannot be changed here")


def _flatten(d: Mapping, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):  # an empty mapping has no settings: {} and an absent section agree
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _without_env_defaults(config: Mapping) -> dict:
    """``config`` with the ``env.config`` entries that equal its env's default config removed."""
    env = config.get("env")
    if not isinstance(env, Mapping) or not isinstance(env.get("config"), Mapping):
        return dict(config)
    import importlib

    from dsmop_torchrl.envs import ENV_IDS, env_id_of_config

    module, _, cls = ENV_IDS[env_id_of_config(config)].partition(":")
    defaults = getattr(importlib.import_module(module), cls).default_config()
    env_config = {k: v for k, v in env["config"].items() if k not in defaults or defaults[k] != v}
    return {**config, "env": {**env, "config": env_config}}


def _free(key: str) -> bool:
    return any(key == free or key.startswith(free + ".") for free in RESUME_FREE_KEYS)


def resume_config_diff(saved_config: Mapping, config: Mapping) -> dict[str, tuple[Any, Any]]:
    """``{dotted key: (checkpoint value, config value)}`` for every key outside
    :data:`RESUME_FREE_KEYS` whose value differs (a key absent on one side counts, except a key of
    :data:`KEYS_ADDED_LATER` absent from the checkpoint, which takes the value its absence means, and
    the two no-differences of the module docstring)."""
    saved, current = _flatten(_without_env_defaults(saved_config)), _flatten(_without_env_defaults(config))
    for key, absent_means in KEYS_ADDED_LATER.items():
        if key in current:
            saved.setdefault(key, absent_means)
    saved = {k: v for k, v in saved.items() if k.split(".")[0] in config}  # sections this run does not have
    a = {k: v for k, v in saved.items() if not _free(k)}
    b = {k: v for k, v in current.items() if not _free(k)}
    return {k: (a.get(k, _MISSING), b.get(k, _MISSING)) for k in sorted(set(a) | set(b))
            if a.get(k, _MISSING) != b.get(k, _MISSING)}


def check_resume_compatible(saved_config: Mapping, config: Mapping) -> None:
    """Refuse to resume (``ValueError`` naming every key) when the config differs from the
    checkpoint's in any key outside :data:`RESUME_FREE_KEYS`."""
    diff = resume_config_diff(saved_config, config)
    if diff:
        details = "; ".join(f"{k}: checkpoint {a!r} vs now {b!r}" for k, (a, b) in diff.items())
        raise ValueError(
            f"checkpoint is from an incompatible config: {len(diff)} key(s) differ ({details}). A resumed run "
            "keeps the checkpoint's learned state, so these settings must stay as they were: resume with the "
            "checkpoint's values, or start a new run (another output_dir=, or overwrite=true)"
        )
