"""Re-evaluate every shipped actor (reference/**/actor.pt) with the Table I protocol and compare the
result with the results.json shipped beside it: ``levels`` (every metric, its std and se) and
``env_config`` must be identical.

    python scripts/check_references.py                          # every reference with a results.json
    python scripts/check_references.py v1/dsmop/seed0 ppo/seed0 # some of them
    python scripts/check_references.py --workers 2 --out outputs/reference_check

Each evaluation runs ``recipes/evaluate.py <run> --out <out>/<run>`` (the command a reader uses) and
its results.json is compared key by key; one line per run says ``identical`` or names the first
differing field. Exit status 1 if any run differs. Nothing is written under reference/.
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "reference"
COMPARED = ("levels", "env_config")


def evaluated_runs() -> list[str]:
    """Runs with both an actor and a results.json (the expert has no actor; a stopped run no results)."""
    return sorted(str(p.parent.relative_to(REFERENCE)) for p in REFERENCE.rglob("actor.pt")
                  if (p.parent / "results.json").is_file())


def first_difference(new, old, path: str = "") -> str | None:
    """The first key path where two JSON values differ (exact: floats bit for bit), or None."""
    if isinstance(new, dict) and isinstance(old, dict):
        for key in sorted(set(new) | set(old)):
            if key not in new or key not in old:
                return f"{path}{key}: only in the {'shipped' if key in old else 'new'} file"
            found = first_difference(new[key], old[key], f"{path}{key}.")
            if found:
                return found
        return None
    if isinstance(new, list) and isinstance(old, list):
        if len(new) != len(old):
            return f"{path.rstrip('.')}: length {len(new)} vs {len(old)}"
        for i, (a, b) in enumerate(zip(new, old)):
            found = first_difference(a, b, f"{path}{i}.")
            if found:
                return found
        return None
    return None if new == old else f"{path.rstrip('.')}: {new!r} (new) vs {old!r} (shipped)"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="*", help="runs under reference/ (default: every evaluated one)")
    parser.add_argument("--workers", type=int, default=None, help="evaluation processes (default: all cores)")
    parser.add_argument("--out", type=Path, default=ROOT / "outputs" / "reference_check",
                        help="where the new results.json go (default outputs/reference_check, never reference/)")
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
    failed = 0
    for run in runs:
        out = args.out / run
        cmd = [sys.executable, str(ROOT / "recipes" / "evaluate.py"), str(REFERENCE / run), "--out", str(out)]
        if args.workers:
            cmd += ["--workers", str(args.workers)]
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - start
        if proc.returncode:
            failed += 1
            print(f"{run}: evaluation failed ({proc.returncode}): {proc.stderr.strip()[-400:]}", flush=True)
            continue
        new = json.loads((out / "results.json").read_text())
        old = json.loads((REFERENCE / run / "results.json").read_text())
        diff = next((d for key in COMPARED if (d := first_difference({key: new.get(key)}, {key: old.get(key)}))),
                    None)
        failed += diff is not None
        print(f"{run}: {'identical' if diff is None else 'differs at ' + diff} ({wall:.0f} s)", flush=True)
    print(f"{len(runs) - failed} of {len(runs)} identical in {', '.join(COMPARED)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
