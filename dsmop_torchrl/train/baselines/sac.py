"""SAC and SAC-Lagrangian (:class:`SACAgent`) with TorchRL's ``DiscreteSACLoss`` / ``SACLoss``.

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
from torch import nn
from torchrl.data import OneHot, TensorSpec

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import ObservationFlatten
from dsmop_torchrl.objectives.cost_critic import CostQValueLoss
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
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


class SACAgent:
    """SAC (and SAC-Lag when ``lagrange`` and ``cost_qvalues`` are given) on TorchRL's losses.

    Args:
        actor: the ``ProbabilisticActor`` (``OneHotCategorical`` -> ``DiscreteSACLoss``; a
            reparameterisable continuous distribution -> ``SACLoss``).
        qvalue: the reward Q network (:func:`make_qvalue_module`); the loss holds ``num_qvalue_nets`` copies.
        action_spec: the env's action spec.
        check: the ConstraintCheck (J_cost of each collected batch; logged for plain SAC too).
        lagrange, cost_qvalues: the multiplier and one cost Q network per constraint (SAC-Lag), or ``None``.
        gamma, lr, batch_size, buffer_size, utd_ratio, tau, num_qvalue_nets, alpha_init,
        target_entropy_weight (discrete: target entropy = weight * log n), max_grad_norm,
        warmup_frames (no gradient step before the buffer holds this many frames, and at least a batch).
    """

    def __init__(self, actor, qvalue, action_spec: TensorSpec, check: ConstraintCheck, *,
                 lagrange: LagrangeMultiplier | None = None, cost_qvalues: Sequence | None = None,
                 gamma: float = 0.99, lr: float = 1e-3, batch_size: int = 256, buffer_size: int = 100_000,
                 utd_ratio: float = 0.25, tau: float = 0.005, num_qvalue_nets: int = 2, alpha_init: float = 0.2,
                 target_entropy_weight: float = 0.5, max_grad_norm: float | None = 10.0,
                 warmup_frames: int = 0) -> None:
        from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        from torchrl.objectives import DiscreteSACLoss, SACLoss, SoftUpdate, ValueEstimators

        if (lagrange is None) != (cost_qvalues is None):
            raise ValueError("SAC-Lagrangian needs both lagrange and cost_qvalues (plain SAC neither)")
        if cost_qvalues is not None and len(cost_qvalues) != lagrange.num_constraints:
            raise ValueError(f"{len(cost_qvalues)} cost critics for {lagrange.num_constraints} constraints")
        self.actor, self.check, self.lagrange = actor, check, lagrange
        self.discrete = isinstance(action_spec, OneHot)
        if self.discrete:
            n = action_spec.shape[-1]
            self.loss = DiscreteSACLoss(actor, qvalue, action_space=action_spec, num_actions=n,
                                        num_qvalue_nets=num_qvalue_nets, alpha_init=alpha_init,
                                        target_entropy=target_entropy_weight * math.log(n), loss_function="l2")
        else:
            self.loss = SACLoss(actor, qvalue, num_qvalue_nets=num_qvalue_nets, alpha_init=alpha_init,
                                action_spec=action_spec, loss_function="l2")
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        self.cost_losses = nn.ModuleList(
            CostQValueLoss(actor, net, discrete=self.discrete, gamma=gamma, cost_index=j)
            for j, net in enumerate(cost_qvalues or ())
        )
        self.targets = [SoftUpdate(self.loss, tau=tau), *(SoftUpdate(c, tau=tau) for c in self.cost_losses)]
        params = [*actor.parameters(), *self.loss.qvalue_network_params.values(True, True), self.loss.log_alpha,
                  *(p for c in self.cost_losses for p in c.cost_qvalue_network_params.values(True, True))]
        self.params = [p for p in dict.fromkeys(params) if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.params, lr=lr)
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(buffer_size), batch_size=batch_size)
        self.batch_size, self.utd_ratio, self.max_grad_norm = int(batch_size), float(utd_ratio), max_grad_norm
        self.warmup_frames = int(warmup_frames)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        missing = [k for k in BUFFER_KEYS if k not in batch.keys(include_nested=True)]
        if missing:
            raise KeyError(f"SACAgent needs {missing} in the batch")
        self.buffer.extend(batch.reshape(-1).select(*BUFFER_KEYS))
        _, metrics = constraint_step(self.check, self.lagrange, batch)
        steps = replay_gradient_steps(len(self.buffer), batch.numel(), batch_size=self.batch_size,
                                      warmup_frames=self.warmup_frames, utd_ratio=self.utd_ratio)
        sums: dict[str, float] = {}
        for _ in range(steps):
            sample = self.buffer.sample()
            out = self.loss(sample)
            actor_loss, loss = out["loss_actor"], out["loss_qvalue"] + out["loss_alpha"]
            if self.cost_losses:
                lams = self.lagrange.value.to(actor_loss.dtype)
                penalty = sum(l * c.penalty(sample) for l, c in zip(lams, self.cost_losses))
                actor_loss = (actor_loss + penalty) / (1 + lams.sum())
                cost_out = [c(sample) for c in self.cost_losses]
                loss = loss + sum(o["loss_cost_qvalue"] for o in cost_out)
                sums["critic/loss_cost_qvalue"] = sums.get("critic/loss_cost_qvalue", 0.0) + sum(
                    float(o["loss_cost_qvalue"].detach()) for o in cost_out)
                sums["critic/cost_qvalue"] = sums.get("critic/cost_qvalue", 0.0) + float(cost_out[0]["cost_qvalue"])
            optimizer_step(self.optimizer, loss + actor_loss, self.params, self.max_grad_norm)
            for target in self.targets:
                target.step()
            for key, name in (("loss_actor", "policy/loss_actor"), ("loss_qvalue", "critic/loss_qvalue"),
                              ("alpha", "policy/alpha"), ("entropy", "policy/entropy")):
                sums[name] = sums.get(name, 0.0) + float(out[key].detach())
        metrics.update({k: v / steps for k, v in sums.items()})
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
