"""The experiment grid on Ray: methods x seeds of the recipes, then Table I / II and the Fig. 2 panels.

    python recipes/grid.py recipes/grids/v1_tables.yaml                  # a local Ray instance on this machine
    python recipes/grid.py recipes/grids/v1_tables.yaml --address auto   # the Ray cluster this node belongs to
    python recipes/grid.py recipes/grids/smoke.yaml --seeds 0 1 --override epochs=2 --out outputs/grid/try
    python recipes/grid.py recipes/grids/v1_tables.yaml --out reference/v1/table --summary-only \
        --fixed-row Expert=reference/v1/expert/results.json                # docs/protocol.md's tables

Each trial is a normal recipe run, called as a function (``train`` of recipes/merge_dsmop.py or
merge_baselines.py) in a Ray task with its own directory ``<out>/<method>/seed<seed>/``. Running the
same command again skips finished trials and resumes interrupted ones from their checkpoints
(dsmop_torchrl/grid.py has the rules; docs/distributed.md the cluster setup). At the end:
``<out>/table.md`` and ``summary.json`` (per method over seeds: mean ± std, rliable's 95% CIs of
the mean and the IQM, the CPU models; one table per entry of the spec's ``tables``, and its
``comparisons`` decided by docs/protocol.md's rule), ``<out>/fig2.png`` (the Fig. 2 panels, mean ± std band over seeds) and
``<out>/grid.json`` (every trial's status). Exit status: 0 when every trial finished, 1 when one
failed, 2 for an invalid spec or trial config (nothing ran).
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

from dsmop_torchrl import run_lock
from dsmop_torchrl.grid import (GridError, check_spec, load_fixed_rows, load_spec, lock_grid_dir, plan, run_grid, summarize,
                                trial_state)

RECIPES_DIR = Path(__file__).resolve().parent
#: the most bootstrap replications --reps takes (each holds one resample of the seeds per metric)
MAX_REPS = 1_000_000


def plot_grid(spec: dict, out: Path) -> Path | None:
    """Fig. 2 of the finished trials (recipes/plot.py), one curve per method; None if none finished."""
    module_spec = importlib.util.spec_from_file_location("dsmop_recipe_plot", RECIPES_DIR / "plot.py")
    plot = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(plot)
    groups = {}
    for t in plan(spec, out):
        if trial_state(t) == "finished":
            groups.setdefault(t.method, []).append(plot.load_run(t.output_dir))
    if not groups:
        return None
    return plot.plot_fig2(plot.compute_curves(groups), out / "fig2.png", title=f"grid {spec['name']}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("spec", help="a grid spec (YAML), e.g. recipes/grids/v1_tables.yaml")
    parser.add_argument("--out", type=Path, default=None, help="grid directory (default outputs/grid/<name>)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="replace the spec's seeds (every method's, its own included)")
    parser.add_argument("--override", nargs="+", default=[], metavar="KEY=VALUE",
                        help="Hydra overrides added to every trial (after the spec's)")
    parser.add_argument("--address", default=None,
                        help="a Ray cluster to join (auto, host:port, ray://host:10001); default: a local instance")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray instance (default: all)")
    parser.add_argument("--summary-only", action="store_true", help="run nothing: tables and figure of what finished")
    parser.add_argument("--reps", type=int, default=10_000, help="bootstrap replications of the CIs")
    parser.add_argument("--fixed-row", action="append", default=[], metavar="NAME=PATH",
                        help="a row that is one evaluation, not a grid method (a results.json, e.g. the expert's "
                             "reference/v1/expert/results.json), shown in the first table; repeatable")
    args = parser.parse_args(argv)
    try:
        spec = load_spec(args.spec)
        if args.seeds is not None:  # every method's seeds, its own included
            spec["seeds"] = args.seeds
            spec["methods"] = {name: {k: v for k, v in m.items() if k != "seeds"}
                               for name, m in (spec.get("methods") or {}).items()}
        spec["overrides"] = [*spec["overrides"], *args.override]
        spec = check_spec(spec)
        out = args.out or Path("outputs") / "grid" / spec["name"]
        if args.num_cpus is not None and args.num_cpus < 1:
            raise GridError(f"--num-cpus must be >= 1, got {args.num_cpus}")
        if not 1 <= args.reps <= MAX_REPS:  # checked now, not after the trials have run
            raise GridError(f"--reps must be in [1, {MAX_REPS}] (bootstrap replications), got {args.reps}")
        fixed_rows = load_fixed_rows(spec, args.fixed_row)  # checked now, not after the trials have run
        lock = lock_grid_dir(out)  # for the trials and the summary: a second grid on --out is refused
    except GridError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        failed = []
        if not args.summary_only:
            failed = run_grid(spec, out, RECIPES_DIR, address=args.address, num_cpus=args.num_cpus).failed
        summary = summarize(spec, out, reps=args.reps, fixed_rows=fixed_rows)
        figure = plot_grid(spec, out)
    except GridError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # run_grid has shut its Ray instance down; the trials' checkpoints stay
        print(f"interrupted: run the same command again to resume the unfinished trials of {out}", file=sys.stderr)
        return 130
    finally:
        run_lock.release(lock)
    print((out / "table.md").read_text())
    print(f"wrote {out / 'table.md'}, {out / 'summary.json'}" + (f", {figure}" if figure else ""))
    if failed:
        print(f"failed trials: {failed} (their errors: {out / 'grid.json'}); run the same command again to retry",
              file=sys.stderr)
    return 1 if failed or (summary["unfinished"] and not args.summary_only) else 0


if __name__ == "__main__":
    sys.exit(main())
