"""cProfile of the merge-ramp simulation at high density: where a step's time goes (docs/performance.md).

    OMP_NUM_THREADS=1 python benchmarks/profile_sim.py                 # the raw gymnasium env, 2000 steps
    OMP_NUM_THREADS=1 python benchmarks/profile_sim.py --batched 8     # MergeRampBatchEnv(8), 300 batched steps

Actions come from a fixed linear map of the observation (deterministic, so every run profiles the
same episodes). Prints the top functions by internal time (raw) or cumulative time (batched).
cProfile inflates Python-call-heavy code, so read shares, not absolute times.
"""
from __future__ import annotations

import argparse
import cProfile
import pstats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batched", type=int, default=0, help="profile MergeRampBatchEnv with this many episodes")
    parser.add_argument("--steps", type=int, default=None, help="default: 2000 raw / 300 batched")
    parser.add_argument("--top", type=int, default=30)
    args = parser.parse_args()
    import numpy as np
    import torch

    torch.set_num_threads(1)
    weights = np.random.default_rng(0).normal(size=(45, 5))
    profile = cProfile.Profile()
    if args.batched:
        from dsmop_torchrl.envs import make_merge_env

        w = torch.as_tensor(weights, dtype=torch.float32)

        def policy(td):
            td["action"] = torch.nn.functional.one_hot((td["observation"].flatten(-2) @ w).argmax(-1), 5)
            return td

        env = make_merge_env("high", env_id="dsmop/MergeRamp-v1", seed=0, num_envs=args.batched)
        env.rollout(20, policy, break_when_any_done=False)
        profile.enable()
        env.rollout(args.steps or 300, policy, break_when_any_done=False)
        profile.disable()
        order = "cumulative"
    else:
        import gymnasium

        from dsmop_torchrl.envs import DENSITY_LEVELS, register_envs

        register_envs()
        env = gymnasium.make("dsmop/MergeRamp-v1", config={"density_range": DENSITY_LEVELS["high"]})
        obs, _ = env.reset(seed=1)
        profile.enable()
        for _ in range(args.steps or 2000):
            obs, _, terminated, truncated, _ = env.step(int(np.argmax(obs.reshape(-1) @ weights)))
            if terminated or truncated:
                obs, _ = env.reset()
        profile.disable()
        order = "tottime"
    pstats.Stats(profile).sort_stats(order).print_stats(args.top)


if __name__ == "__main__":
    main()
