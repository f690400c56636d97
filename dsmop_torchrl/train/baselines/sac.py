"""SAC and SAC-Lagrangian (:class:`SACAgent`): discrete SAC's losses (TorchRL's ``DiscreteSACLoss``, stacked) / TorchRL's ``SACLoss``.

Off-policy: each ``update(batch)`` adds the collected frames to a replay buffer
(``LazyTensorStorage``) and takes ``round(utd_ratio * batch.numel())`` gradient steps on sampled
minibatches; target Q networks follow by ``SoftUpdate``. SAC-Lag adds a cost critic
(:class:`~dsmop_torchrl.objectives.cost_critic.CostQValueLoss`, one per constraint) and the actor
loss ``(L_SAC + sum_j lambda_j E_pi[Q_c_j]) / (1 + sum_j lambda_j)`` (OmniSafe's SACLag), the multiplier
being updated from the episodic cost of the freshly collected batch before the gradient steps.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn
from torchrl.data import OneHot, TensorSpec

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import ObservationFlatten, check_layer_sizes
from dsmop_torchrl.modules.networks import StackedMLP
from dsmop_torchrl.objectives.cost_critic import CostQValueLoss
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
from dsmop_torchrl.objectives.multihead_sac import MultiHeadDiscreteSACLoss
from dsmop_torchrl.train.agent import optimizer_step
from dsmop_torchrl.train.baselines.common import constraint_step

#: the entries the replay buffer keeps
BUFFER_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "cost"),
               ("next", "done"), ("next", "terminated"))


class _StateActionMLP(nn.Module):
    def __init__(self, obs_shape, action_dim: int, hidden: Sequence[int]) -> None:
        from torchrl.modules import MLP

        super().__init__()
        self.flatten = ObservationFlatten(obs_shape)
        check_layer_sizes(self.flatten.in_features + action_dim, list(hidden), 1, where="Q network")
        self.mlp = MLP(in_features=self.flatten.in_features + action_dim, out_features=1, num_cells=list(hidden),
                       activation_class=nn.ReLU)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([self.flatten(observation), action.to(observation.dtype)], -1))


def make_qvalue_module(obs_shape, action_spec: TensorSpec, hidden: Sequence[int] = (256, 256), *,
                       cost: bool = False):
    """A Q network as a TorchRL ``ValueOperator``: discrete (``OneHot`` spec) observation -> ``[*, n]``
    at ``"action_value"``; continuous (observation, ``"action"``) -> ``[*, 1]`` at ``"state_action_value"``
    (TorchRL's SAC key names). ``cost=True``: a cost critic for
    :class:`~dsmop_torchrl.objectives.cost_critic.CostQValueLoss` (``"cost_"`` + those names)."""
    from torchrl.modules import MLP, ValueOperator

    prefix = "cost_" if cost else ""
    if isinstance(action_spec, OneHot):
        flatten = ObservationFlatten(obs_shape)
        check_layer_sizes(flatten.in_features, list(hidden), action_spec.shape[-1], where="Q network")
        net = nn.Sequential(flatten, MLP(in_features=flatten.in_features, out_features=action_spec.shape[-1],
                                         num_cells=list(hidden), activation_class=nn.ReLU))
        return ValueOperator(net, in_keys=["observation"], out_keys=[prefix + "action_value"])
    net = _StateActionMLP(obs_shape, action_spec.shape[-1], hidden)
    return ValueOperator(net, in_keys=["observation", "action"], out_keys=[prefix + "state_action_value"])


def replay_gradient_steps(buffer_frames: int, batch_frames: int, *, batch_size: int, warmup_frames: int,
                          utd_ratio: float) -> int:
    """Gradient steps after adding a batch of ``batch_frames``: ``round(utd_ratio * batch_frames)`` (at
    least 1) once the buffer holds ``max(batch_size, warmup_frames)`` frames, else 0."""
    if buffer_frames < max(batch_size, warmup_frames):
        return 0
    return max(1, round(utd_ratio * batch_frames))


def torchrl_ensemble(qvalue, num_qvalue_nets: int, num_actions: int) -> StackedMLP:
    """``num_qvalue_nets`` copies of the discrete Q network ``qvalue`` (``observation -> [*, n]``) as one
    :class:`~dsmop_torchrl.modules.networks.StackedMLP` ``observation -> [E, *, n, 1]`` (one head),
    initialised as TorchRL's ``DiscreteSACLoss`` initialises its ensemble from ``qvalue``: every
    parameter expanded to the ``E`` copies and redrawn ``U(min, max)`` of ``qvalue``'s values, parameter
    by parameter in ``qvalue``'s order (``LossModule.convert_to_functional``), so a seed gives the
    critics it gave there."""
    net = nn.Sequential(qvalue, nn.Unflatten(-1, (num_actions, 1)))
    ensemble = StackedMLP([net] * num_qvalue_nets)
    with torch.no_grad():
        for p in ensemble.parameters():
            p.uniform_(p.min().item(), p.max().item())
    return ensemble


def sample_minibatch(buffer, batch_size: int) -> TensorDictBase:
    """``buffer.sample()`` of a buffer without transforms: its sampler's draw (the same indices from the
    same seed), read from its storage at once, without the sample's bookkeeping (the index entry,
    the locks: two thirds of ``sample()``'s cost at a 256-frame minibatch)."""
    index, _ = buffer.sampler.sample(buffer.storage, batch_size)
    return buffer.storage.get(index)


