"""Table I / II of the paper with this project's evaluations beside the paper's numbers.

    python recipes/tables.py --table 1 "DSMOP-Drive=reference/dsmop/seed0/results.json" "PPO=reference/ppo/seed0/results.json"
    python recipes/tables.py --table 2 "Full=reference/dsmop/seed0/results.json" "w/o DC-JEPA=reference/dsmop_no_jepa/seed0/results.json"
    python recipes/tables.py --paper brackets "PPO=reference/ppo/seed0/results.json" ...   # ours (paper) per cell

Each ``NAME=PATH`` is one of our columns (a results.json of recipes/evaluate.py, or an aggregate
over seeds); the paper's column of the same method follows it when ``NAME`` is one of the paper's
method names.  The paper's values are reference numbers to compare against, copied from its tables.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from dsmop_torchrl.eval.tables import TABLE_METRICS, format_table_i

# (success rate, average cost, average step reward) per density level, from the paper.
PAPER_TABLE_I = {
    "PPO": {"low": (0.8875, 0.558, 0.666), "medium": (0.8425, 0.814, 0.581), "high": (0.5625, 1.637, 0.262)},
    "SAC": {"low": (0.7550, 1.240, 0.540), "medium": (0.7275, 1.529, 0.500), "high": (0.6125, 2.008, 0.419)},
    "PPO-Lag": {"low": (0.9450, 0.251, 0.663), "medium": (0.9100, 0.309, 0.590), "high": (0.8500, 0.518, 0.420)},
    "SAC-Lag": {"low": (0.9100, 0.290, 0.654), "medium": (0.8725, 0.391, 0.574), "high": (0.7625, 0.651, 0.431)},
    "CRPO": {"low": (0.9375, 0.310, 0.682), "medium": (0.8325, 0.549, 0.588), "high": (0.7325, 0.793, 0.472)},
    "DSMOP-Drive": {"low": (0.9675, 0.232, 0.689), "medium": (0.9725, 0.307, 0.657), "high": (0.9625, 0.457, 0.638)},
}
PAPER_TABLE_II = {
    "Full": PAPER_TABLE_I["DSMOP-Drive"],
    "w/o DC-JEPA": {"low": (0.9625, 0.300, 0.665), "medium": (0.9550, 0.412, 0.609), "high": (0.9525, 0.561, 0.535)},
    "w/o DSR-MOPO": {"low": (0.8725, 0.392, 0.641), "medium": (0.7800, 0.658, 0.557), "high": (0.7100, 0.933, 0.491)},
    "NPG": {"low": (0.8800, 0.365, 0.578), "medium": (0.8525, 0.387, 0.487), "high": (0.8300, 0.533, 0.386)},
}


def paper_results(values: dict) -> dict:
    keys = ("success_rate", "avg_cost", "avg_step_reward")
    return {"levels": {level: dict(zip(keys, v)) for level, v in values.items()}}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("columns", nargs="+", help="NAME=path/to/results.json")
    parser.add_argument("--table", choices=("1", "2"), default="1")
    parser.add_argument("--out", type=Path, help="write the markdown here as well")
    parser.add_argument("--paper", choices=("columns", "brackets"), default="columns",
                        help="the paper's values as their own columns (default) or in brackets after ours")
    args = parser.parse_args(argv)
    paper = PAPER_TABLE_I if args.table == "1" else PAPER_TABLE_II
    ours = []
    for spec in args.columns:
        name, sep, path = spec.partition("=")
        if not sep:
            parser.error(f"column {spec!r} must be NAME=path/to/results.json")
        if not Path(path).is_file():
            parser.error(f"results file not found: {path}")
        ours.append((name, json.loads(Path(path).read_text())))
    if args.paper == "brackets":
        refs = {name: paper_results(paper[name]) for name, _ in ours if name in paper}
        text = "Ours (paper in brackets):\n\n" + format_table_i(ours, metrics=TABLE_METRICS[:3], references=refs)
    else:
        columns = []
        for name, results in ours:
            columns.append((f"{name} (ours)", results))
            if name in paper:
                columns.append((f"{name} (paper)", paper_results(paper[name])))
        text = format_table_i(columns, metrics=TABLE_METRICS[:3])
        ours = [(f"{name} (ours)", results) for name, results in ours]
    text += "\nOurs only, further metrics:\n\n" + format_table_i(ours, metrics=TABLE_METRICS[3:])
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
