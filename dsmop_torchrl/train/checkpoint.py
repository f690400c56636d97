"""What a training run's checkpoint records of its config, and the rule for ``resume=`` (the file
format is :mod:`dsmop_torchrl.checkpoint`'s).

:func:`run_env_spec` reads the env spec a checkpoint stores out of the recipes' config layout
(``env.id``, ``env.config``, the env's own utility and cost settings in ``reward``).

On resume the config wins or the run refuses: a resumed run rebuilds every object from the config
and restores only learned state (weights, optimizer moments, multipliers, running statistics, the
RNGs) from the checkpoint, so a setting that shaped the checkpoint's training (the algorithm, the
networks, the env, the reward, the constraint, learning rates, ...) must be the same as the
checkpoint's.  :func:`check_resume_compatible` refuses any difference outside
:data:`RESUME_FREE_KEYS`, naming every key that differs.  An ``env.config`` entry that equals the
env's own default is no difference (``{}`` and ``{fast_simulation: true}`` build the same env).
"""
from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from dsmop_torchrl.checkpoint import env_spec

#: config keys (dotted prefixes) a resumed run may change: how long and where it runs and what it
#: logs, none of which the checkpoint's learned state depends on (collector.simulator: every simulator
#: gives the same episodes bit for bit; threads: the update's floats after the resume differ in their
#: last bits from another count's, as on another machine)
RESUME_FREE_KEYS = ("epochs", "output_dir", "resume", "overwrite", "progress", "threads", "logger",
                    "eval", "checkpoint", "collector.workers", "collector.backend", "collector.ray_address",
                    "collector.simulator")
_MISSING = "<absent>"

#: ``reward`` keys that are also MergeRampEnv config keys (the env's own utility / cost): the env spec's
#: config carries them, so that an evaluation's step utility is the one the run trained and logged with
REWARD_ENV_KEYS = ("w_steer", "lambda_c", "xi", "v_max", "flow_scale")
ACTION_TYPES = ("DiscreteMetaAction", "ContinuousAction")


def _default_env_config(env_id: str) -> dict:
    import importlib

    from dsmop_torchrl.envs import ENV_IDS

    module, _, cls = ENV_IDS[env_id].partition(":")
    return getattr(importlib.import_module(module), cls).default_config()


def run_env_spec(c: Mapping) -> dict:
    """The env spec (:func:`dsmop_torchrl.checkpoint.env_spec`) of a run config: ``env.id``, the
    ``env.config`` overrides plus the :data:`REWARD_ENV_KEYS` of ``reward`` they do not set, and
    whether ``env.config.action.type`` (the env's default where unset) is DiscreteMetaAction.  The
    training ``env.density`` is not part of it: the evaluation sets each level's density."""
    from dsmop_torchrl.envs import env_id_of_config

    env_id = env_id_of_config(c)
    config = copy.deepcopy(dict(c["env"].get("config") or {}))
    reward = c.get("reward") or {}
    for key in REWARD_ENV_KEYS:
        if key in reward and key not in config:
            config[key] = reward[key]
    action_type = (config.get("action") or {}).get("type") or _default_env_config(env_id)["action"]["type"]
    if action_type not in ACTION_TYPES:
        raise ValueError(f"env.config.action.type must be one of {list(ACTION_TYPES)}, got {action_type!r}")
    return env_spec(env_id, config, discrete=action_type == "DiscreteMetaAction")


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
    from dsmop_torchrl.envs import env_id_of_config

    defaults = _default_env_config(env_id_of_config(config))
    env_config = {k: v for k, v in env["config"].items() if k not in defaults or defaults[k] != v}
    return {**config, "env": {**env, "config": env_config}}


def _free(key: str) -> bool:
    return any(key == free or key.startswith(free + ".") for free in RESUME_FREE_KEYS)


def resume_config_diff(saved_config: Mapping, config: Mapping) -> dict[str, tuple[Any, Any]]:
    """``{dotted key: (checkpoint value, config value)}`` for every key outside
    :data:`RESUME_FREE_KEYS` whose value differs (a key absent on one side counts; an ``env.config``
    entry equal to the env's default is no difference)."""
    saved, current = _flatten(_without_env_defaults(saved_config)), _flatten(_without_env_defaults(config))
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
