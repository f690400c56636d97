"""The constrained baselines against OmniSafe's conventions (docs/baselines.md, "Against reference
implementations: the constrained baselines").

Each test computes OmniSafe's rule by hand, from the formula in its source (PKU-Alignment/omnisafe at
commit 15603dd7a654a991d0a4648216b69d60b81a6366; file:line in each docstring), and compares ours with it:
where we agree it pins the agreement, where we differ on purpose it pins the difference (so that a
change to either is seen). OmniSafe is not installed: nothing here imports it.
"""
import copy
import math

import pytest
import torch
import yaml
from tensordict import TensorDict
from torchrl.data import OneHot
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import make_actor, make_value_module
from dsmop_torchrl.objectives import NaturalGradientUpdater
from dsmop_torchrl.objectives.crpo import CRPOUpdater
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
from dsmop_torchrl.train.baselines import (
    PPOAgent, SACAgent, TrustRegionAgent, ValueCritics, make_qvalue_module, penalized_advantage,
)
from recipe_helpers import ROOT

CONFIG = ROOT / "recipes" / "config"
ACTIONS = 3


def config(path: str) -> dict:
    with open(CONFIG / path) as f:
        return yaml.safe_load(f)


# ---------------------------------------------------------------------------------- the multiplier
def omnisafe_lagrange(js, *, cost_limit, init, lr, optimizer, upper_bound=None, betas=(0.9, 0.999), eps=1e-8):
    """OmniSafe's ``Lagrange.update_lagrange_multiplier`` by hand (``common/lagrange.py:80-97,112,129-136``):
    ``init = max(init, 0)``; per call the loss ``-lambda (J - d)`` (gradient ``-(J - d)``) takes one
    step of ``torch.optim.<optimizer>(lr=lr)`` (torch's defaults otherwise), then
    ``lambda.clamp_(0, upper_bound)``. Returns lambda after each call."""
    lam, m, v, out = max(init, 0.0), 0.0, 0.0, []
    for t, j in enumerate(js, start=1):
        g = -(j - cost_limit)
        if optimizer == "Adam":
            m = betas[0] * m + (1 - betas[0]) * g
            v = betas[1] * v + (1 - betas[1]) * g * g
            lam -= lr * (m / (1 - betas[0] ** t)) / (math.sqrt(v / (1 - betas[1] ** t)) + eps)
        else:  # SGD
            lam -= lr * g
        lam = max(lam, 0.0) if upper_bound is None else min(max(lam, 0.0), upper_bound)
        out.append(lam)
    return out


#: 10 violated epochs, 50 satisfied ones (lambda reaches 0 at the 34th), 8 violated again (d = 0.2, the recipes' limit)
J_SEQUENCE = [0.4] * 10 + [0.0] * 50 + [0.6] * 8


@pytest.mark.parametrize("optimizer, lr, upper_bound", [
    ("Adam", 0.035, None),   # PPOLag.yaml:126-130 (lr, Adam; init 0.001 below)
    ("Adam", 0.035, 0.3),    # lagrangian_upper_bound (lagrange.py:73,133-136)
    ("SGD", 0.1, None),      # lambda_optimizer: "SGD": lambda += lr (J - d) (lagrange.py:121)
])
def test_multiplier_is_omnisafe_lagrange_on_a_sequence_of_episodic_costs(optimizer, lr, upper_bound):
    expected = omnisafe_lagrange(J_SEQUENCE, cost_limit=0.2, init=0.001, lr=lr, optimizer=optimizer,
                                 upper_bound=upper_bound)
    # the sequence exercises the projection: lambda reaches 0 (and the cap, where there is one)
    assert min(expected) == 0.0 and (upper_bound is None or max(expected) == upper_bound)
    lag = LagrangeMultiplier(0.2, init=0.001, lr=lr, optimizer=optimizer.lower(), upper_bound=upper_bound)
    ours = [float(lag.update(j)) for j in J_SEQUENCE]
    assert ours == pytest.approx(expected, abs=1e-12)


