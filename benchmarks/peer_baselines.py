"""A reference implementation against one of our baselines, on the same MDP (issue 44; docs/baselines.md).

Trains stable-baselines3's PPO (its own defaults: the reference as its users run it) on exactly the
MDP that ``recipes/merge_baselines.py algo=ppo`` learns, and evaluates it with the project's
protocol (``dsmop_torchrl.eval.evaluate``: the deterministic policy, 400 episodes per density level
on the fixed evaluation seeds). ``--impl ours`` runs our PPO on the same settings (the recipe's own
``train``), ``--impl both`` (the default) one after the other: a matched pair from one command.

What "the same MDP" means here, each read from the one config both sides are built from (the
recipe's composed config, ``merge_baselines.yaml`` with ``algo`` and the overrides below):

- **env**: ``env.id`` (dsmop/MergeRamp-v1), the training density ``env.density`` (medium) and
  ``env.config``, as ``make_merge_env`` builds them (``{"density_range": ..., **env.config}``), on
  the raw gymnasium env: its episodes are the native batched env's, bit for bit (docs/environment.md).
- **observation**: the env's observation as float32, flattened row-major. Our actor flattens it
  with ``ObservationFlatten`` (``x.flatten(-2)``); SB3's ``MlpPolicy`` with ``FlattenExtractor``
  (``nn.Flatten``): the same vector. Neither normalises it further.
- **reward**: :class:`MergeRewardWrapper`: the utility minus ``reward.crash_penalty`` (auto: 1.0 for
  ppo) on an ego crash, computed by our ``MultiObjectiveReward.step_rewards`` from the step's info
  (the computation the native env runs), and with ``--success-end absorbing`` rewritten by the
  recipe's own ``absorbing_success_utility`` at the horizon (``episode_horizon``) and SB3's gamma.
- **episode end**: terminated on a crash, off-road or success, truncated at the time limit. Both
  bootstrap a truncation from the value of its last observation (TorchRL's GAE on ``terminated``;
  SB3 from ``TimeLimit.truncated``).
- **budget and seed**: ``--frames`` (a multiple of ``collector.frames_per_epoch`` = 2048, our
  epochs) and ``--seed`` for both; SB3 collects ``n_steps=2048`` per rollout on one env.
- **trial layout**: the v1 grid's (one collector worker, one torch thread) for ours; one env in
  this process, one torch thread, for SB3.

Outputs (never a tracked path): ``<out>/<algo>_<success_end>_f<frames>/seed<seed>/{sb3,ours}/``, each
with a ``results.json`` in the format of our runs (``machine`` included; SB3's adds ``impl``,
``sb3_version``, ``sb3_hyperparameters``, ``train_wall_s``, ``eval_wall_s``), and ``pair.json``
beside them (both runs' wall times and per-level metrics).

    OMP_NUM_THREADS=1 python benchmarks/peer_baselines.py --frames 204800 --seed 100 --success-end absorbing
    OMP_NUM_THREADS=1 python benchmarks/peer_baselines.py --impl sb3 --frames 4096 --episodes 10
    OMP_NUM_THREADS=1 python benchmarks/peer_baselines.py --impl ours --override ppo.entropy_coeff=0

``--override KEY=VALUE`` (repeatable) goes to our recipe only (a targeted experiment on our side);
``--sb3-kwargs '{"batch_size": 256}'`` to SB3's ``PPO(...)`` only. SB3 needs the ``bench`` extra
(``pip install dsmop-torchrl[bench]``).
"""
from __future__ import annotations

import argparse
import inspect
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import gymnasium  # noqa: E402

ALGOS = ("ppo",)
SUCCESS_ENDS = ("terminal", "absorbing")
IMPLS = ("sb3", "ours", "both")
DEFAULT_OUT = "outputs/peer_baselines"
#: the info entry of the absorbing end (a success)
SUCCESS_KEY = "is_success"
FRAMES_PER_EPOCH = 2048  # our recipes' collector.frames_per_epoch


