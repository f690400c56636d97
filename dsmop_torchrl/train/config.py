"""Config checks that run before any training starts.

Every numeric (and boolean) setting of the recipes' YAMLs has its range in one table, :data:`RANGES`
(dotted path -> :class:`Range`); :func:`check_ranges` applies it to a run config, naming the key,
the allowed range and the value given. A path of the table that a config lacks is skipped (each
algorithm has its own sections, recipes/config/algo/); a numeric YAML setting missing from the table fails
``tests/test_config.py``.
"""
from __future__ import annotations

import difflib
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from numbers import Real
from pathlib import Path


class ConfigError(ValueError):
    """An invalid recipe configuration; the message names the offending key."""


@dataclass(frozen=True)
class Range:
    """The values a setting may take.

    ``kind``: ``"int"``, ``"float"`` (finite; an int is accepted), ``"bool"``, ``"choice"`` (one of
    ``choices``), or a list of ints / floats (``"int_list"``, ``"float_list"``, each item in range,
    ``length`` items when given). ``low`` / ``high`` bound the number (or each item); ``open_low`` /
    ``open_high`` exclude the bound itself. ``none_ok``: ``null`` is also accepted.
    """

    kind: str
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False
    none_ok: bool = False
    length: int | None = None
    choices: tuple = ()

    def describe(self) -> str:
        if self.kind == "bool":
            text = "true or false"
        elif self.kind == "choice":
            text = f"one of {list(self.choices)}"
        else:
            item = "an integer" if self.kind.startswith("int") else "a finite number"
            if self.low is not None and self.high is not None:
                bounds = f" in {'(' if self.open_low else '['}{self.low:g}, {self.high:g}{')' if self.open_high else ']'}"
            elif self.low is not None:
                bounds = f" {'>' if self.open_low else '>='} {self.low:g}"
            elif self.high is not None:
                bounds = f" {'<' if self.open_high else '<='} {self.high:g}"
            else:
                bounds = ""
            text = item + bounds
            if self.kind.endswith("_list"):
                count = f"{self.length} " if self.length is not None else ""
                text = f"a list of {count}values, each {text}"
        return text + (" (or null)" if self.none_ok else "")

    def _number_ok(self, value) -> bool:
        if isinstance(value, bool) or not isinstance(value, Real):
            return False
        if self.kind.startswith("int") and not isinstance(value, int):
            return False
        if not math.isfinite(value):
            return False
        if self.low is not None and (value < self.low or (self.open_low and value == self.low)):
            return False
        if self.high is not None and (value > self.high or (self.open_high and value == self.high)):
            return False
        return True

    def accepts(self, value) -> bool:
        if value is None:
            return self.none_ok
        if self.kind == "bool":
            return isinstance(value, bool)
        if self.kind == "choice":
            return isinstance(value, str) and value in self.choices
        if self.kind.endswith("_list"):
            if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
                return False
            if self.length is not None and len(value) != self.length:
                return False
            return all(self._number_ok(v) for v in value)
        return self._number_ok(value)

    def check(self, path: str, value) -> None:
        if not self.accepts(value):
            raise ConfigError(f"{path} must be {self.describe()}, got {value!r}")


def _int(low=None, high=None, **kw) -> Range:
    return Range("int", low, high, **kw)


def _float(low=None, high=None, **kw) -> Range:
    return Range("float", low, high, **kw)


_BOOL = Range("bool")
_POSITIVE = _float(0, open_low=True)  # > 0
_NON_NEGATIVE = _float(0)  # >= 0
_COUNT = _int(1)  # an integer >= 1
_HIDDEN = Range("int_list", 1)  # layer widths: integers >= 1 (an empty list: no hidden layer)
_FRACTION_BELOW_ONE = _float(0, 1, open_high=True)  # [0, 1)
_DISCOUNT = _float(0, 1, open_low=True)  # (0, 1]

#: training seeds stay below this: epoch seeds are seed * 1e6 + epoch * 100 < 1e9 (the evaluation seeds' base)
MAX_TRAIN_SEED = 1000

