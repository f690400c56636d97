"""The step-effect study (recipes/studies/step_effect.py): coupled sampling, paired differences, the
branches' steps from one state, and its command line on a tiny training checkpoint."""
import copy
import importlib.util
import json
import math
import sys

import numpy as np
import pytest
import torch
from test_agent import build_agent, fixed_batch, small_config
from recipe_helpers import ROOT, lock_holder, run_recipe

from dsmop_torchrl.eval.checkpoint_policy import coupled_uniform, inverse_cdf_action
from dsmop_torchrl.modules import make_actor
from dsmop_torchrl.train.checkpoint import check_settings_outside_state, parse_settings, state_differences, with_settings


def _load_study():
    """recipes/studies/step_effect.py as the module ``step_effect`` (studies are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location("step_effect", ROOT / "recipes" / "studies" / "step_effect.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["step_effect"] = module  # its policy factories pickle by module name
    spec.loader.exec_module(module)
    return module


study = _load_study()
SampledActorPolicy, paired_difference = study.SampledActorPolicy, study.paired_difference
summarize_effects, take_steps = study.summarize_effects, study.take_steps


def test_coupled_uniform_is_a_deterministic_uniform_of_the_observation():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(4000, 8, 5)).astype(np.float32)
    u = np.array([coupled_uniform(o) for o in obs])
    assert ((u >= 0) & (u < 1)).all()
    assert coupled_uniform(obs[0]) == u[0] and coupled_uniform(obs[0].copy()) == u[0]
    assert coupled_uniform(obs[0], b"other") != u[0]
    # Kolmogorov-Smirnov distance to U(0, 1): about 0.02 at n = 4000 (0.05 is far beyond the 1% level)
    grid = np.sort(u)
    ks = np.max(np.abs(grid - (np.arange(len(grid)) + 0.5) / len(grid)))
    assert ks < 0.05
    assert abs(np.corrcoef(u[:-1], u[1:])[0, 1]) < 0.1


def test_inverse_cdf_action_against_the_definition():
    rng = np.random.default_rng(1)
    for _ in range(200):
        probs = rng.dirichlet(np.ones(5))
        u = rng.random()
        cdf = np.cumsum(probs)
        expected = next(a for a in range(5) if u < cdf[a] or a == 4)  # smallest a with P(A <= a) > u
        assert inverse_cdf_action(probs, u) == expected
    # a fine grid of u gives every action its probability
    probs = np.array([0.1, 0.25, 0.05, 0.4, 0.2])
    counts = np.bincount([inverse_cdf_action(probs, u) for u in (np.arange(10000) + 0.5) / 10000], minlength=5)
    np.testing.assert_allclose(counts / 10000, probs, atol=2e-4)
    assert inverse_cdf_action(probs, 1 - 1e-17) == 4


def _export(actor):
    return {"actor_builder": "dsmop_torchrl.modules:make_actor",
            "actor_kwargs": {"obs_shape": (8, 5), "n_actions": 5, "hidden": (16,)},
            "actor": copy.deepcopy(actor.state_dict())}


def test_sampled_policy_samples_the_actor_and_couples_two_close_policies():
    torch.manual_seed(0)
    actor = make_actor((8, 5), n_actions=5, hidden=(16,))
    with torch.no_grad():
        actor.module[0].module[1][-1].weight.normal_(0, 1.0)  # far from uniform
    policy = SampledActorPolicy(_export(actor))()
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(3000, 8, 5)).astype(np.float32)
    actions = np.array([policy(o) for o in obs])
    with torch.no_grad():
        from tensordict import TensorDict
        probs = actor.get_dist(TensorDict(observation=torch.as_tensor(obs), batch_size=[3000])).probs.numpy()
    # the actions are draws from the policy's probabilities: per action, the count's z-score
    for a in range(5):
        expected, var = probs[:, a].sum(), (probs[:, a] * (1 - probs[:, a])).sum()
        assert abs((actions == a).sum() - expected) < 4 * math.sqrt(var), a
    # a slightly different policy draws the same action almost everywhere (common random numbers) ...
    close = copy.deepcopy(actor)
    with torch.no_grad():
        close.module[0].module[1][-1].bias.add_(torch.tensor([0.05, -0.05, 0.0, 0.02, 0.0]))
    other = SampledActorPolicy(_export(close))()
    differ = np.mean([other(o) != a for o, a in zip(obs[:1000], actions[:1000])])
    assert differ < 0.05
    # ... and another salt draws independently
    salted = SampledActorPolicy(_export(actor), salt=b"x")()
    assert np.mean([salted(o) != a for o, a in zip(obs[:1000], actions[:1000])]) > 0.3


def test_sampled_policy_refuses_a_continuous_actor():
    actor = make_actor((8, 5), action_dim=2, hidden=(16,))
    export = {**_export(actor), "actor_kwargs": {"obs_shape": (8, 5), "action_dim": 2, "hidden": (16,)}}
    with pytest.raises(ValueError, match="discrete"):
        SampledActorPolicy(export)()


def test_paired_difference_by_hand():
    before = [{"seed": 1, "cost": 2.0}, {"seed": 2, "cost": 0.0}, {"seed": 3, "cost": 1.0}]
    after = [{"seed": 3, "cost": 0.0}, {"seed": 1, "cost": 2.0}, {"seed": 2, "cost": 0.0}]
    d = paired_difference(before, after, "cost")  # differences 0, 0, -1
    assert d["mean"] == pytest.approx(-1 / 3)
    assert d["se"] == pytest.approx(math.sqrt(1 / 3) / math.sqrt(3))
    assert d["low"] == pytest.approx(d["mean"] - 1.96 * d["se"]) and d["changed"] == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="same seeds"):
        paired_difference(before, after[:2], "cost")


def test_take_steps_forces_each_branch_from_one_state_and_restores_it():
    c = small_config("dsmop")  # the default limit: the fixed batch violates it, so the check rectifies
    actor, agent = build_agent(c)
    batch = fixed_batch(actor)
    agent_state, actor_state = copy.deepcopy(agent.state_dict()), copy.deepcopy(actor.state_dict())
    out = take_steps(agent, actor, batch, ("ncr", "rectify", "check"), seed=3)
    assert not out["ncr"]["rectified"] and out["rectify"]["rectified"] and out["check"]["rectified"]
    # the same critic update and RNG before each step: "check" is the rectification, bit for bit
    for k, v in out["rectify"]["actor"].items():
        assert torch.equal(v, out["check"]["actor"][k]), k
    assert any(not torch.equal(v, out["ncr"]["actor"][k]) for k, v in out["rectify"]["actor"].items())
    assert out["rectify"]["accepted"] and out["rectify"]["cost_improvement"][0] < 0  # Eq. 10 lowers the cost surrogate
    assert 0 < out["ncr"]["kl"] <= c["updater"]["max_kl"] * 1.5
    for k, v in actor.state_dict().items():  # restored
        assert torch.equal(v, actor_state[k]), k
    assert json.dumps(agent.state_dict()["check"], default=str) == json.dumps(agent_state["check"], default=str)
    with pytest.raises(ValueError, match="branch"):
        take_steps(agent, actor, batch, ("npg",), seed=3)


def _result(effects):
    """A step_effect result whose batches have these (ncr, rectify) cost changes."""
    def branch(e):
        return {"effect": {f: {"mean": e if f == "cost" else 0.0} for f in ("cost", "success", "speed")},
                "cost_improvement": [-0.002]}
    return {"batches": [{"branches": {"ncr": branch(n), "rectify": branch(r)}, "step_cosine": {"ncr/rectify": 0.5}}
                        for n, r in effects]}


def test_summarize_effects_pools_batches_with_a_bootstrap_interval():
    s = summarize_effects([_result([(0.1, -0.1), (0.3, -0.3)]), _result([(0.2, -0.2)])], reps=2000)
    assert s["n_batches"] == 3 and s["step_cosine"] == 0.5
    ncr, rect = s["branches"]["ncr"]["cost"], s["branches"]["rectify"]["cost"]
    assert ncr["mean"] == pytest.approx(0.2) and rect["mean"] == pytest.approx(-0.2)
    assert 0.1 <= ncr["ci"][0] < 0.2 < ncr["ci"][1] <= 0.3  # a percentile interval inside the batches' range
    assert s["branches"]["ncr"]["cost_surrogate"]["mean"] == pytest.approx(-0.002)
    with pytest.raises(ValueError, match="at least one batch"):
        summarize_effects([{"batches": []}])


def test_state_differences_and_the_settings_check():
    a = {"net": {"w": torch.ones(2), "lmbda": torch.tensor(0.95)}, "opt": [{"lr": 1e-3, "eps": math.nan}], "n": 1}
    b = copy.deepcopy(a)
    assert state_differences(a, b) == []  # nan equals nan here
    b["net"]["lmbda"] = torch.tensor(0.8)
    b["opt"][0]["lr"] = 3e-4
    b["net"]["w"] = torch.ones(3)  # another shape
    b["extra"] = 0
    assert state_differences(a, b) == ["extra", "net.lmbda", "net.w", "opt.0.lr"]
    states = {"old": a, "new": b}
    with pytest.raises(ValueError, match="net.lmbda"):
        check_settings_outside_state(lambda c: states[c["v"]], {"v": "old"}, {"v": "new"})
    check_settings_outside_state(lambda c: copy.deepcopy(a), {"v": "old"}, {"v": "new"})  # nothing in the state


def test_parse_settings_reads_yaml_values():
    assert parse_settings(["critic.cost_lmbda=null", "epochs=275", "env.density=[0.5, 1.0]", "a=x"]) == {
        "critic.cost_lmbda": None, "epochs": 275, "env.density": [0.5, 1.0], "a": "x"}
    for bad in ("epochs", "=3"):
        with pytest.raises(ValueError, match="KEY=VALUE"):
            parse_settings([bad])


def test_with_settings_sets_known_keys_only():
    c = {"updater": {"max_kl": 0.01}, "critic": {"lmbda": 0.95}}
    assert with_settings(c, {"critic.lmbda": 0.8}) == {"updater": {"max_kl": 0.01}, "critic": {"lmbda": 0.8}}
    assert c["critic"]["lmbda"] == 0.95
    for key in ("critic.lmbdaa", "nope.x", "critic"):
        with pytest.raises(KeyError, match=key):
            with_settings(c, {key: 1})


TINY = ["collector.frames_per_epoch=128", "collector.workers=1", "logger.backend=none", "logger.video=false",
        "progress=false", "model.critic_hidden=[64]", "model.latent_dim=32", "critic.k_v=2", "eval.run=false"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A 1-epoch DSMOP-Drive training run (its checkpoint.pt holds the agent's state)."""
    run_dir = tmp_path_factory.mktemp("tiny") / "run"
    run_recipe(ROOT / "recipes" / "merge_dsmop.py", ["epochs=1", *TINY, f"output_dir={run_dir}"])
    return run_dir


