"""Where a checkpoint's deterministic policy fails: the ramp's dead end, or another vehicle.

    python recipes/failure_modes.py reference/dsmop/seed0 reference/crpo/seed0 --level medium --episodes 100

Runs the evaluation protocol's first ``--episodes`` seeds of ``--level`` (the same episodes as
``recipes/evaluate.py``, a prefix of its 400) and sorts every episode into: success; crash into the
obstacle that closes the acceleration lane (the ego never merged); crash with a vehicle on the
ramp / acceleration lane; crash with a vehicle on the main road; other (off-road, time limit).
It also splits the cost of Eq. 14 per episode into its crash part (ego + other vehicles' crash
indicators) and its prohibited-action part (steps with a prohibited action in a restricted zone,
times lambda_c).  A crash into the obstacle costs 1; a crash with a vehicle costs 2 or more.
"""
from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import dsmop_torchrl  # noqa: F401  (registers the env id)
from dsmop_torchrl.checkpoint import checkpoint_path, env_id_from_checkpoint
from dsmop_torchrl.envs.merge_ramp import MAIN_ROAD_EDGES, ACCEL_LANE
from dsmop_torchrl.eval.protocol import (
    CheckpointPolicy, env_config_from_checkpoint, eval_seeds, load_checkpoint, make_eval_env, run_episode,
)

KINDS = ("success", "dead_end", "vehicle_ramp", "vehicle_main_road", "other")


def classify(env, record: dict) -> str:
    """The outcome of the episode ``record`` (of :func:`run_episode`) that just ended in ``env``."""
    if record["success"]:
        return "success"
    if not record["crashed"]:
        return "other"
    u = env.unwrapped
    if any(obj.crashed for obj in u.road.objects):  # road.objects: the obstacle closing the accel lane
        return "dead_end"
    lane = u.vehicle.lane_index
    on_main = lane[:2] in MAIN_ROAD_EDGES and lane != ACCEL_LANE
    return "vehicle_main_road" if on_main else "vehicle_ramp"


def failure_modes(checkpoint: str | Path, level: str = "medium", episodes: int = 100) -> dict:
    """``{"episodes", "rates": {kind: fraction}, "crash_cost", "action_cost"}`` (costs per episode)."""
    policy = CheckpointPolicy(checkpoint)()
    ckpt = load_checkpoint(checkpoint)
    env = make_eval_env(env_config_from_checkpoint(ckpt), level, env_id_from_checkpoint(ckpt))
    counts: Counter = Counter()
    crash_cost = action_cost = 0.0
    try:
        for seed in eval_seeds(level, episodes):
            record = run_episode(env, policy, seed)  # the evaluation protocol's own episode loop
            counts[classify(env, record)] += 1
            crash_cost += record["crash_cost"]
            action_cost += record["cost"] - record["crash_cost"]
    finally:
        env.close()
    return {"episodes": episodes, "rates": {k: counts[k] / episodes for k in KINDS},
            "crash_cost": crash_cost / episodes, "action_cost": action_cost / episodes}


def format_table(rows: list[tuple[str, dict]]) -> str:
    head = ["run", "success", "crash: dead end", "crash: vehicle, ramp", "crash: vehicle, main road", "other",
            "cost: crashes / ep", "cost: actions / ep"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for name, r in rows:
        cells = [f"{100 * r['rates'][k]:.0f}%" for k in KINDS] + [f"{r['crash_cost']:.3f}", f"{r['action_cost']:.3f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> list[tuple[str, dict]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories (checkpoint.pt, else actor.pt) or checkpoint files")
    parser.add_argument("--level", default="medium", choices=("low", "medium", "high"))
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    rows = []
    for run in args.runs:
        try:  # a run directory's checkpoint.pt, else its actor.pt (reference/ ships actor exports only)
            ckpt = checkpoint_path(run)
        except FileNotFoundError as err:
            parser.error(str(err))
        rows.append((str(run), failure_modes(ckpt, args.level, args.episodes)))
    print(f"{args.level} density, the first {args.episodes} evaluation seeds, deterministic policy:\n")
    print(format_table(rows))
    return rows


if __name__ == "__main__":
    main()
