"""``MultiHeadDiscreteSACLoss``: discrete soft Q-learning of a vector of objectives, one Q per head.

The off-policy critic of NCR-SAC (:mod:`dsmop_torchrl.train.baselines.ncr_sac`): where DSMOP-Drive's
multi-head value loss (Eq. 1-2) learns ``V_i(s)`` on the fresh batch, this learns ``Q_i(s, a)`` for
every objective ``i`` from a replay buffer, so that the actor can take many small steps per frame
on the objectives' separate gradients (a deviation from the paper, docs/method_map.md).
"""
from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule

from dsmop_torchrl.keys import check_key_names as _check_key_names
from dsmop_torchrl.keys import next_key as _next
from dsmop_torchrl.modules import ObservationFlatten
from dsmop_torchrl.objectives.value import _get_entry

__all__ = ["MultiHeadDiscreteSACLoss", "make_multihead_qvalue_network"]


def make_multihead_qvalue_network(obs_shape, num_actions: int, num_heads: int,
                                  hidden: Sequence[int] = (256, 256)) -> nn.Module:
    """An MLP ``observation [*, *obs_shape] -> Q(s, ., .) [*, num_actions, num_heads]``."""
    from torchrl.modules import MLP

    flatten = ObservationFlatten(tuple(obs_shape))
    return nn.Sequential(flatten, MLP(in_features=flatten.in_features, out_features=num_actions * num_heads,
                                      num_cells=list(hidden), activation_class=nn.ReLU),
                         nn.Unflatten(-1, (num_actions, num_heads)))


