"""The SAC family's fast gradient step against independent references on a fixed batch.

* ``StackedMLP`` (the twin critics as one ensemble) against its members run one by one;
* SAC-Lag's step against the old per-critic computation: TorchRL's ``DiscreteSACLoss`` (the same
  initial critics from the same seed) plus ``CostQValueLoss``'s ``forward`` / ``penalty``, plain
  ``torch.optim.Adam`` and per-parameter target lerps;
* NCR-SAC's step against the old one: each head's gradient by its own backward pass, the losses by
  their separate public calls (``forward``, ``actor_objectives``, ``entropy_objective``, ``penalty``).

Each compares the losses, the gradients and the parameters after one ``agent.update`` of one
gradient step (the minibatch drawn from the same seed) within float rounding.
"""
import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import OneHot
from torchrl.objectives import DiscreteSACLoss, ValueEstimators

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import ObservationFlatten, make_actor
from dsmop_torchrl.modules.networks import StackedMLP
from dsmop_torchrl.objectives.functional import ncr_direction
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
from dsmop_torchrl.objectives.multihead_sac import make_multihead_qvalue_network
from dsmop_torchrl.train.baselines import SACAgent, make_qvalue_module
from dsmop_torchrl.train.baselines.ncr_sac import NCRSACAgent
from dsmop_torchrl.train.baselines.sac import torchrl_ensemble
from dsmop_torchrl.train.dsmop import HeadRewards

N, OBS, ACTIONS, HIDDEN = 64, (2, 2), 3, (16, 16)
SAC = {"gamma": 0.9, "lr": 3e-3, "batch_size": N, "utd_ratio": 1 / N, "tau": 0.05, "target_entropy_weight": 0.4,
       "alpha_init": 0.3, "max_grad_norm": 0.5}  # one gradient step per update; the small clip norm is active


def fixed_batch(seed=1):
    g = torch.Generator().manual_seed(seed)
    eye = torch.eye(ACTIONS)
    terminated = torch.rand(N, 1, generator=g) < 0.2
    nxt = TensorDict(observation=torch.randn(N, *OBS, generator=g), reward=torch.rand(N, 1, generator=g),
                     objectives=torch.rand(N, 3, generator=g), cost=torch.rand(N, 1, generator=g),
                     done=terminated.clone(), terminated=terminated, batch_size=[N])
    return TensorDict(observation=torch.randn(N, *OBS, generator=g), next=nxt, batch_size=[N],
                      action=eye[torch.randint(ACTIONS, (N,), generator=g)])


def minibatch_of_update(batch, seed):
    """The minibatch ``agent.update(batch)`` draws after ``torch.manual_seed(seed)`` (RandomSampler's draw)."""
    torch.manual_seed(seed)
    return batch[torch.randint(0, N, (N,))]


def test_stacked_mlp_is_its_members_run_one_by_one():
    torch.manual_seed(0)
    members = [nn.Sequential(ObservationFlatten(OBS), nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 8, bias=False),
                             nn.ReLU(), nn.Linear(8, 6), nn.Unflatten(-1, (3, 2))) for _ in range(3)]
    stacked = StackedMLP(members)
    x = torch.randn(5, 7, *OBS)
    out = stacked(x)
    assert out.shape == (3, 5, 7, 3, 2)
    for j, net in enumerate(members):
        assert torch.allclose(out[j], net(x), atol=1e-6)
    # the gradients of a loss over all members, member by member
    weights = torch.randn(3, 5, 7, 3, 2)
    (out * weights).sum().backward()
    sum((net(x) * weights[j]).sum() for j, net in enumerate(members)).backward()
    for i, linear in enumerate(m for m in members[0] if isinstance(m, nn.Linear)):
        layer = [[m for m in net if isinstance(m, nn.Linear)][i] for net in members]
        assert torch.allclose(getattr(stacked, f"weight{i}").grad, torch.stack([lin.weight.grad for lin in layer]),
                              atol=1e-5)
        if linear.bias is not None:
            assert torch.allclose(getattr(stacked, f"bias{i}").grad, torch.stack([lin.bias.grad for lin in layer]),
                                  atol=1e-5)
    # its own copy of the weights: training the ensemble leaves the members alone
    assert stacked.weight0.data_ptr() != members[0][1].weight.data_ptr()