class SACAgent:
    """SAC (and SAC-Lag when ``lagrange`` and ``cost_qvalues`` are given).

    Discrete actions: the critics and temperature of
    :class:`~dsmop_torchrl.objectives.multihead_sac.MultiHeadDiscreteSACLoss` with one head (TorchRL's
    ``DiscreteSACLoss`` with its twin critics stacked: one forward and one backward for both, the actor
    evaluated once at the states and once at the next states per step, shared with the cost critics).
    Continuous actions: TorchRL's ``SACLoss``.

    Args:
        actor: the ``ProbabilisticActor`` (``OneHotCategorical`` -> the discrete losses; a
            reparameterisable continuous distribution -> ``SACLoss``).
        qvalue: the reward Q network (:func:`make_qvalue_module`); the loss holds ``num_qvalue_nets`` copies.
        action_spec: the env's action spec.
        check: the ConstraintCheck (J_cost of each collected batch; logged for plain SAC too).
        lagrange, cost_qvalues: the multiplier and one cost Q network per constraint (SAC-Lag), or ``None``.
        gamma, lr, batch_size, buffer_size, utd_ratio, tau, num_qvalue_nets, alpha_init, max_grad_norm: SAC's.
        target_entropy_weight: discrete: target entropy = weight * log n.
        warmup_frames: no gradient step before the buffer holds this many frames, and at least a batch.
    """

    def __init__(self, actor, qvalue, action_spec: TensorSpec, check: ConstraintCheck, *,
                 lagrange: LagrangeMultiplier | None = None, cost_qvalues: Sequence | None = None,
                 gamma: float = 0.99, lr: float = 1e-3, batch_size: int = 256, buffer_size: int = 100_000,
                 utd_ratio: float = 0.25, tau: float = 0.005, num_qvalue_nets: int = 2, alpha_init: float = 0.2,
                 target_entropy_weight: float = 0.5, max_grad_norm: float | None = 10.0,
                 warmup_frames: int = 0) -> None:
        from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators

        if (lagrange is None) != (cost_qvalues is None):
            raise ValueError("SAC-Lagrangian needs both lagrange and cost_qvalues (plain SAC neither)")
        if cost_qvalues is not None and len(cost_qvalues) != lagrange.num_constraints:
            raise ValueError(f"{len(cost_qvalues)} cost critics for {lagrange.num_constraints} constraints")
        self.actor, self.check, self.lagrange = actor, check, lagrange
        self.discrete = isinstance(action_spec, OneHot)
        if self.discrete:
            n = action_spec.shape[-1]
            self.loss = MultiHeadDiscreteSACLoss(actor, torchrl_ensemble(qvalue, num_qvalue_nets, n),
                                                 target_entropy=target_entropy_weight * math.log(n),
                                                 alpha_init=alpha_init, gamma=gamma)
            qvalue_params = list(self.loss.qvalue_network.parameters())
        else:
            self.loss = SACLoss(actor, qvalue, num_qvalue_nets=num_qvalue_nets, alpha_init=alpha_init,
                                action_spec=action_spec, loss_function="l2")
            self.loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
            qvalue_params = list(self.loss.qvalue_network_params.values(True, True))
        self.cost_losses = nn.ModuleList(
            CostQValueLoss(actor, net, discrete=self.discrete, gamma=gamma, cost_index=j)
            for j, net in enumerate(cost_qvalues or ())
        )
        # the target networks' soft update, all of them in one in-place lerp
        pairs = [self.loss.target_pairs()] if self.discrete else []
        pairs += [c.target_pairs() for c in self.cost_losses]
        self._targets = [t for targets, _ in pairs for t in targets]
        self._sources = [s for _, sources in pairs for s in sources]
        self._soft_update = None if self.discrete else SoftUpdate(self.loss, tau=tau)
        self.tau = float(tau)
        params = [*actor.parameters(), *qvalue_params, self.loss.log_alpha,
                  *(p for c in self.cost_losses for p in c.cost_qvalue_network_params.values(True, True))]
        self.params = [p for p in dict.fromkeys(params) if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.params, lr=lr, fused=True)
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(buffer_size), batch_size=batch_size)
        self.batch_size, self.utd_ratio, self.max_grad_norm = int(batch_size), float(utd_ratio), max_grad_norm
        self.warmup_frames = int(warmup_frames)

    def _losses(self, sample: TensorDictBase, lams: Tensor | None) -> tuple[Tensor, dict[str, Tensor]]:
        """``(loss, metrics)`` of one gradient step on ``sample``: the critics', the temperature's and the
        actor's ``(L_SAC + sum_j lambda_j E_pi[Q_c_j]) / (1 + sum_j lambda_j)`` (SAC-Lag) or ``L_SAC``."""
        if self.discrete:
            policy = self.loss.policy(sample)
            with torch.no_grad():
                next_policy = self.loss.policy(sample.get("next"))
            out = self.loss.losses(sample, policy, next_policy)
            actor_loss = -out["actor_objectives"][0]  # L_SAC = E_s sum_a pi (alpha log pi - min_j Q_j)
            cost_out = [c.losses(sample, policy[0], next_policy[0]) for c in self.cost_losses]
            penalties = [o["penalty"] for o in cost_out]
        else:
            out = self.loss(sample)
            actor_loss = out["loss_actor"]
            cost_out = [c(sample) for c in self.cost_losses]
            penalties = [c.penalty(sample) for c in self.cost_losses]
        loss = out["loss_qvalue"] + out["loss_alpha"]
        metrics = {"policy/loss_actor": actor_loss, "critic/loss_qvalue": out["loss_qvalue"],
                   "policy/alpha": out["alpha"], "policy/entropy": out["entropy"]}
        if cost_out:
            actor_loss = (actor_loss + sum(lam * p for lam, p in zip(lams, penalties))) / (1 + lams.sum())
            loss = loss + sum(o["loss_cost_qvalue"] for o in cost_out)
            metrics["critic/loss_cost_qvalue"] = sum(o["loss_cost_qvalue"] for o in cost_out)
            metrics["critic/cost_qvalue"] = cost_out[0]["cost_qvalue"]
        return loss + actor_loss, metrics

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        missing = [k for k in BUFFER_KEYS if k not in batch.keys(include_nested=True)]
        if missing:
            raise KeyError(f"SACAgent needs {missing} in the batch")
        self.buffer.extend(batch.reshape(-1).select(*BUFFER_KEYS))
        _, metrics = constraint_step(self.check, self.lagrange, batch)
        steps = replay_gradient_steps(len(self.buffer), batch.numel(), batch_size=self.batch_size,
                                      warmup_frames=self.warmup_frames, utd_ratio=self.utd_ratio)
        lams = None if self.lagrange is None else self.lagrange.value.to(torch.get_default_dtype())
        sums = None
        for _ in range(steps):
            loss, values = self._losses(sample_minibatch(self.buffer, self.batch_size), lams)
            optimizer_step(self.optimizer, loss, self.params, self.max_grad_norm)
            if self._soft_update is not None:
                self._soft_update.step()
            with torch.no_grad():
                torch._foreach_lerp_(self._targets, self._sources, self.tau)
                step_values = torch.stack([v.detach().to(torch.float64) for v in values.values()])
            sums = step_values if sums is None else sums + step_values
        if steps:
            metrics.update({k: float(v) / steps for k, v in zip(values, sums)})
        metrics.update({"sac/gradient_steps": float(steps), "sac/buffer_frames": float(len(self.buffer))})
        return metrics

    def state_dict(self) -> dict:
        state = {"loss": self.loss.state_dict(), "cost_losses": self.cost_losses.state_dict(),
                 "optimizer": self.optimizer.state_dict(), "buffer": self.buffer.state_dict(),
                 "check": self.check.state_dict()}
        if self.lagrange is not None:
            state["lagrange"] = self.lagrange.state_dict()
        return state

    def load_state_dict(self, state: Mapping) -> None:
        self.loss.load_state_dict(state["loss"])
        self.cost_losses.load_state_dict(state["cost_losses"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.check.load_state_dict(state["check"])
        if self.lagrange is not None:
            self.lagrange.load_state_dict(state["lagrange"])
