"""Numerical core of DSR-MOPO's policy step (paper Eq. 3-10): pure functions on flat tensors.

This module imports only ``torch`` and nothing from the package, so it can be tested alone.
Every function works on a *flat* parameter vector ``w`` of shape ``[n]``; curvature is only
ever touched through matrix-vector products ``mvp(v) -> A v`` (no ``n x n`` matrix is formed),
or block products ``mvp(V [c, n]) -> [c, n]`` that multiply every row.

Contents (paper equation -> function):

- Eq. 5  Fisher ``F(w) = E[grad log pi grad log pi^T]`` on the batch's actions:
  :func:`make_fisher_vector_product`, one-shot :func:`fisher_vector_product`; in closed form for
  ``nn.Linear`` parameters, a whole block of vectors per matmul: :class:`LinearScoreJacobian`.
- Solves of ``A x = b`` with ``A`` given by products: :func:`conjugate_gradient`; of ``A X_i = B_i``
  for several right-hand sides at once (one block product per iteration):
  :func:`batched_conjugate_gradient`.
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
    "BatchedCGResult",
    "CGResult",
    "KLStep",
    "LineSearchResult",
    "LinearScoreJacobian",
    "backtracking_line_search",
    "batched_conjugate_gradient",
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
def make_fisher_vector_product(outputs: Tensor, params: Tensor, *, damping: float = 0.0) -> MatVec:
    """Builds ``v -> (F + damping I) v`` (Eq. 5) from a graph ``outputs = fn(params)``, never forming ``F``.

    ``F = J^T J / N`` with ``J = d outputs / d params``: the empirical Fisher on the sampled actions.

    Args:
        outputs: the per-sample log-probabilities ``log pi_w(a_k | s_k)`` computed from ``params``
            with autograd tracking, shape ``[N]`` (any shape; it is flattened).
        params: the flat parameter vector ``[n]`` (``requires_grad=True``) the graph starts from.
        damping: ``delta >= 0`` added as ``delta * v`` (Tikhonov damping).

    Returns:
        ``mvp(v)`` for ``v`` of shape ``[n]``, or a block ``[c, n]`` of row vectors (returns ``[c, n]``,
        row ``i`` is ``(F + damping I) v_i``), as :func:`batched_conjugate_gradient` needs. Each vector
        costs two backward passes (``J v`` by the double-backward trick, then ``J^T (J v) / N``). A block is
        multiplied one row at a time: on one CPU thread these products are bound by arithmetic, and
        ``torch.autograd.grad(..., is_grads_batched=True)`` on a ``[3, n]`` block measured slower
        than three separate products (57 ms against 42 ms for the benchmark actor). For actors
        made of ``nn.Linear`` layers :class:`LinearScoreJacobian` gives the score form in closed
        form, a whole block per matmul. The graph is built once here and reused by every call.
    """
    if not damping >= 0:
        raise ValueError(f"damping must be >= 0, got {damping}")
    if not params.requires_grad:
        raise ValueError("params must require grad and be the input of the graph that built outputs")
    outputs = outputs.reshape(-1)
    num_samples = outputs.numel()
    # J^T u is linear in the dummy u; differentiating <J^T u, v> w.r.t. u gives J v (no forward mode).
    dummy = torch.zeros_like(outputs, requires_grad=True)
    (jt_dummy,) = torch.autograd.grad(outputs, params, grad_outputs=dummy, create_graph=True)

    def one(v: Tensor) -> Tensor:
        (jv,) = torch.autograd.grad(jt_dummy, dummy, grad_outputs=v, retain_graph=True)
        (jtjv,) = torch.autograd.grad(outputs, params, grad_outputs=jv / num_samples, retain_graph=True)
        return jtjv + damping * v if damping else jtjv

    def mvp(v: Tensor) -> Tensor:
        if v.ndim == 1:
            return one(v)
        return torch.stack([one(row) for row in v]) if v.shape[0] else torch.zeros_like(v)

    return mvp


def fisher_vector_product(
    fn: Callable[[Tensor], Tensor], params: Tensor, v: Tensor, *, damping: float = 0.0
) -> Tensor:
    """One-shot ``(F(params) + damping I) v``; ``fn(params)`` returns per-sample log-probs.

    See :func:`make_fisher_vector_product` (build it once when you need many products).

    Example:
        >>> w = torch.tensor([0.3, -0.2])
        >>> x = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
        >>> fn = lambda p: -((x @ p) - 1.0) ** 2 / 2  # per-sample log-density of a unit Gaussian
        >>> fisher_vector_product(fn, w, torch.tensor([1.0, 0.0])).shape
        torch.Size([2])
    """
    params = params.detach().requires_grad_(True)
    return make_fisher_vector_product(fn(params), params, damping=damping)(v).detach()


class LinearScoreJacobian:
    """The per-sample score Jacobian ``J [N, n]`` of Eq. 5 in closed form, for ``nn.Linear`` parameters.

    For sample ``k`` and a linear layer ``z_k = W h_k + b`` (input ``h_k`` of width ``in``, output of
    width ``out``), the score is ``d log pi_k / d W = delta_k h_k^T`` and ``d log pi_k / d b = delta_k``
    with ``delta_k = d log pi_k / d z_k``. When each sample's log-probability depends on its own rows
    only (no batch statistics, no mixing of samples), one backward pass of ``sum_k log pi_k`` gives
    every ``delta_k`` of every layer at once, and ``J`` is known through the pairs ``(H, Delta)``
    without being formed:

    - ``J V^T`` (``[N, c]``): ``s_kj = sum_layers delta_k^T V_j h_k (+ delta_k^T v_j,b)``, one matmul
      ``H @ [in, c*out]`` per weight;
    - ``J^T S`` (``[c, n]``): per weight ``Delta^T diag(S_j) H``, one ``[c*out, N] @ [N, in]`` matmul.

    Each costs ``N n`` multiply-adds per column and nothing propagates through the network (the
    deltas already carry that), against about twice as much for autograd's ``J v`` and ``J^T u``.
    Whether a network qualifies is the caller's business (the updaters check the layout and compare
    ``J^T u`` with autograd for a random ``u``).

    Args:
        inputs: per layer, the layer's input ``H`` ``[N, in]``.
        deltas: per layer, ``Delta`` ``[N, out]``, row ``k`` = ``d log pi_k / d z_k``.
        segments: the flat parameter vector's layout in order, one ``(layer, "weight" | "bias")`` per
            parameter tensor (weight ``[out, in]`` flattened row-major, bias ``[out]``).

    Example:
        >>> H, D = torch.randn(5, 3), torch.randn(5, 2)  # 5 samples, one 3 -> 2 layer
        >>> jac = LinearScoreJacobian([H], [D], [(0, "weight"), (0, "bias")])
        >>> J = torch.cat([(D[:, :, None] * H[:, None, :]).reshape(5, 6), D], 1)  # explicit [N, n]
        >>> V = torch.randn(4, 8)
        >>> torch.allclose(jac.jvp(V), J @ V.T, atol=1e-5), torch.allclose(jac.vjp(J @ V.T), V @ J.T @ J, atol=1e-4)
        (True, True)
    """

    def __init__(self, inputs: list[Tensor], deltas: list[Tensor], segments: list[tuple[int, str]]):
        if len(inputs) != len(deltas) or not inputs:
            raise ValueError(f"need one delta per layer input, got {len(inputs)} inputs and {len(deltas)} deltas")
        num_samples = inputs[0].shape[0]
        for layer, (h, d) in enumerate(zip(inputs, deltas)):
            if h.ndim != 2 or d.ndim != 2 or h.shape[0] != num_samples or d.shape[0] != num_samples:
                raise ValueError(
                    f"layer {layer}: input {tuple(h.shape)} and delta {tuple(d.shape)} must be "
                    f"[N, in] and [N, out] with N = {num_samples}"
                )
        sizes = []
        for layer, kind in segments:
            if not 0 <= layer < len(inputs) or kind not in ("weight", "bias"):
                raise ValueError(f"bad segment {(layer, kind)!r}: need (layer index, 'weight' | 'bias')")
            out, width = deltas[layer].shape[1], inputs[layer].shape[1]
            sizes.append(out * width if kind == "weight" else out)
        self.inputs, self.deltas, self.segments, self.sizes = list(inputs), list(deltas), list(segments), sizes
        self.num_samples = num_samples
        self.num_params = sum(sizes)

    def jvp(self, V: Tensor) -> Tensor:
        """``J v`` ``[N]`` for ``v`` ``[n]``, or ``J V^T`` ``[N, c]`` for a block ``V`` ``[c, n]``."""
        if V.shape[-1] != self.num_params:
            raise ValueError(f"V must end in {self.num_params} parameters, got shape {tuple(V.shape)}")
        block = V.reshape(-1, self.num_params)
        c, n = block.shape[0], self.num_samples
        out = block.new_zeros(n, c)
        for (layer, kind), chunk in zip(self.segments, block.split(self.sizes, dim=1)):
            h, d = self.inputs[layer], self.deltas[layer]
            if kind == "bias":
                out += d @ chunk.T
                continue
            width_out, width_in = d.shape[1], h.shape[1]
            w = chunk.reshape(c, width_out, width_in)
            if width_out <= width_in:  # delta_k^T (W_j h_k): contract the input side by matmul
                out += (h @ w.reshape(c * width_out, width_in).T).view(n, c, width_out).mul_(d[:, None]).sum(-1)
            else:  # (delta_k^T W_j) h_k
                out += (d @ w.transpose(0, 1).reshape(width_out, c * width_in)).view(n, c, width_in).mul_(
                    h[:, None]
                ).sum(-1)
        return out[:, 0] if V.ndim == 1 else out

    def vjp(self, S: Tensor) -> Tensor:
        """``J^T s`` ``[n]`` for ``s`` ``[N]``, or the rows ``(J^T S)^T`` ``[c, n]`` for ``S`` ``[N, c]``."""
        if S.shape[0] != self.num_samples or S.ndim > 2:
            raise ValueError(f"S must be [N] or [N, c] with N = {self.num_samples}, got shape {tuple(S.shape)}")
        block = S.reshape(self.num_samples, -1)
        c, n = block.shape[1], self.num_samples
        pieces = []
        for layer, kind in self.segments:
            h, d = self.inputs[layer], self.deltas[layer]
            if kind == "bias":
                pieces.append(block.T @ d)
                continue
            width_out, width_in = d.shape[1], h.shape[1]
            if width_out <= width_in:  # scale the narrower factor by S
                scaled = (block[:, :, None] * d[:, None, :]).reshape(n, c * width_out)
                pieces.append((scaled.T @ h).view(c, width_out * width_in))
            else:
                scaled = (block[:, :, None] * h[:, None, :]).reshape(n, c * width_in)
                grad = (d.T @ scaled).view(width_out, c, width_in).transpose(0, 1)
                pieces.append(grad.reshape(c, width_out * width_in))
        out = torch.cat(pieces, dim=1)
        return out[0] if S.ndim == 1 else out

    def fisher_product(self, damping: float = 0.0) -> MatVec:
        """``v -> (J^T J / N + damping I) v`` for ``v`` ``[n]`` or a block ``[c, n]`` (Eq. 5, damped)."""
        if not damping >= 0:
            raise ValueError(f"damping must be >= 0, got {damping}")

        def mvp(v: Tensor) -> Tensor:
            s = self.jvp(v) / self.num_samples
            out = self.vjp(s)
            return out + damping * v if damping else out

        return mvp

    def gram(self, blocks: int = 8) -> Tensor:
        """The sample Gram matrix ``K = J J^T`` ``[N, N]``, ``K_kl = <score_k, score_l>``, without forming ``J``.

        A linear layer adds ``(H H^T) * (Delta Delta^T)`` for its weight and ``Delta Delta^T`` for its
        bias (elementwise products), ``N^2 (in + out)`` multiply-adds. ``K`` is symmetric, so only
        the block upper triangle of a ``blocks x blocks`` tiling is computed (about
        ``(blocks + 1) / (2 blocks)`` of the work) and mirrored.
        """
        if blocks < 1:
            raise ValueError(f"blocks must be >= 1, got {blocks}")
        n = self.num_samples
        kinds: dict[int, set] = {}
        for layer, kind in self.segments:
            kinds.setdefault(layer, set()).add(kind)
        ref = self.deltas[0]
        K = ref.new_empty(n, n)
        edges = [round(i * n / blocks) for i in range(blocks + 1)]
        spans = [(a, b) for a, b in zip(edges, edges[1:]) if b > a]
        for i, (a0, a1) in enumerate(spans):
            for b0, b1 in spans[i:]:
                tile = ref.new_zeros(a1 - a0, b1 - b0)
                for layer, present in kinds.items():
                    d = self.deltas[layer]
                    dd = d[a0:a1] @ d[b0:b1].T
                    if "weight" in present:
                        h = self.inputs[layer]
                        hh = h[a0:a1] @ h[b0:b1].T
                        if "bias" in present:
                            hh += 1.0  # the bias is a weight on a constant input 1
                        tile += hh.mul_(dd)
                    else:
                        tile += dd
                K[a0:a1, b0:b1] = tile
                if b0 != a0:
                    K[b0:b1, a0:a1] = tile.T
        return K

    def solve_costs(self, num_rhs: int, iters: int, blocks: int = 8) -> tuple[float, float]:
        """Multiply-adds of ``num_rhs`` CG solves of ``iters`` products: ``(parameter space, sample space)``.

        Parameter space: ``2 N n`` per product (:meth:`fisher_product`). Sample space
        (:meth:`damped_solve`): :meth:`gram`'s tiles, one ``J B^T`` and one ``J^T U`` (``N n`` per
        row each) and three ``N^2`` coordinate products per row and iteration. A model, not a
        measurement: it ignores that large matmuls run faster per multiply-add than small ones.
        """
        N, n = self.num_samples, self.num_params
        layers = {layer for layer, _ in self.segments}
        widths = sum(self.inputs[layer].shape[1] + self.deltas[layer].shape[1] for layer in layers)
        parameter = float(iters * num_rhs * 2 * N * n)
        sample = N * N * widths * (blocks + 1) / (2 * blocks) + 2.0 * num_rhs * N * n + 3.0 * iters * num_rhs * N * N
        return parameter, float(sample)

    def damped_solve(
        self, B: Tensor, scale: float, shift: float, iters: int = 10, tol: float = 1e-10, gram: Tensor | None = None
    ) -> BatchedCGResult:
        """:func:`batched_conjugate_gradient` on ``M = scale J^T J + shift I`` for the rows of ``B``, run in sample space.

        Started at 0, CG's iterates for ``b`` stay in ``span(b, J^T J b, ...)``, inside
        ``span(rows of B) + span(rows of J)``. Every vector of the run is therefore
        ``v = beta^T B + u^T J`` (``beta [m]``, ``u [N]``), and CG runs on these coordinates with
        each vector's image ``J v`` (``[N]``) beside them:

        - ``J (M p) = shift J p + scale K (J p)`` with ``K = J J^T``: the one ``N x N`` product of an
          iteration; ``M p``'s coordinates are ``(shift beta, shift u + scale J p)``;
        - ``<v, v> = beta^T B B^T beta + beta^T (J B^T)^T u + u^T (J v)`` and
          ``<p, M p> = shift <p, p> + scale ||J p||^2``;
        - the residual's and direction's images follow the same recurrences as the vectors.

        That is the iteration of :func:`batched_conjugate_gradient` (the same iterates, stops,
        breakdowns and frozen rows, equal up to float rounding), but a product costs ``N^2`` per
        row instead of ``2 N n``, and the ``m`` solves share ``K``. Building ``K`` (:meth:`gram`)
        costs about ``N^2 sum(in + out) / 2`` once, one block ``J B^T`` and one ``J^T U`` ``N n`` per
        row each (:meth:`solve_costs`). ``B``'s rows need not lie in the rows of ``J`` (e.g. an
        entropy gradient).

        Args:
            B: right-hand sides ``[m, n]``.
            scale, shift: ``M = scale J^T J + shift I``; ``psi1`` times the damped score Fisher of
                :meth:`fisher_product`, plus ``psi2 I``, is ``scale = psi1 / N``,
                ``shift = psi1 * damping + psi2``.
            iters, tol: as in :func:`batched_conjugate_gradient`.
            gram: ``K`` if already built.

        Returns:
            ``BatchedCGResult`` with the solutions in parameter space ``[m, n]``; ``num_products``
            counts ``K`` products (no Fisher product is made).
        """
        if B.ndim != 2 or B.shape[1] != self.num_params:
            raise ValueError(f"B must be [m, {self.num_params}], got shape {tuple(B.shape)}")
        if iters < 0:
            raise ValueError(f"iters must be >= 0, got {iters}")
        m = B.shape[0]
        bad = ~torch.isfinite(B).all(1)  # never started, as in parameter space (and kept out of K's sums)
        B = torch.where(bad[:, None], 0.0, B)
        K = self.gram() if gram is None else gram
        QT = self.jvp(B).T.contiguous()  # [m, N], row i = J b_i
        BB = B @ B.T

        def sq_norm(beta: Tensor, u: Tensor, image: Tensor) -> Tensor:  # <v, v> per row
            return ((beta @ BB + u @ QT.T) * beta).sum(1) + (u * image).sum(1)

        x_beta, x_u = torch.zeros_like(BB), B.new_zeros(m, self.num_samples)
        r_beta, r_u, r_img = torch.eye(m, dtype=B.dtype, device=B.device), x_u.clone(), QT.clone()
        p_beta, p_u, p_img = r_beta.clone(), r_u.clone(), r_img.clone()
        rr = sq_norm(r_beta, r_u, r_img)
        threshold = tol * rr.sqrt()
        active = torch.isfinite(rr) & (rr > 0)
        iterations = torch.zeros(m, dtype=torch.long, device=B.device)
        calls = 0
        for _ in range(iters):
            if not bool(active.any()):
                break
            k_img = p_img @ K  # the iteration's one N x N product (every row: K is read once either way)
            calls += 1
            iterations += active.long()
            p_ap = shift * sq_norm(p_beta, p_u, p_img) + scale * (p_img * p_img).sum(1)
            ok = torch.isfinite(p_ap) & (p_ap > 0)  # curvature breakdown stops the row where it is
            run = active & ok
            active = run
            if not bool(run.any()):
                break
            alpha = torch.where(run, rr / torch.where(run, p_ap, 1.0), 0.0)[:, None]
            x_beta, x_u = x_beta + alpha * p_beta, x_u + alpha * p_u
            r_beta = r_beta - alpha * (shift * p_beta)
            r_u = r_u - alpha * (shift * p_u + scale * p_img)
            r_img = r_img - alpha * (shift * p_img + scale * k_img)
            rr_new = torch.where(run, sq_norm(r_beta, r_u, r_img), rr)
            going = run & ~(rr_new.sqrt() <= threshold)
            gamma = torch.where(going, rr_new / torch.where(going, rr, 1.0), 0.0)[:, None]
            keep = going[:, None]
            p_beta = torch.where(keep, r_beta + gamma * p_beta, p_beta)
            p_u = torch.where(keep, r_u + gamma * p_u, p_u)
            p_img = torch.where(keep, r_img + gamma * p_img, p_img)
            rr = rr_new
            active = going
        solution = x_beta @ B + self.vjp(x_u.T.contiguous())
        residuals = rr.sqrt().to(torch.float64)
        residuals[bad] = float("nan")
        return BatchedCGResult(solution, residuals, iterations, calls)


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
    (curvature breakdown), returning the iterate reached so far. For several right-hand sides use
    :func:`batched_conjugate_gradient` (the same iteration on every column, one block product).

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


class BatchedCGResult(NamedTuple):
    solution: Tensor  # [m, n], row i solves A x = B_i
    residual_norms: Tensor  # [m] float64, ||r_i|| from the recurrence (||B_i|| if never started)
    iterations: Tensor  # [m] long, products spent on row i
    num_products: int  # calls of mvp_block (each on the rows still running)


def batched_conjugate_gradient(
    mvp_block: MatVec, B: Tensor, iters: int = 10, tol: float = 1e-10
) -> BatchedCGResult:
    """Solves ``A X_i = B_i`` for every row ``B_i`` of ``B`` ``[m, n]`` at once, one block product per iteration.

    Row ``i`` runs exactly the iteration of :func:`conjugate_gradient` on ``B_i`` (start at 0, at most
    ``iters`` products, stop when ``||r_i|| <= tol * ||B_i||`` or on curvature breakdown
    ``p_i^T A p_i <= 0`` / non-finite). Each row stops on its own: a row that converged or broke
    down is frozen with its iterate, and later products are taken only on the rows still running, so
    a finished row never changes and costs nothing more. A zero or non-finite ``B_i`` is never
    started (solution 0, as in :func:`conjugate_gradient`).

    Args:
        mvp_block: ``P [c, n] -> A P`` row-wise (``[c, n]``, row ``j`` is ``A p_j``), for ``c <= m``.
        B: right-hand sides ``[m, n]``.
        iters, tol: per-row limits, as in :func:`conjugate_gradient`.

    Returns:
        ``BatchedCGResult(solution [m, n], residual_norms [m], iterations [m], num_products)``;
        ``iterations.sum()`` is the number of vectors multiplied, ``num_products`` the number of
        ``mvp_block`` calls (at most ``iters``).

    Example:
        >>> A = torch.tensor([[4.0, 1.0], [1.0, 3.0]])
        >>> B = torch.tensor([[1.0, 2.0], [0.0, 0.0], [3.0, -1.0]])
        >>> X, residuals, iterations, calls = batched_conjugate_gradient(lambda P: P @ A, B, iters=10, tol=1e-6)
        >>> torch.allclose(X @ A, B, atol=1e-5), iterations.tolist(), calls
        (True, [2, 0, 2], 2)
    """
    if B.ndim != 2:
        raise ValueError(f"B must be a block [m, n] of right-hand sides, got shape {tuple(B.shape)}")
    if iters < 0:
        raise ValueError(f"iters must be >= 0, got {iters}")
    m = B.shape[0]
    X = torch.zeros_like(B)
    R = B.clone()
    P = R.clone()
    rr = (R * R).sum(1)
    b_norm = rr.sqrt()
    threshold = tol * b_norm
    active = torch.isfinite(b_norm) & (b_norm > 0)
    iterations = torch.zeros(m, dtype=torch.long, device=B.device)
    calls = 0
    for _ in range(iters):
        rows = active.nonzero().squeeze(1)
        if rows.numel() == 0:
            break
        everyone = rows.numel() == m
        p = P if everyone else P[rows]
        ap = mvp_block(p)
        if ap.shape != p.shape:
            raise ValueError(f"mvp_block returned shape {tuple(ap.shape)} for a block of shape {tuple(p.shape)}")
        calls += 1
        iterations[rows] += 1
        p_ap = (p * ap).sum(1)
        ok = torch.isfinite(p_ap) & (p_ap > 0)  # curvature breakdown stops the row where it is
        active[rows[~ok]] = False
        run = rows[ok]
        if run.numel() == 0:
            break
        p_run, ap_run = p[ok], ap[ok]
        alpha = (rr[run] / p_ap[ok])[:, None]
        X[run] = X[run] + alpha * p_run
        R[run] = R[run] - alpha * ap_run
        rr_new = (R[run] * R[run]).sum(1)
        converged = rr_new.sqrt() <= threshold[run]
        going = ~converged
        cont = run[going]
        P[cont] = R[cont] + (rr_new[going] / rr[cont])[:, None] * p_run[going]
        rr[run] = rr_new
        active[run[converged]] = False
    return BatchedCGResult(X, rr.sqrt().to(torch.float64), iterations, calls)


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
    solve: Callable[[Tensor], BatchedCGResult] | None = None,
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
        mvp: block product ``V [c, n] -> F V`` row-wise (``[c, n]``; Eq. 5, include any damping
            there), e.g. :func:`make_fisher_vector_product` or
            :meth:`LinearScoreJacobian.fisher_product`; for an explicit symmetric ``F``,
            ``lambda V: V @ F``. Required when ``psi1 > 0``; with ``psi2 = 0``, ``M = psi1 F`` must be
            positive definite on the gradients' span: use damping.
        xi: positive weights ``[m]``; ones by default.
        psi1, psi2: ``>= 0``, not both zero. ``psi1 = 0`` needs no CG (``M = psi2 I``).
        v0: consensus direction ``[n]``; default the xi-weighted mean gradient
            ``sum_i xi_i g_i / sum_i xi_i``. The default lies in the gradients' span, so
            ``w0 = sum_i c_i u_i`` costs no solve (``m`` CG solves in all); a given ``v0`` costs one
            more solve. The solves run together in :func:`batched_conjugate_gradient`: at most
            ``cg_iters`` calls of ``mvp``, each on the block of rows still running.
        cg_iters, cg_tol: per-solve limits (each row stops on its own).
        solve: ``rhs [r, n] -> BatchedCGResult`` solving ``M X = rhs`` with the same CG by other
            means, e.g. in sample space (:meth:`LinearScoreJacobian.damped_solve` with
            ``scale = psi1 / N``, ``shift = psi1 * damping + psi2``); replaces the block products
            on ``mvp`` (``num_mvp`` then counts coordinate products, not Fisher products).

    Returns:
        ``(d, lambda, info)`` with ``info`` keys ``K``, ``b``, ``v0``, ``weighted_gain`` ``[m]``,
        ``dual_value`` (the optimal value of Eq. 6), ``cg_residuals`` and ``cg_iterations`` (one entry
        per solve), ``num_mvp`` (vectors multiplied by ``F``) and ``num_mvp_calls`` (calls of ``mvp``).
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

    # every solve of M at once: rows g_1..g_m (and a given v0), one block product per CG iteration
    custom_v0 = v0 is not None and psi2 > 0
    rhs = torch.cat([grads, v0[None]]) if custom_v0 else grads
    if psi1 == 0:
        solved = rhs / psi2
        residuals = torch.zeros(0, dtype=torch.float64)
        iterations = torch.zeros(0, dtype=torch.long)
        calls = 0
    else:
        if solve is None:
            result = batched_conjugate_gradient(lambda V: psi1 * mvp(V) + psi2 * V, rhs, cg_iters, cg_tol)
        else:
            result = solve(rhs)
        solved, residuals, iterations, calls = result
    u = solved[:m]  # [m, n], u_i = M^{-1} g_i
    gram = grads @ u.T
    K = xi[:, None] * xi[None, :] * (gram + gram.T) / 2
    if psi2 > 0:
        if v0 is None:
            coef = xi / xi.sum()
            v0 = coef @ grads
            w0 = coef @ u  # M^{-1} v0 by linearity
        else:
            w0 = solved[m]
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
        "cg_residuals": residuals,
        "cg_iterations": iterations,
        "num_mvp": int(iterations.sum()),
        "num_mvp_calls": calls,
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
    grad: Tensor, mvp: MatVec, max_kl: float, cg_iters: int = 10, cg_tol: float = 1e-10,
    solve: Callable[[Tensor], BatchedCGResult] | None = None,
) -> KLStep:
    """Natural-gradient step of Eq. 10, ``beta F^+ g`` (CG from zero), scaled to the KL bound.

    Ascends ``g``; pass ``-grad g_j`` to descend a cost as in Eq. 10. ``cg_iters + 1`` products.
    ``solve``: ``B [1, n] -> BatchedCGResult`` of the same CG on ``F`` by other means (e.g.
    :meth:`LinearScoreJacobian.damped_solve`); ``mvp`` then only scales the step (one product).
    """
    if solve is None:
        direction, residual, used = conjugate_gradient(mvp, grad, cg_iters, cg_tol)
    else:
        result = solve(grad[None])
        direction, residual, used = result.solution[0], float(result.residual_norms[0]), int(result.iterations[0])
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
    max_kl = float(max_kl)
    improvement = kl = float("nan")
    fraction = 1.0
    for k in range(max_steps):
        improvement, kl = evaluate(fraction * full_step)
        improvement, kl = float(improvement), float(kl)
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
