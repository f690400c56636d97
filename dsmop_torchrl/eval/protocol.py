"""The evaluation protocol of Table I / II: fixed seeds, deterministic policy, 400 episodes per level.

Seeds
    Evaluation episode ``i`` of density level ``L`` is reset with the gymnasium seed
    ``EVAL_SEED_BASE + LEVEL_SEED_STRIDE * level_index(L) + i`` where ``level_index`` is the
    position of ``L`` in ``DENSITY_LEVELS`` (low 0, medium 1, high 2), whatever levels a call asks
    for. Training seeds must stay below ``EVAL_SEED_BASE`` (:func:`check_training_seed`), so no
    training episode ever sees an evaluation scene.  Each episode is reset with its own seed, so
    its outcome does not depend on which worker ran it or on what ran before it.

Episode quantities (one record per episode, see :func:`run_episode`)
    ``success``: ``info["is_success"]`` on the last step (merged and past ``goal_x``);
    ``crashed``: the ego crashed on some step; ``offroad``: it left the road; ``timeout``: the
    episode ended by truncation (time limit, or ``max_steps``) rather than termination;
    ``cost``: sum over the episode of ``info["rewards"]["cost"]`` (C_total of Eq. 14);
    ``crash_cost``: its crash part, the sum of ``info["crashed"] + info["other_crashes"]``
    (``cost - crash_cost`` is the prohibited-action part, lambda_c C_action);
    ``return``: sum of the env's scalar reward, the xi-weighted [0, 1] utility;
    ``step_reward``: ``return / length``, the episode's mean per-step utility;
    ``efficiency``/``flow``/``comfort``: the episode's mean per-step raw objective (Eq. 11-13).

Level metrics (:func:`summarize`)
    ``success_rate``, ``crash_rate``, ``offroad_rate``, ``timeout_rate``: fractions of episodes;
    ``avg_cost``: mean episodic cost; ``avg_step_reward``: **per-episode mean** -- the mean over
    episodes of each episode's mean per-step utility (every episode weighs the same, however
    short); ``avg_return``: mean episodic utility sum; ``mean_speed``: mean ego speed over all
    steps of all episodes (pooled); ``episode_length``: mean steps; ``objectives``: per-episode
    means of the raw objectives, averaged over episodes; ``mean_density``.
    ``std`` holds the sample standard deviation (ddof=1; 0 for one episode) of the episode-level
    quantities and ``se`` the standard error ``std / sqrt(n)``; for ``mean_speed`` they are those
    of the per-episode mean speeds.

The utility and cost are those of the env itself, so they follow the env config keys ``xi``,
``v_max``, ``flow_scale``, ``w_steer`` (utility) and ``lambda_c`` (cost): compare methods with the
same values of these keys.

Checkpoint format (the contract between the training recipes and this module)::

    torch.save({
        "format": "dsmop-torchrl/1",
        "algo": str,                 # e.g. "dsmop", "ppo_lag"
        "config": dict,              # the full resolved recipe config: config["env"] is the env
                                     # config passed to make_merge_env(config=...), or
                                     # {"density": ..., "config": <that dict>} (the recipes' layout);
                                     # config["reward"] the MultiObjectiveReward kwargs (optional),
                                     # config["model"] the network kwargs
        "actor": actor.state_dict(),
        "actor_builder": "module.path:function",   # e.g. "dsmop_torchrl.modules:make_actor"
        "actor_kwargs": dict,        # actor = builder(**actor_kwargs)
        "epoch": int, "frames": int,
        # optional: "discrete": bool (else from config["env"]["action"]["type"]),
        #           "obs_key": str (default "observation"), anything else
    }, path)

Loading tries ``torch.load(weights_only=True)`` first (plain data, tensors, torch.nn activation
classes); a checkpoint holding other Python objects (a TensorSpec in ``actor_kwargs``, numpy RNG
state) is then unpickled in full, unless ``trusted=False`` (``recipes/evaluate.py --weights-only``):
evaluate only checkpoints you trust.

:func:`env_config_from_checkpoint` gives the evaluation env config of a checkpoint: the training
env config, plus the utility/cost settings (``w_steer``, ``lambda_c``, ``xi``, ``v_max``,
``flow_scale``) of ``config["reward"]`` where the env config does not set them, so that the
evaluation's step utility is the one the run was trained and logged with.

The actor is a TensorDict module (TorchRL ``ProbabilisticActor``) reading ``obs_key`` -- the raw
env observation, as the gymnasium env returns it (as float32) -- and writing ``"action"``
(one-hot for ``DiscreteMetaAction``, converted to the integer index with argmax; a real vector for
``ContinuousAction``, passed as a float32 numpy array).  It runs under
``set_exploration_type(ExplorationType.DETERMINISTIC)`` and ``torch.no_grad()``.
"""
from __future__ import annotations

