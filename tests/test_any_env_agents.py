"""DSMOPAgent and NCRSACAgent on K != 3 objectives and k costs: no padding, metrics named by the heads,
head indices checked at construction; MultiHeadDiscreteSACLoss's parameters are its trainable ones."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import OneHot

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import ActionEncoder, LatentPredictor, make_actor, make_value_module
from dsmop_torchrl.objectives import JEPALoss, MultiHeadValueLoss, NaturalGradientUpdater, NCRPGUpdater
from dsmop_torchrl.objectives.multihead_sac import MultiHeadDiscreteSACLoss, make_multihead_qvalue_network
from dsmop_torchrl.objectives.shaping import HeadRewards
from dsmop_torchrl.train.baselines import NCRSACAgent, make_qvalue_module
from dsmop_torchrl.train.dsmop import DSMOPAgent

OBS, ACTIONS = 3, 3


def batch_of(actor, num_objectives: int, num_costs: int, T: int = 96, episode: int = 16, seed: int = 0) -> TensorDict:
    """One collected-looking batch [1, T]: action 0 helps objective 0, action 1 objective 1 (if any),
    action 2 costs; an episode ends every ``episode`` steps."""
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(observation=torch.randn(1, T, OBS, generator=g), batch_size=[1, T])
    with torch.no_grad():
        actor(td)
    a = td["action"].argmax(-1).float()
    objectives = torch.stack([(a == min(i, 1)).float() for i in range(num_objectives)], -1)
    cost = torch.stack([(a == 2).float() * (j + 1) for j in range(num_costs)], -1)
    done = (torch.arange(T) % episode == episode - 1).reshape(1, T, 1)
    td["next"] = TensorDict(observation=torch.randn(1, T, OBS, generator=g), objectives=objectives, cost=cost,
                            done=done, terminated=torch.zeros_like(done), batch_size=[1, T])
    return td


def dsmop_parts(names, num_costs=1, jepa_coeff=1.0, **updater):
    torch.manual_seed(0)
    actor = make_actor(OBS, action_spec=OneHot(ACTIONS), hidden=(16,))
    value_module = make_value_module(OBS, num_heads=len(names), latent_dim=8, encoder_hidden=(16,), head_hidden=(8,))
    value_loss = MultiHeadValueLoss(value_module, head_names=names)
    value_loss.make_value_estimator(gamma=0.9, lmbda=0.9)
    jepa = JEPALoss(value_module, ActionEncoder(ACTIONS, 4), LatentPredictor(8, 4, hidden=(8,)), jepa_coeff=jepa_coeff)
    check = ConstraintCheck(cost_limits=[100.0] * num_costs)
    return actor, value_loss, jepa, check


@pytest.mark.parametrize("jepa_coeff", [1.0, 0.0])
def test_dsmop_agent_trains_two_objectives_and_one_cost_with_metrics_named_by_the_heads(jepa_coeff):
    actor, value_loss, jepa, check = dsmop_parts(("progress", "smoothness", "hazard"), jepa_coeff=jepa_coeff)
    updater = NCRPGUpdater(actor, objective_heads=(0, 1), cost_heads=(2,), max_kl=0.05)
    agent = DSMOPAgent(actor, value_loss, jepa, updater, check, k_v=2, minibatch=32)
    before = [p.detach().clone() for p in actor.parameters()]
    metrics = agent.update(batch_of(actor, 2, 1))
    assert metrics["policy/branch"] == 0.0 and metrics["policy/accepted"] == 1.0
    assert {"policy/lambda_progress", "policy/lambda_smoothness"} <= metrics.keys()
    assert not any(k.startswith("policy/lambda_eff") or k == "policy/lambda_hazard" for k in metrics)
    assert math.isclose(metrics["policy/lambda_progress"] + metrics["policy/lambda_smoothness"], 1.0, rel_tol=1e-5)
    assert "critic/explained_variance_hazard" in metrics
    assert any(not torch.equal(a, b) for a, b in zip(before, actor.parameters()))


def test_dsmop_agent_with_one_objective_and_two_costs_rectifies_the_most_violated():
    actor, value_loss, jepa, _ = dsmop_parts(("progress", "crash", "speeding"), num_costs=2, jepa_coeff=0.0)
    check = ConstraintCheck(cost_limits=[100.0, 0.0])  # cost 1 (speeding) is always violated
    updater = NCRPGUpdater(actor, objective_heads=(0,), cost_heads=(1, 2), max_kl=0.05)
    agent = DSMOPAgent(actor, value_loss, jepa, updater, check, k_v=1, minibatch=32)
    metrics = agent.update(batch_of(actor, 1, 2))
    assert metrics["policy/branch"] == 1.0 and metrics["constraint/most_violated"] == 1.0
    assert math.isnan(metrics["policy/lambda_progress"])  # no lambda* on a rectification epoch


def test_the_ablation_without_dsrmopo_scalarizes_k_objectives():
    actor, value_loss, jepa, check = dsmop_parts(("a", "b", "c"), jepa_coeff=0.0)
    agent = DSMOPAgent(actor, value_loss, jepa, NaturalGradientUpdater(actor, max_kl=0.05), check, k_v=1, minibatch=32)
    batch = batch_of(actor, 2, 1)
    agent.update(batch)
    adv = batch["advantage"]
    adv = (adv - adv.reshape(-1, 3).mean(0)) / (adv.reshape(-1, 3).std(0) + 1e-8)
    torch.testing.assert_close(batch["advantage_scalarized"], adv[..., 0] + adv[..., 1] - adv[..., 2])
    with pytest.raises(ValueError, match=r"xi needs 2 weights"):
        DSMOPAgent(actor, value_loss, jepa, NaturalGradientUpdater(actor), check, xi=(1.0, 1.0, 1.0))


def test_head_indices_are_checked_at_construction_naming_the_argument():
    actor, value_loss, jepa, check = dsmop_parts(("progress", "smoothness", "hazard"))
    # NCRPGUpdater's defaults are the merge ramp's 3 + 1 heads: cost head 3 is no column of 3
    with pytest.raises(ValueError, match=r"NCRPGUpdater\(cost_heads=\(3,\)\).*objective_heads=\(0, 1\), cost_heads=\(2,\)"):
        DSMOPAgent(actor, value_loss, jepa, NCRPGUpdater(actor), check)
    with pytest.raises(ValueError, match=r"cost_heads=\(1, 2\)\) names 2 cost heads, the check has 1"):
        DSMOPAgent(actor, value_loss, jepa, NCRPGUpdater(actor, objective_heads=(0,), cost_heads=(1, 2)), check)
    with pytest.raises(ValueError, match="head_rewards='absorbing' normalizes the merge ramp's 3 objectives"):
        DSMOPAgent(actor, value_loss, jepa, NCRPGUpdater(actor, objective_heads=(0, 1), cost_heads=(2,)), check,
                   head_rewards=HeadRewards("absorbing"))
    with pytest.raises(ValueError, match="K >= 1 objective heads"):
        DSMOPAgent(actor, value_loss, jepa, NCRPGUpdater(actor, objective_heads=(0,), cost_heads=(1,)),
                   ConstraintCheck(cost_limits=[1.0, 1.0, 1.0]))


def test_the_value_loss_shape_error_names_k():
    _, value_loss, _, _ = dsmop_parts(("progress", "smoothness", "hazard"))
    td = TensorDict(next=TensorDict(objectives=torch.zeros(4, 2), cost=torch.zeros(5, 1), batch_size=[]), batch_size=[])
    with pytest.raises(ValueError, match=r"must be \[\*, K\] and \[\*, k\].*K \+ k = 3 heads"):
        value_loss.head_reward(td)


def ncr_sac_agent(num_objectives, cost_limits, head_names=None):
    torch.manual_seed(0)
    spec = OneHot(ACTIONS)
    actor = make_actor(OBS, action_spec=spec, hidden=(16,))
    nets = [make_multihead_qvalue_network((OBS,), ACTIONS, num_objectives, (16,)) for _ in range(2)]
    costs = [make_qvalue_module(OBS, spec, (16,), cost=True) for _ in cost_limits]
    return NCRSACAgent(actor, nets, costs[0] if len(costs) == 1 else costs, ACTIONS, ConstraintCheck(cost_limits=cost_limits),
                       HeadRewards("raw"), xi=(1.0,) * num_objectives, batch_size=32, utd_ratio=0.1,
                       head_names=head_names)


def test_ncr_sac_trains_two_objectives_with_lambda_named_by_the_heads():
    agent = ncr_sac_agent(2, [100.0], head_names=("progress", "smoothness"))
    metrics = agent.update(batch_of(agent.actor, 2, 1))
    assert metrics["policy/branch"] == 0.0 and metrics["sac/gradient_steps"] > 0
    assert {"policy/lambda_progress", "policy/lambda_smoothness", "critic/loss_cost_qvalue"} <= metrics.keys()
    with pytest.raises(ValueError, match="head_names must be 2 distinct names"):
        ncr_sac_agent(2, [100.0], head_names=("progress",))


def test_ncr_sac_with_two_costs_keeps_one_cost_critic_per_constraint():
    agent = ncr_sac_agent(2, [100.0, 0.0])  # constraint 1 always violated: every step rectifies it
    assert [c.cost_index for c in agent.cost_losses] == [0, 1]
    metrics = agent.update(batch_of(agent.actor, 2, 2))
    assert metrics["policy/branch"] == 1.0 and metrics["constraint/most_violated"] == 1.0
    assert {"critic/loss_cost_qvalue_0", "critic/loss_cost_qvalue_1", "policy/lambda_0"} - metrics.keys() == {"policy/lambda_0"}
    # the rectification descends cost 1's penalty: the direction is that of constraint 1, not 0
    sample = batch_of(agent.actor, 2, 2).reshape(-1)
    d1, _ = agent.actor_direction(sample, 1)
    d0, _ = agent.actor_direction(sample, 0)
    assert not torch.allclose(d0, d1)
    fresh = ncr_sac_agent(2, [100.0, 0.0])
    fresh.load_state_dict(agent.state_dict())
    for a, b in zip(fresh.cost_losses, agent.cost_losses):
        for x, y in zip(a.parameters(), b.parameters()):
            assert torch.equal(x, y)
    with pytest.raises(ValueError, match=r"2 cost Q networks \(cost_qvalue\), the check has 1"):
        NCRSACAgent(agent.actor, [make_multihead_qvalue_network((OBS,), ACTIONS, 2, (8,))],
                    [make_qvalue_module(OBS, OneHot(ACTIONS), (8,), cost=True) for _ in range(2)], ACTIONS,
                    ConstraintCheck(cost_limits=1.0), HeadRewards("raw"), xi=(1.0, 1.0))


def test_multihead_sac_loss_parameters_are_the_trainable_ones():
    actor = make_actor(OBS, action_spec=OneHot(ACTIONS), hidden=(8,))
    loss = MultiHeadDiscreteSACLoss(actor, [make_multihead_qvalue_network((OBS,), ACTIONS, 2, (8,)) for _ in range(2)],
                                    target_entropy=0.5)
    params = list(loss.parameters())
    assert all(p.requires_grad for p in params)
    target = {id(p) for p in loss.target_qvalue_network.parameters()}
    assert target and not target & {id(p) for p in params}
    assert {id(p) for p in loss.qvalue_network.parameters()} | {id(loss.log_alpha)} <= {id(p) for p in params}
    batch = batch_of(actor, 2, 1).reshape(-1).rename_key_(("next", "objectives"), ("next", "reward"))
    out = loss(batch)
    torch.autograd.grad(out["loss_qvalue"] + out["loss_alpha"], params, allow_unused=True)  # no frozen tensor
    assert any(k.startswith("target_qvalue_network") for k in loss.state_dict())  # still checkpointed