def test_the_recipes_multiplier_is_omnisafe_ppo_lag_default_but_for_the_initial_value():
    """lagrangian/default.yaml against PPOLag.yaml:124-130: Adam, lr 0.035, torch's betas; init 0.0
    instead of 0.001, which shifts lambda by at most 0.001 (Adam's step does not depend on lambda)."""
    c = config("lagrangian/default.yaml")
    assert (c["method"], c["optimizer"], c["lr"], c["betas"], c["parameterization"], c["upper_bound"]) == \
        ("gradient", "adam", 0.035, [0.9, 0.999], "projection", None)
    assert c["init"] == 0.0
    keys = ("init", "method", "optimizer", "lr", "betas", "parameterization", "upper_bound")
    lag = LagrangeMultiplier(0.2, **{k: c[k] for k in keys})
    ours = [float(lag.update(j)) for j in J_SEQUENCE]
    theirs = omnisafe_lagrange(J_SEQUENCE, cost_limit=0.2, init=0.001, lr=0.035, optimizer="Adam")
    gaps = [abs(a - b) for a, b in zip(ours, theirs)]
    assert max(gaps) <= 0.001 + 1e-12 and gaps[0] == pytest.approx(0.001)


# ---------------------------------------------------------------------------------- PPO-Lag
def episodes_batch(actor, episode_costs, steps=5, seed=0, noise=0.0):
    """A batch ``[E, steps]`` of E whole episodes (each ends at its last step) under ``actor``'s
    sampled actions; episode e's cost sits on its last step (plus ``noise`` x U(0, 1) on the others),
    so without noise ``J`` is the mean of ``episode_costs``."""
    g = torch.Generator().manual_seed(seed)
    e = len(episode_costs)
    done = torch.zeros(e, steps, 1, dtype=torch.bool)
    done[:, -1] = True
    cost = torch.zeros(e, steps, 1)
    cost[:, -1, 0] = torch.tensor(episode_costs, dtype=torch.float32)
    obs = torch.randn(e, steps + 1, 2, generator=g)
    batch = TensorDict(observation=obs[:, :-1], batch_size=[e, steps],
                       next=TensorDict(observation=obs[:, 1:], reward=torch.rand(e, steps, 1, generator=g),
                                       cost=cost + noise * torch.rand(e, steps, 1, generator=g) * ~done,
                                       done=done, terminated=done.clone(), batch_size=[e, steps]))
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        actor(batch)
    return batch


def tiny_critics(cost=True):
    def critic(out_key):
        return make_value_module(2, num_heads=1, latent_dim=8, encoder_hidden=(16,), head_hidden=(), out_key=out_key)

    return ValueCritics(critic("state_value"), critic("cost_value") if cost else None, epochs=1, minibatch=10)


def omnisafe_ppo_lag_advantage(adv_r, adv_c, lam):
    """OmniSafe's PPO-Lag advantage by hand: the buffer standardises the reward advantage over the
    epoch, population std + 1e-8, and only *centres* the cost advantage
    (``common/buffer/onpolicy_buffer.py:231-236``, ``utils/distributed.py:382-388``; on in
    PPOLag.yaml:72-74); the surrogate is ``(A_r - lambda A_c) / (1 + lambda)`` (``naive_lagrange/ppo_lag.py:101-102``)."""
    z_r = (adv_r - adv_r.mean()) / (adv_r.std(correction=0) + 1e-8)
    c_c = adv_c - adv_c.mean()
    return (z_r - lam * c_c) / (1 + lam)


def test_ppo_lag_advantage_is_omnisafe_surrogate_when_the_cost_advantage_has_unit_std():
    g = torch.Generator().manual_seed(0)
    adv_r = 3.0 * torch.randn(200, 1, generator=g) + 1.0
    adv_c = torch.randn(200, 1, generator=g)
    adv_c = (adv_c - adv_c.mean()) / adv_c.std(correction=0) + 0.4  # population std 1, mean 0.4
    for lam in (0.0, 0.35, 4.0):
        ours = penalized_advantage(adv_r, adv_c, torch.tensor([lam]))
        assert torch.allclose(ours, omnisafe_ppo_lag_advantage(adv_r, adv_c, lam), atol=1e-6)