import concurrent.futures
import importlib
import math
import multiprocessing
import os
import pickle
import sys
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dsmop_torchrl.envs import DENSITY_LEVELS, ENV_ID

EVAL_SEED_BASE = 1_000_000_000
LEVEL_SEED_STRIDE = 100_000
#: the most episodes per level the seed layout allows
MAX_EPISODES = LEVEL_SEED_STRIDE
LEVEL_ORDER: tuple[str, ...] = tuple(DENSITY_LEVELS)
PROTOCOL_VERSION = "dsmop-torchrl/eval-1"
CHECKPOINT_FORMAT = "dsmop-torchrl/1"
DEFAULT_EPISODES = 400
REQUIRED_CHECKPOINT_KEYS = ("format", "algo", "config", "actor", "actor_builder", "actor_kwargs")

#: the episode-level quantities whose std / se are reported
EPISODE_QUANTITIES = (
    "success", "crashed", "offroad", "timeout", "cost", "step_reward", "return", "length", "speed",
    "efficiency", "flow", "comfort", "density",
)
OBJECTIVE_NAMES = ("efficiency", "flow", "comfort")
# level metric -> the episode quantity it is the mean of
_METRIC_OF = {
    "success_rate": "success", "crash_rate": "crashed", "offroad_rate": "offroad",
    "timeout_rate": "timeout", "avg_cost": "cost", "avg_step_reward": "step_reward",
    "avg_return": "return", "episode_length": "length", "mean_speed": "speed",
    "mean_density": "density",
}


# ------------------------------------------------------------------------------------------ seeds
def _level_index(level: str) -> int:
    if level not in DENSITY_LEVELS:
        raise ValueError(f"unknown density level {level!r}; valid levels: {list(LEVEL_ORDER)}")
    return LEVEL_ORDER.index(level)


def eval_seed(level: str, episode: int) -> int:
    """The gymnasium seed of evaluation episode ``episode`` (0-based) of ``level``."""
    if not isinstance(episode, (int, np.integer)) or isinstance(episode, bool) or not 0 <= episode < MAX_EPISODES:
        raise ValueError(f"episode index must be an int in [0, {MAX_EPISODES}), got {episode!r}")
    return EVAL_SEED_BASE + LEVEL_SEED_STRIDE * _level_index(level) + int(episode)


def eval_seeds(level: str, episodes: int = DEFAULT_EPISODES) -> list[int]:
    """The seeds of the first ``episodes`` evaluation episodes of ``level``."""
    _check_episodes(episodes)
    return [eval_seed(level, i) for i in range(episodes)]


def check_training_seed(seed: int) -> int:
    """Return ``seed`` if it is a valid training seed (an int in ``[0, EVAL_SEED_BASE)``), else
    raise ``ValueError``: seeds from ``EVAL_SEED_BASE`` up are reserved for evaluation.

    A training run that seeds its envs with ``seed + k`` must check the largest seed it uses.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"training seed must be an int, got {seed!r}")
    if not 0 <= seed < EVAL_SEED_BASE:
        raise ValueError(
            f"training seed {seed} is outside [0, {EVAL_SEED_BASE}): seeds >= EVAL_SEED_BASE are "
            "reserved for evaluation episodes"
        )
    return int(seed)


def _check_episodes(episodes) -> None:
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or not 1 <= episodes <= MAX_EPISODES:
        raise ValueError(f"episodes must be an int in [1, {MAX_EPISODES}], got {episodes!r}")


# ---------------------------------------------------------------------------------------- episodes
def make_eval_env(env_config: Mapping[str, Any], level: str):
    """The raw gymnasium env of ``level``: ``env_config`` with the level's ``density_range``."""
    import gymnasium as gym

    _level_index(level)
    return gym.make(ENV_ID, config={**dict(env_config), "density_range": DENSITY_LEVELS[level]})


