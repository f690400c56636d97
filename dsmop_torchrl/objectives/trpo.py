"""KL-bounded natural-gradient policy steps (NPG / TRPO) and the machinery NCR-PG shares with them.

:class:`NaturalGradientUpdater` takes one natural-gradient step on one advantage (Eq. 10 form,
``w <- w +/- beta F^+ grad``), scaled to the KL bound ``eps0`` (Eq. 3) and checked by a backtracking
line search. It serves the NPG and CRPO baselines and the "w/o DSR-MOPO" ablation.
:class:`~dsmop_torchrl.objectives.ncrpg.NCRPGUpdater` subclasses :class:`TrustRegionUpdaterBase`
and reuses :meth:`TrustRegionUpdaterBase._natural_gradient_ascent` for constraint rectification.

The math lives in :mod:`dsmop_torchrl.objectives.functional`; this module maps a TorchRL actor and
a TensorDict batch onto flat parameter vectors (``torch.func.functional_call``) and back.
"""
from __future__ import annotations

import enum
import math
import numbers
from dataclasses import dataclass, fields
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.modules import OneHotCategorical as TorchRLOneHotCategorical

from dsmop_torchrl.objectives.functional import (
    LinearScoreJacobian,
    backtracking_line_search,
    kl_bounded_step,
    make_fisher_vector_product,
    natural_gradient_step,
)

__all__ = ["FisherOperator", "NaturalGradientUpdater", "SkipReason", "TrustRegionUpdaterBase"]


class SkipReason(enum.IntEnum):
    """Why an update left the policy unchanged (``0`` = the step was applied)."""

    OK = 0
    NON_FINITE = 1  # a non-finite advantage, log-probability, surrogate or gradient
    LINE_SEARCH_FAILED = 2  # no fraction of the step kept KL <= eps0 and improved the target
    DEGENERATE_FISHER = 3  # d^T F d <= 0 or non-finite, or CG returned a non-finite direction
    ZERO_GRADIENT = 4  # every target gradient is zero: nothing to improve


class _Skip(Exception):
    def __init__(self, reason: SkipReason):
        super().__init__(reason.name)
        self.reason = reason


class _DistributionOf(nn.Module):
    """``forward(td) -> actor.get_dist(td)``, so ``functional_call`` can evaluate any parameter vector."""

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, td: TensorDictBase) -> torch.distributions.Distribution:
        return self.actor.get_dist(td.copy())  # shallow copy: the actor's writes stay off the batch


