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

from dsmop_torchrl.eval.paper import PAPER_TABLE_I, PAPER_TABLE_II, paper_results
from dsmop_torchrl.eval.tables import TABLE_METRICS, format_table_i

def _tables(ours: list, paper: dict, layout: str) -> str:
    if layout == "brackets":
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
    return text + "\nOurs only, further metrics:\n\n" + format_table_i(ours, metrics=TABLE_METRICS[3:])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("columns", nargs="+", help="NAME=path/to/results.json")
    parser.add_argument("--table", choices=("1", "2"), default="1")
    parser.add_argument("--out", type=Path, help="write the markdown here as well")
    parser.add_argument("--paper", choices=("columns", "brackets"), default="columns",
                        help="the paper's values as their own columns (default) or in brackets after ours")
    args = parser.parse_args(argv)
    paper = PAPER_TABLE_I if args.table == "1" else PAPER_TABLE_II
    ours, paths = [], []
    for spec in args.columns:
        name, sep, path = spec.partition("=")
        if not sep:
            parser.error(f"column {spec!r} must be NAME=path/to/results.json")
        if not Path(path).is_file():
            parser.error(f"results file not found: {path}")
        try:
            results = json.loads(Path(path).read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            parser.error(f"{path}: not valid JSON: {err}")
        if not isinstance(results, dict) or not isinstance(results.get("levels"), dict) or not all(
                isinstance(level, dict) for level in results["levels"].values()):
            parser.error(f"{path}: no 'levels' mapping of level -> metrics; is it a results.json of recipes/evaluate.py?")
        ours.append((name, results))
        paths.append(path)
    try:
        text = _tables(ours, paper, args.paper)
    except (KeyError, TypeError, ValueError) as err:  # a metric missing or not a number
        parser.error(f"the results files {paths} cannot fill the table: "
                     f"{err if isinstance(err, ValueError) else repr(err)}")
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