def run_episode(env, policy: Callable[[np.ndarray], Any], seed: int, max_steps: int | None = None) -> dict:
    """One episode reset with ``seed``; returns its record (see the module docstring)."""
    obs, info = env.reset(seed=int(seed))
    length = 0
    cost = crash_cost = ret = speed = 0.0
    obj = dict.fromkeys(OBJECTIVE_NAMES, 0.0)
    crashed = offroad = False
    terminated = False
    density = float(info.get("density", float("nan")))
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        length += 1
        ret += float(reward)
        rewards = info["rewards"]
        cost += float(rewards["cost"])
        crash_cost += float(info["crashed"]) + float(info["other_crashes"])
        for name in OBJECTIVE_NAMES:
            obj[name] += float(rewards[name])
        speed += float(info["speed"])
        crashed = crashed or bool(info["crashed"])
        offroad = offroad or bool(info["offroad"])
        if terminated or truncated or (max_steps is not None and length >= max_steps):
            break
    record = {
        "seed": int(seed),
        "success": bool(info["is_success"]),
        "crashed": crashed,
        "offroad": offroad,
        "timeout": not terminated,
        "length": length,
        "cost": cost,
        "crash_cost": crash_cost,
        "return": ret,
        "step_reward": ret / length,
        "speed": speed / length,
        "speed_sum": speed,
        "density": density,
    }
    record.update({name: obj[name] / length for name in OBJECTIVE_NAMES})
    return record


class _Runner:
    """Builds the policy once and one env per level; runs episodes."""

    def __init__(self, policy_factory, env_config: Mapping[str, Any], max_steps: int | None) -> None:
        self.policy = policy_factory()
        if not callable(self.policy):
            raise TypeError(f"policy_factory() must return a callable policy(obs) -> action, got {self.policy!r}")
        self.env_config = dict(env_config)
        self.max_steps = max_steps
        self.envs: dict[str, Any] = {}

    def run(self, level: str, seeds: Sequence[int]) -> list[dict]:
        env = self.envs.get(level)
        if env is None:
            env = self.envs[level] = make_eval_env(self.env_config, level)
        return [run_episode(env, self.policy, seed, self.max_steps) for seed in seeds]

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


_WORKER_RUNNER: tuple[str, _Runner] | None = None


def _worker_run(token: str, policy_factory, env_config, max_steps, level: str, seeds: list[int]) -> list[dict]:
    """Task of a spawned worker: (re)uses the worker's runner of this ``evaluate`` call."""
    global _WORKER_RUNNER
    if _WORKER_RUNNER is None or _WORKER_RUNNER[0] != token:
        if _WORKER_RUNNER is not None:
            _WORKER_RUNNER[1].close()
        _WORKER_RUNNER = (token, _Runner(policy_factory, env_config, max_steps))
        torch = sys.modules.get("torch")
        if torch is not None:  # one thread per worker: the workers already use the cores
            torch.set_num_threads(1)
    return _WORKER_RUNNER[1].run(level, seeds)


def _chunks(items: list, n: int) -> list[list]:
    size = math.ceil(len(items) / n)
    return [items[i : i + size] for i in range(0, len(items), size)]


