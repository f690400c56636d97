"""What one NCR-PG step and one rectification do to the policy's cost, on fresh episodes (issue 11).

    python recipes/step_effect.py outputs/v1/dsmop_e250_carry/seed0 --batches 3 --episodes 400 --workers 2
    python recipes/step_effect.py --summary outputs/step_effect/*.json     # pooled over batches (rliable)

For each of ``--batches`` batches collected from the checkpoint's sampled policy, both branches'
steps are taken from the checkpoint's state (the same critic update first), and the policy before
and after each step runs the same ``--episodes`` evaluation seeds of ``--level`` (medium = the
training density), its actions sampled with common random numbers
(:mod:`dsmop_torchrl.eval.step_effect`). Prints one row per batch and branch: the paired change of
the episode cost, the success and the speed, with 95% intervals, beside the step's KL and its
in-batch cost surrogate change; ``--out`` gets the whole result as JSON (default
``outputs/step_effect/<run>.json``, never a tracked path).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dsmop_torchrl.eval.step_effect import step_effect, summarize_effects
from dsmop_torchrl.train.checkpoint import parse_settings


def table(result: dict) -> str:
    settings = " ".join(f"{k}={v}" for k, v in result["settings"].items()) or "the run's settings"
    lines = [
        f"checkpoint {result['checkpoint']} (epoch {result['epoch']}), batches of {result['frames']} frames, "
        f"{settings}; {result['episodes']} episodes of {result['level']} per policy",
        "",
        "| batch | branch | batch J (SE) | KL | in-batch cost surrogate | cost before -> after | change [95%] "
        "| success change [95%] | speed change (m/s) |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in result["batches"]:
        for name, b in row["branches"].items():
            e = b["effect"]
            j = b["batch_j"]
            lines.append(
                f"| {row['batch']} | {name} | {j.get('constraint/j_cost_0', float('nan')):.3f} "
                f"({j.get('constraint/j_se_0', float('nan')):.3f}) | {b['kl']:.4f} | {b['cost_improvement'][0]:+.4f} "
                f"| {row['before']['cost']:.3f} -> {b['after']['cost']:.3f} "
                f"| {e['cost']['mean']:+.3f} [{e['cost']['low']:+.3f}, {e['cost']['high']:+.3f}] "
                f"| {100 * e['success']['mean']:+.2f} [{100 * e['success']['low']:+.2f}, {100 * e['success']['high']:+.2f}] "
                f"| {e['speed']['mean']:+.3f} |"
            )
    for row in result["batches"]:
        for pair, cos in row.get("step_cosine", {}).items():
            lines.append(f"\nbatch {row['batch']}: cosine of the parameter steps {pair} = {cos:.3f}")
    return "\n".join(lines)


def summary_table(files: list[str]) -> str:
    results = [json.loads(Path(f).read_text()) for f in files]
    s = summarize_effects(results)
    lines = [f"{s['n_batches']} batches from {len(files)} files; mean over batches [rliable 95% stratified-bootstrap CI]",
             "", "| branch | cost change | success change (points) | speed change (m/s) | in-batch cost surrogate |",
             "|---|---:|---:|---:|---:|"]
    for name, b in s["branches"].items():
        c, w, v, g = b["cost"], b["success"], b["speed"], b["cost_surrogate"]
        lines.append(f"| {name} | {c['mean']:+.4f} [{c['ci'][0]:+.4f}, {c['ci'][1]:+.4f}] "
                     f"| {100 * w['mean']:+.2f} [{100 * w['ci'][0]:+.2f}, {100 * w['ci'][1]:+.2f}] "
                     f"| {v['mean']:+.3f} [{v['ci'][0]:+.3f}, {v['ci'][1]:+.3f}] | {g['mean']:+.5f} |")
    if "step_cosine" in s:
        lines.append(f"\nmean cosine of the branches' parameter steps: {s['step_cosine']:.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", nargs="?", help="a DSMOP-Drive run directory or its checkpoint.pt")
    parser.add_argument("--summary", nargs="+", metavar="JSON", help="pool the batches of earlier results instead")
    parser.add_argument("--batches", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0, help="batch b is collected with seed + b")
    parser.add_argument("--level", default="medium")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames of each batch (default: the run's collector.frames_per_epoch)")
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                        help="take the steps with another config value, e.g. updater.max_kl=0.03 "
                             "(YAML value; repeatable)")
    parser.add_argument("--out", default=None, help="JSON output (default outputs/step_effect/<run>.json)")
    args = parser.parse_args(argv)
    if args.summary:
        print(summary_table(args.summary))
        return 0
    if args.checkpoint is None:
        parser.error("give a checkpoint, or --summary with result files")
    for name in ("batches", "episodes", "workers", "frames"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    try:
        settings = parse_settings(args.settings)
    except ValueError as err:
        parser.error(f"--set: {err}")
    result = step_effect(args.checkpoint, batches=args.batches, episodes=args.episodes, workers=args.workers,
                         seed=args.seed, level=args.level, frames=args.frames, settings=settings)
    print(table(result))
    ckpt = Path(args.checkpoint)
    run = ckpt.parent if ckpt.suffix == ".pt" else ckpt
    out = Path(args.out) if args.out else Path("outputs/step_effect") / ("_".join(run.parts[-3:]) + ".json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"\nwrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
