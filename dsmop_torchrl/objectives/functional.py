"""Numerical core of DSR-MOPO's policy step (paper Eq. 3-10): pure functions on flat tensors.

This module imports only ``torch`` and nothing from the package, so it can be tested alone.
Every function works on a *flat* parameter vector ``w`` of shape ``[n]``; curvature is only
ever touched through matrix-vector products ``mvp(v) -> A v`` (no ``n x n`` matrix is formed).

Contents (paper equation -> function):

- Eq. 5  Fisher ``F(w) = E[grad log pi grad log pi^T]``: :func:`make_fisher_vector_product`
  (``kind="score"``; ``kind="kl"`` gives the Hessian of ``KL(pi_old || pi_w)``, the exact Fisher of
  the action distribution), one-shot :func:`fisher_vector_product`.
- Solves of ``A x = b`` with ``A`` given by products: :func:`conjugate_gradient`.
- Eq. 8   ``lambda* = argmin_{simplex} 1/2 l^T K l + b^T l``: :func:`solve_simplex_qp` (exact).
- Eq. 6-9 NCR-PG direction ``d*``: :func:`ncr_direction`.
- Eq. 3   step scaled so that the quadratic KL model equals ``eps0``: :func:`kl_step_scale`,
  :func:`kl_bounded_step`; Eq. 10 natural gradient ``F^+ g``: :func:`natural_gradient_step`;
  both followed by :func:`backtracking_line_search` on the measured KL and surrogate.
- Diagnostics: :func:`gradient_cosine_matrix`.

Example:
    >>> import torch
    >>> A = torch.tensor([[4.0, 1.0], [1.0, 3.0]])
    >>> x, residual, iterations = conjugate_gradient(lambda v: A @ v, torch.tensor([1.0, 2.0]), iters=10)
    >>> torch.allclose(A @ x, torch.tensor([1.0, 2.0]), atol=1e-5), iterations
    (True, 2)
    >>> solve_simplex_qp(torch.eye(2), torch.tensor([0.0, 1.0]))
    tensor([1., 0.])
"""
from __future__ import annotations

import itertools
import math
from typing import Callable, NamedTuple

import torch
from torch import Tensor

__all__ = [
    "CGResult",
    "KLStep",
    "LineSearchResult",
    "backtracking_line_search",
    "conjugate_gradient",
    "fisher_vector_product",
    "gradient_cosine_matrix",
    "kl_bounded_step",
    "kl_step_scale",
    "make_fisher_vector_product",
    "natural_gradient_step",
    "ncr_direction",
    "solve_simplex_qp",
]

MatVec = Callable[[Tensor], Tensor]