class MultiHeadDiscreteSACLoss(LossModule):
    r"""Discrete SAC's critic and temperature for ``H`` objectives at once, and the per-objective actor objectives.

    With twin networks :math:`Q_j(s, a) \in \mathbb{R}^H` (``j = 1..J``), their lagged copies
    :math:`\bar Q_j` and the temperature :math:`\alpha`:

    * ``loss_qvalue``: :math:`\sum_j \sum_h` mean squared error of :math:`Q_j(s, a)_h` on
      :math:`y_h = r_h + \gamma (1 - \text{terminated}) \sum_{a'} \pi(a'|s')
      (\min_j \bar Q_j(s', a')_h - \alpha \log \pi(a'|s'))`, each head its own soft TD(0) target
      (discrete SAC's, Christodoulou 2019, per head; the min over the twins is taken per head).
    * ``loss_alpha``: :math:`\log\alpha \, (\mathcal{H}(\pi(\cdot|s)) - \bar{\mathcal{H}})` averaged
      over the states, which moves :math:`\alpha` so that the entropy tracks the target
      :math:`\bar{\mathcal{H}}` (TorchRL's ``DiscreteSACLoss``, exact expectation over the actions).
    * :meth:`actor_objectives`: ``[H]``, :math:`f_h = \mathbb{E}_s \sum_a \pi(a|s)
      (\min_j Q_j(s, a)_h - \alpha \log \pi(a|s))`, to be *maximised*; its gradient reaches the actor
      only. Every head carries the same entropy bonus, so a convex combination of the heads (NCR-PG's
      :math:`\lambda^*`) is the soft objective of the combined reward at temperature :math:`\alpha`.

    Keys follow TorchRL: relative, ``"next"`` implied. ``reward`` (``[*, H]``) and ``terminated`` are
    read at ``("next", key)``, ``action`` (one-hot) at the root; the actor's in-keys at the root and
    under ``"next"``. Rename them with :meth:`set_keys`.

    Args:
        actor_network: a ``ProbabilisticActor`` with a categorical distribution (its ``get_dist``; it
            is not trained by ``forward``).
        qvalue_networks: ``J`` modules ``observation -> [*, n, H]`` (:func:`make_multihead_qvalue_network`),
            separately initialised; their lagged copies are made here and follow :meth:`soft_update`.
        target_entropy: :math:`\bar{\mathcal{H}}` in nats. alpha_init: the initial temperature (> 0).
        gamma: the discount. observation_key: the networks' input.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> from dsmop_torchrl.modules import make_actor
        >>> actor = make_actor(2, action_spec=OneHot(3), hidden=(8,))
        >>> nets = [make_multihead_qvalue_network((2,), 3, 2, (8,)) for _ in range(2)]
        >>> loss = MultiHeadDiscreteSACLoss(actor, nets, target_entropy=0.5)
        >>> td = TensorDict(observation=torch.randn(5, 2), action=torch.eye(3)[torch.tensor([0, 1, 2, 0, 1])],
        ...                 next=TensorDict(observation=torch.randn(5, 2), reward=torch.rand(5, 2),
        ...                                 terminated=torch.zeros(5, 1, dtype=torch.bool), batch_size=[5]),
        ...                 batch_size=[5])
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_")), loss.actor_objectives(td).shape
        (['loss_alpha', 'loss_qvalue'], torch.Size([2]))
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss (TorchRL's: relative, ``"next"`` implied).

        Attributes:
            action: the one-hot action taken. Defaults to ``"action"``.
            reward: the objectives' rewards ``[*, H]``, read under ``"next"``. Defaults to ``"reward"``.
            terminated: end of episode, no bootstrap, read under ``"next"``. Defaults to ``"terminated"``.
            observation: the Q networks' input, at the root and under ``"next"``. Defaults to ``"observation"``.
        """

        action: NestedKey = "action"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        observation: NestedKey = "observation"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    #: the keys read at ``("next", key)``
    NEXT_KEYS = ("reward", "terminated")

    def __init__(self, actor_network, qvalue_networks: Sequence[nn.Module], *, target_entropy: float,
                 alpha_init: float = 0.2, gamma: float = 0.99) -> None:
        super().__init__()
        if len(qvalue_networks) < 1:
            raise ValueError("MultiHeadDiscreteSACLoss needs at least one Q network")
        if not (alpha_init > 0 and math.isfinite(alpha_init)):
            raise ValueError(f"alpha_init must be a finite number > 0, got {alpha_init!r}")
        if not 0 < gamma < 1:
            raise ValueError(f"gamma must lie in (0, 1), got {gamma!r}")
        self.actor_network = actor_network
        self.qvalue_networks = nn.ModuleList(qvalue_networks)
        self.target_qvalue_networks = nn.ModuleList(copy.deepcopy(net) for net in qvalue_networks)
        self.target_qvalue_networks.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha_init)))
        self.target_entropy, self.gamma = float(target_entropy), float(gamma)

    def set_keys(self, **kwargs) -> None:
        """Renames tensordict keys (see ``_AcceptedKeys``); ``None`` restores a default."""
        _check_key_names(self, kwargs, self.NEXT_KEYS)
        super().set_keys(**kwargs)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: the TD(0) target is computed in forward

    @property
    def alpha(self) -> Tensor:
        return self.log_alpha.detach().exp()

    def _policy(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        """``(probs, log_probs)`` ``[*, n]`` of the actor at ``td``'s states."""
        dist = self.actor_network.get_dist(td.select(*self.actor_network.in_keys))
        return dist.probs, torch.log(dist.probs.clamp_min(1e-12))  # clamp: 0 * log 0 = 0, not nan

    @staticmethod
    def _min_q(nets: nn.ModuleList, obs: Tensor) -> Tensor:
        return torch.stack([net(obs) for net in nets]).amin(0)  # [*, n, H]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``loss_qvalue`` and ``loss_alpha``; ``alpha``, ``entropy`` and ``qvalue`` (mean Q of the taken actions) as metrics."""
        reward = _get_entry(self, tensordict, _next(self.tensor_keys.reward))
        terminated_key = _next(self.tensor_keys.terminated)
        terminated = _get_entry(self, tensordict, terminated_key)
        if reward.ndim < 1 or terminated.numel() * reward.shape[-1] != reward.numel():
            raise ValueError(f"{terminated_key!r} has shape {tuple(terminated.shape)}, expected "
                             f"{tuple(reward.shape[:-1])} + [1] for {_next(self.tensor_keys.reward)!r} {tuple(reward.shape)}")
        terminated = terminated.reshape(*reward.shape[:-1], 1)
        obs = _get_entry(self, tensordict, self.tensor_keys.observation)
        action = _get_entry(self, tensordict, self.tensor_keys.action).to(reward.dtype)
        nxt = tensordict.get("next")
        alpha = self.alpha
        with torch.no_grad():
            probs, log_probs = self._policy(nxt)
            next_q = self._min_q(self.target_qvalue_networks, nxt.get(self.tensor_keys.observation))
            if next_q.shape[-1] != reward.shape[-1]:
                raise ValueError(f"the Q networks give {next_q.shape[-1]} heads, {_next(self.tensor_keys.reward)!r} "
                                 f"has {reward.shape[-1]}")
            soft_value = (probs[..., None] * (next_q - alpha * log_probs[..., None])).sum(-2)  # [*, H]
            target = reward + self.gamma * (~terminated).to(reward.dtype) * soft_value
        qs = [(net(obs) * action[..., None]).sum(-2) for net in self.qvalue_networks]  # J x [*, H]
        loss_qvalue = sum(((q - target) ** 2).mean(0).sum() for q in [q.reshape(-1, q.shape[-1]) for q in qs])
        with torch.no_grad():
            probs, log_probs = self._policy(tensordict)
            entropy = -(probs * log_probs).sum(-1)
        loss_alpha = (self.log_alpha * (entropy - self.target_entropy)).mean()
        return TensorDict({"loss_qvalue": loss_qvalue, "loss_alpha": loss_alpha, "alpha": alpha,
                           "entropy": entropy.mean(), "qvalue": qs[0].detach().mean()}, batch_size=[])

    def actor_objectives(self, tensordict: TensorDictBase) -> Tensor:
        """``[H]``: each head's soft objective ``E_s sum_a pi(a|s) (min_j Q_j(s, a)_h - alpha log pi(a|s))``
        (maximise it); the Q networks and alpha are held fixed."""
        probs, log_probs = self._policy(tensordict)
        with torch.no_grad():
            q = self._min_q(self.qvalue_networks, _get_entry(self, tensordict, self.tensor_keys.observation))
        soft = probs[..., None] * (q - self.alpha * log_probs[..., None])  # [*, n, H]
        return soft.sum(-2).reshape(-1, q.shape[-1]).mean(0)

    def entropy_objective(self, tensordict: TensorDictBase) -> Tensor:
        """``alpha * E_s H(pi(.|s))``, the entropy bonus alone (the rectification step keeps it)."""
        probs, log_probs = self._policy(tensordict)
        return self.alpha * (-(probs * log_probs).sum(-1)).mean()

    @torch.no_grad()
    def soft_update(self, tau: float) -> None:
        """``Q_bar <- (1 - tau) Q_bar + tau Q`` for every twin (TorchRL's ``SoftUpdate``, ``tau`` = 1 - eps)."""
        for net, target in zip(self.qvalue_networks, self.target_qvalue_networks):
            for p, p_targ in zip(net.parameters(), target.parameters()):
                p_targ.lerp_(p, tau)