def test_stacked_mlp_refuses_members_that_differ_and_layers_it_cannot_stack():
    with pytest.raises(ValueError, match="member 1"):
        StackedMLP([nn.Sequential(nn.Linear(2, 4)), nn.Sequential(nn.Linear(2, 5))])
    with pytest.raises(ValueError, match="unsupported layer LayerNorm"):
        StackedMLP([nn.Sequential(nn.Linear(2, 4), nn.LayerNorm(4), nn.Linear(4, 1))])
    with pytest.raises(ValueError, match="at least one member"):
        StackedMLP([])


def sac_lag_agent(seed=0):
    torch.manual_seed(seed)
    spec = OneHot(ACTIONS)
    actor = make_actor(OBS, action_spec=spec, hidden=(8,))
    qvalue, cost_q = make_qvalue_module(OBS, spec, HIDDEN), make_qvalue_module(OBS, spec, HIDDEN, cost=True)
    agent = SACAgent(actor, qvalue, spec, ConstraintCheck(cost_limits=0.1, tolerance=0.0),
                     lagrange=LagrangeMultiplier(0.1, init=0.5, lr=0.1), cost_qvalues=[cost_q], **SAC)
    return agent, qvalue


def test_sac_critics_start_where_torchrl_discrete_sac_loss_starts_them():
    torch.manual_seed(3)
    spec = OneHot(ACTIONS)
    actor, qvalue = make_actor(OBS, action_spec=spec, hidden=(8,)), make_qvalue_module(OBS, spec, HIDDEN)
    state = torch.get_rng_state()
    reference = DiscreteSACLoss(actor, qvalue, action_space=spec, num_actions=ACTIONS, num_qvalue_nets=2)
    torch.set_rng_state(state)
    ensemble = torchrl_ensemble(qvalue, 2, ACTIONS)
    expected = list(reference.qvalue_network_params.values(True, True))
    assert [p.shape for p in ensemble.parameters()] == [p.shape for p in expected]
    for mine, theirs in zip(ensemble.parameters(), expected):
        assert torch.equal(mine, theirs.data)
    assert not torch.equal(ensemble.weight0[0], ensemble.weight0[1])  # twins, not copies


def reference_sac_lag_loss(agent, ref, sample, lam):
    """The old SACAgent's loss: TorchRL's DiscreteSACLoss and CostQValueLoss's forward and penalty."""
    out = ref(sample.clone())
    cost = agent.cost_losses[0]
    cost_out = cost(sample)
    actor_loss = (out["loss_actor"] + lam * cost.penalty(sample)) / (1 + lam)
    return out["loss_qvalue"] + out["loss_alpha"] + cost_out["loss_cost_qvalue"] + actor_loss, out, cost_out


def torchrl_reference(agent):
    """TorchRL's DiscreteSACLoss on ``agent``'s actor, critics, targets and temperature."""
    ref = DiscreteSACLoss(agent.actor, make_qvalue_module(OBS, OneHot(ACTIONS), HIDDEN), action_space=OneHot(ACTIONS),
                          num_actions=ACTIONS, num_qvalue_nets=2, alpha_init=SAC["alpha_init"], loss_function="l2",
                          target_entropy=SAC["target_entropy_weight"] * torch.log(torch.tensor(float(ACTIONS))).item())
    ref.make_value_estimator(ValueEstimators.TD0, gamma=SAC["gamma"])
    with torch.no_grad():
        for mine, theirs in zip(agent.loss.qvalue_network.parameters(), ref.qvalue_network_params.values(True, True)):
            theirs.copy_(mine)
        for mine, theirs in zip(agent.loss.target_qvalue_network.parameters(),
                                ref.target_qvalue_network_params.values(True, True)):
            theirs.copy_(mine)
        ref.log_alpha.copy_(agent.loss.log_alpha)
    return ref