#: dotted path -> range of every numeric and boolean setting of the recipes' config groups
#: (recipes/config/**.yaml; a section a run's algorithm lacks is skipped). Cross-setting rules (frames per worker,
#: buffer >= batch, xi's positive sum, the Lagrangian's own checks) live in the functions below.
RANGES: dict[str, Range] = {
    "seed": _int(0, MAX_TRAIN_SEED, open_high=True),
    "epochs": _COUNT,
    "progress": _BOOL,
    # reward: MultiObjectiveReward (dsmop_torchrl.rewards.check_settings repeats these)
    "reward.w_steer": _NON_NEGATIVE,
    "reward.lambda_c": _NON_NEGATIVE,
    "reward.xi": Range("float_list", 0, length=3),
    "reward.v_max": _POSITIVE,
    "reward.flow_scale": _POSITIVE,
    "reward.crash_penalty": _NON_NEGATIVE,
    "success_end": Range("choice", choices=("terminal", "absorbing")),  # the baselines only
    "collector.frames_per_epoch": _int(2),
    "collector.backend": Range("choice", choices=("local", "ray")),  # ray: TorchRL's RayCollector (loop.py)
    # how each worker's envs_per_worker episodes are simulated (dsmop_torchrl.envs.batched.MergeRampBatchEnv)
    "collector.simulator": Range("choice", choices=("auto", "serial", "batched")),
    # episodes go on from one epoch to the next, restarting only where a resume can start (loop.py)
    "collector.carry_episodes": _BOOL,
    # model
    "model.actor_hidden": _HIDDEN,
    "model.critic_hidden": _HIDDEN,
    "model.latent_dim": _COUNT,
    "model.head_hidden": _HIDDEN,
    "model.action_embed": _COUNT,
    "model.predictor_hidden": _HIDDEN,
    # critic (merge_dsmop: policy evaluation + DC-JEPA; merge_baselines: V critics)
    "critic.lr": _POSITIVE,
    "critic.k_v": _COUNT,
    "critic.epochs": _COUNT,
    "critic.minibatch": _COUNT,
    "critic.gamma": _DISCOUNT,
    "critic.lmbda": _float(0, 1),
    "critic.cost_lmbda": _float(0, 1, none_ok=True),  # merge_dsmop: the cost head's GAE lambda (null: lmbda)
    "critic.target_keep": _FRACTION_BELOW_ONE,
    "critic.reward_scale": Range("float_list", 0, length=4),
    # what the objective heads learn (recipes/merge_dsmop.py::head_objectives; docs/method_map.md)
    "critic.head_rewards": Range("choice", choices=("raw", "normalized", "absorbing", "absorbing_mean")),
    "critic.max_grad_norm": _POSITIVE,
    "critic.reuse_batches": _COUNT,  # merge_dsmop: stage A on earlier batches too (V-trace targets)
    "jepa.coef": _NON_NEGATIVE,
    "jepa.tau": _FRACTION_BELOW_ONE,
    # updater (NCR-PG) and trpo (npg, crpo): the trust-region settings
    "updater.max_kl": _POSITIVE,
    "updater.psi1": _NON_NEGATIVE,
    "updater.psi2": _NON_NEGATIVE,
    "updater.cg_iters": _COUNT,
    "updater.cg_damping": _NON_NEGATIVE,
    "updater.fisher": Range("choice", choices=("score", "kl")),
    "updater.line_search_steps": _COUNT,
    "updater.scalarized_cost_weight": _NON_NEGATIVE,
    "updater.entropy_coef": _NON_NEGATIVE,
    "updater.rectify_max_kl": _float(0, open_low=True, none_ok=True),
    "updater.cost_objective_xi": _NON_NEGATIVE,
    "updater.policy_steps": _COUNT,
    "updater.max_total_kl": _float(0, open_low=True, none_ok=True),
    "updater.reuse_batches": _COUNT,
    "trpo.max_kl": _POSITIVE,
    "trpo.cg_iters": _COUNT,
    "trpo.cg_damping": _NON_NEGATIVE,
    "trpo.fisher": Range("choice", choices=("score", "kl")),
    "trpo.line_search_steps": _COUNT,
    # ppo
    "ppo.lr": _POSITIVE,
    "ppo.epochs": _COUNT,
    "ppo.minibatch": _COUNT,
    "ppo.clip_epsilon": _POSITIVE,
    "ppo.entropy_coeff": _NON_NEGATIVE,
    "ppo.normalize_advantage": _BOOL,
    "ppo.max_grad_norm": _POSITIVE,
    # sac
    "sac.lr": _POSITIVE,
    "sac.gamma": _float(0, 1, open_low=True, open_high=True),
    "sac.batch_size": _COUNT,
    "sac.buffer_size": _COUNT,
    "sac.utd_ratio": _POSITIVE,
    "sac.tau": _DISCOUNT,
    "sac.num_qvalue_nets": _COUNT,
    "sac.alpha_init": _POSITIVE,
    "sac.target_entropy_weight": _NON_NEGATIVE,
    "sac.max_grad_norm": _POSITIVE,
    "sac.warmup_frames": _int(0),
    # ncr_sac: the heads' rewards and NCR-PG's consensus pull (psi1 = 0: Adam scales the step)
    "ncr.head_rewards": Range("choice", choices=("normalized", "absorbing", "absorbing_mean")),
    "ncr.psi2": _POSITIVE,
    # lagrangian (LagrangeMultiplier checks its choices and repeats these)
    "lagrangian.init": _NON_NEGATIVE,
    "lagrangian.lr": _POSITIVE,
    "lagrangian.betas": Range("float_list", 0, 1, open_high=True, length=2),
    "lagrangian.upper_bound": _float(0, open_low=True, none_ok=True),
    "lagrangian.kp": _NON_NEGATIVE,
    "lagrangian.ki": _NON_NEGATIVE,
    "lagrangian.kd": _NON_NEGATIVE,
    "lagrangian.pid_ema": _FRACTION_BELOW_ONE,
    "lagrangian.d_delay": _COUNT,
    "constraint.cost_limit": _NON_NEGATIVE,
    "constraint.tolerance": _NON_NEGATIVE,
    "constraint.window": _COUNT,
    "constraint.z": _NON_NEGATIVE,
    "logger.video": _BOOL,
    "checkpoint.every": _COUNT,
    "eval.episodes": _COUNT,
    "eval.run": _BOOL,
}

