"""Env steps/s of the batched simulator against the serial per-episode path (issue 12).

    OMP_NUM_THREADS=1 python benchmarks/bench_batched_sim.py                  # raw envs, high density
    OMP_NUM_THREADS=1 python benchmarks/bench_batched_sim.py --torchrl        # through MergeRampBatchEnv

For N = 1, 4, 16 episodes: "serial" steps N gymnasium envs one after another with ``env.step`` (the
default ``fast_simulation=True`` FastRoad, i.e. today's training path), "batched" steps the same N
envs' episodes with one ``BatchedMergeSim.step`` per decision step.  Every configuration runs on its
own envs, seeded alike, with the same seeded random actions; an episode that ends is reset (inside
the timed region).  The configurations are interleaved round by round on one core; the first round
is a warm-up and is not counted.  Prints env steps/s (episode-steps per second) per configuration,
and the ratios batched-N16 / serial-N1 and batched-N16 / batched-N1 (the largest and smallest N of
``--sizes``; each N between against batched-N1 too):

    OMP_NUM_THREADS=1 python benchmarks/bench_batched_sim.py --sizes 1 16 32 64   # the width (issue 39)
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np


def _make_raw(n: int, density: str, env_id: str, seed: int):
    import gymnasium

    from dsmop_torchrl.envs import DENSITY_LEVELS, register_envs

    register_envs()
    envs = [gymnasium.make(env_id, config={"density_range": DENSITY_LEVELS[density]}).unwrapped for _ in range(n)]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    return envs


class RawRunner:
    def __init__(self, mode: str, n: int, density: str, env_id: str, seed: int) -> None:
        from dsmop_torchrl.envs.batched_sim import BatchedMergeSim

        self.envs = _make_raw(n, density, env_id, seed)
        self.sim = BatchedMergeSim(self.envs) if mode == "batched" else None
        self.rng = np.random.default_rng(seed)
        self.n = n

    def run(self, steps: int) -> int:
        envs, n = self.envs, self.n
        for _ in range(steps):
            actions = self.rng.integers(0, 5, n).tolist()
            if self.sim is not None:
                results = self.sim.step(actions)
            else:
                results = [env.step(a) for env, a in zip(envs, actions)]
            for env, (_, _, terminated, truncated, _) in zip(envs, results):
                if terminated or truncated:
                    env.reset()
        return steps * n


class TorchRLRunner:
    def __init__(self, mode: str, n: int, density: str, env_id: str, seed: int) -> None:
        import torch

        from dsmop_torchrl.envs.batched import MergeRampBatchEnv

        self.env = MergeRampBatchEnv(n, density, env_id=env_id, simulator=mode)
        self.env.set_seed(seed)
        self.gen = torch.Generator().manual_seed(seed)
        self.td = self.env.reset()
        self.n = n

    def run(self, steps: int) -> int:
        import torch

        env, td = self.env, self.td
        for _ in range(steps):
            a = torch.randint(0, 5, (self.n,), generator=self.gen)
            td["action"] = torch.nn.functional.one_hot(a, 5)
            _, td = env.step_and_maybe_reset(td)
        self.td = td
        return steps * self.n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--density", default="high")
    parser.add_argument("--env-id", default="dsmop/MergeRamp-v1")
    parser.add_argument("--episode-steps", type=int, default=1600,
                        help="episode-steps per configuration per round (N * decision steps)")
    parser.add_argument("--rounds", type=int, default=4, help="timed rounds (after one warm-up round)")
    parser.add_argument("--torchrl", action="store_true", help="measure through MergeRampBatchEnv")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    runner_cls = TorchRLRunner if args.torchrl else RawRunner
    configs = [(mode, n) for mode in ("serial", "batched") for n in args.sizes]
    runners = {c: runner_cls(c[0], c[1], args.density, args.env_id, args.seed) for c in configs}
    totals = {c: [0, 0.0] for c in configs}
    for r in range(args.rounds + 1):
        for c in configs:
            steps = max(1, args.episode_steps // c[1])
            t0 = time.perf_counter()
            done = runners[c].run(steps)
            elapsed = time.perf_counter() - t0
            if r > 0:  # round 0 is the warm-up
                totals[c][0] += done
                totals[c][1] += elapsed
    rate = {c: totals[c][0] / totals[c][1] for c in configs}
    print(f"{'path':8} {'N':>3} {'env steps/s':>12}   ({'torchrl MergeRampBatchEnv' if args.torchrl else 'raw envs'}, "
          f"{args.env_id}, density {args.density}, {args.rounds} rounds x {args.episode_steps} episode-steps, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, {platform.processor() or platform.machine()})")
    for c in configs:
        print(f"{c[0]:8} {c[1]:>3} {rate[c]:12.1f}")
    top = max(args.sizes)
    lo = min(args.sizes)
    print(f"batched-N{top} / serial-N{lo}: {rate[('batched', top)] / rate[('serial', lo)]:.2f}x")
    print(f"batched-N{top} / batched-N{lo}: {rate[('batched', top)] / rate[('batched', lo)]:.2f}x")
    print(f"batched-N{top} / serial-N{top}: {rate[('batched', top)] / rate[('serial', top)]:.2f}x")
    for n in sorted(args.sizes)[1:-1]:  # the sizes between, against batched-N{lo} (issue 39: the width's gain)
        print(f"batched-N{n} / batched-N{lo}: {rate[('batched', n)] / rate[('batched', lo)]:.2f}x")


if __name__ == "__main__":
    main()
