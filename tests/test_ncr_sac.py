"""NCR-SAC: the multi-head soft Q loss against a hand computation, the actor's two directions, and
the agent on a tiny constrained multi-objective problem (it must end under the limit)."""
import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Composite, OneHot, Unbounded

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import make_actor
from dsmop_torchrl.objectives.functional import ncr_direction
from dsmop_torchrl.objectives import NCRSACUpdater
from dsmop_torchrl.objectives.multihead_sac import MultiHeadDiscreteSACLoss, make_multihead_qvalue_network
from dsmop_torchrl.objectives.ncr_sac import ncr_sac_direction
from dsmop_torchrl.train.baselines import make_qvalue_module
from dsmop_torchrl.train.baselines.ncr_sac import NCRSACAgent
from dsmop_torchrl.objectives.shaping import HeadRewards
from test_baselines import COSTS, HORIZON, LIMIT, N_ENVS, REWARDS, CostlyChoiceEnv


def tabular_q(table):
    """A Q "network" over one-hot states: ``Q(s) = table[s]`` ``[n, H]`` (a bias-free linear layer)."""
    states, n, heads = table.shape
    net = nn.Sequential(nn.Linear(states, n * heads, bias=False), nn.Unflatten(-1, (n, heads)))
    with torch.no_grad():
        net[0].weight.copy_(table.reshape(states, n * heads).T)
    return net


def one_hot_batch(states, actions, next_states, rewards, terminated, n=3):
    eye_s, eye_a = torch.eye(2), torch.eye(n)
    nxt = TensorDict(observation=eye_s[torch.tensor(next_states)], reward=torch.tensor(rewards),
                     terminated=torch.tensor(terminated).unsqueeze(-1), batch_size=[len(states)])
    return TensorDict(observation=eye_s[torch.tensor(states)], action=eye_a[torch.tensor(actions)], next=nxt,
                      batch_size=[len(states)])


def test_multihead_soft_targets_and_actor_objectives_match_a_hand_computation():
    torch.manual_seed(0)
    actor = make_actor(2, action_spec=OneHot(3), hidden=(8,))
    q1, q2 = torch.randn(2, 3, 2), torch.randn(2, 3, 2)  # [states, actions, heads]
    loss = MultiHeadDiscreteSACLoss(actor, [tabular_q(q1), tabular_q(q2)], target_entropy=0.7, alpha_init=0.3,
                                    gamma=0.9)
    with torch.no_grad():  # targets differ from the online nets, as after some training
        loss.target_qvalue_network.weight0.mul_(0.5)
    batch = one_hot_batch([0, 1, 0], [2, 0, 1], [1, 0, 1], [[0.2, -0.1], [1.0, 0.5], [0.0, 0.3]],
                          [False, False, True])
    probs = actor.get_dist(TensorDict(observation=torch.eye(2), batch_size=[2])).probs.detach()
    alpha = 0.3
    expected = 0.0
    for k, (s, a, s2, term) in enumerate([(0, 2, 1, False), (1, 0, 0, False), (0, 1, 1, True)]):
        for h in range(2):
            soft = sum(probs[s2, b] * (min(0.5 * q1[s2, b, h], 0.5 * q2[s2, b, h]) - alpha * math.log(probs[s2, b]))
                       for b in range(3))
            y = batch["next", "reward"][k, h] + (0.0 if term else 0.9 * soft)
            expected += ((q1[s, a, h] - y) ** 2 + (q2[s, a, h] - y) ** 2) / 3
    out = loss(batch)
    assert out["loss_qvalue"].item() == pytest.approx(float(expected), rel=1e-5)
    entropy = [-sum(probs[s, b] * math.log(probs[s, b]) for b in range(3)) for s in (0, 1, 0)]
    assert out["loss_alpha"].item() == pytest.approx(float(math.log(alpha) * sum(e - 0.7 for e in entropy) / 3), rel=1e-5)
    f = loss.actor_objectives(batch)
    for h in range(2):
        by_hand = sum(sum(probs[s, b] * (min(q1[s, b, h], q2[s, b, h]) - alpha * math.log(probs[s, b])) for b in range(3))
                      for s in (0, 1, 0)) / 3
        assert f[h].item() == pytest.approx(float(by_hand), rel=1e-5)
    # the actor objectives train the actor only, the Q loss the Q networks only
    f.sum().backward()
    assert all(p.grad is None for p in loss.qvalue_network.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())


def test_loss_refuses_heads_that_do_not_match_and_unknown_keys():
    actor = make_actor(2, action_spec=OneHot(3), hidden=(8,))
    loss = MultiHeadDiscreteSACLoss(actor, [tabular_q(torch.zeros(2, 3, 2))], target_entropy=0.5)
    batch = one_hot_batch([0], [1], [1], [[0.0, 1.0, 2.0]], [False])
    with pytest.raises(ValueError, match="2 heads"):
        loss(batch)
    with pytest.raises(ValueError, match="unknown key name"):
        loss.set_keys(rewards="objectives")
    with pytest.raises(ValueError, match="alpha_init"):
        MultiHeadDiscreteSACLoss(actor, [tabular_q(torch.zeros(2, 3, 2))], target_entropy=0.5, alpha_init=0.0)