#: the only device the recipes run on: the networks, collectors and evaluation are built on the CPU
SUPPORTED_DEVICES = ("cpu",)


def _lookup(c: Mapping, path: str):
    """``(found, value)`` of a dotted path in a nested config."""
    node = c
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False, None
        node = node[part]
    return True, node


def check_ranges(c: Mapping, ranges: Mapping[str, Range] | None = None) -> None:
    """Raise ``ConfigError`` naming the first setting of ``c`` outside its :data:`RANGES` entry."""
    for path, allowed in (RANGES if ranges is None else ranges).items():
        found, value = _lookup(c, path)
        if found:
            allowed.check(path, value)


def check_unknown_keys(cfg: Mapping, reference: Mapping, prefix: str = "", open_keys: tuple = ()) -> None:
    """Raise ``ConfigError`` for any key of ``cfg`` absent from ``reference`` (recursively).

    ``open_keys`` are dotted paths whose content is free-form (checked elsewhere), e.g. ``env.config``.
    """
    for key, value in cfg.items():
        path = f"{prefix}{key}"
        if path in open_keys:
            continue
        if key not in reference:
            raise ConfigError(f"unknown config key {path!r}{_did_you_mean(key, reference, prefix)}; "
                              f"valid keys here: {', '.join(sorted(str(k) for k in reference))}")
        ref = reference[key]
        if isinstance(ref, Mapping) and ref and not isinstance(value, Mapping):
            raise ConfigError(f"{path} is a section of settings ({', '.join(sorted(str(k) for k in ref))}), got "
                              f"{value!r}: set one of them, e.g. {path}.{sorted(str(k) for k in ref)[0]}=...")
        if isinstance(value, Mapping) and isinstance(ref, Mapping):
            check_unknown_keys(value, ref, prefix=f"{path}.", open_keys=open_keys)


def _did_you_mean(key, siblings, prefix: str = "") -> str:
    """`` (did you mean 'x.y'?)`` for the closest sibling key names, or ``""``."""
    close = difflib.get_close_matches(str(key), [str(k) for k in siblings], n=2, cutoff=0.6)
    return f" (did you mean {' or '.join(repr(prefix + k) for k in close)}?)" if close else ""