# ------------------------------------------------------------------------------------------ the config
def recipe_config(algo: str, frames: int, seed: int, success_end: str, output_dir: str | os.PathLike,
                  episodes: int, eval_workers: int, frames_per_epoch: int = FRAMES_PER_EPOCH,
                  overrides: Sequence[str] = ()) -> dict:
    """Our recipe's composed, validated config for this pair (``reward.crash_penalty`` resolved):
    the one both sides are built from. ``frames`` must be a whole number of epochs of
    ``frames_per_epoch`` (our ``collector.frames_per_epoch``, SB3's ``n_steps``)."""
    from omegaconf import OmegaConf

    from dsmop_torchrl.grid import load_recipe
    from dsmop_torchrl.train.spec.compose import compose_config

    if frames_per_epoch < 1 or frames < frames_per_epoch or frames % frames_per_epoch:
        raise ValueError(f"--frames must be a positive multiple of --frames-per-epoch ({frames_per_epoch}), "
                         f"got {frames}")
    cfg = compose_config(ROOT / "recipes" / "config", "merge_baselines", [
        f"algo={algo}", f"seed={seed}", f"epochs={frames // frames_per_epoch}", f"success_end={success_end}",
        f"collector.frames_per_epoch={frames_per_epoch}", f"output_dir={output_dir}", "collector.workers=1",
        "threads=1", "logger.backend=none", "logger.video=false", "progress=false", f"eval.episodes={episodes}",
        f"eval.workers={eval_workers}", *overrides])
    return load_recipe(ROOT / "recipes", "merge_baselines").validate(OmegaConf.create(cfg))


def gamma_of(c: Mapping) -> float:
    """The discount our agent learns with (the on-policy critics', or SAC's)."""
    return c["sac"]["gamma"] if "sac" in c else c["critic"]["gamma"]


# ------------------------------------------------------------------------------------------ the MDP
class MergeRewardWrapper(gymnasium.Wrapper):
    """The raw merge-ramp env with the per-step reward our baselines optimise.

    ``reward`` is the recipe's ``reward`` section (``crash_penalty`` resolved to a number): the
    utility minus ``crash_penalty`` on an ego crash, by ``MultiObjectiveReward.step_rewards`` on the
    step's info entries. ``success_end="absorbing"`` then adds the absorbing continuation to a success
    step with the recipe's own ``absorbing_success_utility`` (``horizon``, ``gamma``): the reward our
    recipe's agent receives, step for step. The env's own reward (the penalty-free utility) is kept in
    ``info["utility"]``.
    """

    def __init__(self, env: gymnasium.Env, reward: Mapping, success_end: str, horizon: int, gamma: float) -> None:
        from dsmop_torchrl.transforms import MultiObjectiveReward

        super().__init__(env)
        if success_end not in SUCCESS_ENDS:
            raise ValueError(f"success_end must be one of {SUCCESS_ENDS}, got {success_end!r}")
        if isinstance(reward.get("crash_penalty"), str):
            raise ValueError(f"reward.crash_penalty must be resolved to a number, got {reward['crash_penalty']!r}")
        keys = ("w_steer", "lambda_c", "xi", "v_max", "flow_scale", "crash_penalty")
        self.transform = MultiObjectiveReward(**{k: reward[k] for k in keys if k in reward})
        self.success_end, self.horizon, self.gamma = success_end, int(horizon), float(gamma)
        self.steps = 0

    def reset(self, **kwargs):
        self.steps = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, utility, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        info = dict(info, utility=utility)
        return obs, self.step_reward(info, terminated, self.steps), terminated, truncated, info

    def step_reward(self, info: Mapping, terminated: bool, step_count: int) -> float:
        """The reward of one step from its info entries, its termination and its step count (this one included)."""
        import torch
        from tensordict import TensorDict

        from dsmop_torchrl.train.baselines.common import absorbing_success_utility

        _, _, reward = self.transform.step_rewards(lambda key: torch.as_tensor(info[key]).reshape(1))
        if self.success_end == "absorbing" and terminated:  # it leaves every other step as it is
            batch = TensorDict({"next": {"reward": reward.reshape(1, 1),
                                         "terminated": torch.tensor([[bool(terminated)]]),
                                         "is_success": torch.tensor([[bool(info[SUCCESS_KEY])]]),
                                         "step_count": torch.tensor([[int(step_count)]])}}, batch_size=[1])
            absorbing_success_utility(batch, horizon=self.horizon, gamma=self.gamma)
            reward = batch.get(("next", "reward"))
        return float(reward.reshape(()))


