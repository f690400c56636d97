"""Across training seeds: interval estimates with rliable (stratified bootstrap CIs, mean and IQM).

Each run (training seed) contributes its evaluation results (what :func:`dsmop_torchrl.eval.evaluate`
returns, or a results.json); each (density level, metric) is one score per run, and rliable's
stratified bootstrap over runs gives the 95% confidence interval of the mean and of the
interquartile mean. With 3 seeds these intervals are wide, as they should be.

>>> runs = [{"levels": {"high": {"success_rate": s, "avg_cost": 0.2}}} for s in (0.8, 0.9, 1.0)]
>>> est = seed_intervals(runs, metrics=("success_rate",), reps=200)
>>> round(est["high"]["success_rate"]["mean"], 3), est["high"]["success_rate"]["n_runs"]
(0.9, 3)
>>> 0.8 <= est["high"]["success_rate"]["mean_ci"][0] <= 0.9 <= est["high"]["success_rate"]["mean_ci"][1] <= 1.0
True
"""
from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dsmop_torchrl.envs import DENSITY_LEVELS
from dsmop_torchrl.eval.tables import policy_kinds

#: the metrics of Table I
TABLE_I_METRICS = ("success_rate", "avg_cost", "avg_step_reward")


def _levels(results: Mapping[str, Any]) -> Mapping[str, Any]:
    return results["levels"] if "levels" in results else results


def interval_estimates(scores: Mapping[str, Any], func, reps: int, confidence: float = 0.95,
                       seed: int = 0) -> tuple[dict, dict]:
    """rliable's ``get_interval_estimates`` (stratified bootstrap, percentile intervals), reproducible:
    rliable's bootstraps draw their indices from numpy's global RNG whatever ``random_state`` says
    (rliable 1.x: ``StratifiedBootstrap.update_indices``, ``StratifiedIndependentBootstrap._get_indices``),
    so that RNG is seeded with ``seed`` for the call and the caller's state put back after it."""
    from rliable import library as rly

    global_state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # rliable passes arch a RandomState, which arch deprecates
            warnings.simplefilter("ignore", FutureWarning)
            return rly.get_interval_estimates(scores, func, reps=reps, confidence_interval_size=confidence,
                                              random_state=np.random.RandomState(seed))
    finally:
        np.random.set_state(global_state)


def seed_intervals(runs: Sequence[Mapping[str, Any]], metrics: Sequence[str] = TABLE_I_METRICS,
                   reps: int = 10_000, confidence: float = 0.95, seed: int = 0,
                   levels: Sequence[str] | None = None) -> dict:
    """``{level: {metric: {"mean", "iqm", "mean_ci": [lo, hi], "iqm_ci": [lo, hi], "n_runs"}}}`` over
    ``runs`` (one evaluation result per training seed), by rliable's stratified bootstrap
    (``reps`` replications, ``confidence`` coverage, percentile intervals; ``seed`` fixes them).
    ``levels``: the level names to read (default: the density levels every run has)."""
    from rliable import metrics as rly_metrics

    runs = list(runs)
    if not runs:
        raise ValueError("seed_intervals needs at least one run")
    policy_kinds(runs)  # refuses to mix deterministic and sampled evaluations
    runs = [_levels(r) for r in runs]
    levels = [lv for lv in (DENSITY_LEVELS if levels is None else levels) if all(lv in r for r in runs)]
    if not levels:
        raise ValueError("the runs share no density level")

    def aggregate(scores: np.ndarray) -> np.ndarray:
        return np.array([rly_metrics.aggregate_mean(scores), rly_metrics.aggregate_iqm(scores)])

    out: dict[str, dict] = {}
    for level in levels:
        out[level] = {}
        for metric in metrics:
            if not all(metric in r[level] for r in runs):
                raise ValueError(f"a run lacks {level!r}/{metric!r}")
            scores = np.array([[float(r[level][metric])] for r in runs])  # [runs, 1 task]
            point, interval = interval_estimates({"m": scores}, aggregate, reps, confidence, seed)
            (mean, iqm), ci = point["m"], interval["m"]
            out[level][metric] = {"mean": float(mean), "iqm": float(iqm), "mean_ci": [float(ci[0, 0]), float(ci[1, 0])],
                                  "iqm_ci": [float(ci[0, 1]), float(ci[1, 1])], "n_runs": len(runs)}
    return out