def check_overrides(config_dir: str | os.PathLike, config_name: str, overrides: Sequence[str]) -> None:
    """Refuses a command-line setting the recipe's config does not have, before Hydra does, with the key
    and the closest valid names (Hydra's own message: ``Key 'x' is not in struct``). A recipe calls it
    on ``sys.argv[1:]``; it does nothing when the overrides compose (``+key=`` adds a key on purpose, and
    the run's unknown-key check then decides). Raises ``ConfigError``."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import OmegaConf

    settings = [o for o in overrides if "=" in o and not o.startswith(("-", "hydra.", "hydra/"))]
    with initialize_config_dir(config_dir=str(Path(config_dir).resolve()), version_base=None):
        try:
            compose(config_name=config_name, overrides=settings)
            return
        except (HydraException, ValueError) as err:  # ValueError: e.g. a group set to a number
            found = re.search(r"full_key: (\S+)|Could not override '([^']+)'", f"{err}\n{err.__cause__}")
            if found is None:
                message = str(err).splitlines()[0]
                raise ConfigError(f"{_failing_override(compose, config_name, settings, message)}{message}") from None
            bad = found.group(1) or found.group(2)
        keep = [o for o in settings if o.split("=", 1)[0].lstrip("+~") != bad]
        try:
            base = OmegaConf.to_container(compose(config_name=config_name, overrides=keep), resolve=False)
        except (HydraException, ValueError):  # another setting fails too: name this one alone
            raise ConfigError(f"unknown config key {bad!r}") from None
    node, prefix = base, ""
    for part in bad.split("."):  # down to the first name the config lacks
        if not isinstance(node, Mapping):
            raise ConfigError(f"unknown config key {bad!r}: {prefix.rstrip('.')!r} is a value, not a section")
        if part not in node:
            valid = ", ".join(sorted(str(k) for k in node if k not in ("hydra", "defaults")))
            raise ConfigError(f"unknown config key {bad!r}{_did_you_mean(part, node, prefix)}; valid keys "
                              f"{'here' if prefix else 'at the top'}: {valid}")
        node, prefix = node[part], f"{prefix}{part}."
    raise ConfigError(f"Hydra cannot apply the setting of {bad!r}")


def _failing_override(compose, config_name: str, settings: Sequence[str], message: str) -> str:
    """``"<override>: "`` for the first setting that fails alone with ``message``, else ``""`` (the
    message then names it, or the settings fail only together)."""
    from hydra.errors import HydraException

    for setting in settings:
        try:
            compose(config_name=config_name, overrides=[setting])
        except (HydraException, ValueError) as err:
            if str(err).splitlines()[0] == message:
                return f"{setting}: "
    return ""


def check_env_config(env_config: Mapping) -> None:
    """Unknown ``env.config`` keys would be silently ignored by highway-env: refuse them; then the
    env's own field checks on the merged config, as ``ConfigError``s naming ``env.config``."""
    from dsmop_torchrl.envs.merge_ramp import MergeRampEnv, _check_config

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


def resolve_workers(value, key: str = "collector.workers") -> int:
    """``"auto"``: one worker process per core (at least 1); an int >= 1 as given. ``key`` is the
    setting named in the error (``collector.workers`` or ``eval.workers``)."""
    if value in (None, "auto"):
        return max(1, os.cpu_count() or 1)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{key} must be 'auto' or an integer >= 1, got {value!r}")
    if value < 1:
        raise ConfigError(f"{key} must be >= 1, got {value}")
    return value


def resolve_threads(value, key: str = "threads") -> int:
    """The torch threads of the training process (the update). ``"auto"``: torch's own count as this
    process has it before any collector changes it (the cores, ``OMP_NUM_THREADS``, or a grid
    trial's CPUs); an int >= 1 as given."""
    import torch

    if value in (None, "auto"):
        return max(1, torch.get_num_threads())
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{key} must be 'auto' or an integer >= 1, got {value!r}")
    if value < 1:
        raise ConfigError(f"{key} must be >= 1, got {value}")
    return value


#: the episode slot length ``collector.envs_per_worker=auto`` keeps: every slot (one of the N episodes a
#: worker steps together) runs at least this many steps per epoch. benchmarks/envs_per_worker.py measured
#: the batch's episode statistics (J included) unbiased at 256 steps per slot and J about 0.13 too high
#: at 128 (docs/performance.md); the 250-epoch learning check ran at 256 (docs/results.md)
AUTO_SLOT_STEPS = 256
#: the same with ``collector.carry_episodes``: an episode cut at an epoch's end goes on in the next epoch,
#: so the slot length no longer censors the batch's episodes, except in the epochs where all episodes
#: restart (one in ``checkpoint.every``); 128 steps keep those as long as a 2048-frame epoch on 16 slots
AUTO_SLOT_STEPS_CARRIED = 128
#: the most episodes ``auto`` steps together in one worker (with carried episodes; 2048 frames on one worker)
AUTO_MAX_ENVS = 16