def _load(name):
    spec = importlib.util.spec_from_file_location(f"{name}_recipe", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_fork_run_continues_under_other_settings(tiny_run, tmp_path):
    fork = _load("fork_run")
    target = tmp_path / "fork"
    assert fork.main([str(tiny_run), str(target), "collector.frames_per_epoch=256", "epochs=2"]) == 0
    assert json.loads((target / "forked_from.json").read_text())["settings"] == {
        "collector.frames_per_epoch": 256, "epochs": 2}
    # the unchanged config refuses to resume the fork (the recorded frames differ) ...
    refused = run_recipe(ROOT / "recipes" / "merge_dsmop.py", [f"resume={target}", "epochs=2", *TINY], check=False)
    assert refused.returncode == 2 and "collector.frames_per_epoch" in refused.stderr
    # ... the fork's settings resume it: one more epoch of 256 frames after the source's 128
    run_recipe(ROOT / "recipes" / "merge_dsmop.py",
               [f"resume={target}", "epochs=2", *TINY, "collector.frames_per_epoch=256"])
    rows = [json.loads(line) for line in (target / "metrics.jsonl").read_text().splitlines()]
    assert [(r["epoch"], r["frames"]) for r in rows if "frames" in r][:2] == [(0, 128), (1, 384)]
    assert not (tiny_run / "forked_from.json").exists()  # the source is untouched
    assert fork.main([str(tiny_run), str(target), "epochs=3"]) == 2  # not into an existing run
    assert fork.main([str(tiny_run), str(tmp_path / "other"), "critic.nope=1"]) == 2
    # GAE's lambda is a buffer of the loss: the resumed run would load the old one back, so it is refused
    assert fork.main([str(tiny_run), str(tmp_path / "lmbda"), "critic.lmbda=0.5"]) == 2
    assert not (tmp_path / "lmbda").exists()
    # so is the cost head's own lambda (the loss's per-head buffer)
    assert fork.main([str(tiny_run), str(tmp_path / "cost_lmbda"), "critic.cost_lmbda=0.3"]) == 2
    assert not (tmp_path / "cost_lmbda").exists()
    # the target is a run directory: while another process holds its lock the fork is refused; the
    # lock file a killed holder left is no obstacle
    busy = tmp_path / "busy"
    holder = lock_holder(busy)
    try:
        assert fork.main([str(tiny_run), str(busy), "epochs=3"]) == 2
    finally:
        holder.kill()
        holder.wait()
    assert fork.main([str(tiny_run), str(busy), "epochs=3"]) == 0
    assert not (busy / ".lock").exists() and (busy / "forked_from.json").is_file()


@pytest.mark.slow
def test_step_effect_recipe_on_a_tiny_checkpoint(tiny_run, tmp_path):
    run_dir = tiny_run
    recipe = study
    out = tmp_path / "effect.json"
    assert recipe.main([str(run_dir), "--batches", "1", "--episodes", "3", "--frames", "64",
                        "--set", "updater.max_kl=0.002", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    row = result["batches"][0]
    assert set(row["branches"]) == {"ncr", "rectify"} and result["episodes"] == 3 and result["frames"] == 64
    assert result["settings"] == {"updater.max_kl": 0.002}
    # the setting took effect: both branches within it (the tiny run's own bound, 0.01, lets NCR-PG reach more)
    assert max(b["kl"] for b in row["branches"].values()) <= 0.002 * 1.5
    assert -1 <= row["step_cosine"]["ncr/rectify"] < 1
    for b in row["branches"].values():
        for field in ("cost", "success", "speed"):
            e = b["effect"][field]
            assert e["mean"] == pytest.approx(b["after"][field] - row["before"][field])
    with pytest.raises(SystemExit):
        recipe.main([str(run_dir), "--episodes", "0"])
    with pytest.raises(KeyError, match="updater.nope"):
        recipe.main([str(run_dir), "--episodes", "1", "--set", "updater.nope=1"])
    with pytest.raises(ValueError, match="_value_estimator.lmbda"):
        recipe.main([str(run_dir), "--episodes", "1", "--set", "critic.lmbda=0.5"])
    assert recipe.main(["--summary", str(out)]) == 0