def _is_real(value) -> bool:
    """A real number (not a bool, not NaN); infinities pass (callers bound them)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and not math.isnan(value)


def _per_sample(values: Tensor, num_samples: int, sample_dims: int = 0) -> Tensor:
    """Sums event dimensions left by a distribution without ``Independent`` (``[*S, N, A] -> [*S, N]``)."""
    lead = values.shape[:sample_dims]
    return values.reshape(*lead, num_samples, -1).sum(-1)


class _LinearLayout:
    """The flat parameter vector as ``nn.Linear`` weights and biases: ``segments[i] = (layer, "weight" | "bias")``."""

    def __init__(self, modules: list[nn.Linear], segments: list[tuple[int, str]]):
        self.modules = modules
        self.segments = segments

    @classmethod
    def of(cls, root: nn.Module, names: Sequence[str]) -> "_LinearLayout | None":
        """The layout if every named parameter is the weight or bias of a plain ``nn.Linear``, else ``None``."""
        modules: list[nn.Linear] = []
        segments = []
        for name in names:
            prefix, _, attr = name.rpartition(".")
            module = root.get_submodule(prefix)
            plain = isinstance(module, nn.Linear) and type(module).forward is nn.Linear.forward
            if not plain or attr not in ("weight", "bias"):
                return None
            index = next((i for i, m in enumerate(modules) if m is module), None)
            if index is None:
                modules.append(module)
                index = len(modules) - 1
            segments.append((index, attr))
        return cls(modules, segments)


class _LinearCapture:
    """Records the input and output of each layout module during one forward pass (``with capture: ...``)."""

    def __init__(self, layout: _LinearLayout):
        self.layout = layout
        self.calls: list[list[tuple[Tensor, Tensor]]] = [[] for _ in layout.modules]
        self._handles = []

    def __enter__(self) -> "_LinearCapture":
        for index, module in enumerate(self.layout.modules):

            def hook(module, args, kwargs, output, index=index):
                value = args[0] if args else kwargs.get("input")
                self.calls[index].append((value, output))

            self._handles.append(module.register_forward_hook(hook, with_kwargs=True))
        return self

    def __exit__(self, *exc) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles.clear()

    def result(self, num_samples: int) -> tuple[list[Tensor] | None, list[Tensor] | None]:
        """``(inputs [N, in], outputs [N, out])`` per layer, or ``(None, None)`` if a layer ran other than once on ``[N, in]``."""
        inputs, outputs = [], []
        for module, calls in zip(self.layout.modules, self.calls):
            if len(calls) != 1:
                return None, None
            h, z = calls[0]
            if not (isinstance(h, Tensor) and isinstance(z, Tensor)):
                return None, None
            if h.shape != (num_samples, module.in_features) or z.shape != (num_samples, module.out_features):
                return None, None
            if not z.requires_grad:
                return None, None
            inputs.append(h)
            outputs.append(z)
        return inputs, outputs


class FisherOperator:
    """The damped score Fisher ``F + damping I`` of Eq. 5 on one batch at ``w``: gradients ``J^T S``,
    products ``F v`` and solves of ``(psi1 F + psi2 I) X = B``, in the one form chosen when it is built.

    ``F = J^T J / N`` with ``J`` the per-sample score Jacobian of ``log_prob`` in ``params``. Two forms:

    - *closed form* (``jacobian`` given, :class:`~dsmop_torchrl.objectives.functional.LinearScoreJacobian`):
      when every trainable parameter is the weight or bias of a plain ``nn.Linear`` (the MLP actors of
      this package; the updater checks it against autograd first). All head gradients in one product,
      and a whole block of vectors per matmul, with about half the arithmetic of autograd's
      double-backward product. Its solves can also run in sample space
      (:meth:`~dsmop_torchrl.objectives.functional.LinearScoreJacobian.damped_solve`: the same
      iterates up to float rounding, from the ``N x N`` Gram matrix ``J J^T`` shared by every
      right-hand side): ``cg_space="auto"`` takes it when its multiply-add count is below the
      parameter-space products' (``LinearScoreJacobian.solve_costs``) and ``N <= 8192`` (wide actors
      and several solves, NCR-PG's ``m``); ``"parameter"`` and ``"sample"`` force one.
    - *autograd* (``jacobian=None``: other parameters, such as a state-independent log-std, or samples
      that interact, such as batch norm): gradients one head at a time, products by the double-backward
      trick one vector at a time (:func:`~dsmop_torchrl.objectives.functional.make_fisher_vector_product`,
      built at the first product), CG in parameter space.

    Calling the operator multiplies: ``v [n]`` or a block ``[c, n]`` of rows. ``num_fvp`` counts vectors
    multiplied, ``num_fvp_calls`` products (a block once); ``sample_space`` says whether the last
    :meth:`solver` ran in sample space.
    """

    CG_SPACES = ("auto", "parameter", "sample")
    MAX_SAMPLE_SPACE = 8192  # N above which K = J J^T (N^2 floats) is never built

    def __init__(self, log_prob: Tensor, params: Tensor, jacobian: LinearScoreJacobian | None, *, damping: float,
                 cg_space: str = "auto", cg_iters: int = 10, cg_tol: float = 1e-10):
        self.log_prob, self.params, self.jacobian = log_prob, params, jacobian
        self.damping, self.cg_space, self.cg_iters, self.cg_tol = damping, cg_space, cg_iters, cg_tol
        self.num_samples = log_prob.numel()
        self._product = None if jacobian is None else jacobian.fisher_product(damping)
        self.num_fvp = self.num_fvp_calls = 0
        self.sample_space = False

    @property
    def closed_form(self) -> bool:
        return self.jacobian is not None

    def gradients(self, weights: Tensor) -> Tensor:
        """``J^T weights`` ``[h, n]`` for per-sample weights ``[N, h]``: one surrogate gradient per column."""
        if self.jacobian is not None:
            return self.jacobian.vjp(weights)
        return torch.stack([torch.autograd.grad(self.log_prob, self.params, w, retain_graph=True)[0]
                            for w in weights.unbind(1)])

    def __call__(self, v: Tensor) -> Tensor:
        if self._product is None:
            self._product = make_fisher_vector_product(self.log_prob, self.params, damping=self.damping)
        self.num_fvp += 1 if v.ndim == 1 else v.shape[0]
        self.num_fvp_calls += 1
        return self._product(v).detach()

    def solver(self, num_rhs: int, psi1: float = 1.0, psi2: float = 0.0):
        """``rhs [r, n] -> BatchedCGResult`` solving ``(psi1 F + psi2 I) X = rhs`` in sample space, or
        ``None`` where CG runs in parameter space on this operator's products (``cg_space`` and the cost
        model decide, for ``num_rhs`` right-hand sides)."""
        use = self.jacobian is not None and self.cg_space != "parameter"
        if use and self.cg_space == "auto":
            parameter, sample = self.jacobian.solve_costs(num_rhs, self.cg_iters)
            use = sample < parameter and self.num_samples <= self.MAX_SAMPLE_SPACE
        self.sample_space = bool(use)
        if not use:
            return None
        scale, shift = psi1 / self.num_samples, psi1 * self.damping + psi2

        def solve(rhs: Tensor):
            return self.jacobian.damped_solve(rhs.detach(), scale, shift, self.cg_iters, self.cg_tol)

        return solve


class _BatchContext:
    """Everything one update needs about one batch at the current parameters ``w``."""

    def __init__(self):
        self.fisher: FisherOperator | None = None
        self.last_surrogate = None  # (scaled, raw) surrogates at the last evaluated point


class TrustRegionUpdaterBase:
    """Shared plumbing for KL-bounded steps: flat parameters, surrogates, Fisher products, line search.

    Subclasses call :meth:`_prepare` (per-head surrogates and gradients, Fisher-vector product),
    then either :meth:`_natural_gradient_ascent` or :meth:`_search_and_apply` with their own step.
    The actor is never modified until a step is accepted; a skipped step leaves it bit-identical.
    Every actor parameter with ``requires_grad`` is updated (freeze a shared encoder to keep it out).

    The surrogate of head ``i`` is ``f_i(w) = E_batch[ratio * A_i]`` with
    ``ratio = pi_w(a|s) / pi_behaviour(a|s)`` (the behaviour log-probability is read from the batch),
    and its gradient at ``w`` is ``J^T (ratio * A_i) / N`` with ``J`` the per-sample score Jacobian.

    ``normalize_advantage`` standardises each head over the batch, which makes the heads' gradients
    commensurate for NCR-PG's ``lambda`` (the simplex QP is not scale-invariant across heads).
    The batch must hold *sampled* actions: a ``ProbabilisticActor`` returns the mode unless its
    ``default_interaction_type`` or ``set_exploration_type`` says RANDOM (collectors set it).
    Actions and behaviour log-probabilities are checked against the actor's distribution (integer
    actions for a continuous distribution, or a log-probability shaped neither ``[N]`` nor like the
    distribution's own, raise ``ValueError`` naming the key).

    The score Fisher of Eq. 5 on the batch, its products and solves come from one
    :class:`FisherOperator`, chosen once per batch (``closed_form``, ``cg_space``; see there). The
    diagnostics ``fisher_closed_form`` and ``cg_sample_space`` say which ran, ``num_fvp`` counts
    vectors multiplied by the Fisher and ``num_fvp_calls`` product evaluations (a block once).
    """

    _KL_SAMPLES = 16  # actions per state for the Monte Carlo KL of distributions without closed form

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the updater (set with :meth:`set_keys`).

        Attributes:
            advantage: per-head advantages ``[*, H]`` (or ``[*]`` / ``[*, 1]`` for one scalar head).
                Defaults to ``"advantage"``.
            action: the action taken. Defaults to ``"action"``.
            sample_log_prob: log-probability of ``action`` under the behaviour policy. Defaults to
                the actor's ``log_prob_key`` (``"action_log_prob"`` for a ``ProbabilisticActor`` with
                one ``"action"`` out-key in tensordict 0.15), else ``"action_log_prob"``.
        """

        advantage: NestedKey = "advantage"
        action: NestedKey = "action"
        sample_log_prob: NestedKey = "action_log_prob"

    def __init__(
        self,
        actor: TensorDictModuleBase,
        *,
        max_kl: float = 0.01,
        cg_iters: int = 10,
        cg_tol: float = 1e-10,
        cg_damping: float = 1e-2,
        line_search_steps: int = 10,
        line_search_decay: float = 0.5,
        accept_ratio: float = 0.0,
        normalize_advantage: bool = True,
        closed_form: bool = True,
        cg_space: str = "auto",
    ):
        if not hasattr(actor, "get_dist"):
            raise TypeError(
                f"actor must be a tensordict.nn probabilistic module with get_dist(), got {type(actor).__name__}"
            )
        if not (_is_real(max_kl) and 0 < max_kl < math.inf):
            raise ValueError(f"max_kl must be a finite number > 0, got {max_kl!r}")
        if not (isinstance(cg_iters, numbers.Integral) and not isinstance(cg_iters, bool) and cg_iters >= 1):
            raise ValueError(f"cg_iters must be an integer >= 1, got {cg_iters!r}")
        if not (_is_real(cg_damping) and 0 <= cg_damping < math.inf):
            raise ValueError(f"cg_damping must be a finite number >= 0, got {cg_damping!r}")
        if not (_is_real(cg_tol) and 0 <= cg_tol < math.inf):
            raise ValueError(f"cg_tol must be a finite number >= 0, got {cg_tol!r}")
        if not (_is_real(accept_ratio) and 0 <= accept_ratio < math.inf):
            raise ValueError(f"accept_ratio must be a finite number >= 0, got {accept_ratio!r}")
        if cg_space not in FisherOperator.CG_SPACES:
            raise ValueError(f"cg_space must be one of {FisherOperator.CG_SPACES}, got {cg_space!r}")
        if line_search_steps < 1 or not 0 < line_search_decay < 1:
            raise ValueError(
                f"need line_search_steps >= 1 and 0 < line_search_decay < 1, "
                f"got {line_search_steps} and {line_search_decay}"
            )
        self.actor = actor
        self.max_kl = float(max_kl)
        self.cg_iters = int(cg_iters)
        self.cg_tol = float(cg_tol)
        self.cg_damping = float(cg_damping)
        self.line_search_steps = int(line_search_steps)
        self.line_search_decay = float(line_search_decay)
        self.accept_ratio = float(accept_ratio)
        self.normalize_advantage = bool(normalize_advantage)
        self._dist_of = _DistributionOf(actor)
        named = [(name, p) for name, p in self._dist_of.named_parameters() if p.requires_grad]
        if not named:
            raise ValueError("actor has no parameters that require grad")
        self._param_names = [name for name, _ in named]
        self._params = [p for _, p in named]
        # actors made of nn.Linear layers get Eq. 5 in closed form (checked against autograd per update)
        self.closed_form = bool(closed_form)
        self.cg_space = cg_space
        self._linear_layout = _LinearLayout.of(self._dist_of, self._param_names) if self.closed_form else None
        self.tensor_keys = self.default_keys()
        self.num_calls = 0
        self.num_accepted = 0

    # ------------------------------------------------------------------ keys and state
    def default_keys(self) -> _AcceptedKeys:
        """The default keys, with ``sample_log_prob`` taken from the actor's ``log_prob_key`` if it has one."""
        keys = self._AcceptedKeys()
        try:
            keys.sample_log_prob = self.actor.log_prob_key
        except (AttributeError, RuntimeError):  # no single log-prob key: keep "action_log_prob"
            pass
        return keys

    def set_keys(self, **kwargs: NestedKey) -> None:
        """Renames the tensordict keys read from the batch (see ``_AcceptedKeys``); ``None`` restores a default."""
        accepted = [f.name for f in fields(self._AcceptedKeys)]
        unknown = [name for name in kwargs if name not in accepted]
        if unknown:
            raise ValueError(f"{unknown} are not accepted tensordict keys. Accepted keys are: {accepted}.")
        defaults = self.default_keys()
        for name, value in kwargs.items():
            setattr(self.tensor_keys, name, value if value is not None else getattr(defaults, name))

    def state_dict(self) -> dict:
        """The updater keeps only counters; the actor's parameters belong to the actor."""
        return {"num_calls": self.num_calls, "num_accepted": self.num_accepted}

    def load_state_dict(self, state_dict: dict) -> None:
        expected = set(self.state_dict())
        if set(state_dict) != expected:
            raise KeyError(f"state_dict keys {sorted(state_dict)} differ from the expected {sorted(expected)}")
        for name, value in state_dict.items():
            setattr(self, name, int(value))

    def __call__(self, *args, **kwargs) -> TensorDict:
        return self.update(*args, **kwargs)

    # ------------------------------------------------------------------ flat parameters
    def _flat_params(self) -> Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self._params])

    def _distribution(self, flat: Tensor, td_in: TensorDictBase) -> torch.distributions.Distribution:
        chunks = flat.split([p.numel() for p in self._params])
        params = {name: c.view_as(p) for name, c, p in zip(self._param_names, chunks, self._params)}
        return torch.func.functional_call(self._dist_of, params, (td_in,), strict=False)

    def _write_params(self, flat: Tensor) -> None:
        with torch.no_grad():
            for p, chunk in zip(self._params, flat.split([p.numel() for p in self._params])):
                p.copy_(chunk.view_as(p))

    # ------------------------------------------------------------------ batch -> surrogates, gradients, Fisher
    def _read(self, batch: TensorDictBase, key: NestedKey, field: str) -> Tensor:
        value = batch.get(key, None)
        if value is None:
            raise KeyError(f"batch has no {field!r} entry at key {key!r}; rename it with set_keys({field}=...)")
        return value

    def _select_advantages(self, advantage: Tensor, heads: Sequence[int] | None, num_samples: int) -> Tensor:
        key = self.tensor_keys.advantage
        if heads is None:  # one scalar advantage: [N] or [N, 1]
            if advantage.numel() != num_samples:
                raise ValueError(
                    f"advantage at key {key!r} must be scalar per sample ([*] or [*, 1]), "
                    f"got shape {tuple(advantage.shape)}; pass advantage_head to pick a column"
                )
            return advantage.reshape(num_samples, 1)
        advantage = advantage.reshape(num_samples, -1)
        width = advantage.shape[1]
        bad = [h for h in heads if not -width <= h < width]
        if bad:
            raise ValueError(f"advantage at key {key!r} has {width} heads; head indices {bad} are out of range "
                             "(the updater's objective_heads / cost_heads / advantage_head name its columns)")
        return advantage[:, list(heads)]

    def _prepare(self, batch: TensorDictBase, heads: Sequence[int] | None) -> _BatchContext:
        """Surrogates, per-head gradients ``[h, n]`` and the (damped) Fisher product at the current ``w``."""
        batch = batch.reshape(-1)
        num_samples = batch.numel()
        if num_samples == 0:
            raise ValueError("empty batch")
        missing = [k for k in self.actor.in_keys if k not in batch.keys(include_nested=True)]
        if missing:
            raise KeyError(f"batch lacks the actor's in_keys {missing}")
        ctx = _BatchContext()
        ctx.num_samples = num_samples
        ctx.td_in = batch.select(*self.actor.in_keys).detach()  # the graph starts at the actor's parameters
        ctx.action = self._read(batch, self.tensor_keys.action, "action")
        stored_log_prob = self._read(batch, self.tensor_keys.sample_log_prob, "sample_log_prob").detach()
        if not torch.is_floating_point(stored_log_prob):
            raise ValueError(
                f"sample_log_prob at key {self.tensor_keys.sample_log_prob!r} must be a float tensor, "
                f"got dtype {stored_log_prob.dtype}"
            )
        ctx.behaviour_log_prob = _per_sample(stored_log_prob, num_samples)
        advantage = self._read(batch, self.tensor_keys.advantage, "advantage").detach()
        ctx.raw_advantage = self._select_advantages(advantage, heads, num_samples).to(ctx.behaviour_log_prob.dtype)
        ctx.advantage = ctx.raw_advantage
        if self.normalize_advantage:  # per head; a constant head becomes 0 (nothing to learn from it)
            centered = ctx.raw_advantage - ctx.raw_advantage.mean(0)
            std = ctx.raw_advantage.std(0, correction=0)
            ctx.advantage = centered / torch.where(std > 1e-8, std, 1.0)

        ctx.flat0 = self._flat_params()
        with torch.no_grad():
            ctx.old_dist = self._distribution(ctx.flat0, ctx.td_in)
            self._check_action_and_log_prob(ctx.old_dist, ctx.action, stored_log_prob, num_samples)
        ctx.analytic_kl = True
        try:
            torch.distributions.kl_divergence(ctx.old_dist, ctx.old_dist)
        except NotImplementedError:
            ctx.analytic_kl = False  # Monte Carlo KL on actions drawn once from pi_old (see _mean_kl)
            with torch.no_grad():
                ctx.kl_actions = ctx.old_dist.sample((self._KL_SAMPLES,))
                ctx.kl_old_log_prob = _per_sample(ctx.old_dist.log_prob(ctx.kl_actions), num_samples, 1)

        flat = ctx.flat0.clone().requires_grad_(True)
        capture = _LinearCapture(self._linear_layout) if self._linear_layout is not None else None
        if capture is None:
            dist = self._distribution(flat, ctx.td_in)
        else:
            with capture:
                dist = self._distribution(flat, ctx.td_in)
        log_prob = _per_sample(dist.log_prob(ctx.action), num_samples)
        ratio = torch.exp(log_prob - ctx.behaviour_log_prob)
        ctx.surrogate0 = (ratio.detach()[:, None] * ctx.advantage).mean(0)
        ctx.raw_surrogate0 = (ratio.detach()[:, None] * ctx.raw_advantage).mean(0)
        weights = ratio.detach()[:, None] * ctx.advantage / num_samples  # grad f_i = J^T weights_i
        ctx.finite = bool(torch.isfinite(ctx.surrogate0).all() and torch.isfinite(log_prob.detach()).all())
        jacobian = None
        if ctx.finite and capture is not None:
            jacobian = self._closed_form_jacobian(capture, log_prob, flat, num_samples)
        ctx.fisher = FisherOperator(log_prob, flat, jacobian, damping=self.cg_damping, cg_space=self.cg_space,
                                    cg_iters=self.cg_iters, cg_tol=self.cg_tol)
        ctx.grads = ctx.fisher.gradients(weights)
        ctx.finite = ctx.finite and bool(torch.isfinite(ctx.grads).all())
        return ctx

    def _check_action_and_log_prob(
        self, dist: torch.distributions.Distribution, action: Tensor, stored_log_prob: Tensor, num_samples: int
    ) -> None:
        """Refuses actions or behaviour log-probabilities that would give a silently wrong surrogate."""
        action_key, log_prob_key = self.tensor_keys.action, self.tensor_keys.sample_log_prob
        try:
            discrete = bool(dist.support.is_discrete)
        except Exception:  # support undeclared (or broken: torchrl 0.11's TanhNormal.support raises TypeError)
            discrete = False if dist.has_rsample else None  # reparametrised samples are continuous
        if discrete is False and not torch.is_floating_point(action):
            raise ValueError(
                f"action at key {action_key!r} has dtype {action.dtype}, but {type(dist).__name__} is a continuous "
                "distribution: store the sampled float actions (an integer cast truncates them)"
            )
        if discrete:
            # the encoding, checked on every batch alike: a log_prob of a noisy index, an index out of
            # range, or a noisy or all-zero one-hot row gives a number or raises depending on torch's
            # argument validation and on the batch's values. TorchRL's OneHotCategorical reports
            # Categorical's integer support although it reads one-hot rows.
            one_hot = isinstance(dist, (torch.distributions.OneHotCategorical, TorchRLOneHotCategorical))
            support = torch.distributions.constraints.one_hot if one_hot else dist.support
            try:
                on_support = support.check(action)
            except (RuntimeError, ValueError, TypeError):
                on_support = None  # a shape that does not broadcast: the log_prob check below names it
            if on_support is not None and on_support.numel() % num_samples == 0:
                per_sample = on_support.reshape(num_samples, -1).all(-1)
                if not bool(per_sample.all()):
                    raise ValueError(
                        f"action at key {action_key!r}: {int((~per_sample).sum())} of {num_samples} actions are not "
                        f"on the support of {type(dist).__name__} ({'one-hot rows' if one_hot else support}; dtype "
                        f"{action.dtype}): store the sampled actions as the distribution encodes them"
                    )
        try:
            log_prob = dist.log_prob(action)
        except (RuntimeError, ValueError) as error:
            raise ValueError(
                f"action at key {action_key!r} (shape {tuple(action.shape)}, dtype {action.dtype}) does not fit "
                f"{type(dist).__name__} (batch shape {tuple(dist.batch_shape)}, event shape "
                f"{tuple(dist.event_shape)}): {error}"
            ) from error
        if log_prob.ndim == 0 or log_prob.shape[0] != num_samples or log_prob.shape != dist.batch_shape:
            raise ValueError(
                f"action at key {action_key!r} has shape {tuple(action.shape)}: {type(dist).__name__} gives "
                f"log-probabilities of shape {tuple(log_prob.shape)}, expected its batch shape "
                f"{tuple(dist.batch_shape)} (one action of event shape {tuple(dist.event_shape)} per sample)"
            )
        if stored_log_prob.shape not in (torch.Size([num_samples]), log_prob.shape):
            expected = {(num_samples,), tuple(log_prob.shape)}
            raise ValueError(
                f"sample_log_prob at key {log_prob_key!r} has shape {tuple(stored_log_prob.shape)}; expected "
                f"{' or '.join(str(s) for s in sorted(expected))}: one behaviour log-probability per sample "
                f"(or per action dimension, as the distribution gives them)"
            )

    def _closed_form_jacobian(
        self, capture: "_LinearCapture", log_prob: Tensor, flat: Tensor, num_samples: int
    ) -> LinearScoreJacobian | None:
        """The per-sample score Jacobian from the captured ``nn.Linear`` inputs, or ``None`` (use autograd).

        ``None`` unless every captured layer ran once on a ``[N, in]`` input and the closed form's
        ``J^T u`` agrees with autograd's for a fixed random ``u`` on every parameter tensor: that
        rules out samples that influence each other (batch statistics) and parameters used outside
        their layer. The check costs one backward pass.
        """
        inputs, outputs = capture.result(num_samples)
        if inputs is None:
            return None
        grads = torch.autograd.grad(
            log_prob, outputs, torch.ones_like(log_prob), retain_graph=True, allow_unused=True
        )
        deltas = [torch.zeros_like(z) if g is None else g for z, g in zip(outputs, grads)]
        jacobian = LinearScoreJacobian([h.detach() for h in inputs], [d.detach() for d in deltas],
                                       self._linear_layout.segments)
        generator = torch.Generator(device=log_prob.device).manual_seed(0)  # leaves the global RNG alone
        probe = torch.rand(num_samples, generator=generator, device=log_prob.device, dtype=log_prob.dtype) + 0.5
        (expected,) = torch.autograd.grad(log_prob, flat, probe, retain_graph=True)
        closed = jacobian.vjp(probe)
        tol = max(1e-8, 1e4 * torch.finfo(log_prob.dtype).eps)  # 1.2e-3 in float32
        scale = float(expected.norm()) / max(1, len(jacobian.sizes))
        for e, c in zip(expected.split(jacobian.sizes), closed.split(jacobian.sizes)):
            if not float((e - c).norm()) <= tol * (float(e.norm()) + 1e-3 * scale):
                return None
        return jacobian

    # ------------------------------------------------------------------ evaluation, line search
    def _mean_kl(self, ctx: _BatchContext, dist: torch.distributions.Distribution) -> Tensor:
        if ctx.analytic_kl:
            return _per_sample(torch.distributions.kl_divergence(ctx.old_dist, dist), ctx.num_samples).mean()
        # k3 estimator E_old[(r - 1) - log r], r = pi_new / pi_old: unbiased, >= 0, far lower variance
        # than E_old[-log r] (one sample per state under-read KL by 20x in a test)
        log_ratio = _per_sample(dist.log_prob(ctx.kl_actions), ctx.num_samples, 1) - ctx.kl_old_log_prob
        return (torch.expm1(log_ratio) - log_ratio).mean()

    def _evaluate(self, ctx: _BatchContext, step: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(scaled surrogates [h], raw surrogates [h], mean KL)`` at ``w + step``."""
        with torch.no_grad():
            dist = self._distribution(ctx.flat0 + step, ctx.td_in)
            log_prob = _per_sample(dist.log_prob(ctx.action), ctx.num_samples)
            ratio = torch.exp(log_prob - ctx.behaviour_log_prob)[:, None]
            return (ratio * ctx.advantage).mean(0), (ratio * ctx.raw_advantage).mean(0), self._mean_kl(ctx, dist)

    def _search_and_apply(
        self, ctx: _BatchContext, full_step: Tensor, head_weights: Tensor, expected: float, out: dict,
        max_kl: float | None = None,
    ) -> None:
        """Line search on ``head_weights . (f(w + s) - f(w))`` under ``KL <= max_kl`` (default
        ``eps0``); writes ``w + s`` if accepted."""

        def evaluate(step: Tensor) -> tuple[Tensor, Tensor]:
            surrogate, raw, kl = self._evaluate(ctx, step)
            ctx.last_surrogate = (surrogate, raw)
            return head_weights @ (surrogate - ctx.surrogate0), kl

        result = backtracking_line_search(
            evaluate,
            full_step,
            self.max_kl if max_kl is None else max_kl,
            expected_improvement=expected,
            accept_ratio=self.accept_ratio,
            decay=self.line_search_decay,
            max_steps=self.line_search_steps,
        )
        out["line_search_steps"] = result.num_evaluations
        out["expected_improvement"] = expected
        if not result.accepted:
            raise _Skip(SkipReason.LINE_SEARCH_FAILED)
        self._write_params(ctx.flat0 + result.step_fraction * full_step)
        out["accepted"] = True
        out["kl"] = result.kl
        out["step_size"] = out["step_size"] * result.step_fraction
        out["target_improvement"] = result.improvement
        out["head_improvement"] = ctx.last_surrogate[1] - ctx.raw_surrogate0

    def _natural_gradient_ascent(self, ctx: _BatchContext, grad: Tensor, head_weights: Tensor, out: dict,
                                 max_kl: float | None = None) -> None:
        """Eq. 10 / NPG: step ``beta F^+ grad`` scaled to ``max_kl`` (default ``eps0``; ascends
        ``grad``), then the line search under the same bound."""
        if not bool(grad.abs().max() > 0):
            raise _Skip(SkipReason.ZERO_GRADIENT)
        max_kl = self.max_kl if max_kl is None else max_kl
        step = natural_gradient_step(grad, ctx.fisher, max_kl, self.cg_iters, self.cg_tol, solve=ctx.fisher.solver(1))
        out["cg_residual"] = step.cg_residual
        out["cg_iterations"] = step.cg_iterations
        self._check_step(step, out)
        self._search_and_apply(ctx, step.step, head_weights, float(grad @ step.step), out, max_kl)

    def _scaled_step(self, ctx: _BatchContext, direction: Tensor, out: dict):
        """Scales a precomputed direction to ``eps0`` (Eq. 3); one Fisher product."""
        if not bool(torch.isfinite(direction).all()):
            raise _Skip(SkipReason.DEGENERATE_FISHER)
        step = kl_bounded_step(direction, ctx.fisher, self.max_kl)
        self._check_step(step, out)
        return step

    @staticmethod
    def _check_step(step, out: dict) -> None:
        out["step_size"] = step.step_size
        if not (math.isfinite(step.step_size) and bool(torch.isfinite(step.step).all())):
            raise _Skip(SkipReason.DEGENERATE_FISHER)

    def _base_diagnostics(self, num_heads: int) -> dict:
        return {
            "kl": 0.0,
            "step_size": 0.0,
            "expected_improvement": 0.0,
            "target_improvement": 0.0,
            "head_improvement": torch.zeros(num_heads),
            "cg_residual": 0.0,
            "cg_iterations": 0,
            "num_fvp": 0,
            "num_fvp_calls": 0,
            "fisher_closed_form": False,
            "cg_sample_space": False,
            "line_search_steps": 0,
            "accepted": False,
            "skip_reason": int(SkipReason.OK),
        }

    def _finish(self, out: dict, ctx: _BatchContext | None, skip: _Skip | None) -> TensorDict:
        self.num_calls += 1
        if skip is not None:
            out["skip_reason"] = int(skip.reason)
            out["accepted"] = False
            out["kl"] = out["step_size"] = out["target_improvement"] = 0.0
            out["head_improvement"] = torch.zeros_like(torch.as_tensor(out["head_improvement"]))
        else:
            self.num_accepted += 1
        fisher = getattr(ctx, "fisher", None)
        if fisher is not None:
            out["num_fvp"] = fisher.num_fvp
            out["num_fvp_calls"] = fisher.num_fvp_calls
            out["fisher_closed_form"] = fisher.closed_form
            out["cg_sample_space"] = fisher.sample_space
        return TensorDict(
            {k: torch.as_tensor(v).detach().clone() for k, v in out.items()}, batch_size=[]
        )


class NaturalGradientUpdater(TrustRegionUpdaterBase):
    """One KL-bounded natural-gradient (NPG / TRPO) step on one advantage.

    Direction ``F^+ g`` by conjugate gradient (Eq. 10 form), ``g`` the gradient of
    ``E[ratio * A]``, scaled so the quadratic KL model equals ``max_kl`` (Eq. 3), then a
    backtracking line search that accepts only a measured mean ``KL(pi_old || pi_new) <= max_kl``
    with an improved surrogate (TRPO). With ``maximize=False`` it descends (a cost advantage).

    Args:
        actor: a ``tensordict.nn`` probabilistic actor (e.g. ``torchrl.modules.ProbabilisticActor``
            with ``return_log_prob=True`` when collecting).
        advantage_head: column of a ``[*, H]`` advantage; ``None`` for a scalar advantage ``[*]``/``[*, 1]``.
        maximize: ascend (reward) or descend (cost) the surrogate.

    Keyword Args:
        max_kl: ``eps0``.
        cg_iters, cg_tol, cg_damping: CG on ``F + damping I``.
        line_search_steps, line_search_decay, accept_ratio: see
            :func:`~dsmop_torchrl.objectives.functional.backtracking_line_search`.
        normalize_advantage: standardise the advantage over the batch (mean 0, std 1).
        closed_form: use the closed-form score Jacobian of ``nn.Linear`` actors where it applies
            (see :class:`TrustRegionUpdaterBase`); ``False`` forces autograd products.
        cg_space: ``"auto"`` (default), ``"parameter"`` or ``"sample"``: where CG runs with the closed
            form (:class:`FisherOperator`); the same iterates.

    ``update(batch)`` returns a TensorDict of diagnostics: ``kl``, ``step_size`` (``beta`` times the
    accepted fraction), ``expected_improvement``, ``target_improvement`` (sign-adjusted, scaled-advantage
    units), ``head_improvement`` ``[1]`` (raw change of ``E[ratio * A]``), ``grad_norm``,
    ``cg_residual``, ``cg_iterations``, ``num_fvp`` (vectors multiplied by the Fisher),
    ``num_fvp_calls`` (product evaluations), ``fisher_closed_form``, ``cg_sample_space``,
    ``line_search_steps``, ``accepted``, ``skip_reason`` (:class:`SkipReason`).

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
        >>> batch = actor(TensorDict({"observation": torch.randn(256, 3)}, [256]))
        >>> batch["advantage"] = (batch["action"] == 2).float()  # action 2 is good
        >>> updater = NaturalGradientUpdater(actor, max_kl=0.01)
        >>> info = updater(batch)
        >>> bool(info["accepted"]), bool(info["kl"] <= 0.01), int(info["skip_reason"])
        (True, True, 0)
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        *,
        advantage_head: int | None = None,
        maximize: bool = True,
        **trust_region,
    ):
        # max_kl, cg_*, line_search_*, accept_ratio, normalize_advantage, closed_form, cg_space: TrustRegionUpdaterBase
        super().__init__(actor, **trust_region)
        self.advantage_head = advantage_head
        self.maximize = bool(maximize)

    def update(self, batch: TensorDictBase) -> TensorDict:
        """One NPG/TRPO step on ``batch``; the actor changes only if the step is accepted."""
        out = self._base_diagnostics(1)
        out["grad_norm"] = 0.0
        ctx = skip = None
        try:
            heads = None if self.advantage_head is None else [self.advantage_head]
            ctx = self._prepare(batch, heads)
            if not ctx.finite:
                raise _Skip(SkipReason.NON_FINITE)
            sign = 1.0 if self.maximize else -1.0
            grad = sign * ctx.grads[0]
            out["grad_norm"] = float(grad.norm())
            self._natural_gradient_ascent(ctx, grad, torch.tensor([sign], dtype=grad.dtype), out)
        except _Skip as caught:
            skip = caught
        return self._finish(out, ctx, skip)