def make_training_env(c: Mapping, gamma: float | None = None) -> MergeRewardWrapper:
    """The gymnasium env of our recipe's training MDP (``c``: :func:`recipe_config`'s); ``gamma``
    of the absorbing end (default: our agent's)."""
    from dsmop_torchrl.envs import env_id_of_config, register_envs
    from dsmop_torchrl.envs.registry import resolve_density
    from dsmop_torchrl.train.dsmop import episode_horizon

    register_envs()
    config = {"density_range": resolve_density(c["env"]["density"]), **dict(c["env"]["config"])}
    env = gymnasium.make(env_id_of_config(c), config=config)
    return MergeRewardWrapper(env, c["reward"], c["success_end"], episode_horizon(c),
                              gamma_of(c) if gamma is None else gamma)


# ------------------------------------------------------------------------------------------ the adapter
class SB3Policy:
    """Picklable policy factory of a saved SB3 model for ``dsmop_torchrl.eval.evaluate``:
    ``SB3Policy(path)()`` loads it (CPU) and returns ``policy(obs) -> action`` with SB3's
    deterministic action (the argmax of its categorical), as our ``CheckpointPolicy`` gives ours."""

    deterministic = True

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = str(path)

    def __call__(self):
        import numpy as np
        from stable_baselines3 import PPO

        model = PPO.load(self.path, device="cpu")

        def policy(obs):
            action, _ = model.predict(np.asarray(obs, dtype=np.float32), deterministic=True)
            return int(np.asarray(action).reshape(()))

        return policy

    def __repr__(self) -> str:
        return f"SB3Policy({self.path!r})"


# ------------------------------------------------------------------------------------------ the runs
def evaluate_policy(policy_factory, c: Mapping) -> dict:
    """The evaluation protocol on our recipe's evaluation env (the env spec our checkpoints store)."""
    from dsmop_torchrl.eval import evaluate
    from dsmop_torchrl.train.checkpoint import run_env_spec
    from dsmop_torchrl.train.spec.resolve import resolve_workers

    spec = run_env_spec(c)
    return evaluate(policy_factory, spec["config"], levels=tuple(c["eval"]["levels"]), episodes=c["eval"]["episodes"],
                    workers=resolve_workers(c["eval"]["workers"], key="eval.workers"), env_id=spec["id"])


def train_sb3(c: Mapping, out: Path, sb3_kwargs: Mapping | None = None) -> dict:
    """SB3 PPO (its defaults, ``n_steps`` = our epoch's frames on one env, ``sb3_kwargs`` on top) on
    :func:`make_training_env`, then the evaluation; writes ``out/results.json``, returns its summary."""
    import stable_baselines3
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from dsmop_torchrl.eval import write_results
    from dsmop_torchrl.train.spec.resolve import resolve_workers

    torch.set_num_threads(1)
    frames = c["epochs"] * c["collector"]["frames_per_epoch"]
    kwargs = {"n_steps": c["collector"]["frames_per_epoch"], **dict(sb3_kwargs or {})}
    # the absorbing end at the learner's own discount, as ours at critic.gamma (both 0.99 by default)
    gamma = float(kwargs.get("gamma", inspect.signature(PPO).parameters["gamma"].default))
    env = DummyVecEnv([lambda: make_training_env(c, gamma=gamma)])
    model = PPO("MlpPolicy", env, seed=c["seed"], device="cpu", verbose=0, **kwargs)
    hyper = {k: getattr(model, k) for k in ("learning_rate", "n_steps", "batch_size", "n_epochs", "gamma",
                                             "gae_lambda", "ent_coef", "vf_coef", "max_grad_norm",
                                             "normalize_advantage")}
    hyper.update(clip_range=model.clip_range(1.0), clip_range_vf=None if model.clip_range_vf is None
                 else model.clip_range_vf(1.0), net_arch=str(model.policy.net_arch),
                 activation_fn=model.policy.activation_fn.__name__, ortho_init=model.policy.ortho_init,
                 n_envs=model.n_envs)
    start = time.perf_counter()
    model.learn(total_timesteps=frames)
    train_s = time.perf_counter() - start
    out.mkdir(parents=True, exist_ok=True)
    path = out / "sb3_model.zip"
    model.save(path)
    env.close()
    start = time.perf_counter()
    results = evaluate_policy(SB3Policy(path), c)
    eval_s = time.perf_counter() - start
    spec_id = results["protocol"]["env_id"]
    write_results(results, out, name=f"SB3 {c['algo'].upper()}", checkpoint=str(path), algo=c["algo"],
                  impl="stable-baselines3", epoch=c["epochs"] - 1, frames=int(model.num_timesteps), seed=c["seed"],
                  env_id=spec_id, episodes=c["eval"]["episodes"],
                  seeds={level: m["seeds"] for level, m in results["levels"].items()},
                  workers=resolve_workers(c["eval"]["workers"], key="eval.workers"),
                  success_end=c["success_end"], crash_penalty=c["reward"]["crash_penalty"],
                  sb3_version=stable_baselines3.__version__, sb3_hyperparameters=hyper,
                  train_wall_s=round(train_s, 1), eval_wall_s=round(eval_s, 1))
    return {"train_wall_s": train_s, "eval_wall_s": eval_s, "frames": int(model.num_timesteps)}