def make_agent(*, limit=2.0, xi=(1.0, 1.0, 1.0), utd_ratio=0.1, seed=0):
    torch.manual_seed(seed)
    spec = OneHot(3)
    actor = make_actor(2, action_spec=spec, hidden=(32,))
    nets = [make_multihead_qvalue_network((2,), 3, 3, (32,)) for _ in range(2)]
    return NCRSACAgent(actor, nets, make_qvalue_module(2, spec, (32,), cost=True), 3,
                       ConstraintCheck(cost_limits=limit, tolerance=0.0), HeadRewards("raw"), xi=xi, gamma=0.9,
                       lr=3e-3, batch_size=128, utd_ratio=utd_ratio, tau=0.05, target_entropy_weight=0.4)


def random_batch(n=64):
    eye = torch.eye(3)
    nxt = TensorDict(observation=torch.randn(n, 2), objectives=torch.rand(n, 3), cost=torch.rand(n, 1),
                     done=torch.zeros(n, 1, dtype=torch.bool), terminated=torch.zeros(n, 1, dtype=torch.bool),
                     batch_size=[n])
    return TensorDict(observation=torch.randn(n, 2), action=eye[torch.randint(3, (n,))], next=nxt, batch_size=[n])


def reference_head_gradients(agent, sample, heads=(0, 1, 2)):
    """Each head's gradient by its own backward pass (the reference of the batched one)."""
    grads = []
    for h in heads:
        agent.actor.zero_grad()
        agent.loss.actor_objectives(sample)[h].backward()
        grads.append(torch.cat([p.grad.reshape(-1) for p in agent.actor_params]))
    return torch.stack(grads)


def reference_ncr_direction(agent, sample, heads=(0, 1, 2), xi=None, psi2=0.1):
    """Eq. 6-9 with psi1 = 0 of the per-head gradients, scaled by psi2 / (1 + psi2) (a convex combination)."""
    grads = reference_head_gradients(agent, sample, heads)
    d, lam, _ = ncr_direction(grads, None, xi=xi, psi1=0.0, psi2=psi2)
    return d * psi2 / (1 + psi2), lam, grads


def reference_rectification(agent, sample):
    """grad alpha H - grad E_pi[Q_c], each by its own backward pass."""
    agent.actor.zero_grad()
    agent.cost_loss.penalty(sample).backward()
    g_cost = torch.cat([p.grad.reshape(-1) for p in agent.actor_params])
    agent.actor.zero_grad()
    agent.loss.entropy_objective(sample).backward()
    g_ent = torch.cat([p.grad.reshape(-1) for p in agent.actor_params])
    return g_ent - g_cost


def test_ncr_branch_direction_is_ncr_pg_of_the_heads_gradients_and_rectification_descends_the_cost():
    agent = make_agent()
    sample = random_batch()
    d, lam = agent.actor_direction(sample, rectify=False)
    d_ref, lam_ref, grads = reference_ncr_direction(agent, sample)
    assert torch.allclose(d, d_ref, atol=1e-6) and torch.allclose(lam, lam_ref, atol=1e-6)
    gains = grads @ d  # Eq. 6's equal-gain property: the active heads gain alike, the others no less
    active = lam > 1e-6
    assert torch.allclose(gains[active], gains[active][0].expand(int(active.sum())), rtol=1e-3, atol=1e-6)
    assert (gains[~active] >= gains[active].min() - 1e-6).all()
    d_rect, none = agent.actor_direction(sample, rectify=True)
    assert none is None
    assert torch.allclose(d_rect, reference_rectification(agent, sample), atol=1e-6)


def test_public_updater_gives_both_directions_of_the_references():
    """NCRSACUpdater on its own (the agent's losses only supply the objectives): the same references."""
    agent = make_agent()
    sample = random_batch()
    updater = NCRSACUpdater(agent.actor, xi=[1.0, 1.0, 1.0], psi2=0.1)
    assert updater.num_params == sum(p.numel() for p in agent.actor.parameters())
    d, lam = updater.ncr_direction(agent.loss.actor_objectives(sample))
    d_ref, lam_ref, _ = reference_ncr_direction(agent, sample)
    assert torch.allclose(d, d_ref, atol=1e-6) and torch.allclose(lam, lam_ref, atol=1e-6)
    # other weights and pull, and two of the three heads, picked by objective_heads
    xi = torch.tensor([2.0, 0.5])
    two = NCRSACUpdater(agent.actor, xi=xi, psi2=0.5, objective_heads=(2, 0))
    d2, lam2 = two.ncr_direction(agent.loss.actor_objectives(sample))
    d2_ref, lam2_ref, _ = reference_ncr_direction(agent, sample, heads=(2, 0), xi=xi, psi2=0.5)
    assert torch.allclose(d2, d2_ref, atol=1e-6) and torch.allclose(lam2, lam2_ref, atol=1e-6)
    # the rectification, through direction(rectify=j) as the agent calls it
    d_rect, none = updater.direction(agent.loss.actor_objectives(sample), [agent.cost_loss.penalty(sample)],
                                     agent.loss.entropy_objective(sample), rectify=0)
    assert none is None and torch.allclose(d_rect, reference_rectification(agent, sample), atol=1e-6)
    # the step's gradients: -d in each parameter's .grad, in order
    updater.set_ascent_gradients(d)
    assert torch.equal(torch.cat([p.grad.reshape(-1) for p in agent.actor_params]), -d)


