"""Result tables: markdown rows / tables of evaluation results, and mean ± std over training seeds.

``results`` everywhere is what :func:`dsmop_torchrl.eval.evaluate` returns (or its ``"levels"``
mapping), or what :func:`aggregate_runs` returns, where each metric is ``{"mean", "std", "n"}``
and is printed as ``mean ± std``.

Two layouts:

* :func:`format_markdown_table` -- one row per method, one column per (level, metric);
* :func:`format_table_i` -- the paper's Table I layout: rows (density, metric), one column per method.
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dsmop_torchrl.envs import DENSITY_LEVELS

LEVEL_TITLES = {"low": "Low", "medium": "Medium", "high": "High"}

#: (metric key, column title, kind) in Table I order, then the extra metrics.
TABLE_METRICS: tuple[tuple[str, str, str], ...] = (
    ("success_rate", "Success Rate ↑", "percent"),
    ("avg_cost", "Average Cost ↓", "float3"),
    ("avg_step_reward", "Average Step Reward ↑", "float3"),
    ("crash_rate", "Crash Rate ↓", "percent"),
    ("mean_speed", "Mean Speed [m/s]", "float2"),
    ("episode_length", "Episode Length [steps]", "float1"),
)
_KINDS = {key: kind for key, _, kind in TABLE_METRICS}

#: metrics that aggregate_runs averages over runs (objectives.* too)
AGGREGATED_METRICS = (
    "success_rate", "crash_rate", "offroad_rate", "timeout_rate", "avg_cost", "avg_step_reward",
    "avg_return", "mean_speed", "episode_length", "mean_density",
)


def _levels_of(results: Mapping[str, Any]) -> Mapping[str, Any]:
    if not isinstance(results, Mapping):
        raise TypeError(f"results must be a dict, got {type(results).__name__}")
    levels = results["levels"] if "levels" in results else results
    if not isinstance(levels, Mapping) or not levels:
        raise ValueError("results has no levels")
    unknown = [k for k in levels if k not in DENSITY_LEVELS]
    if unknown:
        raise ValueError(f"results has unknown density level(s) {unknown}; valid: {list(DENSITY_LEVELS)}")
    return levels


def _ordered(levels: Sequence[str]) -> list[str]:
    return [lv for lv in DENSITY_LEVELS if lv in levels]


def format_value(metric: str, value: Any) -> str:
    """One cell: ``96.75%`` / ``0.232`` / ``96.75 ± 1.20%`` (an aggregated ``{"mean", "std"}``; one run,
    ``"n": 1``, has no spread to show, so no ``± 0.00``)."""
    kind = _KINDS.get(metric, "float3")
    if isinstance(value, Mapping):
        mean, std = float(value["mean"]), float(value["std"])
        if value.get("n") == 1:
            std = None
    else:
        mean, std = float(value), None
    if kind == "percent":
        mean, std = 100.0 * mean, None if std is None else 100.0 * std
        digits, unit = 2, "%"
    else:
        digits, unit = {"float1": 1, "float2": 2, "float3": 3}[kind], ""
    if std is None:
        return f"{mean:.{digits}f}{unit}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}{unit}"


def _level_title(level: str) -> str:
    lo, hi = DENSITY_LEVELS[level]
    return f"{LEVEL_TITLES.get(level, level)} ({lo}–{hi})"


def markdown_header(levels: Sequence[str] = tuple(DENSITY_LEVELS), metrics=TABLE_METRICS) -> str:
    """Header and separator lines of :func:`format_markdown_table`."""
    cols = ["Method"] + [f"{_level_title(lv)} {title}" for lv in _ordered(levels) for _, title, _ in metrics]
    return "| " + " | ".join(cols) + " |\n|" + "|".join(["---"] + ["---:"] * (len(cols) - 1)) + "|"


def format_markdown_row(name: str, results: Mapping[str, Any], levels: Sequence[str] | None = None,
                        metrics=TABLE_METRICS) -> str:
    """``| name | <level metrics...> |`` -- levels in DENSITY_LEVELS order (default: those in results)."""
    lv_results = _levels_of(results)
    levels = _ordered(lv_results if levels is None else levels)
    cells = [str(name)]
    for level in levels:
        if level not in lv_results:
            raise ValueError(f"results for {name!r} lack the density level {level!r}")
        for key, _, _ in metrics:
            if key not in lv_results[level]:
                raise ValueError(f"results for {name!r}, level {level!r} lack the metric {key!r}")
            cells.append(format_value(key, lv_results[level][key]))
    return "| " + " | ".join(cells) + " |"


def format_markdown_table(rows: Sequence[tuple[str, Mapping[str, Any]] | str],
                          levels: Sequence[str] | None = None, metrics=TABLE_METRICS) -> str:
    """Header + one row per method. ``rows``: ``(name, results)`` pairs or rows already formatted by
    :func:`format_markdown_row` (then with the same ``levels``).  ``levels`` defaults to those of
    the first ``(name, results)`` pair, else all three."""
    rows = list(rows)
    if not rows:
        raise ValueError("format_markdown_table needs at least one row")
    if levels is None:
        first = next((r for r in rows if not isinstance(r, str)), None)
        levels = list(_levels_of(first[1])) if first is not None else list(DENSITY_LEVELS)
    levels = _ordered(levels)
    n_cols = 1 + len(levels) * len(metrics)
    lines = [markdown_header(levels, metrics)]
    for row in rows:
        if isinstance(row, str):
            if row.count("|") - 1 != n_cols:
                raise ValueError(f"row {row!r} does not have the {n_cols} columns of levels {levels}")
            lines.append(row)
        else:
            name, results = row
            lines.append(format_markdown_row(name, results, levels, metrics))
    return "\n".join(lines) + "\n"


def format_table_i(named_results: Mapping[str, Mapping[str, Any]] | Sequence[tuple[str, Mapping[str, Any]]],
                   levels: Sequence[str] | None = None, metrics=TABLE_METRICS[:3],
                   references: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    """The paper's Table I layout: ``| Density | Metric | method 1 | method 2 | ... |``.

    ``references`` (method name -> results, e.g. the paper's) puts a reference value in brackets
    after each of that method's cells, ``82.50% (94.50%)``, so a wide comparison keeps one column
    per method; a metric the reference lacks gets no bracket. A method whose results are None has
    none yet: its cells read ``pending`` (with the reference in brackets).
    """
    pairs = list(named_results.items()) if isinstance(named_results, Mapping) else list(named_results)
    if not pairs:
        raise ValueError("format_table_i needs at least one method")
    per_method = [(name, None if res is None else _levels_of(res)) for name, res in pairs]
    refs = {name: _levels_of(res) for name, res in (references or {}).items()}
    unknown = [name for name in refs if name not in dict(per_method)]
    if unknown:
        raise ValueError(f"references for unknown method(s) {unknown}; methods: {[n for n, _ in per_method]}")
    if levels is None:
        levels = next((lv for _, lv in per_method if lv is not None), DENSITY_LEVELS)
    levels = _ordered(levels)
    lines = ["| Density | Metric | " + " | ".join(name for name, _ in per_method) + " |",
             "|---|---|" + "|".join(["---:"] * len(per_method)) + "|"]
    for level in levels:
        for i, (key, title, _) in enumerate(metrics):
            cells = []
            for name, lv in per_method:
                if lv is not None and (level not in lv or key not in lv[level]):
                    raise ValueError(f"results for {name!r} lack {level!r}/{key!r}")
                cell = "pending" if lv is None else format_value(key, lv[level][key])
                ref = refs.get(name, {}).get(level, {})
                if key in ref:
                    cell += f" ({format_value(key, ref[key])})"
                cells.append(cell)
            lines.append(f"| {_level_title(level) if i == 0 else ''} | {title} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _mean_std(values: list[float]) -> dict:
    arr = np.asarray(values, dtype=np.float64)
    return {"mean": float(arr.mean()), "std": float(arr.std(ddof=1)) if len(arr) > 1 else 0.0, "n": len(arr)}


def policy_kinds(results_list: Sequence[Mapping[str, Any]]) -> list[bool]:
    """Per result, whether it evaluated the deterministic policy (``protocol.deterministic``, or an
    aggregate's ``deterministic``; a result with neither is a deterministic one). Raises a
    ValueError if they differ: a sampled policy's numbers are not the protocol's."""
    kinds = []
    for r in results_list:
        protocol = r.get("protocol") if isinstance(r.get("protocol"), Mapping) else {}
        kinds.append(bool(protocol.get("deterministic", r.get("deterministic", True))))
    if len(set(kinds)) > 1:
        raise ValueError(f"runs mix deterministic and sampled policies (protocol.deterministic per run: {kinds})")
    return kinds


def aggregate_runs(results_list: Sequence[Mapping[str, Any]]) -> dict:
    """Mean ± sample std (ddof=1; 0 for one run) of each level metric over runs (training seeds).

    Every run must cover the same levels with the same number of episodes, and evaluate the same
    kind of policy (``protocol.deterministic``; a result without it is a deterministic one).
    """
    results_list = list(results_list)
    if not results_list:
        raise ValueError("aggregate_runs needs at least one result")
    kinds = policy_kinds(results_list)
    per_run = [_levels_of(r) for r in results_list]
    levels = _ordered(per_run[0])
    for i, lv in enumerate(per_run[1:], start=1):
        if _ordered(lv) != levels:
            raise ValueError(f"run {i} has levels {_ordered(lv)}, run 0 has {levels}")
    out: dict[str, Any] = {}
    for level in levels:
        n_eps = {int(lv[level]["n_episodes"]) for lv in per_run}
        if len(n_eps) != 1:
            raise ValueError(f"runs differ in n_episodes at level {level!r}: {sorted(n_eps)}")
        agg: dict[str, Any] = {"density_range": list(DENSITY_LEVELS[level]), "n_episodes": n_eps.pop()}
        for key in AGGREGATED_METRICS:
            if all(key in lv[level] for lv in per_run):
                agg[key] = _mean_std([lv[level][key] for lv in per_run])
        if all("objectives" in lv[level] for lv in per_run):
            names = per_run[0][level]["objectives"]
            agg["objectives"] = {k: _mean_std([lv[level]["objectives"][k] for lv in per_run]) for k in names}
        out[level] = agg
    return {"aggregate": "mean ± sample std (ddof=1) over runs", "n_runs": len(results_list),
            "deterministic": kinds[0], "levels": out}


def _jsonable(obj: Any) -> Any:
    """Plain JSON data: tuples -> lists, numpy scalars -> Python, non-finite floats -> None."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return repr(obj)


def write_results(results: Mapping[str, Any], out_dir: str | os.PathLike, name: str,
                  checkpoint: str | os.PathLike | None = None, **metadata: Any) -> tuple[Path, Path]:
    """Write ``<out_dir>/results.json`` (``results`` plus ``name``, ``checkpoint`` and ``metadata``,
    e.g. algo / epoch / frames) and ``<out_dir>/results.md`` (the paper's Table I layout,
    :func:`format_table_i`: a row per density level and metric of :data:`TABLE_METRICS`, one column
    for ``name``). Returns both paths."""
    _levels_of(results)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = {"name": str(name)}
    if checkpoint is not None:
        payload["checkpoint"] = str(Path(checkpoint).resolve())
    payload.update(metadata)
    payload.update(results)
    json_path, md_path = out / "results.json", out / "results.md"
    json_path.write_text(json.dumps(_jsonable(payload), indent=2) + "\n")
    md_path.write_text(format_table_i([(str(name), results)], metrics=TABLE_METRICS))
    return json_path, md_path


__all__ = [
    "AGGREGATED_METRICS",
    "TABLE_METRICS",
    "aggregate_runs",
    "format_markdown_row",
    "format_markdown_table",
    "format_table_i",
    "format_value",
    "markdown_header",
    "write_results",
]
