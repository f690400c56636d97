"""Evaluate a checkpoint with the Table I protocol, or aggregate evaluations over training seeds.

    python recipes/evaluate.py outputs/dsmop/seed0/checkpoint.pt              # 400 episodes x 3 levels
    python recipes/evaluate.py outputs/dsmop/seed0 --episodes 50 --levels high --workers 2
    python recipes/evaluate.py reference/dsmop/seed0 --out outputs/eval/dsmop   # a shipped actor
    python recipes/evaluate.py --aggregate outputs/dsmop/seed*/results.json --name DSMOP --out outputs/dsmop
    python recipes/evaluate.py --expert --env-id dsmop/MergeRamp-v1 --out outputs/expert_v1
    python recipes/evaluate.py outputs/dsmop/seed0 --sampled --out outputs/eval/dsmop_sampled/seed0

``--sampled`` evaluates the *sampled* policy (the one training collects with) instead of the
deterministic one: each action is drawn from the actor's probabilities at a uniform that is a hash of
the observation (``dsmop_torchrl.eval.checkpoint_policy.coupled_uniform``; ``--salt`` varies it), so the same
seeds give the same episodes on any worker. Discrete actors only. results.json records
``protocol.deterministic: false`` (so ``--out`` is required); ``--aggregate`` refuses to mix the two kinds. It is not the
Table I protocol: it measures how much of a method's gap is its argmax.

``--expert`` evaluates the privileged gap-acceptance expert (``dsmop_torchrl.eval.expert``, no
checkpoint) on ``--env-id``: the ceiling row "Expert (privileged)" of Table I.  A checkpoint is
evaluated on the env of its env spec (``dsmop_torchrl.checkpoint``): its gymnasium id and env config.

Evaluation writes ``results.json`` (levels -> metrics, plus the checkpoint path, algo, epoch,
frames, the seeds and episodes) and ``results.md`` (a markdown table row) into ``--out`` (default:
the checkpoint's directory, refused if it already holds a results.json, e.g. a shipped
``reference/`` run: give ``--out``).  The env config is the env spec's (the run's env config with the
utility and cost settings of its reward config); each level's density range replaces the training one.  Seeds: ``dsmop_torchrl.eval.protocol``.

``--aggregate`` reads several ``results.json`` (one per training seed) and writes the
mean ± std over them to ``results.json`` / ``results.md`` in ``--out``.

``--out`` is checked before any episode runs: a file there, or a directory that cannot be written,
exits with status 2 at once.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from dsmop_torchrl.checkpoint import (
    checkpoint_path,
    env_config_from_checkpoint,
    env_id_from_checkpoint,
    load_checkpoint,
)
from dsmop_torchrl.envs import DENSITY_LEVELS, ENV_ID_V1, ENV_IDS
from dsmop_torchrl.eval import (
    DEFAULT_ENVS_PER_WORKER,
    DEFAULT_EPISODES,
    aggregate_runs,
    evaluate,
    format_markdown_table,
    write_results,
)
from dsmop_torchrl.eval.checkpoint_policy import CheckpointPolicy
from dsmop_torchrl.train.spec.resolve import check_output_dir


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", nargs="?",
                        help="checkpoint or actor export (actor.pt), or a directory holding checkpoint.pt or actor.pt")
    parser.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="episodes per level (default 400)")
    parser.add_argument("--levels", nargs="+", default=list(DENSITY_LEVELS), choices=list(DENSITY_LEVELS))
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: all cores)")
    parser.add_argument("--max-steps", type=int, default=None, help="cap on the steps of an episode")
    parser.add_argument("--envs-per-worker", type=int, default=DEFAULT_ENVS_PER_WORKER,
                        help=f"episodes each worker steps together with the batched simulator (default "
                             f"{DEFAULT_ENVS_PER_WORKER}; 1: one at a time; the results do not depend on it)")
    parser.add_argument("--out", default=None, help="output directory (default: the checkpoint's directory)")
    parser.add_argument("--name", default=None, help="row name in results.md (default: the checkpoint's algo)")
    parser.add_argument("--env-override", default=None, metavar="JSON",
                        help='JSON dict of env config keys to override, e.g. \'{"xi": [1, 1, 1]}\'')
    parser.add_argument("--sampled", action="store_true",
                        help="evaluate the sampled policy instead of the deterministic one (discrete actors; "
                             "not the Table I protocol)")
    parser.add_argument("--salt", default="", help="with --sampled: a string that varies the draws (default empty)")
    parser.add_argument("--aggregate", nargs="+", default=None, metavar="RESULTS_JSON",
                        help="aggregate these results.json files (mean ± std) instead of evaluating")
    parser.add_argument("--expert", action="store_true",
                        help="evaluate the privileged gap-acceptance expert (no checkpoint) on --env-id")
    parser.add_argument("--env-id", default=None, choices=sorted(ENV_IDS),
                        help=f"scenario of --expert (default {ENV_ID_V1}); a checkpoint uses its own")
    args = parser.parse_args(argv)
    if sum((args.checkpoint is not None, args.aggregate is not None, args.expert)) != 1:
        parser.error("give exactly one of a checkpoint, --aggregate RESULTS_JSON ... or --expert")
    if args.env_id is not None and not args.expert:
        parser.error("--env-id goes with --expert; a checkpoint is evaluated on the env id it was trained on")
    if args.expert and args.out is None:
        parser.error("--expert needs --out")
    if args.aggregate is not None and args.out is None:
        parser.error("--aggregate needs --out")
    if (args.sampled or args.salt) and args.checkpoint is None:
        parser.error("--sampled and --salt go with a checkpoint")
    if args.salt and not args.sampled:
        parser.error("--salt goes with --sampled")
    if args.sampled and args.out is None:
        parser.error("--sampled needs --out (a run directory's results.json is the deterministic protocol's)")
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    return args


def writable_out(out: str | os.PathLike) -> Path:
    """The output directory, created and proven writable now: a file there, or a directory that
    cannot be written, is refused before the evaluation, not after it (``ValueError``)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} is a file, not a directory")
    return check_output_dir(out, "--out")  # a ConfigError, which is a ValueError


