"""The evaluation protocol of Table I / II: fixed seeds, deterministic policy, 400 episodes per level.

The policy is the deterministic one (the mode of the actor's distribution) unless the policy factory
says otherwise: a factory with ``deterministic = False`` (``CheckpointPolicy(path, sampled=True)``)
is recorded as ``protocol["deterministic"] = False``, and :func:`~dsmop_torchrl.eval.aggregate_runs`
refuses to mix the two. The sampled policy's draws are a function of the observation
(:func:`~dsmop_torchrl.eval.checkpoint_policy.coupled_uniform`), so its records, too, do not depend on the
worker or the batching.

Seeds
    Evaluation episode ``i`` of density level ``L`` is reset with the gymnasium seed
    ``EVAL_SEED_BASE + LEVEL_SEED_STRIDE * level_index(L) + i`` where ``level_index`` is the
    position of ``L`` in ``DENSITY_LEVELS`` (low 0, medium 1, high 2), whatever levels a call asks
    for. Training seeds must stay below ``EVAL_SEED_BASE`` (:func:`check_training_seed`), so no
    training episode ever sees an evaluation scene.  Each episode is reset with its own seed, so
    its outcome does not depend on which worker ran it or on what ran before it.

Stepping
    Each worker steps ``envs_per_worker`` episodes (default 16) together with the batched simulator
    (:func:`run_episodes_batched`), the policy called on each episode's own observation; the
    simulator is exact against stock, so every record is the one of :func:`run_episode`, one
    episode at a time (``envs_per_worker=1``; ``tests/test_eval.py``). A privileged policy
    (``bind_env``) and a config the batched simulator does not run go one at a time.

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

A checkpoint's env comes from its env spec (:func:`dsmop_torchrl.checkpoint.env_config_from_checkpoint`,
:func:`~dsmop_torchrl.checkpoint.env_id_from_checkpoint`) and its policy from
:class:`dsmop_torchrl.eval.checkpoint_policy.CheckpointPolicy`.
"""
from __future__ import annotations

import concurrent.futures
import math
import multiprocessing
import pickle
import sys
import uuid
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from dsmop_torchrl.envs import DENSITY_LEVELS, ENV_ID_V0, check_env_id
from dsmop_torchrl.machine import machine_info

EVAL_SEED_BASE = 1_000_000_000
LEVEL_SEED_STRIDE = 100_000
#: the most episodes per level the seed layout allows
MAX_EPISODES = LEVEL_SEED_STRIDE
LEVEL_ORDER: tuple[str, ...] = tuple(DENSITY_LEVELS)
PROTOCOL_VERSION = "dsmop-torchrl/eval-1"
DEFAULT_EPISODES = 400
#: episodes a worker steps together with the batched simulator (the results do not depend on it)
DEFAULT_ENVS_PER_WORKER = 16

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
def make_eval_env(env_config: Mapping[str, Any], level: str, env_id: str = ENV_ID_V0):
    """The raw gymnasium env ``env_id`` of ``level``: ``env_config`` with the level's ``density_range``."""
    import gymnasium as gym

    import dsmop_torchrl  # noqa: F401  (registers the ids inside spawned workers)

    _level_index(level)
    check_env_id(env_id)
    return gym.make(env_id, config={**dict(env_config), "density_range": DENSITY_LEVELS[level]})


