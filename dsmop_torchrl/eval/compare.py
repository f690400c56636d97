"""Two rows of a table compared by docs/protocol.md's pre-registered rule ("How each comparison is decided").

The primary metric is the high-density success rate. Three statistics feed one outcome:

* over training seeds: rliable's probability of improvement P(a > b) of the per-seed success rates,
  with its 95% stratified-bootstrap CI (:func:`probability_of_improvement`);
* over the shared evaluation episodes (episode i of a's seed s paired with episode i of b's seed s,
  pooled over the seeds both rows have): McNemar's exact two-sided test on the discordant pairs
  (:func:`mcnemar_exact`) and a paired bootstrap of the mean cost difference cost(a) - cost(b)
  that resamples the pairs within each seed (:func:`paired_cost_bootstrap`);
* :func:`decide` turns them into exactly one of :data:`OUTCOMES`.

Every function is pure, and each bootstrap takes its seed, so the same inputs give the same numbers.

>>> decide(poi_ci=(0.6, 1.0), a_only=12, b_only=2, p=0.01, cost_ci=(-0.2, 0.1))
('a better', 'a')
>>> decide(poi_ci=(0.6, 1.0), a_only=12, b_only=2, p=0.01, cost_ci=(0.1, 0.3))
('trade-off', 'a')
>>> decide(poi_ci=(0.4, 1.0), a_only=12, b_only=2, p=0.01, cost_ci=(-0.2, 0.1))
('not separated', None)
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dsmop_torchrl.eval.seeds import interval_estimates

#: the level a comparison is decided on (the paper's headline, and where methods separate)
PRIMARY_LEVEL = "high"
#: McNemar's significance level
ALPHA = 0.05
#: the outcomes docs/protocol.md allows, one per comparison
OUTCOMES = ("a better", "b better", "trade-off", "not separated")


def probability_of_improvement(success_a: Sequence[float], success_b: Sequence[float], reps: int = 10_000,
                               confidence: float = 0.95, seed: int = 0) -> dict:
    """rliable's P(a > b) over training seeds (one score per seed, one task) and its stratified
    bootstrap CI (``reps`` replications, a and b resampled independently, percentile interval).
    Returns ``{"poi", "ci": [lo, hi], "n_a", "n_b"}``."""
    from rliable import metrics as rly_metrics

    a, b = (np.asarray(s, dtype=np.float64).reshape(-1, 1) for s in (success_a, success_b))
    if len(a) == 0 or len(b) == 0:
        raise ValueError(f"probability_of_improvement needs a score per seed for both rows, got {len(a)} and {len(b)}")
    point, interval = interval_estimates({"a,b": (a, b)}, rly_metrics.probability_of_improvement, reps,
                                         confidence, seed)
    ci = np.asarray(interval["a,b"]).reshape(-1)
    return {"poi": float(point["a,b"]), "ci": [float(ci[0]), float(ci[1])], "n_a": len(a), "n_b": len(b)}


def binomial_two_sided_p(k: int, n: int) -> float:
    """The exact two-sided binomial p of ``k`` successes in ``n`` trials at probability 1/2 (scipy's
    ``binomtest``); 1 for ``n = 0`` (no discordant pair: nothing tells the rows apart)."""
    if n == 0:
        return 1.0
    from scipy.stats import binomtest

    return float(binomtest(int(k), int(n), 0.5, alternative="two-sided").pvalue)


def mcnemar_exact(success_a: Sequence[bool], success_b: Sequence[bool]) -> dict:
    """McNemar's exact two-sided test on paired episode outcomes: ``a_only`` pairs a succeeded and b
    did not, ``b_only`` the other way; ``p`` the exact binomial p of the discordant pairs.
    Returns ``{"a_only", "b_only", "n_pairs", "p"}``."""
    a, b = np.asarray(success_a, dtype=bool), np.asarray(success_b, dtype=bool)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"mcnemar_exact needs two equally long lists of paired outcomes, got {a.shape} and {b.shape}")
    a_only, b_only = int(np.sum(a & ~b)), int(np.sum(~a & b))
    return {"a_only": a_only, "b_only": b_only, "n_pairs": int(a.size),
            "p": binomial_two_sided_p(a_only, a_only + b_only)}


def paired_cost_bootstrap(cost_a: Sequence[Sequence[float]], cost_b: Sequence[Sequence[float]],
                          reps: int = 10_000, confidence: float = 0.95, seed: int = 0) -> dict:
    """The mean cost difference cost(a) - cost(b) over the episode pairs pooled across seeds, and its
    paired bootstrap CI: each replication resamples the pairs within each seed (stratified: every
    seed keeps its number of pairs), ``reps`` replications, percentile interval. ``cost_a[s][i]``
    pairs with ``cost_b[s][i]``. Returns ``{"diff", "ci": [lo, hi], "n_pairs"}``."""
    if len(cost_a) != len(cost_b) or not cost_a:
        raise ValueError(f"paired_cost_bootstrap needs the same seeds for both rows, got {len(cost_a)} and {len(cost_b)}")
    diffs = []
    for s, (ca, cb) in enumerate(zip(cost_a, cost_b)):
        ca, cb = np.asarray(ca, dtype=np.float64), np.asarray(cb, dtype=np.float64)
        if ca.shape != cb.shape or ca.ndim != 1 or not ca.size:
            raise ValueError(f"paired_cost_bootstrap: seed {s} has {ca.shape} and {cb.shape} costs, not one per pair")
        diffs.append(ca - cb)
    n_pairs = sum(d.size for d in diffs)
    rng = np.random.default_rng(seed)
    totals = np.zeros(reps)
    for d in diffs:  # the sum of each replication's resampled pairs, seed by seed
        totals += d[rng.integers(0, d.size, size=(reps, d.size))].sum(axis=1)
    tail = 100.0 * (1.0 - confidence) / 2.0
    lo, hi = np.percentile(totals / n_pairs, [tail, 100.0 - tail])
    return {"diff": float(np.concatenate(diffs).mean()), "ci": [float(lo), float(hi)], "n_pairs": int(n_pairs)}


def decide(poi_ci: Sequence[float], a_only: int, b_only: int, p: float, cost_ci: Sequence[float],
           alpha: float = ALPHA) -> tuple[str, str | None]:
    """``(outcome, ahead)`` by docs/protocol.md: a row is ahead when the PoI CI lies wholly on its side
    of 0.5 and McNemar's p < ``alpha`` with that row having more discordant successes. It is
    ``better`` unless the cost difference CI lies wholly on its costly side (a: above 0, b: below 0),
    then the outcome is ``trade-off``. Anything else: ``not separated`` (ahead None)."""
    for ahead in ("a", "b"):
        poi_side = poi_ci[0] > 0.5 if ahead == "a" else poi_ci[1] < 0.5
        mcnemar_side = p < alpha and (a_only > b_only if ahead == "a" else b_only > a_only)
        if poi_side and mcnemar_side:
            costs_more = cost_ci[0] > 0.0 if ahead == "a" else cost_ci[1] < 0.0
            return ("trade-off" if costs_more else f"{ahead} better"), ahead
    return "not separated", None


def deviation_verdicts(joint: str, own: Mapping[str, str]) -> dict[str, str]:
    """docs/protocol.md's "Adopted deviations": ``kept`` or ``reverted`` for each deviation, from the
    outcome of the joint comparison (the default against the paper's configuration) and of each
    deviation's own (``own``: deviation -> outcome of the default against the default with it off).
    Jointly ``a better``: a deviation stays unless turning it off is better (``b better``); else a
    deviation stays only if its own comparison is ``a better``.

    >>> deviation_verdicts("a better", {"x": "not separated", "y": "b better"})
    {'x': 'kept', 'y': 'reverted'}
    >>> deviation_verdicts("not separated", {"x": "not separated", "y": "a better"})
    {'x': 'reverted', 'y': 'kept'}
    """
    for outcome in (joint, *own.values()):
        if outcome not in OUTCOMES:
            raise ValueError(f"unknown comparison outcome {outcome!r}; valid: {list(OUTCOMES)}")
    if joint == "a better":
        return {d: "reverted" if o == "b better" else "kept" for d, o in own.items()}
    return {d: "kept" if o == "a better" else "reverted" for d, o in own.items()}


def paired_episodes(runs_a: Mapping[int, Mapping[str, Any]], runs_b: Mapping[int, Mapping[str, Any]],
                    level: str = PRIMARY_LEVEL, names: tuple[str, str] = ("a", "b")) -> dict:
    """The episode pairs of the seeds both rows have (sorted), from each results.json's
    ``per_episode[level]`` (:func:`dsmop_torchrl.eval.protocol.episode_outcomes`): ``{"seeds",
    "success_a", "success_b" (pooled booleans), "cost_a", "cost_b" (per seed)}``. ``ValueError``
    naming the row (``names``) and seed when a result lacks the record or the two did not run the
    same episodes."""
    seeds = sorted(set(runs_a) & set(runs_b))
    if not seeds:
        raise ValueError(f"the rows share no training seed ({names[0]}: {sorted(runs_a)}, {names[1]}: {sorted(runs_b)})")
    out: dict[str, Any] = {"seeds": seeds, "success_a": [], "success_b": [], "cost_a": [], "cost_b": []}
    for seed in seeds:
        ea, eb = (_episodes(runs[seed], level, f"{row} seed {seed}") for row, runs in zip(names, (runs_a, runs_b)))
        if ea["first_seed"] != eb["first_seed"] or len(ea["success"]) != len(eb["success"]):
            raise ValueError(f"seed {seed}: {names[0]} and {names[1]} ran different {level} episodes "
                             f"({len(ea['success'])} from {ea['first_seed']}, {len(eb['success'])} from "
                             f"{eb['first_seed']}), so none pair")
        out["success_a"] += [c == "1" for c in ea["success"]]
        out["success_b"] += [c == "1" for c in eb["success"]]
        out["cost_a"].append(list(ea["cost"]))
        out["cost_b"].append(list(eb["cost"]))
    return out


def _episodes(results: Mapping[str, Any], level: str, where: str) -> Mapping[str, Any]:
    record = (results.get("per_episode") or {}).get(level)
    if not isinstance(record, Mapping) or not {"first_seed", "success", "cost"} <= set(record):
        raise ValueError(f"{where}: results.json has no per_episode.{level} record (first_seed, success, cost): "
                         "evaluated before episode outcomes were recorded; re-evaluate it (recipes/evaluate.py)")
    if len(record["success"]) != len(record["cost"]):
        raise ValueError(f"{where}: per_episode.{level} has {len(record['success'])} outcomes and "
                         f"{len(record['cost'])} costs")
    return record


def compare_rows(runs_a: Mapping[int, Mapping[str, Any]], runs_b: Mapping[int, Mapping[str, Any]],
                 level: str = PRIMARY_LEVEL, reps: int = 10_000, seed: int = 0, alpha: float = ALPHA,
                 names: tuple[str, str] = ("a", "b")) -> dict:
    """One comparison of two rows, each ``{training seed: results.json}`` (every finished seed):
    the PoI over all their seeds, McNemar and the cost bootstrap over the seeds both have, and the
    outcome (:func:`decide`). ``names`` name the rows in errors."""
    pairs = paired_episodes(runs_a, runs_b, level, names)  # checks the records before the slow bootstrap
    success = [[float(r["levels"][level]["success_rate"]) for _, r in sorted(runs.items())] for runs in (runs_a, runs_b)]
    poi = probability_of_improvement(*success, reps=reps, seed=seed)
    mcnemar = mcnemar_exact(pairs["success_a"], pairs["success_b"])
    cost = paired_cost_bootstrap(pairs["cost_a"], pairs["cost_b"], reps=reps, seed=seed)
    outcome, ahead = decide(poi["ci"], mcnemar["a_only"], mcnemar["b_only"], mcnemar["p"], cost["ci"], alpha)
    return {"level": level, "outcome": outcome, "ahead": ahead, "poi": poi, "mcnemar": mcnemar, "cost_diff": cost,
            "paired_seeds": pairs["seeds"], "reps": reps, "alpha": alpha}


def format_outcome(comparison: Mapping[str, Any]) -> str:
    """``a better``, ``trade-off (b succeeds more, costs more)``, ``not separated``."""
    if comparison["outcome"] == "trade-off":
        return f"trade-off ({comparison['ahead']} succeeds more, costs more)"
    return comparison["outcome"]


def format_numbers(comparison: Mapping[str, Any]) -> str:
    """The numbers the outcome rests on, one markdown cell each: PoI [CI] | McNemar | cost diff [CI]."""
    poi, mc, cost = comparison["poi"], comparison["mcnemar"], comparison["cost_diff"]
    return (f"{poi['poi']:.2f} [{poi['ci'][0]:.2f}, {poi['ci'][1]:.2f}] ({poi['n_a']} vs {poi['n_b']} seeds) | "
            f"{mc['a_only']} a only / {mc['b_only']} b only of {mc['n_pairs']}, {_format_p(mc['p'])} | "
            f"{cost['diff']:+.3f} [{cost['ci'][0]:+.3f}, {cost['ci'][1]:+.3f}]")


def _format_p(p: float) -> str:
    """``p = 0.0021``; an exact p below the smallest float (thousands of discordant pairs one way) as a bound.

    >>> _format_p(0.00213), _format_p(1.0), _format_p(0.0)
    ('p = 0.0021', 'p = 1', 'p < 1e-300')
    """
    return f"p = {p:.2g}" if p > 0 else "p < 1e-300"


__all__ = [
    "ALPHA",
    "OUTCOMES",
    "PRIMARY_LEVEL",
    "binomial_two_sided_p",
    "compare_rows",
    "decide",
    "deviation_verdicts",
    "format_numbers",
    "format_outcome",
    "mcnemar_exact",
    "paired_cost_bootstrap",
    "paired_episodes",
    "probability_of_improvement",
]