def evaluate(
    policy_factory: Callable[[], Callable[[np.ndarray], Any]],
    env_config: Mapping[str, Any] | None = None,
    levels: Sequence[str] = LEVEL_ORDER,
    episodes: int = DEFAULT_EPISODES,
    workers: int = 1,
    max_steps: int | None = None,
    return_episodes: bool = False,
) -> dict:
    """Evaluate a deterministic policy over the density levels with the fixed evaluation seeds.

    Args:
        policy_factory: picklable zero-argument callable returning ``policy(obs) -> action``;
            called once per worker process (e.g. :class:`CheckpointPolicy`).
        env_config: ``MergeRampEnv`` config; its ``density_range`` is replaced by each level's.
        levels: names in ``DENSITY_LEVELS``.
        episodes: episodes per level (the paper: 400).
        workers: processes (spawn); 1 runs in this process. The results do not depend on it.
        max_steps: optional cap on the steps of an episode (a capped episode counts as a timeout).
        return_episodes: also return every episode record under ``"episodes"``.

    Returns:
        ``{"protocol": {...}, "env_config": {...}, "policy": repr, "levels": {level: metrics}}``
        (metrics: see the module docstring), plus ``"episodes": {level: [record, ...]}`` on request.
    """
    if not callable(policy_factory):
        raise TypeError(f"policy_factory must be a zero-argument callable, got {policy_factory!r}")
    if env_config is None:
        env_config = {}
    if not isinstance(env_config, Mapping):
        raise TypeError(f"env_config must be a dict, got {type(env_config).__name__}")
    if isinstance(levels, str):
        levels = (levels,)
    levels = tuple(levels)
    if not levels:
        raise ValueError("levels must name at least one density level")
    for level in levels:
        _level_index(level)
    if len(set(levels)) != len(levels):
        raise ValueError(f"levels has duplicates: {list(levels)}")
    _check_episodes(episodes)
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if max_steps is not None and (
        isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1
    ):
        raise ValueError(f"max_steps must be None or an int >= 1, got {max_steps!r}")
    env_config = {k: v for k, v in dict(env_config).items() if k != "density_range"}

    seeds = {level: eval_seeds(level, episodes) for level in levels}
    records: dict[str, list[dict]] = {}
    if workers == 1:
        runner = _Runner(policy_factory, env_config, max_steps)
        try:
            for level in levels:
                records[level] = runner.run(level, seeds[level])
        finally:
            runner.close()
    else:
        try:
            pickle.dumps(policy_factory)
        except Exception as exc:
            raise TypeError(
                f"policy_factory must be picklable to run in worker processes (workers={workers}): {exc}"
            ) from exc
        token = uuid.uuid4().hex
        n_chunks = min(episodes, 4 * workers)
        tasks = [(level, chunk) for level in levels for chunk in _chunks(seeds[level], n_chunks)]
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=ctx) as pool:
            futures = [
                pool.submit(_worker_run, token, policy_factory, env_config, max_steps, level, chunk)
                for level, chunk in tasks
            ]
            for level in levels:
                records[level] = []
            for (level, _), future in zip(tasks, futures):
                records[level].extend(future.result())
    for level in levels:
        records[level].sort(key=lambda r: r["seed"])

    result = {
        "protocol": {
            "version": PROTOCOL_VERSION,
            "seed_base": EVAL_SEED_BASE,
            "level_seed_stride": LEVEL_SEED_STRIDE,
            "episodes": int(episodes),
            "max_steps": max_steps,
            "deterministic": True,
            "avg_step_reward": "per-episode mean: mean over episodes of the episode's mean step utility",
            "std": "sample std (ddof=1) over episodes; se = std / sqrt(n)",
        },
        "env_config": env_config,
        "policy": repr(policy_factory),
        "levels": {level: summarize(records[level], level) for level in levels},
    }
    if return_episodes:
        result["episodes"] = records
    return result


def _std(values: np.ndarray) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def summarize(records: Sequence[Mapping[str, Any]], level: str | None = None) -> dict:
    """Level metrics (module docstring) from episode records, in the order given."""
    if not records:
        raise ValueError("summarize needs at least one episode record")
    col = {q: np.array([float(r[q]) for r in records], dtype=np.float64) for q in EPISODE_QUANTITIES}
    n = len(records)
    metrics: dict[str, Any] = {}
    if level is not None:
        metrics["density_range"] = list(DENSITY_LEVELS[level])
    metrics["n_episodes"] = n
    metrics["seeds"] = {"first": int(records[0]["seed"]), "last": int(records[-1]["seed"])}
    for metric, q in _METRIC_OF.items():
        metrics[metric] = float(np.mean(col[q]))
    total_steps = float(col["length"].sum())
    metrics["mean_speed"] = float(sum(float(r["speed_sum"]) for r in records) / total_steps)
    metrics["objectives"] = {name: float(np.mean(col[name])) for name in OBJECTIVE_NAMES}
    std = {metric: _std(col[q]) for metric, q in _METRIC_OF.items()}
    std.update({name: _std(col[name]) for name in OBJECTIVE_NAMES})
    metrics["std"] = std
    metrics["se"] = {k: v / math.sqrt(n) for k, v in std.items()}
    return metrics