# ----------------------------------------------------------------------------------------------
# Eq. 5: Fisher-vector products
# ----------------------------------------------------------------------------------------------
def make_fisher_vector_product(
    outputs: Tensor, params: Tensor, *, kind: str = "score", damping: float = 0.0
) -> MatVec:
    """Builds ``v -> (F + damping I) v`` from a graph ``outputs = fn(params)``, never forming ``F``.

    Args:
        outputs: per-sample values computed from ``params`` with autograd tracking, shape ``[N]``
            (any shape; it is flattened). For ``kind="score"`` the per-sample log-probabilities
            ``log pi_w(a_k | s_k)``; for ``kind="kl"`` the per-sample ``KL(pi_old(.|s_k) || pi_w(.|s_k))``
            with ``pi_old`` detached and equal to ``pi_w`` at ``params``.
        params: the flat parameter vector ``[n]`` (``requires_grad=True``) the graph starts from.
        kind: ``"score"`` -> Eq. 5, ``F = J^T J / N`` with ``J = d outputs / d params`` (the empirical
            Fisher on the sampled actions). ``"kl"`` -> Hessian of ``mean(outputs)``; at
            ``pi_old = pi_w`` it equals ``E_s E_{a ~ pi}[grad log pi grad log pi^T]`` exactly (the
            Fisher of the distribution, the Gauss-Newton matrix of the KL).
        damping: ``delta >= 0`` added as ``delta * v`` (Tikhonov damping).

    Returns:
        ``mvp(v)`` for ``v`` of shape ``[n]``. Each call of the score form costs two backward passes
        (``J v`` by the double-backward trick, then ``J^T (J v) / N``); the KL form one backward pass
        through the gradient graph. The graph is built once here and reused by every call.
    """
    if kind not in ("score", "kl"):
        raise ValueError(f"kind must be 'score' or 'kl', got {kind!r}")
    if damping < 0:
        raise ValueError(f"damping must be >= 0, got {damping}")
    if not params.requires_grad:
        raise ValueError("params must require grad and be the input of the graph that built outputs")
    outputs = outputs.reshape(-1)
    if kind == "score":
        num_samples = outputs.numel()
        # J^T u is linear in the dummy u; differentiating <J^T u, v> w.r.t. u gives J v (no forward mode).
        dummy = torch.zeros_like(outputs, requires_grad=True)
        (jt_dummy,) = torch.autograd.grad(outputs, params, grad_outputs=dummy, create_graph=True)

        def mvp(v: Tensor) -> Tensor:
            (jv,) = torch.autograd.grad(jt_dummy, dummy, grad_outputs=v, retain_graph=True)
            (jtjv,) = torch.autograd.grad(outputs, params, grad_outputs=jv / num_samples, retain_graph=True)
            return jtjv + damping * v if damping else jtjv

    else:
        (kl_grad,) = torch.autograd.grad(outputs.mean(), params, create_graph=True)

        def mvp(v: Tensor) -> Tensor:
            (hv,) = torch.autograd.grad(kl_grad, params, grad_outputs=v, retain_graph=True)
            return hv + damping * v if damping else hv

    return mvp


def fisher_vector_product(
    fn: Callable[[Tensor], Tensor], params: Tensor, v: Tensor, *, kind: str = "score", damping: float = 0.0
) -> Tensor:
    """One-shot ``(F(params) + damping I) v``; ``fn(params)`` returns per-sample log-probs or KLs.

    See :func:`make_fisher_vector_product` (build it once when you need many products).

    Example:
        >>> w = torch.tensor([0.3, -0.2])
        >>> x = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
        >>> fn = lambda p: -((x @ p) - 1.0) ** 2 / 2  # per-sample log-density of a unit Gaussian
        >>> fisher_vector_product(fn, w, torch.tensor([1.0, 0.0])).shape
        torch.Size([2])
    """
    params = params.detach().requires_grad_(True)
    return make_fisher_vector_product(fn(params), params, kind=kind, damping=damping)(v).detach()


# ----------------------------------------------------------------------------------------------
# Conjugate gradient
# ----------------------------------------------------------------------------------------------
class CGResult(NamedTuple):
    solution: Tensor
    residual_norm: float
    iterations: int


def conjugate_gradient(mvp: MatVec, b: Tensor, iters: int = 10, tol: float = 1e-10) -> CGResult:
    """Solves ``A x = b`` for symmetric positive (semi-)definite ``A`` given by ``mvp(v) = A v``.

    Starts from ``x = 0`` and stops after ``iters`` products or when ``||b - A x|| <= tol * ||b||``
    (relative tolerance). Started at 0, the iterates stay in ``span(b, A b, ...)``, so for a PSD
    ``A`` with ``b`` in its range (true for the score Fisher and a policy gradient) the limit is the
    pseudo-inverse solution ``A^+ b``. It also stops when ``p^T A p <= 0`` or is not finite
    (curvature breakdown), returning the iterate reached so far.

    Returns:
        ``CGResult(solution, residual_norm, iterations)``: ``residual_norm`` is ``||r||`` from the CG
        recurrence (equal to ``||b - A x||`` up to rounding); ``iterations`` is the number of ``mvp``
        calls made.
    """
    if iters < 0:
        raise ValueError(f"iters must be >= 0, got {iters}")
    x = torch.zeros_like(b)
    r = b.clone()
    p = r.clone()
    rr = torch.dot(r, r)
    b_norm = float(rr.sqrt())
    if b_norm == 0.0 or not math.isfinite(b_norm):
        return CGResult(x, b_norm, 0)
    threshold = tol * b_norm
    used = 0
    for _ in range(iters):
        ap = mvp(p)
        used += 1
        p_ap = torch.dot(p, ap)
        if not (torch.isfinite(p_ap) and p_ap > 0):
            break
        alpha = rr / p_ap
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = torch.dot(r, r)
        if float(rr_new.sqrt()) <= threshold:
            rr = rr_new
            break
        p = r + (rr_new / rr) * p
        rr = rr_new
    return CGResult(x, float(rr.sqrt()), used)