def test_public_updater_refuses_a_bad_head_index_and_a_bad_psi2_by_name():
    agent = make_agent()
    sample = random_batch()
    for psi2 in (-0.1, 0.0, math.inf):
        with pytest.raises(ValueError, match=r"psi2 must be a finite number > 0.*got"):
            NCRSACUpdater(agent.actor, xi=[1.0, 1.0, 1.0], psi2=psi2)
    with pytest.raises(ValueError, match="psi2 must be a finite number > 0"):
        ncr_sac_direction(torch.randn(2, 5), torch.ones(2), psi2=-1.0)
    objectives = agent.loss.actor_objectives(sample)
    with pytest.raises(ValueError, match=r"objective_heads \[0, 5\] name head\(s\) \[5\].*3 heads"):
        NCRSACUpdater(agent.actor, xi=[1.0, 1.0], objective_heads=(0, 5)).ncr_direction(objectives)
    with pytest.raises(ValueError, match="objective_heads must be 2 distinct indices"):
        NCRSACUpdater(agent.actor, xi=[1.0, 1.0], objective_heads=(1, -1))
    with pytest.raises(ValueError, match="objectives has 3 heads, xi has 2"):
        NCRSACUpdater(agent.actor, xi=[1.0, 1.0]).ncr_direction(objectives)
    updater = NCRSACUpdater(agent.actor, xi=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match=r"rectify must be None \(NCR-PG\) or the index of a cost.*got 1"):
        updater.direction(objectives, [agent.cost_loss.penalty(sample)], rectify=1)
    with pytest.raises(ValueError, match="xi must be positive"):
        NCRSACUpdater(agent.actor, xi=[1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match=r"direction must be flat \["):
        updater.set_ascent_gradients(torch.zeros(3))


def test_agent_refuses_non_positive_weights_and_several_constraints():
    with pytest.raises(ValueError, match="xi must be positive"):
        make_agent(xi=(1.0, 0.0, 1.0))
    spec = OneHot(3)
    with pytest.raises(ValueError, match="one cost critic"):
        NCRSACAgent(make_actor(2, action_spec=spec, hidden=(8,)), [make_multihead_qvalue_network((2,), 3, 3, (8,))],
                    make_qvalue_module(2, spec, (8,), cost=True), 3, ConstraintCheck(cost_limits=[1.0, 1.0]),
                    HeadRewards("raw"))


# ---------------------------------------------------------------------------------- the tiny problem
# tests/test_baselines.py's: one state (plus the time left), H steps, three actions. Every objective
# prefers action 0, which costs 1 per step (its reward, 1, 0.5 and 0, for each objective); action 1
# pays half for free; action 2 pays nothing. The unconstrained optimum is always 0 (cost H); under
# d = 0.2 H it mixes 0 and 1.
OBJECTIVES = REWARDS[:, None].expand(3, 3)


class CostlyObjectivesEnv(CostlyChoiceEnv):
    """tests/test_baselines.py's env with the three objectives at ``("next", "objectives")``."""

    def __init__(self):
        super().__init__()
        self.reward_spec = Composite(reward=Unbounded((N_ENVS, 1)), objectives=Unbounded((N_ENVS, 3)),
                                     cost=Unbounded((N_ENVS, 1)), shape=(N_ENVS,))

    def _step(self, td):
        out = super()._step(td)
        out["objectives"] = OBJECTIVES[td["action"].argmax(-1)]
        return out


@pytest.mark.slow
def test_ncr_sac_ends_under_the_cost_limit_without_giving_up_the_objectives():
    agent = make_agent(limit=LIMIT)
    collector = Collector(CostlyObjectivesEnv(), agent.actor, frames_per_batch=N_ENVS * HORIZON, total_frames=-1,
                          reset_at_each_iter=True)
    obs = torch.stack([torch.ones(HORIZON), torch.arange(HORIZON) / HORIZON], -1)
    exact, branches = [], []
    for _, batch in zip(range(40), collector):
        branches.append(agent.update(batch)["policy/branch"])
        collector.update_policy_weights_()
        with torch.no_grad():
            probs = agent.actor.get_dist(TensorDict(observation=obs, batch_size=[HORIZON])).probs
        exact.append((float((probs * COSTS).sum()), float((probs @ OBJECTIVES).sum(0).mean())))
    collector.shutdown()
    assert branches[0] == 1.0 and 0.0 in branches  # it rectified the random start and then took NCR-PG steps
    cost = sum(c for c, _ in exact[-15:]) / 15
    value = sum(v for _, v in exact[-15:]) / 15
    assert cost <= LIMIT + 0.5, cost  # the unconstrained optimum costs 10
    assert value >= 4.5, value  # not collapsed onto the worthless action 2 (the constrained optimum: 6)
