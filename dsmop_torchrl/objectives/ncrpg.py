"""NCR-PG with constraint rectification: the DSR-MOPO policy step (paper Eq. 3-10)."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from dsmop_torchrl.objectives.functional import gradient_cosine_matrix, ncr_direction
from dsmop_torchrl.objectives.trpo import SkipReason, TrustRegionUpdaterBase, _per_sample, _Skip

__all__ = ["NCRPGUpdater"]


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
      KL model equal ``rectify_max_kl`` (Eq. 10's step size eta, which the paper gives no value;
      default ``max_kl``, the same bound as NCR-PG) and the line search under that bound (accepted
      only if that cost surrogate decreases).

    Entropy regularisation (``entropy_coef = beta > 0``; a deviation from the paper, whose default
    ``0`` is Eq. 6-10 as written): every objective of a branch is replaced by itself plus ``beta H``,
    ``H(w) = E_batch[H(pi_w(.|s))]`` the mean policy entropy on the batch's states. NCR-PG solves
    Eq. 6-9 on ``g_i + beta grad H`` (so ``lambda*``, ``v0``, ``d*`` and the equal-gain property all
    refer to the regularised objectives ``f_i + beta H``) and its line search accepts a larger
    ``sum_i lambda*_i xi_i (f_i + beta H)``; the rectification ascends ``-g_cost_j + beta grad H``
    and accepts a smaller ``f_cost_j - beta H``. Adding the term to each objective rather than to
    the final direction keeps the step the solution of the minimax problem it reports, and keeps
    the line search's target the objective the step was computed for. With standardised advantages
    (the default) ``beta`` is in the units of PPO's entropy coefficient. ``entropy_coef=0`` runs
    none of this: the step is bit for bit the one without the argument.

    Cost as an objective of NCR-PG (``cost_objective_xi = xi_c > 0``; a deviation from the paper,
    whose default ``0`` is Eq. 6-9 as written): while the constraints hold, NCR-PG also takes each
    cost head's ``-f_cost_j`` as an objective with weight ``xi_c``, so the minimax of Eq. 6 runs over
    ``m + k`` objectives and ``lambda*`` lies on their simplex (``lambda`` reports the objective
    heads' part, ``lambda_cost`` the cost heads'). By the equal-gain property ``xi_c (-g_cost_j)^T d*``
    is then at least the gain common to the active objectives, so the step lowers each cost to first
    order whenever that gain is positive (always with ``psi2 = 0``, where it is ``lambda^T K lambda``);
    the paper's NCR-PG may raise the cost until the check sends the next epoch to a rectification. Its line search
    accepts a larger ``sum_i lambda*_i xi_i f_i - xi_c sum_j lambda*_j f_cost_j``. The rectification
    branch is unchanged.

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
        max_kl: ``eps0`` of Eq. 3.
        rectify_max_kl: the KL bound of the rectification step (Eq. 10); ``None`` (default): ``max_kl``.
        cg_iters, cg_tol, cg_damping: CG per solve on ``M``; ``F`` is damped, ``F + cg_damping I``
            (needed when ``psi2 = 0``).
        fisher: ``"score"`` (Eq. 5 on the batch's actions) or ``"kl"`` (Hessian of the KL, i.e. the
            Fisher of the action distribution).
        line_search_steps, line_search_decay, accept_ratio: backtracking parameters.
        objective_heads, cost_heads: columns of the ``[*, H]`` advantage (heads eff, flow, comf, cost).
        normalize_advantage: standardise each advantage head over the batch (mean 0, std 1).
        closed_form: use the closed-form score Jacobian of ``nn.Linear`` actors where it applies
            (:class:`~dsmop_torchrl.objectives.trpo.TrustRegionUpdaterBase`); ``False`` forces autograd.
        cg_space: ``"auto"`` (default), ``"parameter"`` or ``"sample"``: where CG runs with the closed
            form (see :class:`~dsmop_torchrl.objectives.trpo.TrustRegionUpdaterBase`); the same iterates.
        cost_objective_xi: ``xi_c >= 0``, the weight of each cost head as an objective of NCR-PG
            (above); 0 (the paper) by default.
        entropy_coef: ``beta >= 0``, the weight of the mean policy entropy added to every objective
            of both branches (above); 0 (the paper) by default. Needs a distribution with
            ``entropy()`` (Categorical, OneHotCategorical, Normal, IndependentNormal; not TanhNormal).
        policy_steps, max_total_kl: up to ``policy_steps`` steps of the same branch per batch, the mean
            KL from the batch's policy bounded by ``max_total_kl`` (``None``: ``policy_steps`` times the
            branch's step bound); see :class:`~dsmop_torchrl.objectives.trpo.TrustRegionUpdaterBase`.
            1 (the paper: one step per batch) by default.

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
    ``E[ratio * A]`` per head at the applied step), ``weighted_gain`` ``[m]`` (``xi_i g_i^T d*``;
    with ``cost_objective_xi`` also ``lambda_cost`` and ``weighted_gain_cost`` ``[k]``),
    ``grad_cosine`` ``[m, m]``, ``grad_cosine_cost`` ``[k, m]``, ``cg_residual`` (largest),
    ``cg_iterations`` (total over the solves), ``num_fvp`` (vectors multiplied by the Fisher: ``m x
    cg_iters + 1`` here), ``num_fvp_calls`` (product evaluations: ``cg_iters + 1``),
    ``fisher_closed_form``, ``cg_sample_space``, ``line_search_steps``, ``accepted``, ``skip_reason``,
    ``policy_steps`` (accepted steps; with ``policy_steps > 1`` the base class says which entries are
    the first step's and which add up), ``entropy`` (mean
    policy entropy on the batch before the step, nats; nan where the distribution has no
    ``entropy()``) and ``entropy_improvement`` (its change at the applied step; measured only when
    ``entropy_coef > 0``, else 0).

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
        entropy_coef: float = 0.0,
        rectify_max_kl: float | None = None,
        cost_objective_xi: float = 0.0,
        **trust_region,
    ):
        # max_kl, cg_*, fisher, line_search_*, accept_ratio, normalize_advantage: TrustRegionUpdaterBase
        super().__init__(actor, **trust_region)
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
        self.xi = torch.ones(num_objectives) if xi is None else torch.as_tensor(xi, dtype=torch.get_default_dtype())
        if self.xi.shape != (num_objectives,) or not bool((self.xi > 0).all()):
            raise ValueError(f"xi must hold {num_objectives} positive weights (one per objective head), got {xi}")
        finite = all(math.isfinite(float(psi)) for psi in (psi1, psi2))
        if not finite or psi1 < 0 or psi2 < 0 or psi1 == psi2 == 0:
            raise ValueError(f"need finite psi1 >= 0, psi2 >= 0, not both zero; got psi1={psi1}, psi2={psi2}")
        self.psi1 = float(psi1)
        self.psi2 = float(psi2)
        if isinstance(entropy_coef, bool) or not isinstance(entropy_coef, (int, float)) \
                or not math.isfinite(entropy_coef) or entropy_coef < 0:
            raise ValueError(f"entropy_coef must be a finite number >= 0, got {entropy_coef!r}")
        self.entropy_coef = float(entropy_coef)
        if rectify_max_kl is not None and (isinstance(rectify_max_kl, bool)
                                           or not isinstance(rectify_max_kl, (int, float))
                                           or not 0 < rectify_max_kl < math.inf):
            raise ValueError(f"rectify_max_kl must be None or a finite number > 0, got {rectify_max_kl!r}")
        self.rectify_max_kl = self.max_kl if rectify_max_kl is None else float(rectify_max_kl)
        if isinstance(cost_objective_xi, bool) or not isinstance(cost_objective_xi, (int, float)) \
                or not math.isfinite(cost_objective_xi) or cost_objective_xi < 0:
            raise ValueError(f"cost_objective_xi must be a finite number >= 0, got {cost_objective_xi!r}")
        self.cost_objective_xi = float(cost_objective_xi)
        self.num_rectified = 0

    def state_dict(self) -> dict:
        return {**super().state_dict(), "num_rectified": self.num_rectified}

    def update(self, batch: TensorDictBase, rectify: int | None = None) -> TensorDict:
        """One DSR-MOPO policy update (``policy_steps`` steps of one branch): NCR-PG if ``rectify is None``,
        else rectify ``cost_heads[rectify]``."""
        k = len(self.cost_heads)
        if rectify is not None and not 0 <= int(rectify) < k:
            raise ValueError(f"rectify must be None or an index into cost_heads {self.cost_heads}, got {rectify}")
        return self._repeated(lambda: self._update_once(batch, rectify))

    def _update_once(self, batch: TensorDictBase, rectify: int | None) -> TensorDict:
        m, k = len(self.objective_heads), len(self.cost_heads)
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
                "entropy_improvement": 0.0,
            }
        )
        if self.cost_objective_xi:
            out.update({"lambda_cost": torch.zeros(k), "weighted_gain_cost": torch.zeros(k)})
        ctx = skip = None
        try:
            ctx = self._prepare(batch, self.objective_heads + self.cost_heads)
            out["entropy"] = self._entropy_of(ctx.old_dist, ctx.num_samples)
            if not ctx.finite:
                raise _Skip(SkipReason.NON_FINITE)
            objective_grads, cost_grads = ctx.grads[:m], ctx.grads[m:]
            out["grad_cosine"] = gradient_cosine_matrix(objective_grads)
            out["grad_cosine_cost"] = gradient_cosine_matrix(cost_grads, objective_grads)
            if self.entropy_coef:  # the mean entropy becomes one more surrogate head, [m + k]
                entropy_grad = self._with_entropy_head(ctx, out["entropy"])
                head_weights = torch.zeros(m + k + 1, dtype=ctx.grads.dtype)
            else:
                head_weights = torch.zeros(m + k, dtype=ctx.grads.dtype)
            if rectify is None:
                if self.entropy_coef:
                    objective_grads = objective_grads + self.entropy_coef * entropy_grad
                self._ncr_step(ctx, objective_grads, head_weights, out, cost_grads)
            else:
                head_weights[m + rectify] = -1.0  # Eq. 10 descends the cost surrogate
                grad = -cost_grads[rectify]
                if self.entropy_coef:
                    head_weights[m + k] = self.entropy_coef
                    grad = grad + self.entropy_coef * entropy_grad
                self._natural_gradient_ascent(ctx, grad, head_weights, out, self.rectify_max_kl)
                self.num_rectified += 1
        except _Skip as caught:
            skip = caught
        result = self._finish(out, ctx, skip)
        improvement = result["head_improvement"]
        result["objective_improvement"] = improvement[:m]
        result["cost_improvement"] = improvement[m:m + k]
        if improvement.numel() > m + k:  # the entropy head of an accepted regularised step
            result["entropy_improvement"] = improvement[m + k]
        del result["head_improvement"]
        return result

    # ------------------------------------------------------------------ entropy regularisation
    @staticmethod
    def _entropy_of(dist: torch.distributions.Distribution, num_samples: int) -> float:
        """Mean entropy over the batch's states (nats), nan if the distribution has no ``entropy()``."""
        try:
            with torch.no_grad():
                return float(_per_sample(dist.entropy(), num_samples).mean())
        except NotImplementedError:
            return math.nan

    def _with_entropy_head(self, ctx, entropy0: float) -> torch.Tensor:
        """Appends the mean entropy to the context's surrogates (evaluated by :meth:`_evaluate`) and
        returns its gradient ``grad H`` ``[n]`` at ``w``."""
        if not math.isfinite(entropy0):
            raise ValueError(
                f"entropy_coef={self.entropy_coef} needs the policy entropy, but {type(ctx.old_dist).__name__} "
                "has no entropy() (or it is not finite); use entropy_coef=0 with this actor"
            )
        flat = ctx.flat0.clone().requires_grad_(True)
        entropy = _per_sample(self._distribution(flat, ctx.td_in).entropy(), ctx.num_samples).mean()
        (grad,) = torch.autograd.grad(entropy, flat)
        if not bool(torch.isfinite(grad).all()):
            raise _Skip(SkipReason.NON_FINITE)
        h0 = entropy.detach().reshape(1).to(ctx.surrogate0.dtype)
        ctx.surrogate0 = torch.cat([ctx.surrogate0, h0])
        ctx.raw_surrogate0 = torch.cat([ctx.raw_surrogate0, h0])
        ctx.entropy_head = True
        return grad.detach().to(ctx.grads.dtype)

    def _evaluate(self, ctx, step: torch.Tensor):
        """The base surrogates at ``w + step``, plus the mean entropy as a last head when regularised."""
        if not getattr(ctx, "entropy_head", False):
            return super()._evaluate(ctx, step)
        with torch.no_grad():
            dist = self._distribution(ctx.flat0 + step, ctx.td_in)
            log_prob = _per_sample(dist.log_prob(ctx.action), ctx.num_samples)
            ratio = torch.exp(log_prob - ctx.behaviour_log_prob)[:, None]
            entropy = _per_sample(dist.entropy(), ctx.num_samples).mean().reshape(1).to(ratio.dtype)
            surrogate = torch.cat([(ratio * ctx.advantage).mean(0), entropy])
            raw = torch.cat([(ratio * ctx.raw_advantage).mean(0), entropy])
            return surrogate, raw, self._bounded_kls(ctx, dist)

    def _ncr_step(self, ctx, objective_grads: torch.Tensor, head_weights: torch.Tensor, out: dict,
                  cost_grads: torch.Tensor) -> None:
        m, k = objective_grads.shape[0], cost_grads.shape[0]
        if not bool(objective_grads.abs().max() > 0):
            raise _Skip(SkipReason.ZERO_GRADIENT)
        xi = self.xi.to(objective_grads.dtype)
        grads = objective_grads
        if self.cost_objective_xi:  # -f_cost_j as k more objectives (the class docstring)
            grads = torch.cat([objective_grads, -cost_grads])
            xi = torch.cat([xi, xi.new_full((k,), self.cost_objective_xi)])
        solve = self._sample_space_solver(ctx, grads.shape[0], self.psi1, self.psi2, out=out) if self.psi1 > 0 else None
        direction, lam, info = ncr_direction(
            grads, ctx.mvp, xi, self.psi1, self.psi2, cg_iters=self.cg_iters, cg_tol=self.cg_tol, solve=solve,
        )
        out["lambda"] = lam[:m]
        out["weighted_gain"] = info["weighted_gain"][:m]
        if self.cost_objective_xi:
            out["lambda_cost"] = lam[m:]
            out["weighted_gain_cost"] = info["weighted_gain"][m:]
        if info["cg_residuals"].numel():
            out["cg_residual"] = float(info["cg_residuals"].max())
        out["cg_iterations"] = int(info["cg_iterations"].sum())
        step = self._scaled_step(ctx, direction, out)
        weights = lam * xi
        head_weights[:m] = weights[:m]
        if self.cost_objective_xi:
            head_weights[m:m + k] = -weights[m:]  # the surrogates are f_cost_j; the objectives -f_cost_j
        if head_weights.numel() > ctx.grads.shape[0]:  # the entropy head: beta H inside every f_i
            head_weights[-1] = self.entropy_coef * weights[:m].sum()
        expected = float(weights @ (grads @ step.step))
        self._search_and_apply(ctx, step.step, head_weights, expected, out)