# ----------------------------------------------------------------------------------------------
# Eq. 8: exact QP over the probability simplex
# ----------------------------------------------------------------------------------------------
def solve_simplex_qp(K: Tensor, b: Tensor | None = None, *, max_dim: int = 12) -> Tensor:
    """Exact ``argmin_{lambda in simplex} 1/2 lambda^T K lambda + b^T lambda`` for a small PSD ``K``.

    Method (support enumeration): for every non-empty support ``S`` (``2^m - 1`` of them) solve the
    KKT system of the face, ``K_SS l_S + b_S = mu 1, 1^T l_S = 1``, with a pseudo-inverse (so singular
    ``K`` is fine: it gives the minimum-norm solution of a consistent system), clip to ``l >= 0``
    and renormalise, which makes every candidate a feasible point. The optimum is one of the
    candidates: a vertex of the (convex) set of minimisers has a support on which the KKT system
    determines ``l`` uniquely (along any null direction ``delta`` of that system ``K delta = 0``,
    so the minimiser set would contain a segment through the vertex). The answer is the feasible
    candidate with the lowest objective; ties (e.g. identical or zero gradients, where the
    minimiser is not unique) go to the candidate with the smallest ``||lambda||`` (the most even
    weights). Cost: ``m`` batched pseudo-inverses of ``(k+1) x (k+1)`` matrices, fine for ``m <= 8``.

    Args:
        K: symmetric PSD matrix ``[m, m]`` (symmetrised here; asymmetry from rounding is harmless).
        b: linear term ``[m]``; zeros by default.
        max_dim: refuse ``m`` above this (the enumeration is exponential in ``m``).

    Returns:
        ``lambda`` of shape ``[m]`` in ``K``'s dtype, ``lambda >= 0``, ``sum(lambda) = 1``.
    """
    if K.ndim != 2 or K.shape[0] != K.shape[1] or K.shape[0] == 0:
        raise ValueError(f"K must be a non-empty square matrix, got shape {tuple(K.shape)}")
    m = K.shape[0]
    if m > max_dim:
        raise ValueError(f"solve_simplex_qp enumerates 2^m supports; m={m} exceeds max_dim={max_dim}")
    if b is None:
        b = torch.zeros(m, dtype=K.dtype, device=K.device)
    if b.shape != (m,):
        raise ValueError(f"b must have shape ({m},), got {tuple(b.shape)}")
    if not (torch.isfinite(K).all() and torch.isfinite(b).all()):
        raise ValueError("solve_simplex_qp: K and b must be finite")
    if m == 1:
        return torch.ones(1, dtype=K.dtype, device=K.device)
    kk = K.detach().to(torch.float64)
    kk = (kk + kk.T) / 2
    bb = b.detach().to(torch.float64)
    scale = max(float(kk.abs().max()), float(bb.abs().max()))
    if scale == 0.0:  # every lambda is optimal: the uniform one has the smallest norm
        return torch.full((m,), 1.0 / m, dtype=K.dtype, device=K.device)
    kk, bb = kk / scale, bb / scale  # same argmin, objective of order one

    candidates = []
    for size in range(1, m + 1):
        support = torch.tensor(list(itertools.combinations(range(m), size)), device=kk.device)  # [C, size]
        count = support.shape[0]
        kkt = torch.zeros(count, size + 1, size + 1, dtype=torch.float64, device=kk.device)
        kkt[:, :size, :size] = kk[support[:, :, None], support[:, None, :]]
        kkt[:, :size, size] = 1.0
        kkt[:, size, :size] = 1.0
        rhs = torch.cat([-bb[support], torch.ones(count, 1, dtype=torch.float64, device=kk.device)], dim=1)
        solution = (torch.linalg.pinv(kkt, hermitian=True, rtol=1e-10) @ rhs[..., None])[..., :size, 0]
        # clip to the simplex; entries within rounding of zero are zero (keeps the faces exact)
        weights = torch.where(solution > 1e-12, solution, 0.0)
        total = weights.sum(dim=1, keepdim=True)
        weights = torch.where(total > 0, weights / total.clamp_min(1e-300), 1.0 / size)
        full = torch.zeros(count, m, dtype=torch.float64, device=kk.device)
        full.scatter_(1, support, weights)
        candidates.append(full)
    lam = torch.cat(candidates)  # [2^m - 1, m], all feasible
    objective = 0.5 * torch.einsum("ci,ij,cj->c", lam, kk, lam) + lam @ bb
    best = objective.min()
    ties = objective <= best + 1e-12 * (1.0 + best.abs())
    norms = torch.where(ties, (lam * lam).sum(dim=1), torch.inf)
    return lam[norms.argmin()].to(K.dtype)