def test_sac_lag_step_equals_torchrl_discrete_sac_loss_and_the_cost_critic_step():
    agent, _ = sac_lag_agent()
    batch = fixed_batch()
    before = copy.deepcopy(agent)
    torch.manual_seed(7)
    metrics = agent.update(batch.clone())
    assert metrics["sac/gradient_steps"] == 1.0
    lam = before.lagrange.update(before.check(batch).j_cost).to(torch.float32)[0]
    assert torch.equal(lam, agent.lagrange.value.to(torch.float32)[0])
    sample = minibatch_of_update(batch, 7)
    ref = torchrl_reference(before)
    loss_ref, out, cost_out = reference_sac_lag_loss(before, ref, sample, lam)
    # the new step's losses on the same minibatch, from `before` (the agent's state before its step)
    loss_new, values = before._losses(sample, lam.reshape(1))
    assert torch.allclose(loss_new, loss_ref, rtol=1e-5, atol=1e-6)
    for key, name in (("loss_actor", "policy/loss_actor"), ("loss_qvalue", "critic/loss_qvalue"),
                      ("entropy", "policy/entropy")):
        assert values[name].item() == pytest.approx(out[key].item(), rel=1e-5, abs=1e-6), key
    assert values["critic/loss_cost_qvalue"].item() == pytest.approx(cost_out["loss_cost_qvalue"].item(), rel=1e-5)
    assert metrics["critic/loss_qvalue"] == pytest.approx(out["loss_qvalue"].item(), rel=1e-5)
    # gradients: actor, twin critics (TorchRL's stacked [2, ...] parameters), temperature, cost critic
    cost_params = list(before.cost_losses[0].cost_qvalue_network_params.values(True, True))
    ref_params = [*before.actor.parameters(), *ref.qvalue_network_params.values(True, True), ref.log_alpha, *cost_params]
    new_params = [*before.actor.parameters(), *before.loss.qvalue_network.parameters(), before.loss.log_alpha,
                  *cost_params]
    ref_grads = torch.autograd.grad(loss_ref, ref_params)
    new_grads = torch.autograd.grad(loss_new, new_params)
    for g_new, g_ref in zip(new_grads, ref_grads):
        assert torch.allclose(g_new, g_ref, rtol=1e-4, atol=1e-6)
    start = [p.detach().clone() for p in [*new_params, *before.loss.target_qvalue_network.parameters(),
                                           *before.cost_losses[0].target_cost_qvalue_network_params.values(True, True)]]
    # one step of the old code: clip the global norm, plain Adam, lerp every target by tau
    with torch.no_grad():
        for p, g in zip(ref_params, ref_grads):
            p.grad = g.clone()
    torch.nn.utils.clip_grad_norm_(ref_params, SAC["max_grad_norm"], foreach=False)
    torch.optim.Adam(ref_params, lr=SAC["lr"], foreach=False).step()
    with torch.no_grad():
        pairs = [*zip(ref.target_qvalue_network_params.values(True, True), ref.qvalue_network_params.values(True, True)),
                 *zip(before.cost_losses[0].target_cost_qvalue_network_params.values(True, True), cost_params)]
        for target, source in pairs:
            target.lerp_(source, SAC["tau"])
    after = [*agent.actor.parameters(), *agent.loss.qvalue_network.parameters(), agent.loss.log_alpha,
             *agent.cost_losses[0].cost_qvalue_network_params.values(True, True),
             *agent.loss.target_qvalue_network.parameters(),
             *agent.cost_losses[0].target_cost_qvalue_network_params.values(True, True)]
    expected = [*ref_params, *ref.target_qvalue_network_params.values(True, True),
                *before.cost_losses[0].target_cost_qvalue_network_params.values(True, True)]
    moved = 0
    for a, e, s in zip(after, expected, start, strict=True):
        assert torch.allclose(a, e, rtol=1e-5, atol=1e-6)
        moved += not torch.equal(a, s)
    assert moved == len(after)  # every parameter and target took the step