def test_ppo_lag_advantage_differs_from_omnisafe_by_the_cost_advantage_scale():
    """Deliberate: ours also divides A_c by its std, so lambda weighs one cost std against one reward
    std; OmniSafe's lambda multiplies A_c in the cost's own units. Ours equals OmniSafe's formula on
    A_c / std(A_c), not on A_c."""
    g = torch.Generator().manual_seed(1)
    adv_r, adv_c = torch.randn(200, 1, generator=g), 0.05 * torch.randn(200, 1, generator=g)  # a small cost scale
    lam = 2.0
    ours = penalized_advantage(adv_r, adv_c, torch.tensor([lam]))
    assert torch.allclose(ours, penalized_advantage(adv_r, 20 * adv_c, torch.tensor([lam])), atol=1e-6)
    assert torch.allclose(ours, omnisafe_ppo_lag_advantage(adv_r, adv_c / adv_c.std(correction=0), lam), atol=1e-6)
    assert not torch.allclose(ours, omnisafe_ppo_lag_advantage(adv_r, adv_c, lam), atol=1e-2)


def test_ppo_lag_updates_lambda_from_the_batch_j_before_the_policy_loss_reads_it():
    """OmniSafe PPO-Lag: ``update_lagrange_multiplier(Jc)`` first, then the PPO update
    (``naive_lagrange/ppo_lag.py:73-78``). Ours: the batch's J moves lambda, and the advantage the
    clipped loss reads is built with the *new* lambda."""
    torch.manual_seed(0)
    actor = make_actor(2, action_spec=OneHot(ACTIONS), hidden=(8,))
    lag = LagrangeMultiplier(0.2, init=0.001, lr=0.035)
    agent = PPOAgent(actor, tiny_critics(), ConstraintCheck(0.2), lagrange=lag, epochs=1, minibatch=10)
    episode_costs = [0.0, 2.0, 0.0, 0.0]  # J = 0.5 plus the noise on the other steps
    batch = episodes_batch(actor, episode_costs, noise=0.1)
    j = float(batch["next", "cost"].sum() / len(episode_costs))
    metrics = agent.update(batch)
    (expected,) = omnisafe_lagrange([j], cost_limit=0.2, init=0.001, lr=0.035, optimizer="Adam")
    assert metrics["constraint/j_cost_0"] == pytest.approx(j, rel=1e-6)
    assert metrics["lagrangian/lambda"] == pytest.approx(expected, abs=1e-7)
    assert expected == pytest.approx(0.036, abs=1e-6)  # J > d: one Adam step of +lr from 0.001
    rebuilt = penalized_advantage(batch["advantage"], batch["cost_advantage"], agent.lagrange.value)
    assert torch.equal(batch["lagrangian_advantage"], rebuilt)
    stale = penalized_advantage(batch["advantage"], batch["cost_advantage"], torch.tensor([0.001]))
    assert not torch.allclose(batch["lagrangian_advantage"], stale)


def test_ppo_lag_per_minibatch_normalisation_cancels_the_one_plus_lambda_divisor():
    """A difference to test: OmniSafe's PPO loss reads the surrogate as it is (``on_policy/base/ppo.py:66-75``),
    so ``1 / (1 + lambda)`` shrinks the policy step as lambda grows. Our recipe's ClipPPOLoss
    standardises its advantage per minibatch (``ppo.normalize_advantage: true``, algo/ppo.yaml:14),
    which removes any positive scale: the divisor has no effect on our gradient."""
    torch.manual_seed(0)
    actor = make_actor(2, action_spec=OneHot(ACTIONS), hidden=(8,))
    ppo = config("algo/ppo.yaml")["ppo"]
    assert ppo["normalize_advantage"] is True
    batch = episodes_batch(actor, [0.0] * 8).reshape(-1)
    adv = torch.randn(batch.shape[0], 1, generator=torch.Generator().manual_seed(3))
    params = [p for p in actor.parameters() if p.requires_grad]
    with torch.no_grad():  # move the policy so that the importance ratios differ from 1
        params[0].add_(0.1)

    def grad(normalize, scale):
        agent = PPOAgent(actor, tiny_critics(cost=False), ConstraintCheck(0.2), **dict(ppo, normalize_advantage=normalize))
        loss = agent.loss(batch.clone().set("advantage", adv * scale))["loss_objective"]
        return torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, params)])

    lam = 3.0
    assert torch.allclose(grad(True, 1 / (1 + lam)), grad(True, 1.0), rtol=1e-5, atol=1e-7)
    assert torch.allclose(grad(False, 1 / (1 + lam)), grad(False, 1.0) / (1 + lam), rtol=1e-5, atol=1e-8)


