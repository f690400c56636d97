"""``CostQValueLoss``: the cost Q-critic of SAC-Lagrangian and the actor's cost penalty."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule
from torchrl.objectives.utils import distance_loss

from dsmop_torchrl.keys import check_key_names as _check_key_names
from dsmop_torchrl.keys import next_key as _next
from dsmop_torchrl.objectives.value import _get_entry

__all__ = ["CostQValueLoss"]


class CostQValueLoss(LossModule):
    r"""TD(0) regression of a cost critic :math:`Q_c` under the current policy, and the penalty
    :math:`\mathbb{E}_{a \sim \pi}[Q_c(s, a)]` that SAC-Lag adds (times :math:`\lambda`) to the actor loss.

    * discrete (one-hot actions): the network maps the observation to :math:`Q_c(s, \cdot)` ``[*, n]``;
      target :math:`y = c + \gamma (1 - \text{terminated}) \sum_{a'} \pi(a'|s') \bar Q_c(s', a')`;
      penalty :math:`\sum_a \pi(a|s) Q_c(s, a)` (exact expectation, as TorchRL's ``DiscreteSACLoss``).
    * continuous: the network maps (observation, action) to :math:`Q_c(s, a)` ``[*, 1]``;
      target :math:`y = c + \gamma (1 - \text{terminated}) \bar Q_c(s', a')`, :math:`a' \sim \pi(s')`;
      penalty :math:`Q_c(s, \tilde a)` with a reparameterised :math:`\tilde a \sim \pi(s)`.

    :math:`\bar Q_c` is the target network (``target_cost_qvalue_network_params``; move it with
    ``SoftUpdate(loss, tau=...)``). No entropy term (the cost is not soft) and one network (the min
    over an ensemble, right for the reward, would *under*-estimate the cost). The cost column is
    ``cost_index`` of ``("next", "cost")``: the critic never sees the reward.

    Keys follow TorchRL: relative, with ``"next"`` implied. ``cost`` and ``terminated`` are read at
    ``("next", key)``; ``action`` and the network's output ``value`` at the root. Rename them with
    :meth:`set_keys`.

    Args:
        actor_network: the ``ProbabilisticActor`` (its ``get_dist``; it is not trained by ``forward``).
        cost_qvalue_network: TensorDict module writing ``"cost_action_value"`` ``[*, n]`` (discrete,
            reading the observation) or ``"cost_state_action_value"`` ``[*, 1]`` (continuous, reading
            the observation and ``"action"``).
        discrete: which of the two.
        gamma: discount. cost_index: the constraint's column. loss_function: ``"l2"``, ``"smooth_l1"``, ...
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss (TorchRL's: relative, ``"next"`` implied).

        Attributes:
            action: the action taken. Defaults to ``"action"``.
            cost: safety costs ``[*, k]``, read under ``"next"``. Defaults to ``"cost"``.
            terminated: end of episode, no bootstrap, read under ``"next"``. Defaults to ``"terminated"``.
            value: the cost critic's output. Defaults to ``"cost_action_value"`` (discrete) or
                ``"cost_state_action_value"`` (continuous).
        """

        action: NestedKey = "action"
        cost: NestedKey = "cost"
        terminated: NestedKey = "terminated"
        value: NestedKey | None = None  # "cost_action_value" (discrete) / "cost_state_action_value"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    #: the keys read at ``("next", key)``
    NEXT_KEYS = ("cost", "terminated")
    cost_qvalue_network: TensorDictModule
    cost_qvalue_network_params: TensorDictParams
    target_cost_qvalue_network_params: TensorDictParams

    def __init__(self, actor_network, cost_qvalue_network: TensorDictModule, *, discrete: bool,
                 gamma: float = 0.99, cost_index: int = 0, loss_function: str = "l2") -> None:
        super().__init__()
        self.discrete = bool(discrete)
        self.actor_network = actor_network
        self.convert_to_functional(cost_qvalue_network, "cost_qvalue_network", create_target_params=True)
        if self.tensor_keys.value is None:
            self.tensor_keys.value = "cost_action_value" if self.discrete else "cost_state_action_value"
        if self.tensor_keys.value not in cost_qvalue_network.out_keys:
            raise ValueError(f"cost_qvalue_network must write {self.tensor_keys.value!r}, it writes "
                             f"{cost_qvalue_network.out_keys}")
        self.obs_keys = [k for k in cost_qvalue_network.in_keys if k != self.tensor_keys.action]
        self.gamma, self.cost_index, self.loss_function = float(gamma), int(cost_index), loss_function

    def set_keys(self, **kwargs) -> None:
        """Renames tensordict keys (see ``_AcceptedKeys``); ``None`` restores a default."""
        _check_key_names(self, kwargs, self.NEXT_KEYS)
        super().set_keys(**kwargs)
        if self.tensor_keys.value is None:
            self.tensor_keys.value = "cost_action_value" if self.discrete else "cost_state_action_value"

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: the TD(0) target is computed in forward

    def _q(self, td: TensorDictBase, params, action: Tensor | None = None) -> Tensor:
        """Q_c(s, .) ``[*, n]`` (discrete) or Q_c(s, action) ``[*, 1]`` (continuous) at ``params``."""
        sub = td.select(*self.obs_keys)
        if not self.discrete:
            sub.set(self.tensor_keys.action, action)
        if params is self.cost_qvalue_network_params and self._module_holds_its_params():
            return self.cost_qvalue_network(sub).get(self.tensor_keys.value)  # no swap needed
        with params.to_module(self.cost_qvalue_network):
            return self.cost_qvalue_network(sub).get(self.tensor_keys.value)

    def _module_holds_its_params(self) -> bool:
        """Whether the network's own parameters are ``cost_qvalue_network_params``' tensors (as
        ``convert_to_functional`` leaves them), so that running it on them needs no ``to_module``."""
        mine = list(self.cost_qvalue_network.parameters())
        params = list(self.cost_qvalue_network_params.values(True, True))
        return len(mine) == len(params) and all(a is b for a, b in zip(mine, params))

    def _expected_q(self, td: TensorDictBase, params, reparameterize: bool, probs: Tensor | None = None) -> Tensor:
        """``E_{a~pi}[Q_c(s, a)]`` ``[*, 1]`` at ``params``; discrete: ``probs`` (the actor's ``[*, n]``
        at ``td``'s states) if already evaluated, else the actor's."""
        if self.discrete:
            probs = self.actor_network.get_dist(td.select(*self.actor_network.in_keys)).probs if probs is None else probs
            return (probs * self._q(td, params)).sum(-1, keepdim=True)
        dist = self.actor_network.get_dist(td.select(*self.actor_network.in_keys))
        action = dist.rsample() if reparameterize else dist.sample()
        return self._q(td, params, action)

    def _cost_and_terminated(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        cost = _get_entry(self, tensordict, _next(self.tensor_keys.cost))
        terminated_key = _next(self.tensor_keys.terminated)
        terminated = _get_entry(self, tensordict, terminated_key)
        if not 0 <= self.cost_index < cost.shape[-1]:
            raise ValueError(f"cost_index {self.cost_index} is out of range for {_next(self.tensor_keys.cost)!r} "
                             f"{tuple(cost.shape)}")
        cost = cost[..., self.cost_index : self.cost_index + 1]
        if terminated.numel() != cost.numel():
            raise ValueError(f"{terminated_key!r} has shape {tuple(terminated.shape)}, expected "
                             f"{tuple(cost.shape[:-1])} + [1]")
        return cost, terminated.reshape(cost.shape)

    def _regression(self, tensordict: TensorDictBase, next_probs: Tensor | None) -> tuple[TensorDict, Tensor | None]:
        """The loss entries and (discrete) ``Q_c(s, .)`` ``[*, n]`` of the same forward."""
        cost, terminated = self._cost_and_terminated(tensordict)
        with torch.no_grad():
            next_value = self._expected_q(tensordict.get("next"), self.target_cost_qvalue_network_params.detach(),
                                          False, next_probs)
            target = cost + self.gamma * (~terminated).to(cost.dtype) * next_value
        action = _get_entry(self, tensordict, self.tensor_keys.action)
        q_all = None
        if self.discrete:
            q_all = self._q(tensordict, self.cost_qvalue_network_params)
            q = (q_all * action.to(cost.dtype)).sum(-1, keepdim=True)
        else:
            q = self._q(tensordict, self.cost_qvalue_network_params, action)
        loss = distance_loss(q, target, loss_function=self.loss_function).mean()
        return TensorDict({"loss_cost_qvalue": loss, "cost_qvalue": q.detach().mean()}, batch_size=[]), q_all

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``loss_cost_qvalue``: MSE (``loss_function``) of Q_c(s, a) on its TD(0) target."""
        return self._regression(tensordict, None)[0]

    def losses(self, tensordict: TensorDictBase, probs: Tensor, next_probs: Tensor) -> TensorDict:
        """Discrete: :meth:`forward`'s entries and ``penalty`` (:meth:`penalty`'s value, differentiable
        through ``probs``), from the actor's probabilities at the states and the next states, already
        evaluated: one forward of ``Q_c`` gives the taken action's value (the loss) and the penalty's
        values (held fixed)."""
        if not self.discrete:
            raise ValueError("CostQValueLoss.losses is the discrete critic's (probabilities over the actions)")
        out, q_all = self._regression(tensordict, next_probs)
        out["penalty"] = (probs * q_all.detach()).sum(-1, keepdim=True).mean()
        return out

    def penalty(self, tensordict: TensorDictBase) -> Tensor:
        """``E_{a~pi}[Q_c(s, a)]`` averaged over the batch; its gradient reaches the actor only."""
        return self._expected_q(tensordict, self.cost_qvalue_network_params.detach(), True).mean()

    def target_pairs(self) -> tuple[list[Tensor], list[Tensor]]:
        """``(targets, sources)``: the target network's parameters and the critic's, paired for a soft update
        (``torch._foreach_lerp_(targets, sources, tau)``, TorchRL's ``SoftUpdate`` at ``eps = 1 - tau``):
        the caller takes over the target's update, as a ``SoftUpdate`` would."""
        self._has_update_associated["cost_qvalue_network"] = True
        targets = self.target_cost_qvalue_network_params
        sources = self.cost_qvalue_network_params
        keys = list(sources.keys(True, True))
        return [targets.get(k) for k in keys], [sources.get(k).detach() for k in keys]