class _EpisodeStats:
    """The running sums of one evaluation episode, and its record (see the module docstring)."""

    def __init__(self, seed: int, info: Mapping) -> None:
        self.seed = int(seed)
        self.length = 0
        self.cost = self.crash_cost = self.ret = self.speed = 0.0
        self.obj = dict.fromkeys(OBJECTIVE_NAMES, 0.0)
        self.crashed = self.offroad = False
        self.density = float(info.get("density", float("nan")))

    def add(self, reward, info: Mapping) -> None:
        """One step's reward and info."""
        self.length += 1
        self.ret += float(reward)
        rewards = info["rewards"]
        self.cost += float(rewards["cost"])
        self.crash_cost += float(info["crashed"]) + float(info["other_crashes"])
        for name in OBJECTIVE_NAMES:
            self.obj[name] += float(rewards[name])
        self.speed += float(info["speed"])
        self.crashed = self.crashed or bool(info["crashed"])
        self.offroad = self.offroad or bool(info["offroad"])

    def ends(self, terminated: bool, truncated: bool, max_steps: int | None) -> bool:
        return bool(terminated or truncated or (max_steps is not None and self.length >= max_steps))

    def record(self, terminated: bool, info: Mapping) -> dict:
        """The episode's record, from its last step's ``terminated`` and info."""
        length = self.length
        record = {
            "seed": self.seed,
            "success": bool(info["is_success"]),
            "crashed": self.crashed,
            "offroad": self.offroad,
            "timeout": not terminated,
            "length": length,
            "cost": self.cost,
            "crash_cost": self.crash_cost,
            "return": self.ret,
            "step_reward": self.ret / length,
            "speed": self.speed / length,
            "speed_sum": self.speed,
            "density": self.density,
        }
        record.update({name: self.obj[name] / length for name in OBJECTIVE_NAMES})
        return record


def run_episode(env, policy: Callable[[np.ndarray], Any], seed: int, max_steps: int | None = None) -> dict:
    """One episode reset with ``seed``; returns its record (see the module docstring).

    A privileged policy (one with a ``bind_env`` method, e.g. the expert of
    :mod:`dsmop_torchrl.eval.expert`) is bound to ``env`` after the reset."""
    obs, info = env.reset(seed=int(seed))
    bind = getattr(policy, "bind_env", None)
    if bind is not None:
        bind(env)
    stats = _EpisodeStats(seed, info)
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        stats.add(reward, info)
        if stats.ends(terminated, truncated, max_steps):
            return stats.record(terminated, info)


def run_episodes_batched(envs: Sequence, policy: Callable[[np.ndarray], Any], seeds: Sequence[int],
                         max_steps: int | None = None) -> list[dict]:
    """The records :func:`run_episode` gives for ``seeds``, with up to ``len(envs)`` episodes stepped
    together by the batched simulator (:class:`~dsmop_torchrl.envs.batched_sim.BatchedMergeSim`).

    Each env runs one episode at a time and takes the next seed when its episode ends; the policy is
    called on each episode's own observation, as in :func:`run_episode`. The simulator gives every
    episode bit for bit the stock steps (``tests/test_batched_sim.py``), so the records are those
    of the one-at-a-time path (``tests/test_eval.py``), in the order the episodes end. Raises the
    simulator's ValueError if it does not run the envs' config (e.g. continuous actions).
    """
    from dsmop_torchrl.envs.batched_sim import BatchedMergeSim, check_supported

    if getattr(policy, "bind_env", None) is not None:
        raise ValueError("a privileged policy (bind_env) sees one env: run it with run_episode")
    for env in envs:
        check_supported(env.unwrapped)
    pending = [int(seed) for seed in reversed(seeds)]
    records: list[dict] = []

    def start(env) -> list:
        seed = pending.pop()
        obs, info = env.reset(seed=seed)
        return [env, obs, _EpisodeStats(seed, info)]

    active = [start(env) for env in list(envs)[: len(pending)]]
    sim = BatchedMergeSim([slot[0].unwrapped for slot in active]) if active else None
    while active:
        results = sim.step([policy(slot[1]) for slot in active])
        kept = []
        for slot, (obs, reward, terminated, truncated, info) in zip(active, results):
            stats = slot[2]
            stats.add(reward, info)
            if stats.ends(terminated, truncated, max_steps):
                records.append(stats.record(terminated, info))
                if pending:  # the same env (and simulator slot) takes the next seed
                    kept.append(start(slot[0]))
            else:
                slot[1] = obs
                kept.append(slot)
        if len(kept) != len(active) and kept:  # seeds ran out: the simulator runs the envs left
            sim = BatchedMergeSim([slot[0].unwrapped for slot in kept])
        active = kept
    return records


