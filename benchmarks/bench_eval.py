"""The evaluation protocol with the batched simulator (``evaluate(envs_per_worker=N)``) against one
episode at a time (``envs_per_worker=1``), side by side in one run, on a shipped actor.

Each round evaluates the same episodes (the protocol's fixed seeds of ``--level``) once per setting,
in alternating order, in this process, one thread, no workers, after a 2-episode warm-up of each; the table gives each setting's median
episodes/s and the ratio is the median of the per-round ratios. The records of every setting are
compared with those of ``envs_per_worker=1``: the benchmark fails if they differ.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_eval.py                      # reference/v1/dsmop/seed0, 48 high-density episodes
    OMP_NUM_THREADS=1 python benchmarks/bench_eval.py --sizes 1 4 16 --episodes 96 --rounds 3
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, default=ROOT / "reference" / "v1" / "dsmop" / "seed0",
                        help="a run directory holding actor.pt (or the actor.pt itself)")
    parser.add_argument("--level", default="high")
    parser.add_argument("--episodes", type=int, default=48)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 16], help="envs_per_worker settings (1 first)")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    if args.sizes[0] != 1:
        parser.error("--sizes must start with 1 (the one-at-a-time reference)")

    import torch

    from dsmop_torchrl.checkpoint import env_config_from_checkpoint, env_id_from_checkpoint, load_checkpoint
    from dsmop_torchrl.eval import evaluate
    from dsmop_torchrl.eval.checkpoint_policy import CheckpointPolicy

    torch.set_num_threads(1)
    path = args.run / "actor.pt" if args.run.is_dir() else args.run
    ckpt = load_checkpoint(str(path))
    kwargs = dict(env_config=env_config_from_checkpoint(ckpt), levels=(args.level,), episodes=args.episodes,
                  env_id=env_id_from_checkpoint(ckpt), return_episodes=True)
    print(f"{path}, {args.episodes} {args.level}-density episodes, {args.rounds} rounds, 1 thread, no workers; "
          f"load average {os.getloadavg()[0]:.1f}", flush=True)
    for n in args.sizes:  # warm-up (imports, first env and actor builds), not timed
        evaluate(CheckpointPolicy(str(path)), envs_per_worker=n, **{**kwargs, "episodes": min(2, args.episodes)})
    rates = {n: [] for n in args.sizes}
    reference = None
    for r in range(args.rounds):
        for n in (args.sizes if r % 2 == 0 else args.sizes[::-1]):
            start = time.perf_counter()
            result = evaluate(CheckpointPolicy(str(path)), envs_per_worker=n, **kwargs)
            seconds = time.perf_counter() - start
            rates[n].append(args.episodes / seconds)
            episodes = result["episodes"][args.level]
            if n == 1 and reference is None:
                reference = episodes
            elif reference is not None and episodes != reference:
                raise SystemExit(f"envs_per_worker={n}: the records differ from one at a time")
            print(f"  round {r}, envs_per_worker={n:<3} {rates[n][-1]:7.2f} episodes/s  ({seconds:.1f} s)", flush=True)
    print("\n| envs_per_worker | episodes/s (median) | x one at a time (median of rounds) |")
    print("|---:|---:|---:|")
    for n in args.sizes:
        ratio = statistics.median(a / b for a, b in zip(rates[n], rates[1]))
        print(f"| {n} | {statistics.median(rates[n]):.2f} | {ratio:.2f} |")
    print("\nrecords: equal to one at a time for every setting")


if __name__ == "__main__":
    main()
