"""How fast a policy drives: the distribution of the ego's speed over its evaluation episodes.

    python recipes/speed_profile.py reference/ppo_lag/seed0 --level high --episodes 100
    python recipes/speed_profile.py --expert --env-id dsmop/MergeRamp-v1 --level high

Prints the share of decision steps in 5 m/s bins centred on the MDP target speeds (0, 5, ..., 30)
and the share of the single most common bin.  A policy "pinned" to one target speed has nearly all
its steps in one bin (every learned policy on v0 drove at the 20 m/s floor).  The episodes are the
first ``--episodes`` evaluation episodes of the level (the Table I seeds), run by the protocol's own
``run_episode``; the speed is read from the simulator at each decision.
"""
from __future__ import annotations

import argparse

import numpy as np

from dsmop_torchrl.checkpoint import env_config_from_checkpoint, env_id_from_checkpoint, load_checkpoint
from dsmop_torchrl.envs import DENSITY_LEVELS, ENV_ID_V1, ENV_IDS
from dsmop_torchrl.eval.checkpoint_policy import CheckpointPolicy
from dsmop_torchrl.eval.protocol import eval_seeds, make_eval_env, run_episode

BIN_CENTRES = np.arange(0.0, 31.0, 5.0)


class SpeedRecorder:
    """Wraps a policy; records the ego's speed at every decision (a privileged read of the env)."""

    def __init__(self, policy) -> None:
        self.policy, self.env, self.speeds = policy, None, []

    def bind_env(self, env) -> None:
        self.env = env.unwrapped
        bind = getattr(self.policy, "bind_env", None)
        if bind is not None:
            bind(env)

    def __call__(self, obs):
        self.speeds.append(float(self.env.vehicle.speed))
        return self.policy(obs)


def speed_histogram(speeds) -> dict:
    """``{"bins": {centre: share}, "top_share": share of the most common bin, "mean", "std"}``."""
    speeds = np.asarray(speeds, dtype=np.float64)
    if speeds.size == 0:
        raise ValueError("no speeds recorded")
    idx = np.clip(np.rint(speeds / 5.0), 0, len(BIN_CENTRES) - 1).astype(int)
    shares = np.bincount(idx, minlength=len(BIN_CENTRES)) / speeds.size
    return {"bins": {float(c): float(s) for c, s in zip(BIN_CENTRES, shares)}, "top_share": float(shares.max()),
            "mean": float(speeds.mean()), "std": float(speeds.std())}


def speed_profile(policy, env_config: dict, env_id: str, level: str, episodes: int) -> dict:
    recorder = SpeedRecorder(policy)
    env = make_eval_env(env_config, level, env_id)
    try:
        for seed in eval_seeds(level, episodes):
            run_episode(env, recorder, seed)
    finally:
        env.close()
    return speed_histogram(recorder.speeds)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", nargs="?", help="checkpoint, actor export or run directory")
    parser.add_argument("--expert", action="store_true", help="the privileged expert instead of a checkpoint")
    parser.add_argument("--env-id", default=ENV_ID_V1, choices=sorted(ENV_IDS), help="scenario of --expert")
    parser.add_argument("--level", default="high", choices=list(DENSITY_LEVELS))
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args(argv)
    if (args.checkpoint is None) == (not args.expert):
        parser.error("give a checkpoint or --expert")
    if args.expert:
        from dsmop_torchrl.eval.expert import GapAcceptanceExpert

        policy, env_config, env_id, name = GapAcceptanceExpert()(), {}, args.env_id, "expert"
    else:
        ckpt = load_checkpoint(args.checkpoint)
        policy = CheckpointPolicy(args.checkpoint)()
        env_config, env_id, name = env_config_from_checkpoint(ckpt), env_id_from_checkpoint(ckpt), args.checkpoint
    profile = speed_profile(policy, env_config, env_id, args.level, args.episodes)
    bins = " ".join(f"{int(c)}:{s:.2f}" for c, s in profile["bins"].items())
    print(f"{name} on {env_id}, {args.level}, {args.episodes} episodes: share of steps per speed bin [m/s] {bins}; "
          f"most common bin {profile['top_share']:.2f}; mean {profile['mean']:.1f} ± {profile['std']:.1f} m/s")
    return profile


if __name__ == "__main__":
    main()