def _carries(collector: Mapping) -> bool:
    return bool(collector.get("carry_episodes", False))  # absent (from before it existed): no


def carries_episodes(c: Mapping) -> bool:
    """``collector.carry_episodes`` of a run config: episodes go on across epochs (absent, from before
    it existed: no)."""
    return _carries(c["collector"])


def auto_slot_steps(collector: Mapping) -> int:
    """The slot length ``envs_per_worker=auto`` keeps: :data:`AUTO_SLOT_STEPS`, or
    :data:`AUTO_SLOT_STEPS_CARRIED` with ``collector.carry_episodes``."""
    return AUTO_SLOT_STEPS_CARRIED if _carries(collector) else AUTO_SLOT_STEPS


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
        if _carries(collector):
            n = min(n, AUTO_MAX_ENVS)
        while n > 1 and frames % (2 * workers * n):
            n -= 1
        return n
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"collector.envs_per_worker must be 'auto' or an integer >= 1, got {value!r}")
    if value < 1:
        raise ConfigError(f"collector.envs_per_worker must be >= 1, got {value}")
    return value


def check_batched_simulator(c: Mapping) -> None:
    """``collector.simulator=batched``: the batched simulator runs the env config (it supports the
    discrete meta-actions and highway-env's IDM traffic only), else a ConfigError before training.
    ``auto`` needs no check: it falls back to the serial path."""
    import gymnasium

    from dsmop_torchrl.envs import env_id_of_config, register_envs
    from dsmop_torchrl.envs.batched_sim import check_supported
    from dsmop_torchrl.envs.factory import resolve_density

    register_envs()
    config = {"density_range": resolve_density(c["env"]["density"]), **dict(c["env"]["config"])}
    env = gymnasium.make(env_id_of_config(c), config=config)
    try:
        check_supported(env.unwrapped)
    except ValueError as err:
        raise ConfigError(f"collector.simulator=batched: {err} (collector.simulator=auto falls back to serial)") from None
    finally:
        env.close()


def check_ray_collector(collector: Mapping, workers: int) -> None:
    """``collector.backend=ray``: Ray installed, ``collector.ray_address`` null or an address, and
    ``frames_per_epoch`` a multiple of the workers (the RayCollector splits a batch evenly)."""
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise ConfigError("collector.backend=ray needs Ray, which is not installed: pip install dsmop-torchrl[ray]")
    address = collector.get("ray_address")
    if address is not None and (not isinstance(address, str) or not address.strip()):
        raise ConfigError(f"collector.ray_address must be null (a local Ray instance) or a Ray cluster address "
                          f"such as auto or host:port, got {address!r}")
    if collector["frames_per_epoch"] % workers:
        raise ConfigError(f"collector.frames_per_epoch must be a multiple of collector.workers ({workers}) with "
                          f"collector.backend=ray, got {collector['frames_per_epoch']}")


def check_device(device) -> None:
    """Only :data:`SUPPORTED_DEVICES`: the recipes build every network and env on the CPU and never
    read another device, so ``device=cuda`` would silently train on the CPU."""
    if device not in SUPPORTED_DEVICES:
        raise ConfigError(
            f"device must be one of {list(SUPPORTED_DEVICES)}, got {device!r}: the recipes do not move the "
            "networks, collectors or evaluation to another device yet (the setting is not wired), so "
            "anything else would silently run on the CPU"
        )


def check_eval_config(e: Mapping) -> None:
    """``eval.*`` up front (the evaluation runs after training): levels, episodes, workers, run."""
    from dsmop_torchrl.envs import DENSITY_LEVELS

    check_ranges({"eval": e}, {k: v for k, v in RANGES.items() if k.startswith("eval.")})
    levels = e.get("levels")
    if "levels" in e:
        if isinstance(levels, (str, bytes)) or not isinstance(levels, Sequence) or not levels:
            raise ConfigError(f"eval.levels must be a non-empty list of density levels {sorted(DENSITY_LEVELS)}, "
                              f"got {levels!r}")
        unknown = [lv for lv in levels if lv not in DENSITY_LEVELS]
        if unknown:
            raise ConfigError(f"eval.levels: unknown density level(s) {unknown}; valid: {sorted(DENSITY_LEVELS)}")
        if len(set(levels)) != len(levels):
            raise ConfigError(f"eval.levels must not repeat a level, got {list(levels)}")
    if "workers" in e:
        resolve_workers(e["workers"], key="eval.workers")


