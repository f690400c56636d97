"""Do two checkouts train bit-identically? Runs the recipes' short trainings in each and compares
every logged float of metrics.jsonl (time/* keys excepted: wall clock).

A change to the agents, losses or updaters must leave the recipes' trainings float-for-float equal,
or the grid's finished trials go stale. A committed test cannot pin those floats across machines, so
this compares a reference checkout (e.g. main) with the candidate on one machine, same threads:

    python scripts/check_training_identical.py --base /path/to/main --head . --out /tmp/same_floats

Each checkout runs with PYTHONPATH set to itself. An existing <out>/<checkout>/<run>/metrics.jsonl
is reused (delete it to rerun), so a reference recorded once serves many candidates. Exit status 0
when all runs match, 1 naming the first differing key otherwise.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from pathlib import Path

SHORT = ["epochs=3", "collector.frames_per_epoch=256", "eval.run=false", "logger.backend=none",
         "logger.video=false", "progress=false"]
RUNS = {
    "dsmop": ["recipes/merge_dsmop.py"],
    "ncr_sac": ["recipes/merge_baselines.py", "algo=ncr_sac"],
    "sac_lag": ["recipes/merge_baselines.py", "algo=sac_lag"],
    "ppo_lag": ["recipes/merge_baselines.py", "algo=ppo_lag"],
}


def train(checkout: Path, run: str, out: Path, python: str) -> Path:
    metrics = out / "metrics.jsonl"
    if metrics.exists():
        return metrics
    env = dict(os.environ, PYTHONPATH=str(checkout), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    command = [python, *RUNS[run][:1], *RUNS[run][1:], *SHORT, f"output_dir={out}"]
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.parent / f"{run}.log", "w") as log:
        subprocess.run(command, cwd=checkout, env=env, stdout=log, stderr=subprocess.STDOUT, check=True)
    return metrics


def records(path: Path) -> list[dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [{k: v for k, v in row.items() if not k.startswith("time/")} for row in rows]


def same(a, b) -> bool:
    """Equal, or both NaN (a metric logged as NaN on purpose, e.g. lambda* on a rectification epoch)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def first_difference(base: list[dict], head: list[dict]) -> str | None:
    if len(base) != len(head):
        return f"{len(base)} rows vs {len(head)}"
    for i, (b, h) in enumerate(zip(base, head)):
        if b.keys() != h.keys():
            return f"row {i}: keys only in base {sorted(b.keys() - h.keys())}, only in head {sorted(h.keys() - b.keys())}"
        for key in b:
            if not same(b[key], h[key]):
                return f"row {i}: {key} = {b[key]!r} (base) vs {h[key]!r} (head)"
    return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", type=Path, required=True, help="the reference checkout (e.g. main)")
    parser.add_argument("--head", type=Path, required=True, help="the candidate checkout")
    parser.add_argument("--out", type=Path, required=True, help="where the runs write (not a tracked path)")
    parser.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    parser.add_argument("--python", default=sys.executable)
    args = parser.parse_args()
    failed = False
    for run in args.runs:
        base = records(train(args.base.resolve(), run, args.out / "base" / run, args.python))
        head = records(train(args.head.resolve(), run, args.out / "head" / run, args.python))
        difference = first_difference(base, head)
        floats = sum(len(row) for row in base)
        print(f"{run}: {'identical' if difference is None else 'DIFFERENT'} ({len(base)} rows, {floats} values)"
              + ("" if difference is None else f": {difference}"), flush=True)
        failed |= difference is not None
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
