"""Copy a grid's finished trials into the tracked folder they ship in (docs/protocol.md).

    python scripts/ship_trials.py /work/grid/reference/v1/table reference/v1/table

A grid may run in another checkout (so that edits here do not reach its running trials). For each
trial of SRC whose trial.json says finished, this copies trial.json, results.json, actor.pt and
metrics.jsonl into the same <method>/seed<s>/ folder of DST. A trial already in DST with other
contents is refused (exit status 1): a finished trial is never replaced silently. Checkpoints and
logs stay behind. Then `git add DST` takes what reference/v1/table/.gitignore lets through.
"""
from __future__ import annotations

import argparse
import filecmp
import json
import shutil
import sys
from pathlib import Path

SHIPPED = ("trial.json", "results.json", "actor.pt", "metrics.jsonl")


def finished_trials(root: Path) -> list[Path]:
    out = []
    for marker in sorted(root.glob("*/seed*/trial.json")):
        try:
            if json.loads(marker.read_text()).get("status") == "finished":
                out.append(marker.parent)
        except (OSError, ValueError):
            pass
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path, help="the grid's --out")
    parser.add_argument("dst", type=Path, help="the tracked folder, e.g. reference/v1/table")
    args = parser.parse_args(argv)
    if not args.src.is_dir():
        parser.error(f"{args.src} is not a directory")
    copied, same, refused = [], [], []
    for trial in finished_trials(args.src):
        rel = trial.relative_to(args.src)
        target = args.dst / rel
        files = [trial / name for name in SHIPPED if (trial / name).is_file()]
        if (target / "trial.json").is_file():
            differs = [f.name for f in files if not (target / f.name).is_file()
                       or not filecmp.cmp(f, target / f.name, shallow=False)]
            (refused if differs else same).append(f"{rel}" + (f" ({', '.join(differs)} differ)" if differs else ""))
            continue
        target.mkdir(parents=True, exist_ok=True)
        for f in files:
            shutil.copy2(f, target / f.name)
        copied.append(str(rel))
    for label, items in (("copied", copied), ("already shipped", same), ("REFUSED, shipped with other contents", refused)):
        if items:
            print(f"{label}: " + ", ".join(items))
    return 1 if refused else 0


if __name__ == "__main__":
    sys.exit(main())