# ----------------------------------------------------------------------------------------------
# Eq. 6-9: NCR-PG direction
# ----------------------------------------------------------------------------------------------
def ncr_direction(
    grads: Tensor,
    mvp: MatVec,
    xi: Tensor | None = None,
    psi1: float = 1.0,
    psi2: float = 0.0,
    v0: Tensor | None = None,
    cg_iters: int = 10,
    cg_tol: float = 1e-10,
) -> tuple[Tensor, Tensor, dict]:
    """NCR-PG direction ``d*`` (Eq. 9) with ``lambda*`` from the exact dual (Eq. 8).

    Problem (Eq. 6): ``max_d min_i { xi_i g_i^T d - psi1/2 d^T F d - psi2/2 ||d - v0||^2 }``.

    Derivation. With ``g_lambda = sum_i lambda_i xi_i g_i`` the minimax theorem swaps the order
    (Eq. 7). Expanding ``||d - v0||^2`` the inner objective is
    ``(g_lambda + psi2 v0)^T d - 1/2 d^T M d - psi2/2 ||v0||^2`` with ``M = psi1 F + psi2 I``, maximised
    by ``d = M^{-1}(g_lambda + psi2 v0)`` (Eq. 9) with value
    ``1/2 (g_lambda + psi2 v0)^T M^{-1} (g_lambda + psi2 v0) - psi2/2 ||v0||^2`` (Eq. 8 plus a constant).
    With ``u_i = M^{-1} g_i`` and ``w0 = M^{-1} v0`` this is, up to the constant
    ``psi2^2/2 v0^T w0 - psi2/2 ||v0||^2``, the ``m x m`` simplex QP
    ``1/2 lambda^T K lambda + b^T lambda`` with ``K_ij = xi_i xi_j g_i^T u_j`` and
    ``b_i = psi2 xi_i v0^T u_i`` (the cross term appears twice and ``M`` is symmetric), solved exactly by
    :func:`solve_simplex_qp`; then ``d* = sum_i lambda_i xi_i u_i + psi2 w0``.

    Property (KKT of the QP): ``(K lambda + b)_i = xi_i g_i^T d*``, so the weighted first-order gains
    ``xi_i g_i^T d*`` are equal on the active set (``lambda_i > 0``) and no smaller off it, for
    ``psi2 = 0`` and ``psi2 > 0`` alike; ``info["weighted_gain"]`` reports them.

    Args:
        grads: ``[m, n]`` objective gradients ``grad f_i(w)`` (rows).
        mvp: ``v -> F v`` (Eq. 5; include any damping there). Required when ``psi1 > 0``; with
            ``psi2 = 0``, ``M = psi1 F`` must be positive definite on the gradients' span: use damping.
        xi: positive weights ``[m]``; ones by default.
        psi1, psi2: ``>= 0``, not both zero. ``psi1 = 0`` needs no CG (``M = psi2 I``).
        v0: consensus direction ``[n]``; default the xi-weighted mean gradient
            ``sum_i xi_i g_i / sum_i xi_i``. The default lies in the gradients' span, so
            ``w0 = sum_i c_i u_i`` costs no solve (``m`` CG solves in all); a given ``v0`` costs one
            more solve.
        cg_iters, cg_tol: per-solve limits of :func:`conjugate_gradient`.

    Returns:
        ``(d, lambda, info)`` with ``info`` keys ``K``, ``b``, ``v0``, ``weighted_gain`` ``[m]``,
        ``dual_value`` (the optimal value of Eq. 6), ``cg_residuals`` and ``cg_iterations`` (one entry
        per solve), ``num_mvp`` (products of ``mvp`` made).
    """
    if grads.ndim != 2 or grads.shape[0] == 0:
        raise ValueError(f"grads must have shape [m, n] with m >= 1, got {tuple(grads.shape)}")
    m, n = grads.shape
    if xi is None:
        xi = torch.ones(m, dtype=grads.dtype, device=grads.device)
    xi = torch.as_tensor(xi, dtype=grads.dtype, device=grads.device)
    if xi.shape != (m,) or not bool((xi > 0).all()):
        raise ValueError(f"xi must be {m} positive weights, got {xi.tolist()}")
    if psi1 < 0 or psi2 < 0 or (psi1 == 0 and psi2 == 0):
        raise ValueError(f"need psi1 >= 0, psi2 >= 0 and not both zero, got psi1={psi1}, psi2={psi2}")
    if v0 is not None and v0.shape != (n,):
        raise ValueError(f"v0 must have shape ({n},), got {tuple(v0.shape)}")

    residuals: list[float] = []
    iterations: list[int] = []

    def solve_m(rhs: Tensor) -> Tensor:  # M^{-1} rhs
        if psi1 == 0:
            return rhs / psi2
        result = conjugate_gradient(lambda v: psi1 * mvp(v) + psi2 * v, rhs, cg_iters, cg_tol)
        residuals.append(result.residual_norm)
        iterations.append(result.iterations)
        return result.solution

    u = torch.stack([solve_m(g) for g in grads])  # [m, n], u_i = M^{-1} g_i
    gram = grads @ u.T
    K = xi[:, None] * xi[None, :] * (gram + gram.T) / 2
    if psi2 > 0:
        if v0 is None:
            coef = xi / xi.sum()
            v0 = coef @ grads
            w0 = coef @ u  # M^{-1} v0 by linearity
        else:
            w0 = solve_m(v0)
        b = psi2 * xi * (u @ v0)
    else:
        v0 = torch.zeros(n, dtype=grads.dtype, device=grads.device) if v0 is None else v0
        w0 = torch.zeros_like(v0)
        b = torch.zeros(m, dtype=grads.dtype, device=grads.device)
    lam = solve_simplex_qp(K, b)
    d = (lam * xi) @ u + psi2 * w0
    dual_value = 0.5 * lam @ K @ lam + b @ lam + 0.5 * psi2**2 * (v0 @ w0) - 0.5 * psi2 * (v0 @ v0)
    info = {
        "K": K,
        "b": b,
        "v0": v0,
        "weighted_gain": xi * (grads @ d),
        "dual_value": dual_value,
        "cg_residuals": torch.tensor(residuals, dtype=torch.float64),
        "cg_iterations": torch.tensor(iterations, dtype=torch.long),
        "num_mvp": int(sum(iterations)),
    }
    return d, lam, info