def _read_results(path: str) -> dict:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"results file not found: {p}")
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("levels"), dict):
        raise ValueError(f"{p}: no 'levels' mapping; is it a results.json of recipes/evaluate.py?")
    return data


def run_aggregate(args: argparse.Namespace) -> dict:
    runs = [_read_results(p) for p in args.aggregate]
    writable_out(args.out)
    agg = aggregate_runs(runs)
    name = args.name or runs[0].get("name", "method")
    agg["runs"] = [{"results": str(Path(p).resolve()), "checkpoint": r.get("checkpoint"), "seed": r.get("seed"),
                    "algo": r.get("algo")} for p, r in zip(args.aggregate, runs)]
    json_path, md_path = write_results(agg, args.out, name)
    print(format_markdown_table([(name, agg)]), end="")
    print(f"wrote {json_path} and {md_path}")
    return agg


def _env_override(args: argparse.Namespace) -> dict:
    if not args.env_override:
        return {}
    try:
        override = json.loads(args.env_override)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--env-override is not valid JSON: {exc}") from exc
    if not isinstance(override, dict):
        raise ValueError(f"--env-override must be a JSON object, got {args.env_override!r}")
    return override


def run_expert(args: argparse.Namespace) -> dict:
    from dsmop_torchrl.eval.expert import GapAcceptanceExpert

    env_id = args.env_id or ENV_ID_V1
    name = args.name or "Expert (privileged)"
    writable_out(args.out)
    t0 = time.perf_counter()
    results = evaluate(GapAcceptanceExpert(), _env_override(args), levels=tuple(args.levels),
                       episodes=args.episodes, workers=args.workers, max_steps=args.max_steps, env_id=env_id,
                       envs_per_worker=args.envs_per_worker)
    wall = time.perf_counter() - t0
    json_path, md_path = write_results(
        results, args.out, name, algo="expert", env_id=env_id, episodes=args.episodes,
        seeds={level: m["seeds"] for level, m in results["levels"].items()}, workers=args.workers,
        wall_s=round(wall, 2),
    )
    print(format_markdown_table([(name, results)]), end="")
    print(f"wrote {json_path} and {md_path} ({wall:.1f} s)")
    return results


def run_evaluate(args: argparse.Namespace) -> dict:
    ckpt_path = checkpoint_path(args.checkpoint)  # a directory: its checkpoint.pt, else its actor.pt
    ckpt = load_checkpoint(ckpt_path)  # weights-only
    env_config = env_config_from_checkpoint(ckpt)
    env_config.update(_env_override(args))
    config = ckpt["config"]
    env_id = env_id_from_checkpoint(ckpt)
    name = args.name or (str(ckpt["algo"]) + (" (sampled)" if args.sampled else ""))
    out = Path(args.out) if args.out else ckpt_path.parent
    if not args.out and (out / "results.json").exists():
        # e.g. reference/<run>/seed0: a default must never overwrite what ships
        raise ValueError(f"{out / 'results.json'} exists; pass --out (the same directory to replace it)")
    writable_out(out)
    t0 = time.perf_counter()
    policy = CheckpointPolicy(str(ckpt_path), sampled=args.sampled, salt=args.salt.encode())
    results = evaluate(policy, env_config,
                       levels=tuple(args.levels), episodes=args.episodes, workers=args.workers,
                       max_steps=args.max_steps, env_id=env_id, envs_per_worker=args.envs_per_worker)
    wall = time.perf_counter() - t0
    json_path, md_path = write_results(
        results, out, name, checkpoint=ckpt_path, algo=ckpt["algo"], epoch=ckpt.get("epoch"),
        frames=ckpt.get("frames"), seed=config.get("seed"), env_id=env_id, episodes=args.episodes,
        seeds={level: m["seeds"] for level, m in results["levels"].items()},
        workers=args.workers, wall_s=round(wall, 2),
    )
    print(format_markdown_table([(name, results)]), end="")
    print(f"wrote {json_path} and {md_path} ({wall:.1f} s)")
    return results


def main(argv=None) -> dict:
    args = parse_args(argv)
    try:
        if args.expert:
            return run_expert(args)
        return run_aggregate(args) if args.aggregate is not None else run_evaluate(args)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
