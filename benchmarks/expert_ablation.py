"""The privileged expert on v0, on v1, and on v1 with one v0 -> v1 difference undone at a time.

    python benchmarks/expert_ablation.py --episodes 100 [--level high] [--workers 1]

Prints a markdown table (docs/environment.md, "v0 -> v1"): success, crash and timeout rates, the
average cost and its C_action part, the mean speed.  The episodes are the first ``--episodes``
evaluation episodes of the level (the Table I seeds), so the rows are paired.
"""
from __future__ import annotations

import argparse

from dsmop_torchrl.envs import DENSITY_LEVELS, ENV_ID_V0, ENV_ID_V1
from dsmop_torchrl.envs.merge_ramp import V1_TARGET_SPEEDS
from dsmop_torchrl.eval import evaluate
from dsmop_torchrl.eval.expert import GapAcceptanceExpert

V0_SPEEDS = {"action": {"type": "DiscreteMetaAction", "target_speeds": [20.0, 25.0, 30.0]}}
V1_SPEEDS = {"action": {"type": "DiscreteMetaAction", "target_speeds": list(V1_TARGET_SPEEDS)}}
ROWS = (
    ("v0", ENV_ID_V0, {}),
    ("v0 + v1 target speeds", ENV_ID_V0, V1_SPEEDS),
    ("v1 with v0 target speeds", ENV_ID_V1, V0_SPEEDS),
    ("v1 with action-label C_action", ENV_ID_V1, {"prohibited_maneuvers": "action_label"}),
    ("v1 without ramp_min_speed", ENV_ID_V1, {"ramp_min_speed": 0.0}),
    ("v1 without lane_change_lock", ENV_ID_V1, {"lane_change_lock": False}),
    ("v1", ENV_ID_V1, {}),
)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--level", default="high", choices=list(DENSITY_LEVELS))
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    print(f"| scenario (expert, {args.level} density, {args.episodes} episodes) | success | crash | timeout "
          "| avg cost | C_action part | mean speed [m/s] |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, env_id, config in ROWS:
        r = evaluate(GapAcceptanceExpert(), config, levels=[args.level], episodes=args.episodes, env_id=env_id,
                     workers=args.workers, return_episodes=True)
        m, episodes = r["levels"][args.level], r["episodes"][args.level]
        action_cost = sum(e["cost"] - e["crash_cost"] for e in episodes) / len(episodes)
        print(f"| {name} | {m['success_rate']:.2f} | {m['crash_rate']:.2f} | {m['timeout_rate']:.2f} "
              f"| {m['avg_cost']:.3f} | {action_cost:.3f} | {m['mean_speed']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