# ----------------------------------------------------------------------------------------------
# Eq. 3 / Eq. 10: KL-bounded steps and the line search
# ----------------------------------------------------------------------------------------------
def kl_step_scale(quad: Tensor | float, max_kl: float) -> Tensor:
    """``beta = sqrt(2 eps0 / (d^T F d))``: the quadratic KL model ``beta^2/2 d^T F d`` equals ``eps0``.

    ``quad = d^T F d``; a non-positive or non-finite ``quad`` (degenerate Fisher) gives ``nan``.
    """
    quad = torch.as_tensor(quad, dtype=torch.float64)
    if not (torch.isfinite(quad) and quad > 0):
        return torch.tensor(float("nan"), dtype=torch.float64)
    return torch.sqrt(2.0 * max_kl / quad)


class KLStep(NamedTuple):
    step: Tensor  # beta * direction, the full step handed to the line search
    direction: Tensor
    step_size: float  # beta (nan if the Fisher is degenerate along direction)
    quad: float  # direction^T F direction
    cg_residual: float
    cg_iterations: int


def kl_bounded_step(direction: Tensor, mvp: MatVec, max_kl: float) -> KLStep:
    """Scales ``direction`` to the KL bound (Eq. 3); one ``mvp`` call."""
    quad = float(direction @ mvp(direction))
    beta = float(kl_step_scale(quad, max_kl))
    return KLStep(beta * direction, direction, beta, quad, 0.0, 0)