def train_ours(c: Mapping, out: Path) -> dict:
    """Our recipe's ``train`` on ``c`` (in ``out``: ``c["output_dir"]``), its evaluation separated so
    that both wall times are known; writes ``out/results.json`` (the recipe's own ``run_evaluation``)."""
    from dsmop_torchrl.grid import load_recipe
    from dsmop_torchrl.train.loop import run_evaluation

    recipe = load_recipe(ROOT / "recipes", "merge_baselines")
    train_cfg = {**c, "eval": {**c["eval"], "run": False}}
    start = time.perf_counter()
    try:
        result = recipe.train(train_cfg)
    except SystemExit as exc:
        raise RuntimeError(f"merge_baselines: the recipe exited with status {exc.code}") from None
    train_s = time.perf_counter() - start
    start = time.perf_counter()
    run_evaluation(c, out / "checkpoint.pt", out, epoch=result["epoch"], frames=result["frames"])
    eval_s = time.perf_counter() - start
    path = out / "results.json"
    payload = json.loads(path.read_text())
    payload.update(impl="dsmop-torchrl", success_end=c["success_end"], crash_penalty=c["reward"]["crash_penalty"],
                   train_wall_s=round(train_s, 1), eval_wall_s=round(eval_s, 1))
    path.write_text(json.dumps(payload, indent=2) + "\n")
    return {"train_wall_s": train_s, "eval_wall_s": eval_s, "frames": result["frames"]}


def level_summary(results_path: Path) -> dict:
    data = json.loads(results_path.read_text())
    return {level: {k: m[k] for k in ("success_rate", "crash_rate", "timeout_rate", "avg_cost", "avg_step_reward")}
            for level, m in data["levels"].items()}


def discordant(a: Sequence[bool], b: Sequence[bool]) -> tuple[int, int, float]:
    """McNemar's exact test on paired episode outcomes (episode i of ``a`` with episode i of ``b``: the
    same evaluation seed): ``(a only, b only, two-sided p)``, by :func:`dsmop_torchrl.eval.compare.mcnemar_exact`."""
    from dsmop_torchrl.eval.compare import mcnemar_exact

    if len(a) != len(b):
        raise ValueError(f"paired outcomes need the same episodes, got {len(a)} and {len(b)}")
    m = mcnemar_exact(list(a), list(b))
    return m["a_only"], m["b_only"], m["p"]