def compose_config(config_dir: str | os.PathLike, config_name: str, overrides: Sequence[str] = ()) -> dict:
    """The recipe config ``config_name`` as Hydra composes it from the groups in ``config_dir`` (the
    command line's ``overrides`` applied), resolved, as a plain dict without Hydra's own node.

    Inside a running ``@hydra.main`` app (or a caller's ``initialize_config_dir`` block) Hydra is
    already initialized on the recipes' config folder, and a nested initialization is refused: the
    running one composes. Raises ``ConfigError`` for an override Hydra cannot apply.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf import OmegaConf

    try:
        if GlobalHydra.instance().is_initialized():
            cfg = compose(config_name=config_name, overrides=list(overrides))
        else:
            with initialize_config_dir(config_dir=str(Path(config_dir).resolve()), version_base=None):
                cfg = compose(config_name=config_name, overrides=list(overrides))
    except HydraException as err:
        raise ConfigError(str(err).split("\n")[0]) from None
    c = OmegaConf.to_container(cfg, resolve=True)
    c.pop("hydra", None)
    return c


def recipe_reference(config_dir: str | os.PathLike, config_name: str, algo: str) -> dict:
    """The keys a run of ``algo`` may have: the recipe's composed config for ``algo=<algo>``,
    the reference of :func:`check_run_config`'s unknown-key check."""
    return compose_config(config_dir, config_name, [f"algo={algo}"])


def check_run_config(c: Mapping, reference: Mapping, algos: tuple[str, ...]) -> None:
    """The checks every training recipe shares, all before any work: ``algo``, unknown keys
    (against ``reference``, the recipe's composed config for that algo: :func:`recipe_reference`), the ranges of :data:`RANGES`, ``device``, the env
    and reward settings, the collector, the logger backend and ``eval.*``. Raises ``ConfigError``
    naming the key."""
    from dsmop_torchrl.envs.factory import resolve_density
    from dsmop_torchrl.transforms import MultiObjectiveReward

    if c.get("algo") not in algos:
        raise ConfigError(f"unknown algo {c.get('algo')!r}; valid: {', '.join(algos)}")
    reference = {k: v for k, v in reference.items() if k != "defaults"}
    check_unknown_keys(c, reference, open_keys=("env.config",))
    check_ranges(c)
    if "device" in c:
        check_device(c["device"])
    resolve_threads(c.get("threads", "auto"))
    check_env_config(c["env"]["config"])
    try:
        resolve_density(c["env"]["density"])
    except (TypeError, ValueError) as err:
        raise ConfigError(f"env.density: {err}") from None
    try:
        MultiObjectiveReward(**c["reward"])
    except (TypeError, ValueError) as err:
        raise ConfigError(f"reward: {err}") from None
    workers = resolve_workers(c["collector"]["workers"])
    if c["collector"]["frames_per_epoch"] < 2 * workers:
        raise ConfigError(f"collector.frames_per_epoch must be >= 2 per worker ({workers} workers)")
    envs = resolve_envs_per_worker(c["collector"])
    if envs > 1 and c["collector"]["frames_per_epoch"] % (2 * workers * envs):
        raise ConfigError(f"collector.frames_per_epoch must be a multiple of 2 x collector.workers x "
                          f"collector.envs_per_worker ({2 * workers * envs}: at least 2 steps of every episode slot), "
                          f"got {c['collector']['frames_per_epoch']}")
    if c["collector"].get("backend", "local") == "ray":
        check_ray_collector(c["collector"], workers)
    if c["collector"].get("simulator", "auto") == "batched":
        check_batched_simulator(c)
    if "logger" in c:
        from dsmop_torchrl.train.run_logger import BACKENDS

        if c["logger"].get("backend", BACKENDS[0]) not in BACKENDS:
            raise ConfigError(f"logger.backend must be one of {list(BACKENDS)}, got {c['logger']['backend']!r}")
    if "eval" in c:
        check_eval_config(c["eval"])
