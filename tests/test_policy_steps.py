"""Several trust-region steps per batch (``policy_steps``): re-linearised steps under a KL bound from the batch's policy.

References: successive one-step updates on the same batch (the steps the loop must repeat), the KL and
the ratio-weighted surrogates computed here from the actor's distributions, and the line search's
bounds checked on a hand-made objective.
"""
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule
from torchrl.modules import ProbabilisticActor

from dsmop_torchrl.objectives import NaturalGradientUpdater, NCRPGUpdater
from dsmop_torchrl.objectives.functional import backtracking_line_search


def make_actor(seed: int = 0) -> ProbabilisticActor:
    torch.manual_seed(seed)
    net = TensorDictModule(torch.nn.Linear(3, 4), in_keys=["observation"], out_keys=["logits"])
    return ProbabilisticActor(net, in_keys=["logits"], distribution_class=torch.distributions.Categorical,
                              return_log_prob=True, default_interaction_type=InteractionType.RANDOM)


def make_batch(actor, n: int = 512, seed: int = 1) -> TensorDict:
    """Heads eff, flow, comf, cost: actions 0 and 1 help different objectives, action 3 costs."""
    torch.manual_seed(seed)
    with torch.no_grad():
        batch = actor(TensorDict({"observation": torch.randn(n, 3)}, [n]))
    a = batch["action"]
    batch["advantage"] = torch.stack([a == 0, a == 1, a != 3, a == 3], -1).float()
    return batch


def flat(actor) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in actor.parameters()])


def distribution(actor, batch):
    with torch.no_grad():
        return actor.get_dist(batch.select("observation"))


def mean_kl(p, q) -> float:
    return float(torch.distributions.kl_divergence(p, q).mean())


@pytest.mark.parametrize("rectify", [None, 0])
def test_steps_are_successive_one_step_updates_when_the_total_bound_is_loose(rectify):
    """policy_steps=3 with a total bound that never binds takes the steps three one-step updates take on
    the same batch (the behaviour log-probabilities stay the batch's): the same parameters, bit for bit."""
    batch = make_batch(make_actor())
    three, one = make_actor(), make_actor()
    NCRPGUpdater(three, max_kl=0.01, psi2=0.01, policy_steps=3, max_total_kl=10.0).update(batch.clone(), rectify)
    single = NCRPGUpdater(one, max_kl=0.01, psi2=0.01)
    for _ in range(3):
        assert bool(single.update(batch.clone(), rectify)["accepted"])
    assert torch.equal(flat(three), flat(one))
    assert not torch.equal(flat(three), flat(make_actor()))