def seeds_summary(parent: str | os.PathLike, reps: int = 10_000) -> dict:
    """The matched pairs of a folder ``<parent>/seed<s>/{sb3,ours}/results.json`` over their seeds, by
    docs/protocol.md's rule (issue 44's check, a = ours, b = SB3): per level each side's mean success
    and cost with rliable's 95% stratified-bootstrap CI over the seeds
    (:func:`dsmop_torchrl.eval.seeds.seed_intervals`), and the high-density comparison
    (:func:`dsmop_torchrl.eval.compare.compare_rows`). Only seeds with both results count."""
    from dsmop_torchrl.eval.compare import compare_rows
    from dsmop_torchrl.eval.seeds import seed_intervals

    runs: dict[str, dict[int, dict]] = {"sb3": {}, "ours": {}}
    for seed_dir in sorted(Path(parent).glob("seed*")):
        files = {impl: seed_dir / impl / "results.json" for impl in runs}
        if all(f.is_file() for f in files.values()):
            for impl, f in files.items():
                runs[impl][int(seed_dir.name[4:])] = json.loads(f.read_text())
    if not runs["ours"]:
        raise ValueError(f"{parent}: no seed<s>/ folder holds both sb3/results.json and ours/results.json")
    intervals = {impl: seed_intervals(list(r.values()), metrics=("success_rate", "avg_cost"), reps=reps)
                 for impl, r in runs.items()}
    comparison = compare_rows(runs["ours"], runs["sb3"], reps=reps, names=("ours", "SB3"))
    return {"seeds": sorted(runs["ours"]), "intervals": intervals, "comparison": comparison,
            "cpus": sorted({r["machine"]["cpu"] for rs in runs.values() for r in rs.values()})}


def seeds_table(summary: dict) -> str:
    """:func:`seeds_summary` as markdown: mean [95% CI] per level and side, then the comparison."""
    from dsmop_torchrl.eval.compare import format_numbers, format_outcome

    names = {"sb3": "SB3 PPO", "ours": "our PPO"}
    lines = [f"Seeds {', '.join(map(str, summary['seeds']))}; CPU {', '.join(summary['cpus'])}.", "",
             "| level | run | success [95% CI] | cost [95% CI] |", "|---|---|---:|---:|"]
    for level in summary["intervals"]["ours"]:
        for impl in ("sb3", "ours"):
            m = summary["intervals"][impl][level]
            sr, cost = m["success_rate"], m["avg_cost"]
            lines.append(f"| {level} | {names[impl]} | {100 * sr['mean']:.2f}% [{100 * sr['mean_ci'][0]:.2f}, "
                         f"{100 * sr['mean_ci'][1]:.2f}] | {cost['mean']:.3f} [{cost['mean_ci'][0]:.3f}, "
                         f"{cost['mean_ci'][1]:.3f}] |")
    c = summary["comparison"]
    lines += ["", "| a = ours, b = SB3 ({} density) | PoI [CI] | McNemar | cost diff [CI] |".format(c["level"]),
              "|---|---|---|---|", f"| {format_outcome(c)} | {format_numbers(c)} |"]
    return "\n".join(lines) + "\n"


