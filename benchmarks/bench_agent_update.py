"""The recipes' whole ``agent.update(batch)`` (critics, losses, optimizer, policy step), this checkout
against another git revision, side by side in one run.

For each algorithm (``--algos``: ``ppo`` is ``recipes/merge_baselines.py algo=ppo``, the others
``recipes/merge_dsmop.py algo=<name>``) and each of the two code versions, a fresh subprocess
imports that version (``PYTHONPATH`` = its tree; the other version's is a temporary ``git worktree``
of ``--against``), builds the recipe's agent from its default config at seed 0, collects one
``--frames`` batch with the recipe's env (``collector.envs_per_worker`` episodes, the batched
simulator where the recipe uses it) and times ``--updates`` updates on copies of that batch, the
agent and actor restored to their built state before each one (outside the timed region), so every
update does the same work. The table gives the median update per version; the ratio (this checkout
/ ``--against``) is the median of the per-round ratios, and the rounds alternate which version runs
first, so a load change moves both sides alike.

``--clock cpu`` times each update by the process's CPU time (``time.process_time``: all its threads)
instead of the wall clock: on a machine other work shares, a run that waits for a core is not
charged for the wait, so the two versions' times move less with the load (what they still share,
caches and memory bandwidth, moves both). With more than one thread it sums the threads' time.

Not timed: start-up, imports, the collection. One CPU thread (``OMP_NUM_THREADS=1``,
``torch.set_num_threads(1)``) in every subprocess, unless ``--threads`` (this checkout's) or
``--against-threads`` (the other version's; default ``--threads``) give another count, as the
recipes' ``threads`` setting gives their update.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_agent_update.py --against 33b74fa            # ~4 min
    OMP_NUM_THREADS=1 python benchmarks/bench_agent_update.py --against HEAD~3 --algos dsmop --rounds 5
    OMP_NUM_THREADS=1 python benchmarks/bench_agent_update.py --against e30719b --threads 2 --against-threads 1
    OMP_NUM_THREADS=1 python benchmarks/bench_agent_update.py --against 8004f50 --algos dsmop --clock cpu
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worker(root: Path, algo: str, frames: int, updates: int, threads: int = 1, clock: str = "wall") -> list[float]:
    """Seconds of each of ``updates`` updates of ``algo``'s agent, as the tree at ``root`` builds it."""
    sys.path[:0] = [str(root / "recipes"), str(root)]
    import torch
    from hydra import compose, initialize_config_dir

    import dsmop_torchrl
    from dsmop_torchrl.train.loop import env_factory

    if not Path(dsmop_torchrl.__file__).resolve().is_relative_to(root.resolve()):
        raise RuntimeError(f"imported {dsmop_torchrl.__file__}, not the tree at {root}")
    torch.set_num_threads(threads)
    name, overrides = ("merge_baselines", ["algo=ppo"]) if algo == "ppo" else ("merge_dsmop", [f"algo={algo}"])
    recipe = __import__(name)
    with initialize_config_dir(config_dir=str(root / "recipes" / "config"), version_base=None):
        cfg = compose(config_name=name, overrides=[*overrides, f"collector.frames_per_epoch={frames}"])
    c = recipe.validate(cfg)
    torch.manual_seed(0)
    make_env, obs_shape, action_spec = env_factory(c)
    parts = recipe.build(c, obs_shape, action_spec)
    agent, actor = parts["agent"], parts["actor"]
    env = make_env()
    env.set_seed(0)
    with torch.no_grad():
        batch = env.rollout(frames // env.batch_size.numel(), actor, break_when_any_done=False)
    env.close()
    agent_state, actor_state = copy.deepcopy(agent.state_dict()), copy.deepcopy(actor.state_dict())
    now = time.perf_counter if clock == "wall" else time.process_time
    times = []
    for k in range(updates + 1):  # the first is a warm-up
        agent.load_state_dict(copy.deepcopy(agent_state))
        actor.load_state_dict(actor_state)
        work = batch.clone()
        torch.manual_seed(k)
        start = now()
        agent.update(work)
        if k:
            times.append(now() - start)
    return times


def run_worker(root: Path, algo: str, args, threads: int = 1) -> float:
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(root), "--algos", algo,
           "--frames", str(args.frames), "--updates", str(args.updates), "--threads", str(threads),
           "--clock", args.clock]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    if proc.returncode:
        raise RuntimeError(f"{algo} at {root} failed:\n{proc.stderr[-3000:]}")
    times = json.loads(proc.stdout.strip().splitlines()[-1])
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", help="the git revision to compare this checkout with (e.g. a commit)")
    parser.add_argument("--algos", nargs="+", default=["ppo", "dsmop"])
    parser.add_argument("--frames", type=int, default=2048, help="frames of the batch (the recipes' default)")
    parser.add_argument("--updates", type=int, default=5, help="timed updates per subprocess (median taken)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of this checkout's updates")
    parser.add_argument("--against-threads", type=int, default=None,
                        help="torch threads of the other version's updates (default: --threads)")
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                        help="time each update by the wall clock (default) or the process's CPU time")
    parser.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        print(json.dumps(worker(args.worker, args.algos[0], args.frames, args.updates, args.threads, args.clock)))
        return
    args.against_threads = args.threads if args.against_threads is None else args.against_threads
    if min(args.threads, args.against_threads) < 1:
        parser.error("--threads and --against-threads must be >= 1")
    if not args.against:
        parser.error("--against REV is required (the revision to compare this checkout with)")
    rev = subprocess.run(["git", "rev-parse", "--short", args.against], cwd=ROOT, capture_output=True, text=True)
    if rev.returncode:
        parser.error(f"--against {args.against!r} is not a git revision here: {rev.stderr.strip()}")
    head = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        other = Path(tmp) / "against"
        subprocess.run(["git", "worktree", "add", "--detach", "-q", str(other), args.against], cwd=ROOT, check=True)
        try:
            versions = {f"this checkout ({head}), {args.threads} thr": ROOT,
                        f"--against {rev.stdout.strip()}, {args.against_threads} thr": other}
            threads = dict(zip(versions, (args.threads, args.against_threads)))
            names = list(versions)
            print(f"{args.frames}-frame batch, {args.updates} timed updates per subprocess, {args.rounds} rounds; "
                  f"threads {args.threads} / {args.against_threads}; {args.clock} clock; "
                  f"load average {os.getloadavg()[0]:.1f}", flush=True)
            medians = {(a, v): [] for a in args.algos for v in names}
            for r in range(args.rounds):
                for algo in args.algos:
                    for v in (names if r % 2 == 0 else names[::-1]):
                        medians[algo, v].append(run_worker(versions[v], algo, args, threads[v]))
                        print(f"  round {r}, {algo:<16} {v:<36} {medians[algo, v][-1] * 1e3:8.1f} ms", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(other)], cwd=ROOT, check=False)
    print(f"\n| algo | {names[0]}: ms | {names[1]}: ms | ratio (median of rounds) | per-round range |")
    print("|---|---:|---:|---:|---:|")
    for algo in args.algos:
        mine, theirs = medians[algo, names[0]], medians[algo, names[1]]
        ratios = [a / b for a, b in zip(mine, theirs)]
        print(f"| {algo} | {statistics.median(mine) * 1e3:.1f} | {statistics.median(theirs) * 1e3:.1f} | "
              f"{statistics.median(ratios):.2f} | {min(ratios):.2f}-{max(ratios):.2f} |")


if __name__ == "__main__":
    main()
