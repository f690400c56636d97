"""Re-evaluate every shipped actor (reference/**/actor.pt) with the Table I protocol and compare the
result with the results.json shipped beside it: ``levels`` (every metric, its std and se) and
``env_config``. A run is ``identical`` when every value is equal bit for bit, ``equal to rounding``
when the only differences are floats within 1e-12 relative (the last bits of a mean or a standard
error: numpy's summation and BLAS paths round differently on another CPU; the counts, successes,
crashes and costs are then equal), and ``differs`` otherwise.

    python scripts/check_references.py                          # every reference with a results.json
    python scripts/check_references.py v1/dsmop/seed0 ppo/seed0 # some of them
    python scripts/check_references.py --workers 2 --out outputs/reference_check
    python scripts/check_references.py --compare-only              # the evaluations already written
    # the same actors evaluated by another checkout (its own recipes/evaluate.py and reference/ files),
    # then today's evaluations compared with those instead of the shipped files:
    python scripts/check_references.py --code /tmp/old --out outputs/reference_check_old
    python scripts/check_references.py --compare-only --against outputs/reference_check_old

Each evaluation runs ``recipes/evaluate.py <run> --out <out>/<run>`` (the command a reader uses) and
its results.json is compared key by key; one line per run gives its verdict. Exit status 1 if any
run differs beyond rounding. Nothing is written under reference/.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from dsmop_torchrl.machine import cpu_model

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "reference"
COMPARED = ("levels", "env_config")


def evaluated_runs() -> list[str]:
    """Runs with both an actor and a results.json (the expert has no actor; a stopped run no results)."""
    return sorted(str(p.parent.relative_to(REFERENCE)) for p in REFERENCE.rglob("actor.pt")
                  if (p.parent / "results.json").is_file())


ROUNDING = 1e-12  # relative: a few ulps of a float64 mean over 400 episodes


def differences(new, old, path: str = "") -> list[tuple[str, object, object]]:
    """Every (key path, new, shipped) where two JSON values differ (floats bit for bit)."""
    if isinstance(new, dict) and isinstance(old, dict):
        return [d for key in sorted(set(new) | set(old), key=str)
                for d in differences(new.get(key, "<missing>"), old.get(key, "<missing>"), f"{path}{key}.")]
    if isinstance(new, list) and isinstance(old, list) and len(new) == len(old):
        return [d for i, (a, b) in enumerate(zip(new, old)) for d in differences(a, b, f"{path}{i}.")]
    return [] if new == old else [(path.rstrip("."), new, old)]


def is_rounding(new, old) -> bool:
    return (isinstance(new, float) and isinstance(old, float) and not isinstance(new, bool)
            and abs(new - old) <= ROUNDING * max(abs(new), abs(old)))


def verdict(new: dict, old: dict) -> str:
    found = [d for key in COMPARED for d in differences({key: new.get(key)}, {key: old.get(key)})]
    if not found:
        return "identical"
    real = [d for d in found if not is_rounding(d[1], d[2])]
    if not real:
        worst = max(abs(a - b) / max(abs(a), abs(b)) for _, a, b in found)
        return f"equal to rounding ({len(found)} floats differ, at most {worst:.1e} relative)"
    key, a, b = real[0]
    return f"differs at {key}: {a!r} (new) vs {b!r} (shipped); {len(real)} values beyond rounding"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="*", help="runs under reference/ (default: every evaluated one)")
    parser.add_argument("--workers", type=int, default=None, help="evaluation processes (default: all cores)")
    parser.add_argument("--out", type=Path, default=ROOT / "outputs" / "reference_check",
                        help="where the new results.json go (default outputs/reference_check, never reference/)")
    parser.add_argument("--code", type=Path, default=None,
                        help="evaluate with another checkout of this repository (its recipes/evaluate.py, its "
                             "reference/ files, PYTHONPATH set to it)")
    parser.add_argument("--against", type=Path, default=None,
                        help="compare with <AGAINST>/<run>/results.json instead of the shipped reference/<run>")
    parser.add_argument("--compare-only", action="store_true",
                        help="compare the results.json already under --out, without evaluating")
    args = parser.parse_args(argv)
    runs = args.runs or evaluated_runs()
    unknown = [r for r in runs if not (REFERENCE / r / "results.json").is_file()]
    if unknown:
        print(f"error: no reference/<run>/results.json for {unknown}; evaluated runs: {evaluated_runs()}", file=sys.stderr)
        return 2
    if args.out.resolve().is_relative_to(REFERENCE.resolve()):
        print("error: --out must not be under reference/ (it would overwrite what ships)", file=sys.stderr)
        return 2
    print(f"cpu: {cpu_model()}")
    failed, counts = 0, {}
    for run in runs:
        out = args.out / run
        tree = (args.code or ROOT).resolve()
        cmd = [sys.executable, str(tree / "recipes" / "evaluate.py"), str(tree / "reference" / run), "--out", str(out)]
        if args.workers:
            cmd += ["--workers", str(args.workers)]
        start = time.perf_counter()
        env = {**os.environ, "PYTHONPATH": str(tree)} if args.code else None
        proc = None if args.compare_only else subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tree)
        wall = time.perf_counter() - start
        if proc is not None and proc.returncode:
            failed += 1
            print(f"{run}: evaluation failed ({proc.returncode}): {proc.stderr.strip()[-400:]}", flush=True)
            continue
        new = json.loads((out / "results.json").read_text())
        old = json.loads(((args.against or REFERENCE) / run / "results.json").read_text())
        said = verdict(new, old)
        kind = next(k for k in ("identical", "equal to rounding", "differs") if said.startswith(k))
        counts[kind] = counts.get(kind, 0) + 1
        failed += kind == "differs"
        print(f"{run}: {said} ({wall:.0f} s)", flush=True)
    print(f"{len(runs)} runs, {', '.join(COMPARED)}: " + ", ".join(f"{n} {k}" for k, n in counts.items()))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