def summary_table(pair_dir: str | os.PathLike) -> str:
    """A markdown table of a pair's two results.json (per level: success, crash, time-out, cost, step
    utility, each +- its standard error), McNemar's test on the paired successes, and the wall times."""
    pair_dir = Path(pair_dir)
    runs = {impl: json.loads((pair_dir / impl / "results.json").read_text()) for impl in ("sb3", "ours")
            if (pair_dir / impl / "results.json").is_file()}
    names = {"sb3": "SB3 PPO", "ours": "our PPO"}
    lines = ["| level | run | success | crash | time-out | cost | step utility |", "|---|---|---:|---:|---:|---:|---:|"]
    levels = next(iter(runs.values()))["levels"] if runs else {}
    for level in levels:
        for impl, r in runs.items():
            m, se = r["levels"][level], r["levels"][level]["se"]
            cells = [f"{100 * m[k]:.2f}% ± {100 * se[k]:.2f}" for k in ("success_rate", "crash_rate", "timeout_rate")]
            cells += [f"{m[k]:.3f} ± {se[k]:.3f}" for k in ("avg_cost", "avg_step_reward")]
            lines.append(f"| {level} | {names[impl]} | " + " | ".join(cells) + " |")
    if len(runs) == 2:
        lines.append("")
        lines.append("| level | successes only SB3's / only ours | McNemar p (two-sided) |")
        lines.append("|---|---:|---:|")
        for level in levels:
            # per_episode's outcomes are a string of "0" / "1" (eval.protocol.episode_outcomes): "0" is truthy
            a, b, p = discordant(*([c == "1" for c in runs[impl]["per_episode"][level]["success"]] for impl in ("sb3", "ours")))
            lines.append(f"| {level} | {a} / {b} | {p:.3g} |")
    lines.append("")
    for impl, r in runs.items():
        lines.append(f"- {names[impl]}: train {r.get('train_wall_s')} s, evaluation {r.get('eval_wall_s')} s wall, "
                     f"{r['frames']} frames, CPU {r['machine']['cpu']} ({r['machine']['cores']} cores)")
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--impl", choices=IMPLS, default="both", help="sb3, ours, or both one after the other")
    p.add_argument("--algo", choices=ALGOS, default="ppo")
    p.add_argument("--frames", type=int, default=512_000, help="a multiple of 2048 (default: the v1 budget)")
    p.add_argument("--seed", type=int, default=100, help="the training seed of both (v1's seeds are 100-104)")
    p.add_argument("--success-end", choices=SUCCESS_ENDS, default="absorbing")
    p.add_argument("--frames-per-epoch", type=int, default=FRAMES_PER_EPOCH,
                   help="our collector.frames_per_epoch and SB3's n_steps (default 2048, the recipes')")
    p.add_argument("--episodes", type=int, default=400, help="evaluation episodes per density level")
    p.add_argument("--eval-workers", type=int, default=1)
    p.add_argument("--out", default=DEFAULT_OUT, help=f"parent folder (default {DEFAULT_OUT}, gitignored)")
    p.add_argument("--override", action="append", default=[], help="a Hydra override of our recipe only")
    p.add_argument("--sb3-kwargs", default="{}", help="JSON keyword arguments of SB3's PPO(...) only")
    p.add_argument("--tag", default="", help="a suffix of the pair's folder (e.g. for a targeted experiment)")
    p.add_argument("--summary", metavar="PAIR_DIR", help="print the markdown table of a finished pair and exit")
    p.add_argument("--summary-seeds", metavar="PARENT",
                   help="print the pairs of PARENT/seed<s>/ over their seeds (CIs, the protocol's comparison) and exit")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.summary:
        print(summary_table(args.summary), end="")
        return {}
    if args.summary_seeds:
        print(seeds_table(seeds_summary(args.summary_seeds)), end="")
        return {}
    sb3_kwargs = json.loads(args.sb3_kwargs)
    if not isinstance(sb3_kwargs, dict):
        raise SystemExit(f"error: --sb3-kwargs must be a JSON object, got {args.sb3_kwargs!r}")
    pair_dir = Path(args.out) / f"{args.algo}_{args.success_end}_f{args.frames}{args.tag}" / f"seed{args.seed}"
    impls = ("sb3", "ours") if args.impl == "both" else (args.impl,)
    from dsmop_torchrl.machine import cpu_model

    pair = {"algo": args.algo, "frames": args.frames, "frames_per_epoch": args.frames_per_epoch, "seed": args.seed, "success_end": args.success_end,
            "episodes": args.episodes, "cpu": cpu_model(), "command": " ".join(sys.argv), "runs": {}}
    pair_path = pair_dir / "pair.json"
    if pair_path.is_file():
        pair["runs"] = json.loads(pair_path.read_text()).get("runs", {})
    for impl in impls:
        out = pair_dir / impl
        c = recipe_config(args.algo, args.frames, args.seed, args.success_end, out, args.episodes, args.eval_workers,
                          args.frames_per_epoch, args.override if impl == "ours" else ())
        print(f"{impl}: training {args.frames} frames, seed {args.seed}, success_end={args.success_end} -> {out}",
              file=sys.stderr, flush=True)
        timing = train_sb3(c, out, sb3_kwargs) if impl == "sb3" else train_ours(c, out)
        pair["runs"][impl] = {**timing, "overrides": args.override if impl == "ours" else [],
                              "sb3_kwargs": sb3_kwargs if impl == "sb3" else {},
                              "levels": level_summary(out / "results.json")}
        pair_dir.mkdir(parents=True, exist_ok=True)
        pair_path.write_text(json.dumps(pair, indent=2) + "\n")
        print(json.dumps({impl: pair["runs"][impl]}, indent=1), flush=True)
    return pair


if __name__ == "__main__":
    main()