class _Runner:
    """Builds the policy once and the envs of each level; runs episodes, ``envs_per_worker`` at a time
    with the batched simulator where it runs the config and the policy needs no env of its own."""

    def __init__(self, policy_factory, env_config: Mapping[str, Any], max_steps: int | None,
                 env_id: str = ENV_ID_V0, envs_per_worker: int = 1) -> None:
        self.policy = policy_factory()
        self.env_id = env_id
        if not callable(self.policy):
            raise TypeError(f"policy_factory() must return a callable policy(obs) -> action, got {self.policy!r}")
        self.env_config = dict(env_config)
        self.max_steps = max_steps
        self.envs_per_worker = int(envs_per_worker)
        self.envs: dict[str, list] = {}

    def _batched(self, env) -> bool:
        from dsmop_torchrl.envs.batched_sim import check_supported

        if self.envs_per_worker < 2 or getattr(self.policy, "bind_env", None) is not None:
            return False
        try:
            check_supported(env.unwrapped)
        except ValueError:  # e.g. continuous actions: one episode at a time, the same records
            return False
        return True

    def run(self, level: str, seeds: Sequence[int]) -> list[dict]:
        envs = self.envs.setdefault(level, [])
        if not envs:
            envs.append(make_eval_env(self.env_config, level, self.env_id))
        if not self._batched(envs[0]):
            return [run_episode(envs[0], self.policy, seed, self.max_steps) for seed in seeds]
        while len(envs) < min(self.envs_per_worker, len(seeds)):
            envs.append(make_eval_env(self.env_config, level, self.env_id))
        return run_episodes_batched(envs[: len(seeds)], self.policy, seeds, self.max_steps)

    def close(self) -> None:
        for envs in self.envs.values():
            for env in envs:
                env.close()
        self.envs.clear()


_WORKER_RUNNER: tuple[str, _Runner] | None = None