# ---------------------------------------------------------------------------------- CRPO
def test_crpo_branch_is_omnisafe_rule_on_a_hand_made_j_sequence():
    """OmniSafe OnCRPO: the reward advantage when ``Jc <= cost_limit + distance``, else ``-adv_c``
    (``primal/crpo.py:69-80``). Ours: ConstraintCheck(cost_limit, tolerance) rectifies iff
    ``J - d > tolerance``. The sequence crosses the boundary, and sits on it exactly (reward there in both)."""
    d, distance = 0.25, 0.5  # dyadic, so J = d + distance is exact
    js = [0.0, 0.5, 0.75, 0.76, 2.0, 0.75, 0.25, 1.0]
    torch.manual_seed(0)
    actor = make_actor(2, action_spec=OneHot(ACTIONS), hidden=(8,))
    agent = TrustRegionAgent(actor, tiny_critics(), ConstraintCheck(d, tolerance=distance),
                             CRPOUpdater(actor, max_kl=0.01))
    branches = []
    for epoch, j in enumerate(js):
        metrics = agent.update(episodes_batch(actor, [j, j], seed=epoch))
        assert metrics["constraint/j_cost_0"] == pytest.approx(j)
        branches.append(int(metrics["policy/branch"]))
    omnisafe = [0 if j <= d + distance else 1 for j in js]
    assert branches == omnisafe == [0, 0, 0, 1, 1, 0, 0, 1]


def test_crpo_rectification_is_the_trust_region_step_on_minus_the_cost_advantage():
    """OmniSafe's rectification returns ``-adv_c`` as the surrogate the TRPO step ascends
    (``primal/crpo.py:80``, ``on_policy/base/trpo.py:179-207``), the cost advantage only centred
    (onpolicy_buffer.py:235-236); TRPO rescales its step to the KL bound (trpo.py:192), so that
    advantage's scale does not matter. Ours descends the cost advantage (``maximize=False``): the
    same step as the reward updater ascending ``-A_c``, whatever A_c's scale."""
    torch.manual_seed(0)
    actor = make_actor(2, action_spec=OneHot(ACTIONS), hidden=(8,))
    batch = episodes_batch(actor, [0.0] * 40).reshape(-1)
    g = torch.Generator().manual_seed(5)
    batch["advantage"] = torch.randn(batch.shape[0], 1, generator=g)
    batch["cost_advantage"] = torch.randn(batch.shape[0], 1, generator=g) + (batch["action"][:, :1] == 1)
    trust = dict(max_kl=0.01, cg_iters=10, cg_damping=0.1, line_search_steps=10)  # algo/npg.yaml's trpo

    def step(advantage=None, rectify=None):
        a = copy.deepcopy(actor)
        b = batch.clone()
        if advantage is None:
            info = CRPOUpdater(a, **trust).update(b, rectify=rectify)
        else:
            info = NaturalGradientUpdater(a, **trust).update(b.set("advantage", advantage))
        assert bool(info["accepted"])
        return torch.cat([p.detach().reshape(-1) for p in a.parameters()])

    before = torch.cat([p.detach().reshape(-1) for p in actor.parameters()])
    rectified = step(rectify=0)
    assert not torch.equal(rectified, before)
    assert torch.allclose(rectified, step(advantage=-batch["cost_advantage"]), atol=1e-6)
    assert torch.allclose(rectified, step(advantage=-7.0 * batch["cost_advantage"] + 3.0), atol=1e-6)
    assert not torch.allclose(rectified, step(rectify=None), atol=1e-4)  # the reward step is another one


