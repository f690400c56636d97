"""Where a checkpoint's policy fails: the ramp's dead end, or another vehicle; and its prohibited actions.

    python recipes/failure_modes.py reference/dsmop/seed0 reference/crpo/seed0 --level medium --episodes 100

Runs the evaluation protocol's first ``--episodes`` seeds of ``--level`` (the same episodes as
``recipes/evaluate.py``, a prefix of its 400) and sorts every episode into: success; crash into the
obstacle that closes the acceleration lane (the ego never merged); crash with a vehicle on the
ramp / acceleration lane; crash with a vehicle on the main road; other (off-road, time limit).
It also splits the cost of Eq. 14 per episode into its crash part (ego + other vehicles' crash
indicators) and its prohibited-action part (steps with a prohibited action in a restricted zone,
times lambda_c).  A crash into the obstacle costs 1; a crash with a vehicle costs 2 or more.

``--crashes`` adds, for the crashes with a vehicle, where the other vehicle was (alongside: its
centre within one vehicle length of the ego's, else ahead or behind), how many decisions before
the crash the ego's lane last changed, and the two speeds and the ego's target speed at the crash.

``--prohibited`` adds where the prohibited-action cost comes from: the prohibited steps per episode
by zone and kind (v1's behaviour rules, ``MergeRampEnv.prohibited_maneuver``): ``slow`` (slower than
``ramp_min_speed`` on the ramp or the acceleration lane, not speeding up), ``drift`` (towards a
barrier) and ``end zone`` (gaining speed towards the dead end, or too fast to stop before it), and
the share of the episodes with any (v0 judges the action's label: ``action label``).

``--sampled`` runs the sampled policy instead of the deterministic one (``CheckpointPolicy(...,
sampled=True)``: the draws of ``recipes/evaluate.py --sampled``, so the same episodes).
"""
from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import gymnasium as gym

import dsmop_torchrl  # noqa: F401  (registers the env id)
from dsmop_torchrl.checkpoint import checkpoint_path, env_config_from_checkpoint, env_id_from_checkpoint, load_checkpoint
from dsmop_torchrl.envs.geometry import ACCEL_LANE, MAIN_ROAD_EDGES
from dsmop_torchrl.envs.merge_ramp import SPEED_TOL
from dsmop_torchrl.eval.checkpoint_policy import CheckpointPolicy
from dsmop_torchrl.eval.protocol import eval_seeds, make_eval_env, run_episode

KINDS = ("success", "dead_end", "vehicle_ramp", "vehicle_main_road", "other")
#: the kinds of a prohibited step (prohibited_kind)
PROHIBITED_KINDS = ("ramp: slow", "ramp: drift", "accel lane: slow", "accel lane: drift", "end zone", "action label")


def prohibited_kind(info: dict, ramp_min_speed: float, by_behaviour: bool = True) -> str | None:
    """Which rule a step broke (:data:`PROHIBITED_KINDS`), from its info; ``None`` if it broke none.
    Mirrors the order of ``MergeRampEnv.prohibited_maneuver``: the end zone's rule, then the speed,
    then the drift towards a barrier. ``by_behaviour=False`` (v0, ``prohibited_maneuvers=
    "action_label"``: the action's name was prohibited) is ``"action label"``."""
    if not (info["in_zone"] and info["invalid_action"]):
        return None
    zone = info["zone"]
    if not by_behaviour:
        return "action label"
    if zone == "accel_lane_end":
        return "end zone"
    where = "ramp" if zone == "ramp" else "accel lane"
    return f"{where}: slow" if info["speed"] < ramp_min_speed - SPEED_TOL else f"{where}: drift"


class _InfoRecorder(gym.Wrapper):
    """Keeps each step's info (the evaluation loop keeps only the episode's sums)."""

    def __init__(self, env) -> None:
        super().__init__(env)
        self.infos: list[dict] = []

    def reset(self, **kwargs):
        self.infos = []
        return self.env.reset(**kwargs)

    def step(self, action):
        out = self.env.step(action)
        self.infos.append(out[-1])
        return out


def lateral_lane(lane_index) -> str:
    """Which lane across the road: ``main0`` / ``main1``, or ``ramp`` for the on-ramp and the
    acceleration lane it flows into (moving from one edge to the next is not a lane change)."""
    if lane_index[:2] in MAIN_ROAD_EDGES and lane_index != ACCEL_LANE:
        return f"main{lane_index[2]}"
    return "ramp"


def classify(env, record: dict) -> str:
    """The outcome of the episode ``record`` (of :func:`run_episode`) that just ended in ``env``."""
    if record["success"]:
        return "success"
    if not record["crashed"]:
        return "other"
    u = env.unwrapped
    if any(obj.crashed for obj in u.road.objects):  # road.objects: the obstacle closing the accel lane
        return "dead_end"
    return "vehicle_ramp" if lateral_lane(u.vehicle.lane_index) == "ramp" else "vehicle_main_road"


def crash_detail(env, lanes: list) -> dict | None:
    """For an episode that just ended in a crash with a vehicle: the crashed vehicle nearest the ego
    (``dx`` its x minus the ego's, ``where`` alongside / ahead / behind), the decisions since the ego
    last changed lanes (:func:`lateral_lane`; ``lanes``: the lane index at each decision of this
    episode), the ego's and the other's speeds and the ego's target speed. ``None`` for any other
    ending."""
    u = env.unwrapped
    ego = u.vehicle
    others = [v for v in u.road.vehicles if v is not ego and v.crashed]
    if not ego.crashed or not others:
        return None
    other = min(others, key=lambda v: abs(v.position[0] - ego.position[0]))
    dx = float(other.position[0] - ego.position[0])
    since, final = 0, lateral_lane(ego.lane_index)
    for lane in reversed([*lanes, ego.lane_index]):
        if lateral_lane(lane) != final:
            break
        since += 1
    where = "alongside" if abs(dx) < ego.LENGTH else ("ahead" if dx > 0 else "behind")
    return {"dx": dx, "where": where, "decisions_since_lane_change": since - 1, "ego_speed": float(ego.speed),
            "other_speed": float(other.speed), "ego_target_speed": float(getattr(ego, "target_speed", ego.speed))}