def _worker_run(token: str, policy_factory, env_config, max_steps, env_id: str, envs_per_worker: int,
                level: str, seeds: list[int]) -> list[dict]:
    """Task of a spawned worker: (re)uses the worker's runner of this ``evaluate`` call."""
    global _WORKER_RUNNER
    if _WORKER_RUNNER is None or _WORKER_RUNNER[0] != token:
        if _WORKER_RUNNER is not None:
            _WORKER_RUNNER[1].close()
        _WORKER_RUNNER = (token, _Runner(policy_factory, env_config, max_steps, env_id, envs_per_worker))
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
    env_id: str = ENV_ID_V0,
    envs_per_worker: int = DEFAULT_ENVS_PER_WORKER,
) -> dict:
    """Evaluate a policy over the density levels with the fixed evaluation seeds (deterministic unless
    ``policy_factory.deterministic`` is False: the module docstring).

    Args:
        policy_factory: picklable zero-argument callable returning ``policy(obs) -> action``;
            called once per worker process (e.g. :class:`~dsmop_torchrl.eval.checkpoint_policy.CheckpointPolicy`).
        env_config: ``MergeRampEnv`` config; its ``density_range`` is replaced by each level's.
        levels: names in ``DENSITY_LEVELS``.
        episodes: episodes per level (the paper: 400).
        workers: processes (spawn); 1 runs in this process. The results do not depend on it.
        max_steps: optional cap on the steps of an episode (a capped episode counts as a timeout).
        return_episodes: also return every episode record under ``"episodes"``.
        env_id: the gymnasium id of the scenario (``dsmop/MergeRamp-v0`` or ``-v1``); a checkpoint's
            id is :func:`~dsmop_torchrl.checkpoint.env_id_from_checkpoint`.
        envs_per_worker: episodes each worker steps together with the batched simulator
            (:func:`run_episodes_batched`); 1 runs them one at a time. The results do not depend on
            it. Policies with ``bind_env`` (the expert) and configs the batched simulator does not run
            (continuous actions) go one at a time.

    Returns:
        ``{"protocol": {...}, "env_config": {...}, "policy": repr, "machine": {"cpu", ...}, "levels": {level: metrics},
        "per_episode": {level: outcomes}}`` (outcomes: :func:`episode_outcomes`)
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
    if isinstance(envs_per_worker, bool) or not isinstance(envs_per_worker, (int, np.integer)) or envs_per_worker < 1:
        raise ValueError(f"envs_per_worker must be an int >= 1, got {envs_per_worker!r}")
    check_env_id(env_id)
    env_config = {k: v for k, v in dict(env_config).items() if k != "density_range"}

    seeds = {level: eval_seeds(level, episodes) for level in levels}
    records: dict[str, list[dict]] = {}
    if workers == 1:
        runner = _Runner(policy_factory, env_config, max_steps, env_id, envs_per_worker)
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
                pool.submit(_worker_run, token, policy_factory, env_config, max_steps, env_id, envs_per_worker,
                            level, chunk)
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
            "env_id": env_id,
            "deterministic": bool(getattr(policy_factory, "deterministic", True)),
            "avg_step_reward": "per-episode mean: mean over episodes of the episode's mean step utility",
            "std": "sample std (ddof=1) over episodes; se = std / sqrt(n)",
        },
        "env_config": env_config,
        "policy": repr(policy_factory),
        "machine": machine_info(),  # the last bits of the means depend on the CPU
        "levels": {level: summarize(records[level], level) for level in levels},
        # each episode's outcome in seed order: what the paired tests between two policies need
        "per_episode": {level: episode_outcomes(records[level]) for level in levels},
    }
    if return_episodes:
        result["episodes"] = records
    return result


def _std(values: np.ndarray) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def episode_outcomes(records: Sequence[Mapping[str, Any]]) -> dict:
    """The outcome of each episode, in the order given (seed order in :func:`evaluate`): the first
    seed, ``success`` and ``crashed`` as strings of ``0``/``1`` (one character per episode) and the
    episodic ``cost`` and mean per-step utility ``step_reward``. Two results on the same seeds pair
    episode ``i`` with episode ``i`` (McNemar's test for success, a paired bootstrap for the cost).

    >>> episode_outcomes([{"seed": 7, "success": True, "crashed": False, "cost": 0.0, "step_reward": 0.5},
    ...                   {"seed": 8, "success": False, "crashed": True, "cost": 2.0, "step_reward": 0.25}])
    {'first_seed': 7, 'success': '10', 'crashed': '01', 'cost': [0.0, 2.0], 'step_reward': [0.5, 0.25]}
    """
    seeds = [int(r["seed"]) for r in records]
    if not seeds:
        raise ValueError("episode_outcomes needs at least one episode record")
    if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise ValueError("episode_outcomes needs the records of consecutive seeds, in order")
    return {
        "first_seed": seeds[0],
        "success": "".join("1" if r["success"] else "0" for r in records),
        "crashed": "".join("1" if r["crashed"] else "0" for r in records),
        "cost": [float(r["cost"]) for r in records],
        "step_reward": [float(r["step_reward"]) for r in records],
    }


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


__all__ = [
    "DEFAULT_ENVS_PER_WORKER",
    "DEFAULT_EPISODES",
    "EVAL_SEED_BASE",
    "LEVEL_ORDER",
    "LEVEL_SEED_STRIDE",
    "MAX_EPISODES",
    "PROTOCOL_VERSION",
    "check_training_seed",
    "episode_outcomes",
    "eval_seed",
    "eval_seeds",
    "evaluate",
    "make_eval_env",
    "run_episode",
    "run_episodes_batched",
    "summarize",
]
