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
from tensordict.nn import ProbabilisticTensorDictModule, ProbabilisticTensorDictSequential
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule

from dsmop_torchrl.keys import check_key_names as _check_key_names
from dsmop_torchrl.keys import next_key as _next
from dsmop_torchrl.modules import ObservationFlatten, check_layer_sizes
from dsmop_torchrl.modules.networks import StackedMLP
from dsmop_torchrl.objectives.value import _get_entry

__all__ = ["MultiHeadDiscreteSACLoss", "make_multihead_qvalue_network"]


def make_multihead_qvalue_network(obs_shape, num_actions: int, num_heads: int,
                                  hidden: Sequence[int] = (256, 256)) -> nn.Module:
    """An MLP ``observation [*, *obs_shape] -> Q(s, ., .) [*, num_actions, num_heads]``."""
    from torchrl.modules import MLP

    flatten = ObservationFlatten(tuple(obs_shape))
    check_layer_sizes(flatten.in_features, list(hidden), num_actions * num_heads, where="multi-head Q network")
    return nn.Sequential(flatten, MLP(in_features=flatten.in_features, out_features=num_actions * num_heads,
                                      num_cells=list(hidden), activation_class=nn.ReLU),
                         nn.Unflatten(-1, (num_actions, num_heads)))


def _logits_key(actor) -> NestedKey | None:
    """The key of the logits that alone parameterise ``actor``'s categorical distribution, else ``None``."""
    last = actor[-1] if isinstance(actor, ProbabilisticTensorDictSequential) else None
    if not isinstance(last, ProbabilisticTensorDictModule) or last.distribution_kwargs:
        return None
    if not issubclass(last.distribution_class, (torch.distributions.Categorical, torch.distributions.OneHotCategorical)):
        return None
    keys = dict(zip(last.dist_keys, last.in_keys))
    return keys["logits"] if list(keys) == ["logits"] else None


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
            separately initialised, or a :class:`~dsmop_torchrl.modules.networks.StackedMLP` of them: held as
            one stacked ensemble ``qvalue_network`` (``[J, *, n, H]``, one batched forward for the
            twins) with its lagged copy ``target_qvalue_network``, which follows :meth:`soft_update`.
        target_entropy: :math:`\bar{\mathcal{H}}` in nats. alpha_init: the initial temperature (> 0).
        gamma: the discount. The Q networks' input is the ``observation`` key (:meth:`set_keys`).

    :meth:`parameters` are the trainable ones (the twins, ``log_alpha`` and the actor's): the lagged
    copies are left out, as TorchRL's losses leave out their target parameters, so that
    ``torch.optim.Adam(loss.parameters())`` or ``autograd.grad(..., loss.parameters())`` work.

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

    def __init__(self, actor_network, qvalue_networks: Sequence[nn.Module] | StackedMLP, *, target_entropy: float,
                 alpha_init: float = 0.2, gamma: float = 0.99) -> None:
        super().__init__()
        if not isinstance(qvalue_networks, StackedMLP) and len(qvalue_networks) < 1:
            raise ValueError("MultiHeadDiscreteSACLoss needs at least one Q network")
        if not (alpha_init > 0 and math.isfinite(alpha_init)):
            raise ValueError(f"alpha_init must be a finite number > 0, got {alpha_init!r}")
        if not 0 < gamma < 1:
            raise ValueError(f"gamma must lie in (0, 1), got {gamma!r}")
        self.actor_network = actor_network
        # the J twins as one stacked ensemble (their weights as given): one batched forward for all
        self.qvalue_network = qvalue_networks if isinstance(qvalue_networks, StackedMLP) else StackedMLP(qvalue_networks)
        self.target_qvalue_network = copy.deepcopy(self.qvalue_network).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(alpha_init)))
        self.target_entropy, self.gamma = float(target_entropy), float(gamma)

    def named_parameters(self, prefix: str = "", recurse: bool = True):
        # the lagged copies follow soft_update, never a gradient (state_dict keeps them)
        for name, param in super().named_parameters(prefix=prefix, recurse=recurse):
            if not name[len(prefix):].lstrip(".").startswith("target_qvalue_network."):
                yield name, param

    def set_keys(self, **kwargs) -> None:
        """Renames tensordict keys (see ``_AcceptedKeys``); ``None`` restores a default."""
        _check_key_names(self, kwargs, self.NEXT_KEYS)
        super().set_keys(**kwargs)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: the TD(0) target is computed in forward

    @property
    def alpha(self) -> Tensor:
        return self.log_alpha.detach().exp()

    def policy(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        """``(probs, log_probs)`` ``[*, n]`` of the actor at ``td``'s states (differentiable).

        An actor whose distribution is a categorical over logits alone (``make_actor``'s) gives
        ``log_softmax`` of its logits, without building the distribution object; any other the
        distribution's ``probs`` (and their log, clamped: ``0 * log 0 = 0``, not nan)."""
        actor, key = self.actor_network, _logits_key(self.actor_network)
        if key is not None:
            log_probs = torch.log_softmax(actor.get_dist_params(td.select(*actor.in_keys)).get(key), -1)
            return log_probs.exp(), log_probs
        dist = actor.get_dist(td.select(*actor.in_keys))
        return dist.probs, torch.log(dist.probs.clamp_min(1e-12))

    @staticmethod
    def _soft_value(probs: Tensor, log_probs: Tensor, q: Tensor, alpha: Tensor) -> Tensor:
        """``sum_a pi(a|s) (q(s, a)_h - alpha log pi(a|s))`` ``[*, H]`` of ``q`` ``[*, n, H]``."""
        return (probs[..., None] * (q - alpha * log_probs[..., None])).sum(-2)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``loss_qvalue`` and ``loss_alpha``; ``alpha``, ``entropy`` and ``qvalue`` (mean Q of the taken actions) as metrics."""
        with torch.no_grad():
            policy, next_policy = self.policy(tensordict), self.policy(tensordict.get("next"))
        return self.losses(tensordict, policy, next_policy).exclude("actor_objectives")

    def losses(self, tensordict: TensorDictBase, policy: tuple[Tensor, Tensor],
               next_policy: tuple[Tensor, Tensor]) -> TensorDict:
        """:meth:`forward`'s entries and ``actor_objectives`` (:meth:`actor_objectives`'s ``[H]``), from
        the actor's ``(probs, log_probs)`` at the states (:meth:`policy`; the objectives are differentiable
        through them) and at the next states, so that a step evaluates the actor once at each and the
        Q networks once: the same forward gives the taken actions' Q (the loss) and the min over the
        twins (the objectives, held fixed)."""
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
            next_q = self.target_qvalue_network(nxt.get(self.tensor_keys.observation)).amin(0)  # [*, n, H]
            if next_q.shape[-1] != reward.shape[-1]:
                raise ValueError(f"the Q networks give {next_q.shape[-1]} heads, {_next(self.tensor_keys.reward)!r} "
                                 f"has {reward.shape[-1]}")
            target = reward + self.gamma * (~terminated).to(reward.dtype) * self._soft_value(*next_policy, next_q, alpha)
        q = self.qvalue_network(obs)  # [J, *, n, H]
        taken = (q * action[..., None]).sum(-2)  # [J, *, H]
        heads = reward.shape[-1]
        loss_qvalue = ((taken - target) ** 2).reshape(q.shape[0], -1, heads).mean(1).sum()
        probs, log_probs = policy
        entropy = -(probs * log_probs).sum(-1).detach()
        loss_alpha = (self.log_alpha * (entropy - self.target_entropy)).mean()
        objectives = self._soft_value(probs, log_probs, q.detach().amin(0), alpha).reshape(-1, heads).mean(0)
        return TensorDict({"loss_qvalue": loss_qvalue, "loss_alpha": loss_alpha, "actor_objectives": objectives,
                           "alpha": alpha, "entropy": entropy.mean(), "qvalue": taken[0].detach().mean()}, batch_size=[])

    def actor_objectives(self, tensordict: TensorDictBase) -> Tensor:
        """``[H]``: each head's soft objective ``E_s sum_a pi(a|s) (min_j Q_j(s, a)_h - alpha log pi(a|s))``
        (maximise it); the Q networks and alpha are held fixed."""
        probs, log_probs = self.policy(tensordict)
        with torch.no_grad():
            q = self.qvalue_network(_get_entry(self, tensordict, self.tensor_keys.observation)).amin(0)
        return self._soft_value(probs, log_probs, q, self.alpha).reshape(-1, q.shape[-1]).mean(0)

    def entropy_objective(self, tensordict: TensorDictBase, policy: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """``alpha * E_s H(pi(.|s))``, the entropy bonus alone (the rectification step keeps it);
        ``policy``: the actor's :meth:`policy` at ``tensordict``'s states, if already evaluated."""
        probs, log_probs = self.policy(tensordict) if policy is None else policy
        return self.alpha * (-(probs * log_probs).sum(-1)).mean()

    def target_pairs(self) -> tuple[list[Tensor], list[Tensor]]:
        """``(targets, sources)``: the lagged copies' parameters and the twins', paired for :meth:`soft_update`."""
        return list(self.target_qvalue_network.parameters()), [p.detach() for p in self.qvalue_network.parameters()]

    @torch.no_grad()
    def soft_update(self, tau: float) -> None:
        """``Q_bar <- (1 - tau) Q_bar + tau Q`` for every twin (TorchRL's ``SoftUpdate``, ``tau`` = 1 - eps)."""
        torch._foreach_lerp_(*self.target_pairs(), tau)
