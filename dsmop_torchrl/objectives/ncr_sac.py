"""NCR-SAC's policy step: DSR-MOPO's two directions (Eq. 6-10) on an off-policy actor's per-head objectives.

NCR-SAC (a deviation from the paper, docs/method_map.md "NCR-SAC") moves a SAC actor by gradient
steps, not by one trust-region step per batch. Each step it needs one ascent direction of the actor's
flat parameters:

* **NCR-PG** (when the constraint holds): the K heads' all-action policy-gradient objectives
  ``f_i = E_s[sum_a pi(a|s) (Q_i(s, a) - alpha log pi(a|s))]`` are differentiated one by one
  (:func:`head_gradients`), and their NCR-PG direction (Eq. 6-9, :func:`~dsmop_torchrl.objectives.functional.ncr_direction`)
  is taken in the Euclidean metric (``psi1 = 0``: Adam takes the place of the Fisher's scaling), with
  the consensus pull ``psi2``. With ``psi1 = 0`` that direction is ``(g_lambda + psi2 v0) / psi2``, ``1 / psi2``
  times a gradient; :func:`ncr_sac_direction` scales it by ``psi2 / (1 + psi2)`` to the convex
  combination ``(g_lambda + psi2 v0) / (1 + psi2)``, of the rectification gradient's size: both branches
  share Adam's moment estimates, and a 10x larger direction after a rectification epoch would take
  10x larger steps.
* **rectification** (Eq. 10's, when the check found a constraint violated): the gradient of
  ``alpha H(pi) - E_pi[Q_c]``, descending the violated cost's soft value and keeping the entropy bonus.

:class:`NCRSACUpdater` holds the actor's parameters, ``xi`` and ``psi2`` and gives both directions;
:class:`~dsmop_torchrl.train.baselines.ncr_sac.NCRSACAgent` (the recipe's NCR-SAC) calls it every
gradient step, with the objectives of
:class:`~dsmop_torchrl.objectives.multihead_sac.MultiHeadDiscreteSACLoss` and the penalty of
:class:`~dsmop_torchrl.objectives.cost_critic.CostQValueLoss`.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch
from torch import Tensor, nn

from dsmop_torchrl.objectives.functional import ncr_direction

__all__ = ["NCRSACUpdater", "flat_gradient", "head_gradients", "ncr_sac_direction"]


def _check_psi2(psi2: float) -> float:
    if isinstance(psi2, bool) or not isinstance(psi2, (int, float)) or not (math.isfinite(psi2) and psi2 > 0):
        raise ValueError(f"psi2 must be a finite number > 0 (NCR-SAC's psi1 is 0, so M = psi2 I), got {psi2!r}")
    return float(psi2)


def head_gradients(objectives: Tensor, params: Sequence[Tensor]) -> Tensor:
    """``[H, P]``: the gradient of each of the ``H`` scalars ``objectives`` ``[H]`` with respect to the flat ``params``.

    One batched backward (a vmap over the basis vectors' vector-Jacobian products), not H; a
    parameter no objective reaches gets zero columns.
    """
    eye = torch.eye(len(objectives), dtype=objectives.dtype, device=objectives.device)
    grads = torch.autograd.grad(objectives, params, grad_outputs=eye, is_grads_batched=True, allow_unused=True)
    return torch.cat([(p.new_zeros(len(objectives), p.numel()) if g is None else g.reshape(len(objectives), -1))
                      for g, p in zip(grads, params)], 1)


def flat_gradient(objective: Tensor, params: Sequence[Tensor]) -> Tensor:
    """``[P]``: the gradient of the scalar ``objective`` with respect to the flat ``params`` (zeros where unused)."""
    grads = torch.autograd.grad(objective, params, allow_unused=True)
    return torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1) for g, p in zip(grads, params)])


def ncr_sac_direction(grads: Tensor, xi: Tensor, psi2: float) -> tuple[Tensor, Tensor]:
    """``(d, lambda*)``: NCR-PG's direction (Eq. 6-9) of the head gradients ``grads`` ``[K, P]`` with
    ``psi1 = 0`` and the consensus pull ``psi2 > 0``, scaled by ``psi2 / (1 + psi2)``.

    Unscaled, Eq. 9 with ``M = psi2 I`` is ``d* = (g_lambda + psi2 v0) / psi2`` (``g_lambda = sum_i lambda_i xi_i g_i``,
    ``v0`` the xi-weighted mean gradient); the scale makes it the convex combination
    ``(g_lambda + psi2 v0) / (1 + psi2)`` of gradients. ``lambda*`` ``[K]`` is Eq. 8's dual solution.
    """
    psi2 = _check_psi2(psi2)
    d, lam, _ = ncr_direction(grads, None, xi=xi.to(grads.dtype), psi1=0.0, psi2=psi2)
    return d * (psi2 / (1.0 + psi2)), lam


class NCRSACUpdater:
    """The actor's ascent direction of an NCR-SAC gradient step: NCR-PG of the K heads, or the rectification.

    Args:
        params: the actor's parameters (those with ``requires_grad`` are kept, in order), or the actor.
        xi: positive weights ``[K]`` of the objectives in NCR-PG's minimax (Eq. 6), one per objective head.
        psi2: the consensus pull (> 0; ``psi1`` is 0).
        objective_heads: which entries of the objectives :meth:`ncr_direction` is given are the K heads
            (default: all of them, in order).

    :meth:`direction` is the step's direction, the branch picked by ``rectify`` (``None``: NCR-PG; ``j``: the
    rectification of cost ``j``); :meth:`set_ascent_gradients` writes ``-d`` into the parameters' ``.grad`` so
    that a descending optimizer (Adam) ascends ``d``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> from dsmop_torchrl.modules import make_actor
        >>> from dsmop_torchrl.objectives.multihead_sac import MultiHeadDiscreteSACLoss, make_multihead_qvalue_network
        >>> _ = torch.manual_seed(0)
        >>> actor = make_actor(4, action_spec=OneHot(3), hidden=(16,))
        >>> loss = MultiHeadDiscreteSACLoss(actor, [make_multihead_qvalue_network((4,), 3, 2, (16,))], target_entropy=0.5)
        >>> updater = NCRSACUpdater(actor, xi=[1.0, 1.0], psi2=0.1)
        >>> sample = TensorDict(observation=torch.randn(32, 4), batch_size=[32])
        >>> d, lam = updater.ncr_direction(loss.actor_objectives(sample))  # the 2 heads' NCR-PG direction
        >>> d.shape == (updater.num_params,), round(float(lam.sum()), 6)
        (True, 1.0)
        >>> penalty = torch.tensor(0.0, requires_grad=True)  # E_pi[Q_c]: CostQValueLoss's "penalty" in NCR-SAC
        >>> d_rect = updater.rectification_direction(penalty, loss.entropy_objective(sample))
        >>> optimizer = torch.optim.Adam(actor.parameters(), lr=1e-3)
        >>> updater.set_ascent_gradients(d)  # p.grad = -d: Adam's descent ascends d
        >>> optimizer.step()
    """

    def __init__(self, params: nn.Module | Iterable[Tensor], *, xi: Sequence[float] | Tensor, psi2: float = 0.1,
                 objective_heads: Sequence[int] | None = None) -> None:
        self.params = [p for p in (params.parameters() if isinstance(params, nn.Module) else params) if p.requires_grad]
        if not self.params:
            raise ValueError("params holds no parameter that requires grad: nothing for the step to move")
        self.psi2 = _check_psi2(psi2)
        self.xi = torch.as_tensor(xi, dtype=torch.float32)
        if self.xi.ndim != 1 or len(self.xi) == 0 or not bool((self.xi > 0).all()) or not bool(self.xi.isfinite().all()):
            raise ValueError(f"xi must be positive finite weights, one per objective head, got {xi!r}")
        if objective_heads is not None:
            heads = tuple(objective_heads)
            if len(heads) != len(self.xi) or len(set(heads)) != len(heads) or \
                    not all(isinstance(h, int) and not isinstance(h, bool) and h >= 0 for h in heads):
                raise ValueError(f"objective_heads must be {len(self.xi)} distinct indices >= 0 (one per weight of xi), "
                                 f"got {objective_heads!r}")
            objective_heads = heads
        self.objective_heads = objective_heads
        self.num_params = sum(p.numel() for p in self.params)

    @property
    def num_objectives(self) -> int:
        """K, the number of objective heads."""
        return len(self.xi)

    def _objective_heads_of(self, objectives: Tensor) -> Tensor:
        if objectives.ndim != 1:
            raise ValueError(f"objectives must be a vector [H] of the heads' scalar objectives, got shape "
                             f"{tuple(objectives.shape)}")
        if self.objective_heads is None:
            if len(objectives) != self.num_objectives:
                raise ValueError(f"objectives has {len(objectives)} heads, xi has {self.num_objectives} weights; "
                                 "give objective_heads to pick the heads")
            return objectives
        bad = [h for h in self.objective_heads if h >= len(objectives)]
        if bad:
            raise ValueError(f"objective_heads {list(self.objective_heads)} name head(s) {bad}, but objectives has "
                             f"{len(objectives)} heads (indices 0-{len(objectives) - 1})")
        return objectives[list(self.objective_heads)]

    def ncr_direction(self, objectives: Tensor) -> tuple[Tensor, Tensor]:
        """``(d [P], lambda* [K])``: the NCR-PG direction of the heads' objectives ``[H]`` (differentiable
        in the actor), by :func:`head_gradients` and :func:`ncr_sac_direction`."""
        objectives = self._objective_heads_of(objectives)
        grads = head_gradients(objectives, self.params)
        return ncr_sac_direction(grads, self.xi, self.psi2)

    def rectification_direction(self, cost_penalty: Tensor, entropy_objective: Tensor | None = None) -> Tensor:
        """``d [P]``: the gradient of ``entropy_objective - cost_penalty`` (Eq. 10's descent of the violated
        cost, ``-grad E_pi[Q_c]``, keeping SAC's ``grad alpha H``; without ``entropy_objective``: ``-grad E_pi[Q_c]``)."""
        objective = -cost_penalty if entropy_objective is None else entropy_objective - cost_penalty
        if objective.numel() != 1:
            raise ValueError(f"cost_penalty and entropy_objective must be scalars, got shape {tuple(objective.shape)}")
        return flat_gradient(objective, self.params)

    def direction(self, objectives: Tensor, cost_penalties: Sequence[Tensor] = (), entropy_objective: Tensor | None = None,
                  *, rectify: int | None = None) -> tuple[Tensor, Tensor | None]:
        """``(d, lambda*)``, the branch ``rectify`` picks: ``None`` NCR-PG of ``objectives`` (``lambda*`` ``[K]``),
        an index ``j`` the rectification of ``cost_penalties[j]`` (``lambda*`` ``None``; ``objectives`` unused)."""
        if rectify is None:
            return self.ncr_direction(objectives)
        if isinstance(rectify, bool) or not isinstance(rectify, int) or not 0 <= rectify < len(cost_penalties):
            raise ValueError(f"rectify must be None (NCR-PG) or the index of a cost in cost_penalties "
                             f"(0-{len(cost_penalties) - 1}), got {rectify!r}")
        return self.rectification_direction(cost_penalties[rectify], entropy_objective), None

    def set_ascent_gradients(self, direction: Tensor) -> None:
        """Writes ``-direction`` into the parameters' ``.grad`` (replacing what is there), so that an
        optimizer's descent step ascends the direction."""
        if direction.shape != (self.num_params,):
            raise ValueError(f"direction must be flat [{self.num_params}] (the parameters' count), "
                             f"got shape {tuple(direction.shape)}")
        offset = 0
        for p in self.params:
            p.grad = -direction[offset: offset + p.numel()].view_as(p).to(p.dtype)
            offset += p.numel()