# -------------------------------------------------------------------------------------- checkpoints
def _safe_classes() -> list:
    """Classes a weights-only load may meet in actor_kwargs: the torch.nn activations."""
    import inspect

    import torch.nn.modules.activation as act

    return [c for _, c in inspect.getmembers(act, inspect.isclass) if issubclass(c, act.Module)]


def load_checkpoint(path: str | os.PathLike, *, trusted: bool = True) -> dict:
    """Load and validate a ``dsmop-torchrl/1`` checkpoint (module docstring).

    A directory means its ``checkpoint.pt``.  Tries a weights-only load first (plain data, tensors,
    torch.nn activation classes); if the file holds other objects, unpickles it in full when
    ``trusted`` (only for checkpoints you trust), else raises ``ValueError``.
    """
    import torch

    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        try:
            with torch.serialization.safe_globals(_safe_classes()):
                ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as exc:
            if not trusted:
                raise ValueError(
                    f"{path}: the checkpoint holds Python objects a weights-only load refuses ({exc}); "
                    "if you trust it, load it with trusted=True (recipes/evaluate.py without --weights-only)"
                ) from exc
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except (RuntimeError, EOFError, OSError, pickle.UnpicklingError) as exc:
        raise ValueError(f"{path}: not a readable torch checkpoint: {exc}") from exc
    if not isinstance(ckpt, Mapping):
        raise ValueError(f"{path}: a checkpoint must be a dict, got {type(ckpt).__name__}")
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: checkpoint 'format' is {ckpt.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    missing = [k for k in REQUIRED_CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise ValueError(f"{path}: checkpoint lacks the key(s) {missing}")
    if not isinstance(ckpt["config"], Mapping):
        raise ValueError(f"{path}: checkpoint 'config' must be a dict, got {type(ckpt['config']).__name__}")
    if not isinstance(ckpt["config"].get("env", {}), Mapping):
        raise ValueError(f"{path}: checkpoint 'config.env' must be a dict")
    if not isinstance(ckpt["actor_kwargs"], Mapping):
        raise ValueError(f"{path}: checkpoint 'actor_kwargs' must be a dict")
    if not isinstance(ckpt["actor"], Mapping):
        raise ValueError(f"{path}: checkpoint 'actor' must be a state dict")
    return dict(ckpt)


def resolve_callable(spec: str, field: str = "actor_builder") -> Callable:
    """``"package.module:function"`` -> the function (``field`` names the setting in errors)."""
    if not isinstance(spec, str) or spec.count(":") != 1 or not all(spec.split(":")):
        raise ValueError(f"{field} must be 'module.path:function', got {spec!r}")
    module_name, attr = spec.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"{field} {spec!r}: cannot import {module_name!r}: {exc}") from exc
    obj = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ValueError(f"{field} {spec!r}: {module_name!r} has no attribute {attr!r}") from None
    if not callable(obj):
        raise ValueError(f"{field} {spec!r} is not callable")
    return obj


def build_actor(ckpt: Mapping[str, Any], path: str | os.PathLike = "<checkpoint>"):
    """Rebuild the checkpoint's actor: ``actor_builder(**actor_kwargs)``, then its state dict."""
    builder = resolve_callable(ckpt["actor_builder"], "actor_builder")
    try:
        actor = builder(**dict(ckpt["actor_kwargs"]))
    except TypeError as exc:
        raise ValueError(f"{path}: actor_builder {ckpt['actor_builder']!r} rejected actor_kwargs: {exc}") from exc
    try:
        actor.load_state_dict(ckpt["actor"])
    except RuntimeError as exc:
        raise ValueError(f"{path}: the 'actor' state dict does not fit the rebuilt actor: {exc}") from exc
    actor.eval()
    return actor


#: ``config["reward"]`` keys that are also MergeRampEnv config keys (the env's own utility / cost)
REWARD_ENV_KEYS = ("w_steer", "lambda_c", "xi", "v_max", "flow_scale")


def env_config_from_checkpoint(ckpt_or_config: Mapping[str, Any]) -> dict:
    """The evaluation env config of a checkpoint (or of its ``config``): ``config["env"]["config"]``
    (recipes' layout) or ``config["env"]``, plus the ``REWARD_ENV_KEYS`` of ``config["reward"]``
    that it does not set.  ``density_range`` is kept here; :func:`evaluate` replaces it."""
    config = ckpt_or_config.get("config", ckpt_or_config) if "format" in ckpt_or_config else ckpt_or_config
    if not isinstance(config, Mapping):
        raise ValueError(f"checkpoint 'config' must be a dict, got {type(config).__name__}")
    env = config.get("env", {})
    if env is None:
        env = {}
    if not isinstance(env, Mapping):
        raise ValueError(f"checkpoint 'config.env' must be a dict, got {type(env).__name__}")
    if isinstance(env.get("config"), Mapping) or (env.get("config") is None and "config" in env):
        env_config = dict(env.get("config") or {})
    else:
        env_config = dict(env)
    reward = config.get("reward") or {}
    if not isinstance(reward, Mapping):
        raise ValueError(f"checkpoint 'config.reward' must be a dict, got {type(reward).__name__}")
    for key in REWARD_ENV_KEYS:
        if key in reward and key not in env_config:
            env_config[key] = reward[key]
    return env_config


def checkpoint_is_discrete(ckpt: Mapping[str, Any]) -> bool:
    """``ckpt["discrete"]`` if given, else whether the env config's ``action.type`` is
    DiscreteMetaAction (the env default when absent)."""
    if "discrete" in ckpt:
        return bool(ckpt["discrete"])
    action = env_config_from_checkpoint(ckpt).get("action", {}) or {}
    action_type = action.get("type", "DiscreteMetaAction")
    if action_type not in ("DiscreteMetaAction", "ContinuousAction"):
        raise ValueError(f"config.env.action.type must be DiscreteMetaAction or ContinuousAction, got {action_type!r}")
    return action_type == "DiscreteMetaAction"


class ActorPolicy:
    """``policy(obs) -> action`` around a TensorDict actor, deterministic, without gradients."""

    def __init__(self, actor, discrete: bool, obs_key: str = "observation") -> None:
        self.actor, self.discrete, self.obs_key = actor, bool(discrete), obs_key

    def __call__(self, obs: np.ndarray):
        import torch
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = TensorDict({self.obs_key: torch.as_tensor(np.asarray(obs), dtype=torch.float32)}, batch_size=[])
            action = self.actor(td).get("action")
        if self.discrete:
            flat = action.reshape(-1)
            if flat.numel() == 1 and not flat.dtype.is_floating_point and flat.dtype != torch.bool:
                return int(flat.item())  # already an index (Categorical)
            return int(torch.argmax(flat.to(torch.float32)).item())
        return action.detach().cpu().numpy().astype(np.float32)


class CheckpointPolicy:
    """Picklable policy factory: ``CheckpointPolicy(path)()`` loads the checkpoint and returns the
    deterministic :class:`ActorPolicy`.  ``discrete`` overrides :func:`checkpoint_is_discrete`."""

    def __init__(self, path: str | os.PathLike, *, trusted: bool = True, discrete: bool | None = None) -> None:
        self.path = str(path)
        self.trusted = bool(trusted)
        self.discrete = discrete

    def __call__(self) -> ActorPolicy:
        ckpt = load_checkpoint(self.path, trusted=self.trusted)
        actor = build_actor(ckpt, self.path)
        discrete = checkpoint_is_discrete(ckpt) if self.discrete is None else bool(self.discrete)
        return ActorPolicy(actor, discrete, str(ckpt.get("obs_key", "observation")))

    def __repr__(self) -> str:
        return f"CheckpointPolicy({self.path!r})"


def policy_from_checkpoint(path: str | os.PathLike, *, trusted: bool = True) -> CheckpointPolicy:
    """The picklable policy factory of a checkpoint (checks the file exists now; a directory means
    its ``checkpoint.pt``)."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    return CheckpointPolicy(path, trusted=trusted)


__all__ = [
    "CHECKPOINT_FORMAT",
    "DEFAULT_EPISODES",
    "EVAL_SEED_BASE",
    "LEVEL_ORDER",
    "LEVEL_SEED_STRIDE",
    "MAX_EPISODES",
    "PROTOCOL_VERSION",
    "ActorPolicy",
    "CheckpointPolicy",
    "build_actor",
    "check_training_seed",
    "checkpoint_is_discrete",
    "env_config_from_checkpoint",
    "eval_seed",
    "eval_seeds",
    "evaluate",
    "load_checkpoint",
    "make_eval_env",
    "policy_from_checkpoint",
    "resolve_callable",
    "run_episode",
    "summarize",
]
