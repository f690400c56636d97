"""The tutorials in docs/tutorials run, and do what they say: learning moved and the constraint holds."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

TUTORIALS = Path(__file__).resolve().parents[1] / "docs" / "tutorials"


def load(name: str):
    if str(TUTORIALS) not in sys.path:  # trainer_hooks.py imports any_env.py's env, as `python docs/tutorials/x.py` would
        sys.path.insert(0, str(TUTORIALS))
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


@pytest.mark.slow
def test_trainer_hooks_tutorial_learns_both_objectives_under_the_cost_limit():
    """any_env.py's parts and env through torchrl's Trainer: 15 epochs of 1000 frames (23-27 s of
    one core). Seeds 0, 1, 2 gave: progress 12.2-12.9 at epoch 0 -> 18.6-20.0 (mean of the last 5),
    smoothness -22.4..-23.2 -> -4.9..-6.2, the stochastic policy's J_c 3.65-3.95 -> 0.71-1.24
    (limit 1; it hovers about the limit, switching between the branches, each epoch's branch the
    one its J_c calls for), the critic's mean loss 18-22 -> 1.5-1.6, and the greedy policy
    19.0 / -4.0 / cost 0 each time: what any_env.py's loop learns."""
    tutorial = load("trainer_hooks")
    args = tutorial.parse_args(["--epochs", "15", "--seed", "0"])
    out = tutorial.train(args, log=lambda line: None)
    history, final = out["history"], out["final"]
    assert [h["epoch"] for h in history] == list(range(15))  # the trainer stopped at total_frames

    def last(key):
        return sum(h[key] for h in history[-5:]) / 5

    first = history[0]
    # learning moved: both objectives' returns rose, and the critic (the trainer's optimization loop) fit
    assert last("return_progress") > first["return_progress"] + 5.0
    assert last("return_smoothness") > first["return_smoothness"] + 10.0
    assert last("loss_value") < 0.25 * first["loss_value"]
    # the constraint: the check ran at batch_process and the policy step at post_steps took its branch
    assert first["j_cost"] > 2 * args.cost_limit and first["branch"] == "rectify"
    assert all((h["branch"] == "rectify") == (h["j_cost"] > args.cost_limit) for h in history)
    assert last("j_cost") < 1.5 * args.cost_limit
    assert {h["branch"] for h in history} == {"NCR-PG", "rectify"}
    assert final["cost"] <= args.cost_limit
    assert final["return_progress"] > first["return_progress"] + 5.0


def test_policy_step_hook_steps_once_per_kept_batch():
    """PolicyStep's two ops: the batch_process one keeps the batch, the post_steps one steps on it once."""
    tutorial = load("trainer_hooks")
    any_env = load("any_env")

    class Recorder:
        def __init__(self):
            self.calls = []

        def update(self, batch, rectify=None):
            self.calls.append((batch, rectify))
            return {"kl": 0.0, "accepted": True}

    class Trainer:
        def __init__(self):
            self.ops, self.modules = [], {}

        def register_op(self, dest, op):
            self.ops.append((dest, op))

        def register_module(self, name, module):
            self.modules[name] = module

    env = any_env.make_env(seed=0)
    batch = env.rollout(25)
    from dsmop_torchrl.hooks import ConstraintCheck
    from dsmop_torchrl.modules import make_value_module
    from dsmop_torchrl.objectives import MultiHeadValueLoss

    value_loss = MultiHeadValueLoss(make_value_module(3, num_heads=3, latent_dim=8, encoder_hidden=(8,)),
                                    head_names=("progress", "smoothness", "hazard"))
    value_loss.make_value_estimator(gamma=0.99, lmbda=0.95)
    check, updater, trainer = ConstraintCheck(cost_limits=100.0), Recorder(), Trainer()
    step = tutorial.PolicyStep(updater, value_loss, check)
    step.register(trainer)
    assert [dest for dest, _ in trainer.ops] == ["batch_process", "post_steps"]
    with pytest.raises(RuntimeError, match="before any batch"):
        step.step()
    check(batch)
    assert trainer.ops[0][1](batch) is batch
    trainer.ops[1][1]()
    assert len(updater.calls) == 1 and updater.calls[0][0] is batch and updater.calls[0][1] is None
    assert "advantage" in batch.keys()  # from the refined critic, for the step
    with pytest.raises(RuntimeError, match="before any batch"):  # one step per batch
        step.step()


@pytest.mark.slow
def test_merge_ramp_loop_tutorial_fits_its_critic_and_rectifies_on_a_tight_limit():
    """The merge ramp, v1, with the recipe's parts: 10 epochs of 1,024 frames, 8 episodes at a time
    (~23 s of one core). What that budget learns, seeds 0, 1, 2: the critic's loss on each batch falls
    1.4-4.3x over stage A's passes (seed 0: 1.7-4.2x), DC-JEPA's loss from 0.24-0.27 to 0.009-0.014
    (the last 3 epochs' mean: 4-5% of epoch 0's); J_c is 2.0-3.3 at epoch 0 against d = 0.2, every
    epoch rectifies, every step accepted at KL 0.003-0.007 (limit 0.01).

    The policy does not measurably improve on this budget, and this test does not claim it: J_c ends
    at 1.7-2.4 within its noise, and the critic's explained variance of a fresh batch's Monte Carlo
    returns stays in [-0.13, 0.24] (the recipe trains 250 epochs of 2,048 frames)."""
    tutorial = load("merge_ramp_loop")
    args = tutorial.parse_args(["--epochs", "10", "--frames-per-epoch", "1024", "--num-envs", "8", "--seed", "0"])
    out = tutorial.train(args, log=lambda line: None)
    history = out["history"]
    assert [h["epoch"] for h in history] == list(range(10))
    # (A) learned: every epoch's passes fit the critic to the batch's targets, and DC-JEPA's predictor
    # learned to predict the next latent
    assert all(h["loss_value_after"] < h["loss_value_before"] / 1.3 for h in history)
    first_jepa = history[0]["loss_jepa"]
    assert sum(h["loss_jepa"] for h in history[-3:]) / 3 < 0.25 * first_jepa
    # the check: J is the mean episodic cost of the batch's finished episodes (window 1), the random start
    # violates the tight limit d = 0.2, and each epoch's branch is the one its J calls for
    for h in history:
        assert h["j_cost"] == pytest.approx(h["episode_cost"], rel=1e-5)
        assert (h["branch"] == "rectify") == (h["j_cost"] > args.cost_limit)
    assert history[0]["j_cost"] > 2 * args.cost_limit and history[0]["branch"] == "rectify"
    # every policy step stayed in its trust region
    assert all(h["accepted"] and 0 < h["kl"] <= args.max_kl for h in history)


def test_finished_returns_against_a_hand_computation():
    """The Monte Carlo returns the merge-ramp tutorial scores its critic with: one row, two episodes,
    the first terminated (kept), the second cut by the batch's end (masked out)."""
    import torch

    tutorial = load("merge_ramp_loop")
    reward = torch.tensor([[[1.0], [2.0], [3.0], [4.0], [5.0]]])
    done = torch.tensor([[False, False, True, False, False]])
    terminated = done.clone()
    returns, mask = tutorial.finished_returns(reward, done, terminated, gamma=0.5)
    assert returns[0, :3, 0].tolist() == [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3.0]
    assert mask.tolist() == [[True, True, True, False, False]]
    # a truncation (done, not terminated) ends the return but is no exact target: masked out
    returns, mask = tutorial.finished_returns(reward, done, torch.zeros_like(done), gamma=0.5)
    assert not mask.any()
