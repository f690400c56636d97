"""Training curves of several runs side by side: the mean of metrics.jsonl keys over epoch windows.

    python recipes/training_means.py carried=outputs/v1/dsmop_e250_carry/seed0 "N = 8, seed 0=outputs/grid/issue11_v1_e250/DSMOP-Drive/seed0"
    python recipes/training_means.py a=RUN_A b=RUN_B --window 25 --keys train/episode_cost train/success_rate

Each ``NAME=RUN`` is a run directory (or its metrics.jsonl). A cell is ``mean(key 1) / mean(key 2) ...``
over the epoch rows of the window that hold the keys (the final evaluation's row has none); the last
row is the NCR-PG share (1 - mean ``policy/branch``) over ``--share-from`` to the last epoch, where a
run logs ``policy/branch``. Prints a markdown table.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from plot import load_run  # recipes/plot.py: reads and checks a run's metrics.jsonl


def load_rows(path: str | Path) -> list[dict]:
    """A run's records, one per epoch (``plot.load_run``, which merges an epoch's lines)."""
    return list(load_run(path)["records"].values())


def window_mean(rows: list[dict], key: str, lo: int, hi: int) -> float:
    """The mean of ``key`` over the rows with ``lo <= epoch < hi`` that hold it (nan if none)."""
    values = [r[key] for r in rows if lo <= r.get("epoch", -1) < hi and key in r]
    return sum(values) / len(values) if values else math.nan


def table(runs: dict[str, list[dict]], keys: list[str], window: int, share_from: int | None) -> str:
    last = max(r.get("epoch", 0) for rows in runs.values() for r in rows)
    lines = ["| epochs | " + " | ".join(runs) + " |", "|---|" + "---:|" * len(runs)]
    for lo in range(0, last + 1, window):
        hi = lo + window
        cells = [" / ".join(f"{window_mean(rows, k, lo, hi):.3f}" for k in keys) for rows in runs.values()]
        lines.append(f"| {lo}-{min(hi, last + 1) - 1} | " + " | ".join(cells) + " |")
    if share_from is not None:
        cells = [f"{1 - window_mean(rows, 'policy/branch', share_from, last + 1):.2f}" for rows in runs.values()]
        lines.append(f"| NCR-PG share, epochs {share_from}-{last} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="NAME=run directory (or its metrics.jsonl)")
    parser.add_argument("--keys", nargs="+", default=["train/episode_cost", "train/success_rate"])
    parser.add_argument("--window", type=int, default=50, help="epochs per row (default 50)")
    parser.add_argument("--share-from", type=int, default=150,
                        help="first epoch of the NCR-PG share row (default 150; -1: no such row)")
    args = parser.parse_args(argv)
    if args.window < 1:
        parser.error(f"--window must be >= 1, got {args.window}")
    runs = {}
    for spec in args.runs:
        name, sep, path = spec.rpartition("=")
        if not sep or not name:
            parser.error(f"run {spec!r} must be NAME=path/to/run")
        try:
            runs[name] = load_rows(path)
        except (FileNotFoundError, ValueError) as err:
            parser.error(str(err))
    print(table(runs, args.keys, args.window, None if args.share_from < 0 else args.share_from))


if __name__ == "__main__":
    main()
