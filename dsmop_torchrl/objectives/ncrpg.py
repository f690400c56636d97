"""NCR-PG with constraint rectification: the DSR-MOPO policy step (paper Eq. 3-10)."""
from __future__ import annotations

import math
import operator
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from dsmop_torchrl.objectives.functional import gradient_cosine_matrix, ncr_direction
from dsmop_torchrl.objectives.trpo import SkipReason, TrustRegionUpdaterBase, _per_sample, _Skip

__all__ = ["NCRPGUpdater"]


def _is_index(value) -> bool:
    """An int >= 0 (numpy's and 0-d integer tensors' too), not a bool or a float."""
    if isinstance(value, bool):
        return False
    try:
        return operator.index(value) >= 0
    except TypeError:
        return False


def _iterable(value) -> tuple:
    try:
        return tuple(value)
    except TypeError:
        return (None,)  # not a sequence: refused by the caller's check


class NCRPGUpdater(TrustRegionUpdaterBase):
    """DSR-MOPO policy improvement: the NCR-PG step (Eq. 6-9) or a constraint rectification (Eq. 10).

    ``update(batch, rectify=None)``:

    - ``rectify=None`` (all constraints hold) -> NCR-PG. Per-objective surrogate gradients
      ``g_i = grad E[ratio * A_i]`` (``i`` in ``objective_heads``), the Fisher product of Eq. 5 on the
      batch, ``lambda*`` and ``d*`` from
      :func:`~dsmop_torchrl.objectives.functional.ncr_direction` with ``M = psi1 F + psi2 I``, the
      step ``beta d*`` with ``beta`` making the quadratic KL model equal ``max_kl`` (Eq. 3), then a
      backtracking line search accepting only a measured mean ``KL(pi_old || pi_new) <= max_kl`` with
      a larger ``sum_i lambda*_i xi_i f_i``.
    - ``rectify=j`` (constraint ``cost_heads[j]`` is the most violated one) -> Eq. 10:
      natural-gradient step ``-beta F^+ grad E[ratio * A_cost_j]`` with ``beta`` making the quadratic
      KL model equal ``max_kl`` (Eq. 10's step size eta, which the paper gives no value: the same
      bound as NCR-PG) and the line search under that bound (accepted only if that cost surrogate
      decreases).

    A non-finite input or gradient, a degenerate Fisher or a failed line search leaves the actor's
    parameters untouched and is reported in ``skip_reason`` (:class:`~dsmop_torchrl.objectives.trpo.SkipReason`).

    Args:
        actor: a ``tensordict.nn`` probabilistic actor (e.g. ``torchrl.modules.ProbabilisticActor``;
            collect with ``return_log_prob=True`` so the batch holds the behaviour log-probability).
        xi: positive objective weights ``xi_i`` (one per objective head); ones by default.
        psi1, psi2: Fisher and consensus regularisers of Eq. 6 (``M = psi1 F + psi2 I``). Because the
            step is rescaled to ``max_kl`` afterwards only ratios matter: ``psi2 / psi1`` against the
            Fisher spectrum (the preconditioner) and ``psi2`` against the gradients (the pull to
            ``v0``, the xi-weighted mean objective gradient). The paper gives no values.
        objective_heads, cost_heads: columns of the ``[*, H]`` advantage; the defaults are the merge
            ramp's (eff, flow, comf; cost). For K objectives and k costs pass ``tuple(range(K))`` and
            ``tuple(range(K, K + k))`` (:meth:`check_heads` checks them against H).

    Keyword Args:
        max_kl: ``eps0`` of Eq. 3, the bound of both branches.
        cg_iters, cg_tol, cg_damping: CG per solve on ``M``; ``F`` is damped, ``F + cg_damping I``
            (needed when ``psi2 = 0``).
        line_search_steps, line_search_decay, accept_ratio: backtracking parameters.
        normalize_advantage: standardise each advantage head over the batch (mean 0, std 1).
        closed_form, cg_space: how the Fisher's products and solves run
            (:class:`~dsmop_torchrl.objectives.trpo.FisherOperator`); the same iterates.

    The ``m`` solves of ``M`` run together (:func:`~dsmop_torchrl.objectives.functional.batched_conjugate_gradient`):
    one Fisher product on the ``[m, n]`` block of the rows still running per CG iteration, each row
    with its own stopping rule, the same iterates as ``m`` separate solves. Where it costs less (wide
    actors), they run in sample space on one shared Gram matrix ``J J^T`` (``cg_space``).

    Keys (:meth:`set_keys`): ``advantage`` (``[*, H]``), ``action``, ``sample_log_prob`` (defaults to
    the actor's ``log_prob_key``, ``"action_log_prob"`` in torchrl 0.15), plus the actor's in_keys.

    Diagnostics returned by :meth:`update` (a ``TensorDict`` with empty batch size): ``lambda``
    ``[m]`` (zeros on the rectify branch), ``branch`` (0 NCR, 1 rectify), ``rectified_index``
    (``j`` or -1), ``kl``, ``step_size`` (``beta`` times the accepted fraction),
    ``expected_improvement`` and ``target_improvement`` (line-search target, in scaled-advantage units),
    ``objective_improvement`` ``[m]`` and ``cost_improvement`` ``[k]`` (raw changes of
    ``E[ratio * A]`` per head at the applied step), ``weighted_gain`` ``[m]`` (``xi_i g_i^T d*``),
    ``grad_cosine`` ``[m, m]``, ``grad_cosine_cost`` ``[k, m]``, ``cg_residual`` (largest),
    ``cg_iterations`` (total over the solves), ``num_fvp`` (vectors multiplied by the Fisher: ``m x
    cg_iters + 1`` here), ``num_fvp_calls`` (product evaluations: ``cg_iters + 1``),
    ``fisher_closed_form``, ``cg_sample_space``, ``line_search_steps``, ``accepted``, ``skip_reason``
    and ``entropy`` (mean policy entropy on the batch before the step, nats; nan where the
    distribution has no ``entropy()``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import InteractionType, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <...>
        >>> net = TensorDictModule(torch.nn.Linear(3, 4), in_keys=["observation"], out_keys=["logits"])
        >>> actor = ProbabilisticActor(net, in_keys=["logits"], distribution_class=torch.distributions.Categorical,
        ...                            return_log_prob=True, default_interaction_type=InteractionType.RANDOM)
        >>> batch = actor(TensorDict({"observation": torch.randn(512, 3)}, [512]))
        >>> a = batch["action"]
        >>> # heads: eff, flow, comf, cost. Actions 0 and 1 help different objectives; action 3 is costly.
        >>> batch["advantage"] = torch.stack([a == 0, a == 1, a != 3, a == 3], -1).float()
        >>> updater = NCRPGUpdater(actor, max_kl=0.01, psi2=0.01)
        >>> info = updater(batch)  # constraints hold: NCR-PG
        >>> int(info["branch"]), bool(info["accepted"]), bool(info["kl"] <= 0.01), info["lambda"].shape
        (0, True, True, torch.Size([3]))
        >>> batch = actor(TensorDict({"observation": torch.randn(512, 3)}, [512]))
        >>> batch["advantage"] = torch.stack([torch.zeros(512)] * 3 + [(batch["action"] == 3).float()], -1)
        >>> info = updater(batch, rectify=0)  # constraint 0 violated: Eq. 10
        >>> int(info["branch"]), bool(info["accepted"]), bool(info["cost_improvement"][0] < 0)
        (1, True, True)
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        *,
        xi: Sequence[float] | torch.Tensor | None = None,
        psi1: float = 1.0,
        psi2: float = 0.01,
        objective_heads: Sequence[int] = (0, 1, 2),
        cost_heads: Sequence[int] = (3,),
        **trust_region,
    ):
        # max_kl, cg_*, line_search_*, accept_ratio, normalize_advantage, closed_form, cg_space: TrustRegionUpdaterBase
        super().__init__(actor, **trust_region)
        for name, heads in (("objective_heads", objective_heads), ("cost_heads", cost_heads)):
            if isinstance(heads, (str, bytes)) or not all(_is_index(h) for h in _iterable(heads)):
                raise ValueError(f"{name} must be a sequence of advantage column indices (ints >= 0), got {heads!r}")
        self.objective_heads = tuple(int(h) for h in objective_heads)
        self.cost_heads = tuple(int(h) for h in cost_heads)
        if not self.objective_heads:
            raise ValueError("objective_heads must name at least one advantage column")
        overlap = set(self.objective_heads) & set(self.cost_heads)
        if overlap or len(set(self.objective_heads + self.cost_heads)) != len(self.objective_heads + self.cost_heads):
            raise ValueError(
                f"objective_heads {self.objective_heads} and cost_heads {self.cost_heads} must be distinct columns"
            )
        num_objectives = len(self.objective_heads)
        try:
            self.xi = torch.ones(num_objectives) if xi is None else torch.as_tensor(xi, dtype=torch.get_default_dtype())
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"xi must hold {num_objectives} positive weights (one per objective head), got {xi!r}") from None
        if self.xi.shape != (num_objectives,) or not bool((self.xi > 0).all()):
            raise ValueError(f"xi must hold {num_objectives} positive weights (one per objective head), got {xi}")
        finite = all(math.isfinite(float(psi)) for psi in (psi1, psi2))
        if not finite or psi1 < 0 or psi2 < 0 or psi1 == psi2 == 0:
            raise ValueError(f"need finite psi1 >= 0, psi2 >= 0, not both zero; got psi1={psi1}, psi2={psi2}")
        self.psi1 = float(psi1)
        self.psi2 = float(psi2)
        self.num_rectified = 0

    def check_heads(self, num_heads: int) -> None:
        """Refuses (``ValueError`` naming the argument) an ``objective_heads`` or ``cost_heads`` index that
        is no column of a ``[*, num_heads]`` advantage: a caller that knows the value heads (e.g.
        :class:`~dsmop_torchrl.train.dsmop.DSMOPAgent`) fails at construction, not at the first update."""
        for name, heads in (("objective_heads", self.objective_heads), ("cost_heads", self.cost_heads)):
            bad = [h for h in heads if h >= num_heads]
            if bad:
                raise ValueError(
                    f"NCRPGUpdater({name}={heads}): indices {bad} are no columns of the {num_heads}-head advantage; "
                    f"e.g. objective_heads={tuple(range(num_heads - 1))}, cost_heads=({num_heads - 1},) for "
                    f"{num_heads - 1} objectives and 1 cost")

    def state_dict(self) -> dict:
        return {**super().state_dict(), "num_rectified": self.num_rectified}

    def update(self, batch: TensorDictBase, rectify: int | None = None) -> TensorDict:
        """One DSR-MOPO policy step: NCR-PG if ``rectify is None``, else rectify ``cost_heads[rectify]``."""
        m, k = len(self.objective_heads), len(self.cost_heads)
        if rectify is not None and not 0 <= int(rectify) < k:
            raise ValueError(f"rectify must be None or an index into cost_heads {self.cost_heads}, got {rectify}")
        out = self._base_diagnostics(m + k)
        out.update(
            {
                "branch": 0 if rectify is None else 1,
                "rectified_index": -1 if rectify is None else int(rectify),
                "lambda": torch.zeros(m),
                "weighted_gain": torch.zeros(m),
                "grad_cosine": torch.zeros(m, m),
                "grad_cosine_cost": torch.zeros(k, m),
                "entropy": math.nan,
            }
        )
        ctx = skip = None
        try:
            ctx = self._prepare(batch, self.objective_heads + self.cost_heads)
            out["entropy"] = self._entropy_of(ctx.old_dist, ctx.num_samples)
            if not ctx.finite:
                raise _Skip(SkipReason.NON_FINITE)
            objective_grads, cost_grads = ctx.grads[:m], ctx.grads[m:]
            out["grad_cosine"] = gradient_cosine_matrix(objective_grads)
            out["grad_cosine_cost"] = gradient_cosine_matrix(cost_grads, objective_grads)
            head_weights = torch.zeros(m + k, dtype=ctx.grads.dtype)
            if rectify is None:
                self._ncr_step(ctx, objective_grads, head_weights, out)
            else:
                head_weights[m + rectify] = -1.0  # Eq. 10 descends the cost surrogate
                self._natural_gradient_ascent(ctx, -cost_grads[rectify], head_weights, out)
                self.num_rectified += 1
        except _Skip as caught:
            skip = caught
        result = self._finish(out, ctx, skip)
        improvement = result["head_improvement"]
        result["objective_improvement"] = improvement[:m]
        result["cost_improvement"] = improvement[m:m + k]
        del result["head_improvement"]
        return result

    @staticmethod
    def _entropy_of(dist: torch.distributions.Distribution, num_samples: int) -> float:
        """Mean entropy over the batch's states (nats), nan if the distribution has no ``entropy()``."""
        try:
            with torch.no_grad():
                return float(_per_sample(dist.entropy(), num_samples).mean())
        except NotImplementedError:
            return math.nan

    def _ncr_step(self, ctx, objective_grads: torch.Tensor, head_weights: torch.Tensor, out: dict) -> None:
        m = objective_grads.shape[0]
        if not bool(objective_grads.abs().max() > 0):
            raise _Skip(SkipReason.ZERO_GRADIENT)
        xi = self.xi.to(objective_grads.dtype)
        solve = ctx.fisher.solver(m, self.psi1, self.psi2) if self.psi1 > 0 else None
        direction, lam, info = ncr_direction(
            objective_grads, ctx.fisher, xi, self.psi1, self.psi2, cg_iters=self.cg_iters, cg_tol=self.cg_tol,
            solve=solve,
        )
        out["lambda"] = lam
        out["weighted_gain"] = info["weighted_gain"]
        if info["cg_residuals"].numel():
            out["cg_residual"] = float(info["cg_residuals"].max())
        out["cg_iterations"] = int(info["cg_iterations"].sum())
        step = self._scaled_step(ctx, direction, out)
        weights = lam * xi
        head_weights[:m] = weights
        expected = float(weights @ (objective_grads @ step.step))
        self._search_and_apply(ctx, step.step, head_weights, expected, out)
