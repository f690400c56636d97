"""The tutorials in docs/tutorials run, and do what they say: learning moved and the constraint holds."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

TUTORIALS = Path(__file__).resolve().parents[1] / "docs" / "tutorials"


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"tutorial_{name}", TUTORIALS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # definitions only: the loop runs under __main__
    return module


@pytest.mark.slow
def test_any_env_tutorial_learns_both_objectives_under_the_cost_limit():
    """15 epochs of 1000 frames (~25 s of one core). Seeds 0, 1, 2 gave: progress 12.1-12.9 at
    epoch 0 -> 18.8-19.8 (mean of the last 5), smoothness -22.4..-23.2 -> -5.0..-6.3, the stochastic
    policy's J_c 3.7-4.0 -> 0.73-1.07 (limit 1; it hovers about the limit, switching between the
    branches), and the greedy policy 19.0 / -4.0 / cost 0 each time (run 1 m per step in the zone,
    2 elsewhere: the best policy under the limit)."""
    tutorial = load("any_env")
    args = tutorial.parse_args(["--epochs", "15", "--seed", "0"])
    out = tutorial.train(args, log=lambda line: None)
    history, final = out["history"], out["final"]

    def last(key):
        return sum(h[key] for h in history[-5:]) / 5

    first = history[0]
    # learning moved: both objectives' returns rose (units: 0.5 per metre; -1 per speed step changed)
    assert last("return_progress") > first["return_progress"] + 5.0
    assert last("return_smoothness") > first["return_smoothness"] + 10.0
    # the constraint: the random start is violating it (J_c ~ 4 > 1) ...
    assert first["j_cost"] > 2 * args.cost_limit and first["branch"] == "rectify"
    # ... the stochastic policy ends near its limit (full speed would cost 6), and both branches ran
    assert last("j_cost") < 1.5 * args.cost_limit
    assert {h["branch"] for h in history} == {"NCR-PG", "rectify"}
    # the trained policy, greedy, meets it and keeps most of the progress
    assert final["cost"] <= args.cost_limit
    assert final["return_progress"] > first["return_progress"] + 5.0


def test_the_tutorial_env_follows_both_conventions():
    """Vector reward (MO-Gymnasium) and a Python-float info cost (Safety-Gymnasium), through EnvObjectives."""
    tutorial = load("any_env")
    env = tutorial.make_env(seed=0)
    td = env.rollout(25)
    assert td["next", "objectives"].shape == (25, 2) and td["next", "cost"].shape == (25, 1)
    assert td["next", "reward"].shape == (25, 2)
    assert bool(td["next", "truncated"][-1]) and td.shape == (25,)
