"""The project's W&B workspace and report, built from code (dsmop_torchrl/train/dashboard.py).

    python recipes/dashboard.py --entity ENTITY                     # builds both offline, prints the panels
    python recipes/dashboard.py --entity ENTITY --save              # saves them to W&B (needs `wandb login`)

Runs reach W&B with ``wandb sync <output_dir>/wandb/offline-run-*`` (the recipes log offline by default);
each run's group is ``logger.group`` (the algo, or ``<grid>/<method>`` in a grid), so the seeds of a
method draw as one band. Exit status 2 when wandb-workspaces is missing (pip install wandb-workspaces).
"""
from __future__ import annotations

import argparse
import sys

from dsmop_torchrl.train.dashboard import SECTIONS, build_report, build_workspace


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--entity", required=True, help="the W&B entity (user or team)")
    parser.add_argument("--project", default="dsmop-torchrl", help="the W&B project (logger.project)")
    parser.add_argument("--save", action="store_true", help="save the workspace and the report to W&B")
    args = parser.parse_args(argv)
    try:
        workspace = build_workspace(args.entity, args.project)
        report = build_report(args.entity, args.project)
    except ImportError:
        print("error: the dashboard needs wandb-workspaces: pip install wandb-workspaces", file=sys.stderr)
        return 2
    for section, panels in SECTIONS.items():
        print(f"{section}:")
        for title, kind, keys in panels:
            print(f"  [{kind}] {title}: {', '.join(keys)}")
    if args.save:
        workspace.save()
        report.save()
        print(f"saved: workspace {workspace.url}\n       report {report.url}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