def natural_gradient_step(
    grad: Tensor, mvp: MatVec, max_kl: float, cg_iters: int = 10, cg_tol: float = 1e-10
) -> KLStep:
    """Natural-gradient step of Eq. 10, ``beta F^+ g`` (CG from zero), scaled to the KL bound.

    Ascends ``g``; pass ``-grad g_j`` to descend a cost as in Eq. 10. ``cg_iters + 1`` products.
    """
    direction, residual, used = conjugate_gradient(mvp, grad, cg_iters, cg_tol)
    scaled = kl_bounded_step(direction, mvp, max_kl)
    return scaled._replace(cg_residual=residual, cg_iterations=used)


class LineSearchResult(NamedTuple):
    accepted: bool
    step_fraction: float  # of the full step; 0.0 when nothing was accepted
    improvement: float  # at the accepted (or last tried) fraction
    kl: float
    num_evaluations: int


def backtracking_line_search(
    evaluate: Callable[[Tensor], tuple[Tensor | float, Tensor | float]],
    full_step: Tensor,
    max_kl: float,
    *,
    expected_improvement: float | None = None,
    accept_ratio: float = 0.0,
    decay: float = 0.5,
    max_steps: int = 10,
) -> LineSearchResult:
    """Tries ``full_step * decay^k`` for ``k = 0..max_steps-1`` and accepts the first that is safe.

    ``evaluate(step)`` returns ``(improvement, kl)`` measured at ``w + step``: the change of the
    target surrogate (positive = better) and the mean ``KL(pi_w || pi_{w+step})``. A fraction is
    accepted when both are finite, ``kl <= max_kl``, ``improvement > 0`` and, when
    ``expected_improvement`` (the linear model at the full step) is given,
    ``improvement >= accept_ratio * fraction * expected_improvement``. The search stops at the first
    accepted fraction, so the last ``evaluate`` call is the accepted point.
    """
    if not 0 < decay < 1:
        raise ValueError(f"decay must be in (0, 1), got {decay}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    improvement = kl = float("nan")
    fraction = 1.0
    for k in range(max_steps):
        improvement, kl = (float(x) for x in evaluate(fraction * full_step))
        finite = math.isfinite(improvement) and math.isfinite(kl)
        enough = expected_improvement is None or improvement >= accept_ratio * fraction * expected_improvement
        if finite and kl <= max_kl and improvement > 0 and enough:
            return LineSearchResult(True, fraction, improvement, kl, k + 1)
        fraction *= decay
    return LineSearchResult(False, 0.0, improvement, kl, max_steps)


# ----------------------------------------------------------------------------------------------
# Diagnostics
# ----------------------------------------------------------------------------------------------
def gradient_cosine_matrix(grads: Tensor, other: Tensor | None = None, eps: float = 1e-12) -> Tensor:
    """Pairwise cosines ``[m, k]`` between the rows of ``grads`` ``[m, n]`` and ``other`` (default ``grads``).

    Rows with norm below ``eps`` count as zero vectors: their cosines (diagonal included) are 0.
    """
    other = grads if other is None else other
    a = grads / grads.norm(dim=1, keepdim=True).clamp_min(eps)
    c = other / other.norm(dim=1, keepdim=True).clamp_min(eps)
    a = torch.where(grads.norm(dim=1, keepdim=True) < eps, 0.0, a)
    c = torch.where(other.norm(dim=1, keepdim=True) < eps, 0.0, c)
    return a @ c.T
