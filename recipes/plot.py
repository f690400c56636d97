"""Fig. 2 panels from training logs: average reward, crash ratio and cost per epoch, mean ± std over seeds.

    python recipes/plot.py reference/dsmop/seed* reference/ppo_lag/seed* --out fig2.png
    python recipes/plot.py reference/*/seed* --out fig2b.png --x frames --smooth 5 --curves-json curves.json
    python recipes/plot.py reference/ppo/seed0 reference/ppo_lag/seed0 --log-y train/episode_cost --out fig2a.png
    python recipes/plot.py outputs/dsmop/seed0 --panels ncrpg --smooth 5 --out ncrpg.png

Each RUN_DIR holds ``metrics.jsonl`` (written by the recipes' RunLogger): one JSON object per line
with at least ``epoch``, and (on training lines) ``frames``, ``algo``, ``seed`` and the ``train/*``
metrics.  Lines of the same epoch are merged (a later line's keys win), so the end-of-training
``eval/*`` line does not hide that epoch's training metrics.  Runs are grouped by ``--group-by``
(default ``algo``): one curve per group, the mean over its runs and a band of ± the sample std
(ddof=1; no band where one run has the epoch).  Missing or non-finite values (an epoch in which no
episode finished logs NaN) are left out of that epoch's statistics.

Panels (``--panels`` picks a set, ``--metrics`` any keys): ``fig2`` (the default): "Average Reward" =
``train/avg_step_reward`` (each finished episode's mean step utility, averaged), "Crash Ratio" =
``train/crash_ratio``, "Cost" = ``train/episode_cost`` (mean episodic C_total). ``ncrpg``: what
DSR-MOPO's policy step did, per epoch (recipes/merge_dsmop.py): the share of NCR-PG decisions over
the last 100 epochs (``policy/ncr_share``), lambda* of each objective head on NCR-PG epochs
(``policy/lambda_eff``, ``_flow``, ``_comf``; NaN, so left out, on rectification epochs) and the policy
entropy on the batch (``policy/entropy``, nats). ``constraint``: the windowed J and its standard
error (``constraint/j_cost_0``, ``constraint/j_se_0``) beside the batch's own J. A panel whose metric a
run logs only as NaN stays empty; a metric no run logs at all is an error.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

PANELS: tuple[tuple[str, str], ...] = (
    ("train/avg_step_reward", "Average Reward"),
    ("train/crash_ratio", "Crash Ratio"),
    ("train/episode_cost", "Cost"),
)
METRICS_FILE = "metrics.jsonl"
#: ``--panels`` sets
PRESETS: dict[str, tuple[tuple[str, str], ...]] = {
    "fig2": PANELS,
    "ncrpg": (
        ("policy/ncr_share", "NCR-PG share (last 100 epochs)"),
        ("policy/lambda_eff", "λ* efficiency (NCR-PG epochs)"),
        ("policy/lambda_flow", "λ* flow (NCR-PG epochs)"),
        ("policy/lambda_comf", "λ* comfort (NCR-PG epochs)"),
        ("policy/entropy", "Policy entropy (nats)"),
    ),
    "constraint": (
        ("constraint/j_cost_0", "J (window)"),
        ("constraint/j_se_0", "SE of J"),
        ("constraint/j_batch_0", "J (this batch)"),
    ),
}


def load_run(path: str | Path) -> dict:
    """One run: ``{"dir", "meta": {key: value}, "records": {epoch: merged record}}``.

    ``path`` is a run directory or its ``metrics.jsonl``.  ``meta`` holds the first value of every
    non-numeric key, plus ``algo``/``seed``; a run whose ``algo`` or ``seed`` changes raises.
    """
    path = Path(path)
    file = path / METRICS_FILE if path.is_dir() else path
    if not file.is_file():
        raise FileNotFoundError(f"no {METRICS_FILE} in run directory: {path}")
    records: dict[int, dict] = {}
    meta: dict[str, Any] = {}
    for lineno, line in enumerate(file.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{file}:{lineno}: not valid JSON: {exc}") from None
        if not isinstance(rec, dict):
            raise ValueError(f"{file}:{lineno}: a line must be a JSON object")
        epoch = rec.get("epoch")
        if isinstance(epoch, bool) or not isinstance(epoch, (int, float)) or not float(epoch).is_integer():
            raise ValueError(f"{file}:{lineno}: 'epoch' must be an integer, got {epoch!r}")
        for key in ("algo", "seed"):
            if key in rec:
                if key in meta and meta[key] != rec[key]:
                    raise ValueError(f"{file}:{lineno}: {key!r} changes within the run ({meta[key]!r} -> {rec[key]!r})")
                meta[key] = rec[key]
        for key, value in rec.items():
            if isinstance(value, str) and key not in meta:
                meta[key] = value
        records.setdefault(int(epoch), {}).update(rec)
    if not records:
        raise ValueError(f"{file}: no records")
    return {"dir": str(path), "meta": meta, "records": dict(sorted(records.items()))}


def group_runs(runs: Sequence[Mapping[str, Any]], group_by: str = "algo") -> dict[str, list]:
    """Runs grouped by ``meta[group_by]`` (groups in order of first appearance)."""
    groups: dict[str, list] = {}
    for run in runs:
        if group_by not in run["meta"]:
            raise ValueError(f"run {run['dir']}: no {group_by!r} in its {METRICS_FILE} (needed by --group-by)")
        groups.setdefault(str(run["meta"][group_by]), []).append(run)
    return groups


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def compute_curve(runs: Sequence[Mapping[str, Any]], metric: str, x: str = "epoch") -> dict[str, np.ndarray]:
    """Mean / sample-std curve of ``metric`` over ``runs``, aligned on the epoch.

    Returns ``{"x", "epoch", "mean", "std", "n"}`` arrays over the epochs at which at least one run
    has a finite value; ``x`` is the epoch, or (``x="frames"``) the mean ``frames`` of those runs.
    """
    if x not in ("epoch", "frames"):
        raise ValueError(f"x must be 'epoch' or 'frames', got {x!r}")
    values: dict[int, list[float]] = {}
    frames: dict[int, list[float]] = {}
    for run in runs:
        for epoch, rec in run["records"].items():
            y = _finite(rec.get(metric))
            if y is None:
                continue
            values.setdefault(epoch, []).append(y)
            if x == "frames":
                f = _finite(rec.get("frames"))
                if f is None:
                    raise ValueError(f"run {run['dir']}: epoch {epoch} has no 'frames' (needed by --x frames)")
                frames.setdefault(epoch, []).append(f)
    epochs = sorted(values)
    mean = np.array([np.mean(values[e]) for e in epochs], dtype=np.float64)
    std = np.array([np.std(values[e], ddof=1) if len(values[e]) > 1 else 0.0 for e in epochs], dtype=np.float64)
    n = np.array([len(values[e]) for e in epochs], dtype=np.int64)
    xs = np.array(epochs, dtype=np.float64) if x == "epoch" else np.array([np.mean(frames[e]) for e in epochs])
    return {"x": xs, "epoch": np.array(epochs, dtype=np.int64), "mean": mean, "std": std, "n": n}


def smooth_curve(curve: Mapping[str, np.ndarray], window: int) -> dict[str, np.ndarray]:
    """Trailing moving average of ``mean`` and ``std`` over ``window`` points (1: unchanged)."""
    if window < 1:
        raise ValueError(f"smoothing window must be >= 1, got {window}")
    out = dict(curve)
    if window == 1 or len(curve["mean"]) == 0:
        return out
    for key in ("mean", "std"):
        arr = np.asarray(curve[key], dtype=np.float64)
        csum = np.cumsum(np.concatenate([[0.0], arr]))
        idx = np.arange(1, len(arr) + 1)
        lo = np.maximum(idx - window, 0)
        out[key] = (csum[idx] - csum[lo]) / (idx - lo)
    return out


def compute_curves(groups: Mapping[str, Sequence], panels=PANELS, x: str = "epoch", smooth: int = 1) -> dict:
    """``{metric: {group: curve}}`` for every panel. A metric that no run logs at all raises
    ``ValueError``; one logged only as NaN (e.g. lambda* of a run that never took NCR-PG) gives
    empty curves."""
    curves: dict[str, dict] = {}
    for metric, _ in panels:
        per_group = {g: smooth_curve(compute_curve(runs, metric, x), smooth) for g, runs in groups.items()}
        if all(len(c["mean"]) == 0 for c in per_group.values()):
            logged = any(metric in rec for runs in groups.values() for run in runs for rec in run["records"].values())
            if not logged:
                raise ValueError(f"no run has a finite value of the metric {metric!r}")
        curves[metric] = per_group
    return curves


def plot_fig2(curves: Mapping[str, Mapping[str, Mapping]], out: str | Path, panels=PANELS, x: str = "epoch",
              title: str | None = None, log_y: Sequence[str] = ()) -> Path:
    """One panel per metric, one line (mean) and band (± std) per group; writes the PNG ``out``.

    Panels whose metric is in ``log_y`` get a symmetric-log y axis (linear below 1), so an
    unconstrained method's cost of ~30 does not flatten the constrained ones' ~0.3."""
    unknown = [m for m in log_y if m not in dict(panels)]
    if unknown:
        raise ValueError(f"--log-y metric(s) {unknown} are not panels; panels: {[m for m, _ in panels]}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.6), squeeze=False)
    for ax, (metric, label) in zip(axes[0], panels):
        for i, (group, curve) in enumerate(curves[metric].items()):
            if len(curve["mean"]) == 0:
                continue
            color = f"C{i % 10}"
            ax.plot(curve["x"], curve["mean"], color=color, label=group, linewidth=1.6)
            ax.fill_between(curve["x"], curve["mean"] - curve["std"], curve["mean"] + curve["std"],
                            color=color, alpha=0.2, linewidth=0)
        ax.set_title(label)
        if metric in log_y:
            ax.set_yscale("symlog", linthresh=1.0)
        ax.set_xlabel("Epoch" if x == "epoch" else "Frames")
        ax.grid(alpha=0.3)
    axes[0][0].legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=150)
    plt.close(fig)
    return out


def _parse_metrics(specs: Sequence[str] | None, preset: str = "fig2"):
    if not specs:
        return PRESETS[preset]
    panels = []
    for spec in specs:
        key, _, label = spec.partition("=")
        if not key:
            raise ValueError(f"--metrics entries are KEY or KEY=LABEL, got {spec!r}")
        panels.append((key, label or key))
    return tuple(panels)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories (or their metrics.jsonl)")
    parser.add_argument("--out", default="fig2.png", help="PNG to write (default fig2.png)")
    parser.add_argument("--group-by", default="algo", help="metrics.jsonl key whose value names a curve")
    parser.add_argument("--x", default="epoch", choices=("epoch", "frames"))
    parser.add_argument("--smooth", type=int, default=1, help="moving-average window in points (default 1: none)")
    parser.add_argument("--panels", default="fig2", choices=sorted(PRESETS),
                        help="a set of panels: fig2 (default: the three Fig. 2 panels), ncrpg (NCR-PG share, "
                             "lambda* per head, policy entropy), constraint (windowed J, its SE, the batch's J)")
    parser.add_argument("--metrics", nargs="+", default=None, metavar="KEY[=LABEL]",
                        help="panels of any metrics.jsonl keys (instead of --panels)")
    parser.add_argument("--title", default=None)
    parser.add_argument("--log-y", nargs="+", default=(), metavar="KEY",
                        help="panels with a symmetric-log y axis, e.g. train/episode_cost")
    parser.add_argument("--curves-json", default=None, help="also write the curves as JSON here")
    args = parser.parse_args(argv)
    try:
        panels = _parse_metrics(args.metrics, args.panels)
        groups = group_runs([load_run(r) for r in args.runs], args.group_by)
        curves = compute_curves(groups, panels, args.x, args.smooth)
        path = plot_fig2(curves, args.out, panels, args.x, args.title, args.log_y)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    if args.curves_json:
        Path(args.curves_json).write_text(json.dumps(
            {m: {g: {k: v.tolist() for k, v in c.items()} for g, c in per.items()} for m, per in curves.items()},
            indent=1))
    for group, runs in groups.items():
        last = ", ".join(
            f"{label} {curves[m][group]['mean'][-1]:.3f}" for m, label in panels if len(curves[m][group]["mean"])
        ) or "no finite values"
        print(f"{group}: {len(runs)} run(s); last epoch: {last}")
    print(f"wrote {path}")
    return curves


if __name__ == "__main__":
    main()
