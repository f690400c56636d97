"""What ``collector.envs_per_worker`` does to a training batch: collection speed and the episodes in it.

Here every epoch starts fresh episodes from its own seed (``train.loop.start_episodes``; the recipes do so
at the epochs a resume can start from, and carry episodes on between them). With N episode
slots per worker each slot runs ``frames_per_epoch / (workers * N)`` steps per epoch, and the episode
still running at the end is cut: its frames are trained on (bootstrapped), but it is not a finished
episode, so the episode statistics of the batch, the constraint estimate J among them, only see the
episodes that ended. Long episodes (successes, time-outs) are more likely to be cut than short ones
(crashes), so a large N biases them. This script measures the effect with a trained actor acting as
in training (sampled actions), the same epochs and seeds for every N:

    OMP_NUM_THREADS=1 python benchmarks/envs_per_worker.py                          # ~3 min
    OMP_NUM_THREADS=1 python benchmarks/envs_per_worker.py --envs 1 8 --epochs 20 --actor <run>/actor.pt

Per N: collection frames/s (the collector's own loop, one process), the finished episodes per epoch,
their success rate, crash ratio, episodic cost and length (means over all epochs' finished
episodes, as ``train/*`` logs them), and the share of frames that belong to cut episodes.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_ACTOR = ROOT / "reference" / "v1" / "dsmop_e100" / "seed0" / "actor.pt"


def cut_share(batch) -> float:
    """The share of frames after the last finished episode of each slot (all of it if none ended)."""
    import torch

    done = batch["next", "done"].reshape(-1, batch.shape[-1])  # [slots, T]
    steps = done.shape[-1]
    index = torch.arange(steps).expand_as(done)
    last_end = torch.where(done, index, torch.full_like(index, -1)).max(-1).values  # -1: none ended
    return float((steps - 1 - last_end).sum()) / done.numel()


def measure(n: int, args) -> dict:
    import torch

    from omegaconf import OmegaConf

    from dsmop_torchrl.checkpoint import build_actor, load_checkpoint
    from dsmop_torchrl.grid import load_recipe
    from dsmop_torchrl.train.loop import env_factory, make_collector, start_episodes
    from dsmop_torchrl.train.spec.compose import compose_config
    from dsmop_torchrl.train.metrics import episode_metrics

    torch.set_num_threads(1)
    cfg = compose_config(ROOT / "recipes" / "config", "merge_dsmop",
                         [f"collector.envs_per_worker={n}", "collector.workers=1",
                          f"collector.frames_per_epoch={args.frames}", f"env.density={args.density}"])
    c = load_recipe(ROOT / "recipes", "merge_dsmop").validate(OmegaConf.create(cfg))  # as a run resolves it
    actor = build_actor(load_checkpoint(args.actor), args.actor)
    make_env, _, _ = env_factory(c)
    collector = make_collector(c, make_env, actor)
    batches, seconds = [], 0.0
    try:
        iterator = iter(collector)
        for epoch in range(args.epochs):
            start_episodes(collector, c, epoch)  # what it measures: fresh episodes every epoch
            start = time.perf_counter()
            batches.append(next(iterator))
            seconds += time.perf_counter() - start
    finally:
        collector.shutdown()
    episodes = [float(b["next", "done"].sum()) for b in batches]
    stats = [episode_metrics(b, prefix="") for b in batches]

    def mean_over_episodes(name):  # weighted by each epoch's finished episodes, as one long batch
        total = sum(k for k in episodes)
        return sum(s[name] * k for s, k in zip(stats, episodes) if k) / total if total else float("nan")

    return {"n": n, "fps": args.epochs * args.frames / seconds, "episodes": sum(episodes) / args.epochs,
            **{name: mean_over_episodes(name) for name in ("success_rate", "crash_ratio", "episode_cost",
                                                             "episode_length")},
            "cut_share": sum(cut_share(b) for b in batches) / len(batches)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--frames", type=int, default=2048, help="collector.frames_per_epoch")
    parser.add_argument("--density", default="medium")
    parser.add_argument("--actor", type=Path, default=DEFAULT_ACTOR, help="an actor-only export (weights-only load)")
    args = parser.parse_args()
    for n in args.envs:
        if n < 1 or args.frames % (2 * n):
            parser.error(f"--envs: each N must be >= 1 and divide --frames / 2 ({args.frames // 2}), got {n}")
    print(f"actor {args.actor}; {args.epochs} epochs x {args.frames} frames, 1 worker, density {args.density}, "
          f"epoch seeds as in training (seed 0)\n")
    print("| envs per worker | collection frames/s | x N=1 | finished episodes per epoch | success | crash | "
          "episodic cost | episode length | frames in cut episodes |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    base = None
    for n in args.envs:
        r = measure(n, args)
        base = base or r["fps"]
        print(f"| {n} | {r['fps']:.1f} | {r['fps'] / base:.2f} | {r['episodes']:.1f} | {r['success_rate']:.3f} | "
              f"{r['crash_ratio']:.3f} | {r['episode_cost']:.3f} | {r['episode_length']:.1f} | "
              f"{r['cut_share']:.3f} |", flush=True)


if __name__ == "__main__":
    main()
