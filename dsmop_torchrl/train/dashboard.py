"""The W&B dashboard of this project's runs: a saved workspace and a report, built from code.

:data:`SECTIONS` is the dashboard as data. Each section is a list of panels, and each panel names the
metric keys it plots. Those keys are the ones the recipes log (``metrics.jsonl``, and W&B through
:class:`~dsmop_torchrl.train.run_logger.RunLogger`). ``tests/test_dashboard.py`` checks each of them
against a real run. :func:`build_workspace` and :func:`build_report` turn the data into
``wandb-workspaces`` objects, offline. Saving them needs a W&B login
(``recipes/dashboard.py --save``). The runs group by ``logger.group``: the recipes default it to the
algorithm, and a grid trial's is ``<grid>/<method>``, so the seeds of one method draw as one band.
"""
from __future__ import annotations

from collections.abc import Iterable

LEVELS = ("low", "medium", "high")

#: section -> [(panel title, kind, keys)]; kind "line": the keys over training steps, "bar": the final
#: evaluation's values (logged once, at the end of a run)
SECTIONS: dict[str, list[tuple[str, str, list[str]]]] = {
    "Evaluation (Table I, 400 episodes per level)": [
        (f"success rate, {lv} density", "bar", [f"eval/{lv}/success_rate"]) for lv in LEVELS
    ] + [
        (f"average cost, {lv} density", "bar", [f"eval/{lv}/avg_cost"]) for lv in LEVELS
    ] + [
        (f"average step utility, {lv} density", "bar", [f"eval/{lv}/avg_step_reward"]) for lv in LEVELS
    ],
    "Training: success and cost": [
        ("success rate of the epoch's episodes", "line", ["train/success_rate"]),
        ("crash ratio", "line", ["train/crash_ratio"]),
        ("episodic cost J (the check's estimate)", "line", ["constraint/j_cost_0"]),
        ("J - d: above 0 the constraint is violated", "line", ["constraint/violation_0"]),
        ("step utility", "line", ["train/avg_step_reward"]),
    ],
    "DSR-MOPO: NCR-PG and the rectification": [
        ("lambda*: the min-norm weights of Eq. 8", "line", ["policy/lambda_eff", "policy/lambda_flow",
                                                            "policy/lambda_comf"]),
        ("share of NCR-PG steps (1) against rectification (0)", "line", ["policy/ncr_share"]),
        ("KL of the policy step", "line", ["policy/kl"]),
    ],
    "Critic and DC-JEPA": [
        ("value loss (Eq. 1-2)", "line", ["critic/loss_value"]),
        ("DC-JEPA loss (Eq. 15-18)", "line", ["critic/loss_jepa"]),
        ("explained variance per head", "line", ["critic/explained_variance_eff", "critic/explained_variance_flow",
                                                 "critic/explained_variance_comf", "critic/explained_variance_cost"]),
    ],
    "Speed profile": [
        ("seconds per epoch: collection", "line", ["time/collect_s"]),
        ("seconds per epoch: update", "line", ["time/update_s"]),
        ("frames per second", "line", ["time/frames_per_s"]),
    ],
}


def dashboard_keys(sections: dict = SECTIONS) -> list[str]:
    """Every metric key the dashboard plots, once each, in order.

    >>> "eval/high/success_rate" in dashboard_keys() and "time/update_s" in dashboard_keys()
    True
    """
    seen: dict[str, None] = {}
    for panels in sections.values():
        for _, _, keys in panels:
            seen.update(dict.fromkeys(keys))
    return list(seen)


def _panels(panels: Iterable[tuple[str, str, list[str]]]):
    import wandb_workspaces.reports.v2 as wr

    out = []
    for title, kind, keys in panels:
        if kind == "line":
            out.append(wr.LinePlot(title=title, x="Step", y=list(keys), smoothing_factor=0.6))
        elif kind == "bar":
            out.append(wr.BarPlot(title=title, metrics=list(keys), groupby_aggfunc="mean",
                                  groupby_rangefunc="stddev"))
        else:
            raise ValueError(f"panel {title!r}: kind must be 'line' or 'bar', got {kind!r}")
    return out


def build_workspace(entity: str, project: str, name: str = "DSMOP-Drive runs", sections: dict = SECTIONS):
    """The saved W&B workspace (``wandb_workspaces.workspaces.Workspace``), runs grouped by their group."""
    import wandb_workspaces.workspaces as ws
    from wandb_workspaces import expr

    return ws.Workspace(entity=entity, project=project, name=name,
                        sections=[ws.Section(name=s, panels=_panels(p), is_open=True) for s, p in sections.items()],
                        runset_settings=ws.RunsetSettings(groupby=[expr.Config("logger.group")]))


def build_report(entity: str, project: str, title: str = "DSMOP-Drive: Table I and the training curves",
                 sections: dict = SECTIONS):
    """A W&B report (``wandb_workspaces.reports.v2.Report``): a heading and a panel grid per section."""
    import wandb_workspaces.reports.v2 as wr

    blocks = []
    for s, p in sections.items():
        blocks += [wr.H2(text=s),
                   wr.PanelGrid(panels=_panels(p), runsets=[wr.Runset(entity=entity, project=project,
                                                                      groupby=["logger.group"])])]
    return wr.Report(entity=entity, project=project, title=title, blocks=blocks)