def test_the_total_kl_from_the_batch_policy_is_bounded_and_reported():
    """Each step may spend max_kl, but the policy after all of them stays within max_total_kl of the batch's
    (measured here from the two distributions), ``kl`` reports that KL, and the improvements add up to the
    change of the ratio-weighted surrogates from the batch's policy."""
    actor = make_actor()
    batch = make_batch(actor)
    before = distribution(actor, batch)
    info = NCRPGUpdater(actor, max_kl=0.01, psi2=0.01, policy_steps=5, max_total_kl=0.015).update(batch.clone())
    after = distribution(actor, batch)
    total = mean_kl(before, after)
    assert int(info["policy_steps"]) >= 2 and bool(info["accepted"])
    assert 0.01 < total <= 0.015  # further than one step may go, within the total bound
    assert math.isclose(float(info["kl"]), total, rel_tol=1e-4)
    ratio = torch.exp(after.log_prob(batch["action"]) - batch["action_log_prob"])[:, None]
    change = (ratio * batch["advantage"]).mean(0) - batch["advantage"].mean(0)
    torch.testing.assert_close(info["objective_improvement"], change[:3], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(info["cost_improvement"], change[3:], rtol=1e-4, atol=1e-6)


def test_default_total_bound_is_policy_steps_times_the_branch_bound():
    """max_total_kl=None: P x max_kl for NCR-PG, P x rectify_max_kl for a rectification."""
    for rectify, bound in ((None, 0.004), (0, 0.008)):
        actor = make_actor()
        batch = make_batch(actor)
        before = distribution(actor, batch)
        NCRPGUpdater(actor, max_kl=0.004, rectify_max_kl=0.008, psi2=0.01, policy_steps=2).update(batch.clone(), rectify)
        total = mean_kl(before, distribution(actor, batch))
        assert bound < total <= 2 * bound, (rectify, total)


def test_a_refused_step_ends_the_update_and_keeps_the_last_accepted_one():
    """With no room left under the total bound and one line-search try, the second step is refused: the
    update keeps the first step's parameters, is accepted, and counts one step."""
    actor, reference = make_actor(), make_actor()
    batch = make_batch(actor)
    kwargs = dict(max_kl=0.01, psi2=0.01, line_search_steps=1)
    info = NCRPGUpdater(actor, policy_steps=3, max_total_kl=0.01, **kwargs).update(batch.clone())
    one = NCRPGUpdater(reference, **kwargs).update(batch.clone())
    assert int(info["policy_steps"]) == 1 and bool(info["accepted"]) and int(info["skip_reason"]) == 0
    assert torch.equal(flat(actor), flat(reference))
    assert int(info["line_search_steps"]) == 2  # the first step's try and the refused second one
    torch.testing.assert_close(info["kl"], one["kl"])


def test_one_step_is_unchanged_and_counts_its_acceptance():
    actor, reference = make_actor(), make_actor()
    batch = make_batch(actor)
    info = NCRPGUpdater(actor, max_kl=0.01, psi2=0.01, policy_steps=1).update(batch.clone())
    ref = NCRPGUpdater(reference, max_kl=0.01, psi2=0.01).update(batch.clone())
    assert torch.equal(flat(actor), flat(reference))
    assert set(info.keys()) == set(ref.keys()) and int(info["policy_steps"]) == 1
    for key in ref.keys():
        assert torch.equal(info[key], ref[key]), key


def test_more_steps_per_batch_learn_more_from_the_same_batches():
    """A bandit where action 2 pays: after the same 4 batches, 3 steps per batch put more probability on
    it than 1 (both natural-gradient, as the ablation w/o DSR-MOPO and the NPG baseline use it)."""
    probs = {}
    for steps in (1, 3):
        actor = make_actor()
        updater = NaturalGradientUpdater(actor, max_kl=0.01, policy_steps=steps)
        for epoch in range(4):
            batch = make_batch(actor, seed=10 + epoch)
            batch["advantage"] = (batch["action"] == 2).float()
            assert bool(updater.update(batch)["accepted"])
        probs[steps] = float(distribution(actor, make_batch(actor, seed=99)).probs[:, 2].mean())
    assert probs[3] > probs[1] + 0.02, probs


@pytest.mark.parametrize("kwargs, message", [
    (dict(policy_steps=0), "policy_steps must be an integer >= 1"),
    (dict(policy_steps=1.5), "policy_steps must be an integer >= 1"),
    (dict(policy_steps=True), "policy_steps must be an integer >= 1"),
    (dict(max_total_kl=0.0), "max_total_kl must be None or a finite number > 0"),
    (dict(max_total_kl=math.inf), "max_total_kl must be None or a finite number > 0"),
    (dict(max_total_kl=math.nan), "max_total_kl must be None or a finite number > 0"),
])
def test_bad_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        NCRPGUpdater(make_actor(), **kwargs)
    with pytest.raises(ValueError, match=message):
        NaturalGradientUpdater(make_actor(), **kwargs)


def test_line_search_accepts_only_within_every_bound():
    """Improvement = step, KLs = (step^2, 4 step^2): the second bound binds and halves the step once more."""
    def evaluate(step):
        x = float(step[0])
        return x, (x * x, 4 * x * x)

    one = backtracking_line_search(lambda step: (evaluate(step)[0], evaluate(step)[1][0]), torch.tensor([1.0]), 0.3)
    assert one.accepted and one.step_fraction == 0.5  # the first KL alone, a scalar: 0.25 <= 0.3
    both = backtracking_line_search(evaluate, torch.tensor([1.0]), (0.3, 0.3))
    assert both.accepted and both.step_fraction == 0.25 and both.kl == 0.0625  # 4 * 0.0625 <= 0.3
    with pytest.raises(ValueError, match="2 KLs for 3 bounds"):
        backtracking_line_search(evaluate, torch.tensor([1.0]), (0.3, 0.3, 0.3))