def ncr_agent(limit, seed=0):
    torch.manual_seed(seed)
    spec = OneHot(ACTIONS)
    actor = make_actor(OBS, action_spec=spec, hidden=(8,))
    nets = [make_multihead_qvalue_network(OBS, ACTIONS, 3, HIDDEN) for _ in range(2)]
    return NCRSACAgent(actor, nets, make_qvalue_module(OBS, spec, HIDDEN, cost=True), ACTIONS,
                       ConstraintCheck(cost_limits=limit, tolerance=0.0), HeadRewards("raw"), xi=(1.0, 2.0, 0.5),
                       **SAC)


def flat_grad(objective, params):
    grads = torch.autograd.grad(objective, params, retain_graph=True, allow_unused=True)
    return torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1) for g, p in zip(grads, params)])


@pytest.mark.parametrize("rectify", [False, True])
def test_ncr_sac_step_equals_the_per_head_backward_passes(rectify):
    agent = ncr_agent(limit=1e3 if not rectify else 0.0)
    batch = fixed_batch()
    before = copy.deepcopy(agent)
    torch.manual_seed(5)
    metrics = agent.update(batch.clone())
    assert metrics["sac/gradient_steps"] == 1.0 and metrics["policy/branch"] == float(rectify)
    sample = minibatch_of_update(batch, 5)
    loss, cost_loss, actor_params = before.loss, before.cost_loss, list(before.actor.parameters())
    # (from the copy's modules: a deepcopy's TensorDictParams are not the copied agent's lists' tensors)
    critic_params = [*loss.qvalue_network.parameters(), loss.log_alpha,
                     *cost_loss.cost_qvalue_network_params.values(True, True)]
    # the old step: each loss by its own call, each head's gradient by its own backward pass
    if rectify:
        d = flat_grad(loss.entropy_objective(sample) - cost_loss.penalty(sample), actor_params)
    else:
        objectives = loss.actor_objectives(sample)
        grads = torch.stack([flat_grad(f, actor_params) for f in objectives])
        d, lam, _ = ncr_direction(grads, None, xi=torch.tensor([1.0, 2.0, 0.5]), psi1=0.0, psi2=0.1)
        d = d * 0.1 / 1.1
        for i in range(3):
            assert metrics[f"policy/lambda_{i}"] == pytest.approx(lam[i].item(), abs=1e-5)
    before.actor_params = actor_params
    d_new, _ = before.actor_direction(sample, rectify)
    assert torch.allclose(d_new, d, rtol=1e-4, atol=1e-6)
    out, cost_out = loss(sample), cost_loss(sample)
    critic_loss = out["loss_qvalue"] + out["loss_alpha"] + cost_out["loss_cost_qvalue"]
    critic_grads = torch.autograd.grad(critic_loss, critic_params)
    assert metrics["critic/loss_qvalue"] == pytest.approx(out["loss_qvalue"].item(), rel=1e-5)
    assert metrics["policy/direction_norm"] == pytest.approx(d.norm().item(), rel=1e-4)
    params = [*actor_params, *critic_params]
    with torch.no_grad():
        offset = 0
        for p in actor_params:
            p.grad = -d[offset: offset + p.numel()].view_as(p).clone()
            offset += p.numel()
        for p, g in zip(critic_params, critic_grads):
            p.grad = g.clone()
    torch.nn.utils.clip_grad_norm_(actor_params, SAC["max_grad_norm"], foreach=False)
    torch.nn.utils.clip_grad_norm_(critic_params, SAC["max_grad_norm"], foreach=False)
    torch.optim.Adam(params, lr=SAC["lr"], foreach=False).step()
    targets = [*loss.target_qvalue_network.parameters(), *cost_loss.target_cost_qvalue_network_params.values(True, True)]
    sources = [*loss.qvalue_network.parameters(), *cost_loss.cost_qvalue_network_params.values(True, True)]
    with torch.no_grad():
        for target, source in zip(targets, sources):
            target.lerp_(source, SAC["tau"])
    after = [*agent.actor_params, *agent.critic_params, *agent.loss.target_qvalue_network.parameters(),
             *agent.cost_loss.target_cost_qvalue_network_params.values(True, True)]
    for a, e in zip(after, [*params, *targets]):
        assert torch.allclose(a, e, rtol=1e-5, atol=1e-6)
