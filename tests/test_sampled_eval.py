"""The sampled policy of a checkpoint (``CheckpointPolicy(path, sampled=True)``, ``evaluate.py --sampled``).

What it must do: draw each action from the actor's probabilities (not the argmax); give the same
episodes for the same seeds whatever the worker or the batching; say in the results that it is not
the deterministic protocol; and never be averaged with deterministic results.
"""
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import dsmop_torchrl  # noqa: F401
from dsmop_torchrl.checkpoint import ACTOR_FORMAT, env_spec, save_checkpoint
from dsmop_torchrl.eval import aggregate_runs, evaluate
from dsmop_torchrl.eval.checkpoint_policy import ActorPolicy, CheckpointPolicy
from dsmop_torchrl.eval.policies import make_linear_actor
from dsmop_torchrl.eval.seeds import seed_intervals

ROOT = Path(__file__).resolve().parents[1]
BUILDER = "dsmop_torchrl.eval.policies:make_linear_actor"


def _save(path, actor, kwargs, env_id="dsmop/MergeRamp-v0", discrete=True):
    return save_checkpoint(path, {"algo": "test", "config": {"seed": 3}, "env": env_spec(env_id, {}, discrete=discrete),
                                  "actor": actor.state_dict(), "actor_builder": BUILDER, "actor_kwargs": kwargs,
                                  "epoch": 1, "frames": 10}, fmt=ACTOR_FORMAT)


def _wide_actor(seed=0, scale=0.3):
    """A linear actor over the v1 observation (9 x 5) whose probabilities vary with the observation
    and are far from one-hot, so the sampled and the argmax policies part at once."""
    torch.manual_seed(seed)
    kwargs = {"obs_shape": [9, 5], "n_actions": 5}
    actor = make_linear_actor(**kwargs)
    with torch.no_grad():
        linear = actor.module[0].module[1]
        linear.weight.normal_(0, scale)
        linear.bias.zero_()
    return actor, kwargs


def test_sampled_actor_policy_draws_from_the_actor_probabilities():
    actor, _ = _wide_actor(scale=1.0)
    policy = ActorPolicy(actor, discrete=True, sampled=True)
    obs = np.random.default_rng(1).normal(size=(4000, 9, 5)).astype(np.float32)
    actions = np.array([policy(o) for o in obs])
    with torch.no_grad():
        probs = actor.get_dist(TensorDict(observation=torch.as_tensor(obs), batch_size=[4000])).probs.numpy()
    # per action, the count's z-score against its expectation under the actor's own probabilities
    for a in range(5):
        expected, var = probs[:, a].sum(), (probs[:, a] * (1 - probs[:, a])).sum()
        assert abs((actions == a).sum() - expected) < 4 * math.sqrt(var), a
    # not the argmax: it takes another action on a good share of these states
    argmax = ActorPolicy(actor, discrete=True)
    assert np.mean(actions[:500] != np.array([argmax(o) for o in obs[:500]])) > 0.05
    # a function of the observation (and of the salt)
    assert [policy(o) for o in obs[:50]] == list(actions[:50])
    salted = ActorPolicy(actor, discrete=True, sampled=True, salt=b"other")
    assert [salted(o) for o in obs[:200]] != list(actions[:200])


def test_sampled_policy_refuses_a_continuous_actor(tmp_path):
    kwargs = {"obs_shape": [5, 5], "action_dim": 2}
    actor = make_linear_actor(**kwargs)
    with pytest.raises(ValueError, match="discrete"):
        ActorPolicy(actor, discrete=False, sampled=True)
    path = _save(tmp_path / "c.pt", actor, kwargs, discrete=False)
    with pytest.raises(ValueError, match="DiscreteMetaAction"):
        CheckpointPolicy(path, sampled=True)()
    assert CheckpointPolicy(path)().sampled is False  # the deterministic one still loads


@pytest.mark.slow
def test_sampled_evaluation_is_reproducible_batched_and_marked(tmp_path):
    actor, kwargs = _wide_actor()
    path = _save(tmp_path / "a.pt", actor, kwargs, env_id="dsmop/MergeRamp-v1")
    run = dict(env_config={}, levels=("high",), episodes=4, return_episodes=True, env_id="dsmop/MergeRamp-v1")
    sampled = CheckpointPolicy(path, sampled=True)
    assert sampled.deterministic is False and "sampled=True" in repr(sampled)
    one = evaluate(sampled, envs_per_worker=1, **run)
    # the draws are a function of the observation: the batched simulator and worker processes give
    # the same records as one episode at a time
    assert evaluate(sampled, envs_per_worker=3, **run) == one
    assert evaluate(sampled, envs_per_worker=2, workers=2, **run)["episodes"] == one["episodes"]
    assert one["protocol"]["deterministic"] is False
    det = evaluate(CheckpointPolicy(path), envs_per_worker=1, **run)
    assert det["protocol"]["deterministic"] is True
    assert det["episodes"] != one["episodes"]  # the argmax drives other episodes
    # another salt, other draws, other episodes
    other = evaluate(CheckpointPolicy(path, sampled=True, salt=b"1"), envs_per_worker=1, **run)
    assert other["episodes"] != one["episodes"]
    # sampled and deterministic results are never averaged together
    with pytest.raises(ValueError, match="mix deterministic and sampled"):
        aggregate_runs([det, one])
    with pytest.raises(ValueError, match="mix deterministic and sampled"):
        seed_intervals([det, one, one], metrics=("success_rate",), reps=50)
    agg = aggregate_runs([one, other])
    assert agg["deterministic"] is False and agg["n_runs"] == 2
    assert aggregate_runs([det])["deterministic"] is True


def _evaluate_recipe():
    spec = importlib.util.spec_from_file_location("recipe_evaluate", ROOT / "recipes" / "evaluate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_evaluate_recipe_sampled(tmp_path, capsys):
    actor, kwargs = _wide_actor()
    path = _save(tmp_path / "a.pt", actor, kwargs, env_id="dsmop/MergeRamp-v1")
    recipe = _evaluate_recipe()
    common = ["--episodes", "2", "--levels", "low", "--workers", "1"]
    recipe.main([str(path), "--sampled", *common, "--out", str(tmp_path / "s")])
    recipe.main([str(path), *common, "--out", str(tmp_path / "d")])
    s = json.loads((tmp_path / "s" / "results.json").read_text())
    d = json.loads((tmp_path / "d" / "results.json").read_text())
    assert s["protocol"]["deterministic"] is False and s["name"] == "test (sampled)"
    assert d["protocol"]["deterministic"] is True and d["name"] == "test"
    with pytest.raises(SystemExit):
        recipe.main(["--aggregate", str(tmp_path / "s" / "results.json"), str(tmp_path / "d" / "results.json"),
                     "--out", str(tmp_path / "agg")])
    assert "mix deterministic and sampled" in capsys.readouterr().err
    for bad in ([str(path), "--salt", "x", "--out", str(tmp_path / "x")],  # --salt without --sampled
                ["--aggregate", str(tmp_path / "s" / "results.json"), "--sampled", "--out", str(tmp_path / "x")],
                [str(path), "--sampled"]):  # no --out: a run directory's results.json is the protocol's
        with pytest.raises(SystemExit):
            recipe.main(bad)
    assert not (tmp_path / "x").exists() and not (tmp_path / "results.json").exists()