# ---------------------------------------------------------------------------------- SAC-Lag
def sac_lag_agent(seed=0):
    torch.manual_seed(seed)
    spec = OneHot(ACTIONS)
    actor = make_actor(2, action_spec=spec, hidden=(8,))
    sac = config("algo/sac.yaml")["sac"]
    agent = SACAgent(actor, make_qvalue_module(2, spec, (16,)), spec, ConstraintCheck(0.2),
                     lagrange=LagrangeMultiplier(0.2), cost_qvalues=[make_qvalue_module(2, spec, (16,), cost=True)],
                     **dict(sac, batch_size=32))
    g = torch.Generator().manual_seed(seed + 1)
    terminated = torch.rand(32, 1, generator=g) < 0.2
    sample = TensorDict(observation=torch.randn(32, 2, generator=g), batch_size=[32],
                        action=torch.eye(ACTIONS)[torch.randint(ACTIONS, (32,), generator=g)],
                        next=TensorDict(observation=torch.randn(32, 2, generator=g), reward=torch.rand(32, 1, generator=g),
                                        cost=torch.rand(32, 1, generator=g), done=terminated.clone(),
                                        terminated=terminated, batch_size=[32]))
    return agent, sample, sac


def test_sac_lag_actor_loss_is_omnisafe_formula_in_exact_expectation():
    """OmniSafe SACLag's actor loss ``(alpha log pi - min(Q1, Q2) + lambda Q_c).mean() / (1 + lambda)``
    at one reparameterised action (``off_policy/sac_lag.py:93-100``), lambda a constant (``.item()``).
    Ours, for discrete actions, takes that expectation over the policy exactly; the gradient the
    actor receives from our joint loss is that of the formula."""
    agent, sample, _ = sac_lag_agent()
    actor_params = list(agent.actor.parameters())
    for lam in (0.0, 0.7, 5.0):
        lams = torch.tensor([lam])
        loss, _ = agent._losses(sample, lams)
        ours = torch.autograd.grad(loss, actor_params)
        dist = agent.actor.get_dist(sample.select("observation"))
        probs, log_probs = dist.probs, torch.log(dist.probs)
        with torch.no_grad():
            q_min = agent.loss.qvalue_network(sample["observation"]).amin(0)[..., 0]  # [N, n]
            cost_loss = agent.cost_losses[0]
            with cost_loss.cost_qvalue_network_params.to_module(cost_loss.cost_qvalue_network):
                q_c = cost_loss.cost_qvalue_network(sample.select("observation"))["cost_action_value"]
            alpha = agent.loss.log_alpha.exp()
        per_state = (probs * (alpha * log_probs - q_min + lam * q_c)).sum(-1)
        reference = per_state.mean() / (1 + lam)
        theirs = torch.autograd.grad(reference, actor_params)
        for a, b in zip(ours, theirs):
            assert torch.allclose(a, b, rtol=1e-5, atol=1e-7)


def test_sac_alpha_loss_is_the_usual_temperature_loss_with_our_target_entropy():
    """OmniSafe SAC (``auto_alpha: true``): ``-log_alpha (log pi + target).mean()``, target ``-dim A``
    (``off_policy/sac.py:69,167``); SACLag.yaml:74-76 keeps alpha fixed at 0.2. Ours learns alpha with
    the same loss, log pi's expectation exact, target ``0.5 log n`` (algo/sac.yaml:13-14)."""
    agent, sample, sac = sac_lag_agent()
    policy = agent.loss.policy(sample)
    with torch.no_grad():
        next_policy = agent.loss.policy(sample.get("next"))
    out = agent.loss.losses(sample, policy, next_policy)
    probs, log_probs = policy
    target = sac["target_entropy_weight"] * math.log(ACTIONS)
    expected = -(agent.loss.log_alpha * ((probs * log_probs).sum(-1).detach() + target)).mean()
    assert out["loss_alpha"].item() == pytest.approx(expected.item(), rel=1e-6)
    assert math.exp(agent.loss.log_alpha.item()) == pytest.approx(sac["alpha_init"])
    (grad,) = torch.autograd.grad(out["loss_alpha"], agent.loss.log_alpha)
    entropy = float(-(probs * log_probs).sum(-1).mean().detach())
    assert float(grad) == pytest.approx(entropy - target, rel=1e-5)  # alpha falls while H > target
