"""What one DSR-MOPO policy step does to the policy's own cost, measured on fresh episodes.

The constraint check reads J from the batch the step is computed on, and the training curves read
the next batch. Both are one noisy batch (SE about 0.15 at 2048 frames), and the branch is chosen
from that same J, so "the cost rose after NCR-PG epochs and fell after rectifications" mixes the
step's effect with regression to the mean (docs/notebook/v1.md, "The cost as an objective of NCR-PG").
This module measures the effect without the selection:

1. from one training checkpoint, collect a batch with the sampled policy;
2. from the same state (agent, actor, RNG), take each branch's step on it: NCR-PG (Eq. 6-9) and
   the rectification of the cost (Eq. 10), after the same critic update (stage A);
3. run the same episodes with the policy before and after each step.

The episodes sample the policy's actions (J is an expectation under the sampled training policy,
not the evaluation protocol's deterministic one), with common random numbers: the uniform behind
each action is a hash of the observation (``coupled_uniform`` of the policy wrapper), so two policies draw the same
action wherever their probabilities do not straddle it, and a before/after difference over the same
seeds is a paired one, with far less variance than two independent estimates.

A one-off study (issue 11), kept beside the library rather than in it: it drives a DSMOP-Drive
agent through its training steps (``dsmop_torchrl.train``) and evaluates with ``dsmop_torchrl.eval``.

    python recipes/studies/step_effect.py outputs/v1/dsmop_e250_carry/seed0 --batches 3 --episodes 400 --workers 2
    python recipes/studies/step_effect.py --summary outputs/step_effect/*.json   # pooled over batches (rliable)

Prints one row per batch and branch: the paired change of the episode cost, the success and the
speed, with 95% intervals, beside the step's KL and its in-batch cost surrogate change; ``--out``
gets the whole result as JSON (default ``outputs/step_effect/<run>.json``, never a tracked path).
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dsmop_torchrl.checkpoint import (
    actor_export, build_actor, env_config_from_checkpoint, env_id_from_checkpoint, load_checkpoint,
)
from dsmop_torchrl.eval.checkpoint_policy import ActorPolicy
from dsmop_torchrl.eval.protocol import evaluate
from dsmop_torchrl.eval.seeds import seed_intervals
from dsmop_torchrl.train.checkpoint import check_settings_outside_state, parse_settings, with_settings
from dsmop_torchrl.train.dsmop import DSMOPAgent
from dsmop_torchrl.train.loop import env_factory

#: per-episode record fields compared before and after a step
EFFECT_FIELDS = ("cost", "crash_cost", "success", "crashed", "speed", "length", "step_reward")


class SampledActorPolicy:
    """Picklable policy factory: the actor of an actor export / checkpoint dict, *sampled*, with
    actions drawn by :func:`inverse_cdf_action` at :func:`coupled_uniform` of the observation.

    Discrete (categorical, e.g. ``OneHotCategorical``) actors only: a continuous action has no
    inverse CDF to couple.

    Args:
        ckpt: a dict with ``actor_builder``, ``actor_kwargs`` and ``actor`` (the state dict), e.g.
            :func:`dsmop_torchrl.checkpoint.actor_export` of a training checkpoint.
        salt: varies the random numbers (the same salt for policies that are to be compared).
    """

    def __init__(self, ckpt: Mapping[str, Any], salt: bytes = b"") -> None:
        self.ckpt = {k: ckpt[k] for k in ("actor_builder", "actor_kwargs", "actor")}
        self.salt = bytes(salt)

    def __call__(self) -> ActorPolicy:
        return ActorPolicy(build_actor(self.ckpt), discrete=True, sampled=True, salt=self.salt)

    def __repr__(self) -> str:
        return f"SampledActorPolicy(salt={self.salt!r})"


def paired_difference(before: Sequence[Mapping], after: Sequence[Mapping], field: str) -> dict[str, float]:
    """Mean of ``after - before`` of ``field`` over episodes of the same seeds, its standard error
    and a normal-approximation 95% interval; ``changed``: the share of episodes whose value moved."""
    by_seed = {r["seed"]: float(r[field]) for r in before}
    seeds = [r["seed"] for r in after]
    if sorted(seeds) != sorted(by_seed):
        raise ValueError(f"{field}: before and after must hold the same seeds")
    diff = np.array([float(r[field]) - by_seed[r["seed"]] for r in after])
    mean = float(diff.mean())
    se = float(diff.std(ddof=1) / math.sqrt(len(diff))) if len(diff) > 1 else math.nan
    return {"mean": mean, "se": se, "low": mean - 1.96 * se, "high": mean + 1.96 * se,
            "changed": float(np.mean(diff != 0))}


def _vector(metrics: Mapping[str, float], name: str) -> list[float]:
    """A vector diagnostic back from the flat metrics (``name``, or ``name_0``, ``name_1``, ...)."""
    if name in metrics:
        return [metrics[name]]
    values, i = [], 0
    while f"{name}_{i}" in metrics:
        values.append(metrics[f"{name}_{i}"])
        i += 1
    return values


def take_steps(agent, actor, batch, branches: Sequence[str], seed: int) -> dict[str, dict]:
    """From the agent's and actor's current state, each branch's step on ``batch``.

    ``branches``: ``"ncr"`` (NCR-PG, Eq. 6-9), ``"rectify"`` (Eq. 10 on the first cost head) or
    ``"check"`` (whichever the constraint check picks, as training does). Each branch starts from
    the same state with ``torch.manual_seed(seed)``, so stage A (the critic update) is the same
    in all of them; the agent and actor are restored afterwards. Returns per branch the actor's new
    state dict and the step's diagnostics (``kl``, ``objective_improvement`` and
    ``cost_improvement`` per head, ``accepted``, the
    check's J estimate and SE).
    """
    state = copy.deepcopy(agent.state_dict())
    actor_state = copy.deepcopy(actor.state_dict())
    out = {}
    try:
        for branch in branches:
            if branch not in ("ncr", "rectify", "check"):
                raise ValueError(f"branch must be 'ncr', 'rectify' or 'check', got {branch!r}")
            agent.load_state_dict(copy.deepcopy(state))
            actor.load_state_dict(actor_state)
            torch.manual_seed(seed)
            work = batch.clone()
            agent.policy_evaluation(work)  # stage A, then the agent's own stage B / C with the branch forced
            m = agent.policy_improvement(work, rectify={"ncr": None, "rectify": 0, "check": "check"}[branch])
            out[branch] = {
                "actor": copy.deepcopy(actor.state_dict()),
                "rectified": m["policy/branch"] == 1,
                "kl": m["policy/kl"],
                "accepted": bool(m["policy/accepted"]),
                # the raw surrogates' change on this batch (advantage units, per step)
                "objective_improvement": _vector(m, "policy/objective_improvement"),
                "cost_improvement": _vector(m, "policy/cost_improvement"),
                "batch_j": {k: v for k, v in m.items() if k.startswith(("constraint/j_", "constraint/cost"))},
            }
    finally:
        agent.load_state_dict(state)
        actor.load_state_dict(actor_state)
    return out


def step_effect(checkpoint, *, batches: int = 3, episodes: int = 400, workers: int = 1, seed: int = 0,
                branches: Sequence[str] = ("ncr", "rectify"), envs_per_worker: int = 16,
                level: str = "medium", frames: int | None = None,
                settings: Mapping[str, Any] | None = None) -> dict:
    """The study of the module docstring on a DSMOP-Drive training checkpoint (``checkpoint.pt``).

    ``batches`` replicates: each collects its own batch of ``frames`` (default: the run's
    ``collector.frames_per_epoch``; seed ``seed + b``) from the checkpoint's policy and takes every
    branch's step from the checkpoint's state. The episodes are the evaluation protocol's first
    ``episodes`` seeds of ``level`` (``medium`` = the training density 0.5-0.9), each run by the
    policy before and after each step, with the salt of the batch. ``settings``: config values to
    take the steps with instead of the run's
    (:func:`~dsmop_torchrl.train.checkpoint.with_settings`).
    """
    ckpt = load_checkpoint(checkpoint)
    if "state" not in ckpt or "agent" not in ckpt.get("state", {}):
        raise ValueError(f"{checkpoint}: a training checkpoint (with the agent's state) is needed, not an actor export")
    saved = ckpt["config"]
    c = with_settings(saved, settings or {})
    if c.get("algo") not in ("dsmop", "dsmop_paper", "dsmop_no_jepa"):
        raise ValueError(f"{checkpoint}: algo {c.get('algo')!r} has no rectification branch: needs dsmop, dsmop_paper or dsmop_no_jepa")
    make_env, obs_shape, action_spec = env_factory(c)

    def built_state(config: Mapping) -> dict:
        fresh = build_actor(ckpt, checkpoint)
        return {"actor": fresh.state_dict(),
                "agent": DSMOPAgent.from_config(config, fresh, obs_shape, action_spec).state_dict()}

    check_settings_outside_state(built_state, saved, c)  # e.g. critic.lmbda: the GAE's buffer is loaded back
    actor = build_actor(ckpt, checkpoint)
    agent = DSMOPAgent.from_config(c, actor, obs_shape, action_spec)
    agent.load_state_dict(ckpt["state"]["agent"])
    export = actor_export(ckpt)
    env_config, env_id = env_config_from_checkpoint(ckpt), env_id_from_checkpoint(ckpt)
    frames = int(c["collector"]["frames_per_epoch"] if frames is None else frames)

    def run(actor_state, salt: bytes) -> list[dict]:
        factory = SampledActorPolicy({**export, "actor": actor_state}, salt)
        result = evaluate(factory, env_config, levels=(level,), episodes=episodes, workers=workers,
                          return_episodes=True, env_id=env_id, envs_per_worker=envs_per_worker)
        return result["episodes"][level]

    rows = []
    for b in range(batches):
        env = make_env()
        env.set_seed(seed + b)
        torch.manual_seed(seed + b)
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            batch = env.rollout(frames // env.batch_size[0], actor, break_when_any_done=False)
        env.close()
        steps = take_steps(agent, actor, batch, branches, seed + b)
        salt = f"batch{seed + b}".encode()
        before = run(copy.deepcopy(actor.state_dict()), salt)
        row = {"batch": b, "seed": seed + b, "before": {f: float(np.mean([r[f] for r in before])) for f in EFFECT_FIELDS},
               "branches": {}}
        for branch, step in steps.items():
            after = run(step["actor"], salt)
            row["branches"][branch] = {
                **{k: v for k, v in step.items() if k != "actor"},
                "after": {f: float(np.mean([r[f] for r in after])) for f in EFFECT_FIELDS},
                "effect": {f: paired_difference(before, after, f) for f in EFFECT_FIELDS},
            }
        # how alike the branches' parameter steps are (1: the same direction)
        delta = {name: torch.cat([(step["actor"][k] - v).reshape(-1).double() for k, v in actor.state_dict().items()])
                 for name, step in steps.items()}
        names = list(delta)
        row["step_cosine"] = {f"{x}/{y}": float(torch.nn.functional.cosine_similarity(delta[x], delta[y], dim=0))
                              for i, x in enumerate(names) for y in names[i + 1:]}
        rows.append(row)
    return {"checkpoint": str(checkpoint), "epoch": int(ckpt.get("epoch", -1)), "level": level,
            "episodes": episodes, "frames": frames, "settings": dict(settings or {}), "batches": rows,
            "head_names": list(agent.value_loss.head_names)}


def summarize_effects(results: Sequence[Mapping], fields: Sequence[str] = ("cost", "success", "speed"),
                      reps: int = 10_000) -> dict:
    """Over every batch of ``results`` (:func:`step_effect` outputs, e.g. one per checkpoint): per
    branch and field, the mean of the batches' paired changes and rliable's 95% stratified-bootstrap
    interval of it (each batch one replicate, :func:`~dsmop_torchrl.eval.seeds.seed_intervals`), and
    the mean in-batch cost surrogate change; ``"n_batches"`` and, where logged, the mean step cosine."""
    rows = [row for result in results for row in result["batches"]]
    if not rows:
        raise ValueError("summarize_effects needs at least one batch")
    branches = [b for b in rows[0]["branches"] if all(b in row["branches"] for row in rows)]
    replicates = []
    for row in rows:
        scores = {f"{b}/{f}": row["branches"][b]["effect"][f]["mean"] for b in branches for f in fields}
        scores.update({f"{b}/cost_surrogate": row["branches"][b]["cost_improvement"][0] for b in branches})
        replicates.append({"levels": {"all": scores}})
    metrics = list(replicates[0]["levels"]["all"])
    est = seed_intervals(replicates, metrics=metrics, reps=reps, levels=("all",))["all"]
    out = {"n_batches": len(rows), "branches": {}}
    for b in branches:
        out["branches"][b] = {f: {"mean": est[f"{b}/{f}"]["mean"], "ci": est[f"{b}/{f}"]["mean_ci"]}
                              for f in [*fields, "cost_surrogate"]}
    cosines = [c for row in rows for c in row.get("step_cosine", {}).values()]
    if cosines:
        out["step_cosine"] = float(np.mean(cosines))
    return out


def table(result: dict) -> str:
    settings = " ".join(f"{k}={v}" for k, v in result["settings"].items()) or "the run's settings"
    lines = [
        f"checkpoint {result['checkpoint']} (epoch {result['epoch']}), batches of {result['frames']} frames, "
        f"{settings}; {result['episodes']} episodes of {result['level']} per policy",
        "",
        "| batch | branch | batch J (SE) | KL | in-batch cost surrogate | cost before -> after | change [95%] "
        "| success change [95%] | speed change (m/s) |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in result["batches"]:
        for name, b in row["branches"].items():
            e = b["effect"]
            j = b["batch_j"]
            lines.append(
                f"| {row['batch']} | {name} | {j.get('constraint/j_cost_0', float('nan')):.3f} "
                f"({j.get('constraint/j_se_0', float('nan')):.3f}) | {b['kl']:.4f} | {b['cost_improvement'][0]:+.4f} "
                f"| {row['before']['cost']:.3f} -> {b['after']['cost']:.3f} "
                f"| {e['cost']['mean']:+.3f} [{e['cost']['low']:+.3f}, {e['cost']['high']:+.3f}] "
                f"| {100 * e['success']['mean']:+.2f} [{100 * e['success']['low']:+.2f}, {100 * e['success']['high']:+.2f}] "
                f"| {e['speed']['mean']:+.3f} |"
            )
    for row in result["batches"]:
        for pair, cos in row.get("step_cosine", {}).items():
            lines.append(f"\nbatch {row['batch']}: cosine of the parameter steps {pair} = {cos:.3f}")
    return "\n".join(lines)


def summary_table(files: list[str]) -> str:
    results = [json.loads(Path(f).read_text()) for f in files]
    s = summarize_effects(results)
    lines = [f"{s['n_batches']} batches from {len(files)} files; mean over batches [rliable 95% stratified-bootstrap CI]",
             "", "| branch | cost change | success change (points) | speed change (m/s) | in-batch cost surrogate |",
             "|---|---:|---:|---:|---:|"]
    for name, b in s["branches"].items():
        c, w, v, g = b["cost"], b["success"], b["speed"], b["cost_surrogate"]
        lines.append(f"| {name} | {c['mean']:+.4f} [{c['ci'][0]:+.4f}, {c['ci'][1]:+.4f}] "
                     f"| {100 * w['mean']:+.2f} [{100 * w['ci'][0]:+.2f}, {100 * w['ci'][1]:+.2f}] "
                     f"| {v['mean']:+.3f} [{v['ci'][0]:+.3f}, {v['ci'][1]:+.3f}] | {g['mean']:+.5f} |")
    if "step_cosine" in s:
        lines.append(f"\nmean cosine of the branches' parameter steps: {s['step_cosine']:.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", nargs="?", help="a DSMOP-Drive run directory or its checkpoint.pt")
    parser.add_argument("--summary", nargs="+", metavar="JSON", help="pool the batches of earlier results instead")
    parser.add_argument("--batches", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0, help="batch b is collected with seed + b")
    parser.add_argument("--level", default="medium")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames of each batch (default: the run's collector.frames_per_epoch)")
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                        help="take the steps with another config value, e.g. updater.max_kl=0.03 "
                             "(YAML value; repeatable)")
    parser.add_argument("--out", default=None, help="JSON output (default outputs/step_effect/<run>.json)")
    args = parser.parse_args(argv)
    if args.summary:
        print(summary_table(args.summary))
        return 0
    if args.checkpoint is None:
        parser.error("give a checkpoint, or --summary with result files")
    for name in ("batches", "episodes", "workers", "frames"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    try:
        settings = parse_settings(args.settings)
    except ValueError as err:
        parser.error(f"--set: {err}")
    result = step_effect(args.checkpoint, batches=args.batches, episodes=args.episodes, workers=args.workers,
                         seed=args.seed, level=args.level, frames=args.frames, settings=settings)
    print(table(result))
    ckpt = Path(args.checkpoint)
    run = ckpt.parent if ckpt.suffix == ".pt" else ckpt
    out = Path(args.out) if args.out else Path("outputs/step_effect") / ("_".join(run.parts[-3:]) + ".json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"\nwrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