def failure_modes(checkpoint: str | Path, level: str = "medium", episodes: int = 100, sampled: bool = False) -> dict:
    """``{"episodes", "rates": {kind: fraction}, "crash_cost", "action_cost", "crashes", "prohibited",
    "episodes_with_prohibited"}`` (costs per episode; ``crashes``: the :func:`crash_detail` of every
    crash with a vehicle; ``prohibited``: prohibited steps per episode, per :data:`PROHIBITED_KINDS`).
    ``sampled``: the sampled policy instead of the deterministic one."""
    policy = CheckpointPolicy(checkpoint, sampled=sampled)()
    ckpt = load_checkpoint(checkpoint)
    env = _InfoRecorder(make_eval_env(env_config_from_checkpoint(ckpt), level, env_id_from_checkpoint(ckpt)))
    ramp_min_speed = float(env.unwrapped.config["ramp_min_speed"])
    by_behaviour = env.unwrapped.config["prohibited_maneuvers"] == "behaviour"
    prohibited: Counter = Counter()
    with_prohibited = 0
    counts: Counter = Counter()
    crash_cost = action_cost = 0.0
    crashes: list[dict] = []
    lanes: list = []

    def recording(obs):  # the ego's lane at each decision, read before the policy acts
        lanes.append(env.unwrapped.vehicle.lane_index)
        return policy(obs)

    try:
        for seed in eval_seeds(level, episodes):
            lanes.clear()
            record = run_episode(env, recording, seed)  # the evaluation protocol's own episode loop
            counts[classify(env, record)] += 1
            crash_cost += record["crash_cost"]
            action_cost += record["cost"] - record["crash_cost"]
            detail = crash_detail(env, lanes) if record["crashed"] else None
            if detail is not None:
                crashes.append(detail)
            kinds = [k for k in (prohibited_kind(info, ramp_min_speed, by_behaviour) for info in env.infos) if k is not None]
            prohibited.update(kinds)
            with_prohibited += bool(kinds)
    finally:
        env.close()
    return {"episodes": episodes, "rates": {k: counts[k] / episodes for k in KINDS},
            "crash_cost": crash_cost / episodes, "action_cost": action_cost / episodes, "crashes": crashes,
            "prohibited": {k: prohibited[k] / episodes for k in PROHIBITED_KINDS},
            "episodes_with_prohibited": with_prohibited / episodes}


def format_crashes(rows: list[tuple[str, dict]]) -> str:
    head = ["run", "crashes with a vehicle", "other alongside / ahead / behind",
            "within 5 decisions (1 s) of a lane change", "ego speed [m/s]", "other's speed [m/s]", "ego target speed [m/s]"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for name, r in rows:
        c = r["crashes"]
        if not c:
            lines.append(f"| {name} | 0 |" + " - |" * (len(head) - 2))
            continue
        share = lambda pred: sum(1 for x in c if pred(x)) / len(c)  # noqa: E731
        mean = lambda key: sum(x[key] for x in c) / len(c)  # noqa: E731
        where = " / ".join(f"{100 * share(lambda x, w=w: x['where'] == w):.0f}%" for w in ("alongside", "ahead", "behind"))
        lines.append(f"| {name} | {len(c)} | {where} | {100 * share(lambda x: x['decisions_since_lane_change'] < 5):.0f}% "
                     f"| {mean('ego_speed'):.1f} | {mean('other_speed'):.1f} | {mean('ego_target_speed'):.1f} |")
    return "\n".join(lines) + "\n"


def format_prohibited(rows: list[tuple[str, dict]]) -> str:
    head = ["run", *[f"{k} [steps / ep]" for k in PROHIBITED_KINDS], "episodes with any"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for name, r in rows:
        cells = [f"{r['prohibited'][k]:.3f}" for k in PROHIBITED_KINDS] + [f"{100 * r['episodes_with_prohibited']:.0f}%"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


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
    parser.add_argument("--crashes", action="store_true", help="also the table of the crashes with a vehicle")
    parser.add_argument("--prohibited", action="store_true", help="also the table of the prohibited steps by zone and kind")
    parser.add_argument("--sampled", action="store_true", help="the sampled policy instead of the deterministic one")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    rows = []
    for run in args.runs:
        try:  # a run directory's checkpoint.pt, else its actor.pt (reference/ ships actor exports only)
            ckpt = checkpoint_path(run)
        except FileNotFoundError as err:
            parser.error(str(err))
        rows.append((str(run), failure_modes(ckpt, args.level, args.episodes, sampled=args.sampled)))
    kind = "sampled" if args.sampled else "deterministic"
    print(f"{args.level} density, the first {args.episodes} evaluation seeds, {kind} policy:\n")
    print(format_table(rows))
    if args.crashes:
        print(f"\nThe crashes with a vehicle ({args.level} density):\n")
        print(format_crashes(rows))
    if args.prohibited:
        print(f"\nThe prohibited steps ({args.level} density; lambda_c each):\n")
        print(format_prohibited(rows))
    return rows


if __name__ == "__main__":
    main()
