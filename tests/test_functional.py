"""Tests of the numerical core (objectives/functional.py) against independent references.

References: scipy SLSQP with restarts and an explicit KKT certificate for the simplex QP, dense
``torch.linalg.solve`` with explicitly formed Fisher matrices for FVP / CG / NCR direction.
"""
import itertools
import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from dsmop_torchrl.objectives.functional import (
    LinearScoreJacobian,
    backtracking_line_search,
    batched_conjugate_gradient,
    conjugate_gradient,
    fisher_vector_product,
    gradient_cosine_matrix,
    kl_bounded_step,
    kl_step_scale,
    make_fisher_vector_product,
    natural_gradient_step,
    ncr_direction,
    solve_simplex_qp,
)

torch.set_num_threads(1)
DTYPE = torch.float64


# ---------------------------------------------------------------------------------------------
# simplex QP
# ---------------------------------------------------------------------------------------------
def _qp_objective(K, b, lam):
    return 0.5 * lam @ K @ lam + b @ lam


def _slsqp_reference(K, b, rng, restarts=4):
    """Best of several SLSQP runs from random simplex points (independent of the enumeration)."""
    m = K.shape[0]
    cons = [{"type": "eq", "fun": lambda x: x.sum() - 1.0, "jac": lambda x: np.ones_like(x)}]
    best = None
    starts = [np.full(m, 1.0 / m)] + [rng.dirichlet(np.ones(m)) for _ in range(restarts - 1)]
    for x0 in starts:
        res = minimize(
            lambda x: 0.5 * x @ K @ x + b @ x,
            x0,
            jac=lambda x: K @ x + b,
            bounds=[(0.0, 1.0)] * m,
            constraints=cons,
            method="SLSQP",
            options={"ftol": 1e-15, "maxiter": 500},
        )
        x = np.clip(res.x, 0, None)
        x = x / x.sum()
        if best is None or _qp_objective(K, b, x) < _qp_objective(K, b, best):
            best = x
    return best


def _assert_kkt(K, b, lam, tol=1e-8):
    """Optimality certificate for a convex QP on the simplex: grad_i = mu on the support, >= mu off it."""
    assert lam.min() >= 0 and abs(lam.sum() - 1) < 1e-12
    grad = K @ lam + b
    support = lam > 1e-9
    mu = grad[support].mean()
    scale = 1.0 + np.abs(K).max() + np.abs(b).max()
    assert np.abs(grad[support] - mu).max() <= tol * scale
    assert (grad[~support] >= mu - tol * scale).all()


def _random_instance(rng, m, kind):
    n = {"full": m + 3, "singular": max(1, m // 2), "duplicate": m + 2, "zero_rows": m + 2}[kind]
    G = rng.standard_normal((m, n))
    if kind == "duplicate" and m > 1:
        G[rng.integers(1, m)] = G[0]
    if kind == "zero_rows":
        G[rng.integers(0, m)] = 0.0
    K = G @ G.T
    b = rng.standard_normal(m) * rng.choice([0.0, 0.3, 1.0])
    return K, b


def test_simplex_qp_matches_slsqp_and_kkt_on_random_instances():
    rng = np.random.default_rng(0)
    count = 0
    for m, kind, _ in itertools.product(range(1, 9), ["full", "singular", "duplicate", "zero_rows"], range(8)):
        K, b = _random_instance(rng, m, kind)
        lam = solve_simplex_qp(torch.tensor(K), torch.tensor(b)).numpy()
        _assert_kkt(K, b, lam)
        ref = _slsqp_reference(K, b, rng)
        ours, theirs = _qp_objective(K, b, lam), _qp_objective(K, b, ref)
        assert ours <= theirs + 1e-9  # exact: never worse than a local solver
        assert theirs - ours <= 1e-6 * (1 + abs(theirs))
        if kind == "full" and np.linalg.eigvalsh(K).min() > 1e-2:  # strictly convex: unique minimiser
            np.testing.assert_allclose(lam, ref, atol=1e-4)
        count += 1
    assert count == 256


def test_simplex_qp_degenerate_cases():
    # m = 1
    assert solve_simplex_qp(torch.tensor([[2.0]]), torch.tensor([5.0])).tolist() == [1.0]
    # all-zero gradients: every lambda optimal, the documented choice is the uniform one
    np.testing.assert_allclose(solve_simplex_qp(torch.zeros(4, 4)).numpy(), np.full(4, 0.25))
    # identical gradients: K = c 11^T, objective constant on the simplex -> uniform (minimum norm)
    g = torch.randn(1, 6, dtype=DTYPE).repeat(3, 1)
    lam = solve_simplex_qp(g @ g.T)
    np.testing.assert_allclose(lam.numpy(), np.full(3, 1 / 3), atol=1e-9)
    # one zero gradient among independent ones: the unique minimiser puts all weight on it
    G = torch.randn(4, 10, dtype=DTYPE)
    G[2] = 0
    np.testing.assert_allclose(solve_simplex_qp(G @ G.T).numpy(), [0, 0, 1, 0], atol=1e-12)
    # two opposite gradients: min-norm point of the segment is the midpoint (lambda = 1/2, 1/2)
    g = torch.randn(5, dtype=DTYPE)
    G = torch.stack([g, -g])
    np.testing.assert_allclose(solve_simplex_qp(G @ G.T).numpy(), [0.5, 0.5], atol=1e-12)
    # hand-computed: K = I, b = (0, 1): lambda = (1, 0); K = diag(1, 3): lambda = (3/4, 1/4)
    np.testing.assert_allclose(solve_simplex_qp(torch.eye(2), torch.tensor([0.0, 1.0])).numpy(), [1, 0])
    np.testing.assert_allclose(solve_simplex_qp(torch.diag(torch.tensor([1.0, 3.0]))).numpy(), [0.75, 0.25])
    # dtype preserved
    assert solve_simplex_qp(torch.eye(3, dtype=torch.float32)).dtype == torch.float32


def test_simplex_qp_rejects_bad_input():
    with pytest.raises(ValueError, match="square"):
        solve_simplex_qp(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="finite"):
        solve_simplex_qp(torch.tensor([[float("nan")]]))
    with pytest.raises(ValueError, match="b must have shape"):
        solve_simplex_qp(torch.eye(2), torch.zeros(3))
    with pytest.raises(ValueError, match="max_dim"):
        solve_simplex_qp(torch.eye(13))


# ---------------------------------------------------------------------------------------------
# tiny policies with explicit Fisher matrices
# ---------------------------------------------------------------------------------------------
class _TinyPolicy:
    """Two-layer tanh network on a flat parameter vector; categorical or diagonal Gaussian head."""

    def __init__(self, kind, obs_dim=3, hidden=5, act_dim=3, num_samples=40, seed=0):
        g = torch.Generator().manual_seed(seed)
        self.kind, self.obs_dim, self.hidden = kind, obs_dim, hidden
        self.out_dim = act_dim if kind == "categorical" else 2 * act_dim
        self.shapes = [(hidden, obs_dim), (hidden,), (self.out_dim, hidden), (self.out_dim,)]
        self.n = sum(math.prod(s) for s in self.shapes)
        self.params = torch.randn(self.n, generator=g, dtype=DTYPE) * 0.7
        self.obs = torch.randn(num_samples, obs_dim, generator=g, dtype=DTYPE)
        with torch.no_grad():
            self.actions = self.dist(self.params).sample()

    def outputs(self, p):
        w1, b1, w2, b2 = (c.view(s) for c, s in zip(p.split([math.prod(s) for s in self.shapes]), self.shapes))
        return torch.tanh(self.obs @ w1.T + b1) @ w2.T + b2

    def dist(self, p):
        out = self.outputs(p)
        if self.kind == "categorical":
            return torch.distributions.Categorical(logits=out)
        mean, log_std = out.chunk(2, -1)
        return torch.distributions.Independent(torch.distributions.Normal(mean, log_std.exp()), 1)

    def log_prob(self, p):
        return self.dist(p).log_prob(self.actions)

    def score_fisher(self):
        J = torch.autograd.functional.jacobian(self.log_prob, self.params)  # [N, n] per-sample scores
        return J.T @ J / J.shape[0]


@pytest.mark.parametrize("kind", ["categorical", "gaussian"])
def test_score_fvp_equals_explicit_empirical_fisher(kind):
    policy = _TinyPolicy(kind)
    F = policy.score_fisher()
    for damping in (0.0, 0.1):
        v = torch.randn(policy.n, dtype=DTYPE)
        fv = fisher_vector_product(policy.log_prob, policy.params, v, damping=damping)
        torch.testing.assert_close(fv, F @ v + damping * v, rtol=1e-10, atol=1e-12)
    # a product closure reuses one graph for many vectors
    params = policy.params.clone().requires_grad_(True)
    mvp = make_fisher_vector_product(policy.log_prob(params), params)
    V = torch.randn(3, policy.n, dtype=DTYPE)
    torch.testing.assert_close(torch.stack([mvp(v) for v in V]), V @ F, rtol=1e-10, atol=1e-12)


def test_fvp_rejects_bad_arguments():
    p = torch.zeros(3, requires_grad=True)
    with pytest.raises(ValueError, match="damping"):
        make_fisher_vector_product(p * 1, p, damping=-1.0)
    with pytest.raises(ValueError, match="require grad"):
        make_fisher_vector_product(torch.zeros(3), torch.zeros(3))


# ---------------------------------------------------------------------------------------------
# conjugate gradient
# ---------------------------------------------------------------------------------------------
def test_conjugate_gradient_solves_random_spd_system():
    g = torch.Generator().manual_seed(1)
    n = 40
    Q, _ = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=DTYPE))
    A = Q @ torch.diag(torch.logspace(0, 2, n, dtype=DTYPE)) @ Q.T  # condition number 100
    b = torch.randn(n, generator=g, dtype=DTYPE)
    x, residual, iterations = conjugate_gradient(lambda v: A @ v, b, iters=200, tol=1e-12)
    torch.testing.assert_close(x, torch.linalg.solve(A, b), rtol=1e-9, atol=1e-9)
    assert 0 < iterations <= 200
    assert residual <= 1e-12 * b.norm() * 1.0001
    # the reported residual is ||b - A x|| (recurrence vs recomputed), also when stopped early
    x5, residual5, iterations5 = conjugate_gradient(lambda v: A @ v, b, iters=5, tol=1e-12)
    assert iterations5 == 5
    assert residual5 == pytest.approx(float((b - A @ x5).norm()), rel=1e-6)
    assert residual5 > residual
    # zero right-hand side: nothing to do
    x0, r0, i0 = conjugate_gradient(lambda v: A @ v, torch.zeros(n, dtype=DTYPE), iters=5)
    assert i0 == 0 and r0 == 0.0 and not x0.any()


def test_conjugate_gradient_gives_pseudo_inverse_solution_for_singular_psd():
    g = torch.Generator().manual_seed(2)
    J = torch.randn(6, 15, generator=g, dtype=DTYPE)
    F = J.T @ J / 6  # rank 6, like an empirical Fisher with 6 samples
    rhs = J.T @ torch.randn(6, generator=g, dtype=DTYPE)  # a policy gradient lies in range(F)
    x, _, _ = conjugate_gradient(lambda v: F @ v, rhs, iters=50, tol=1e-13)
    torch.testing.assert_close(x, torch.linalg.pinv(F) @ rhs, rtol=1e-7, atol=1e-8)


def test_conjugate_gradient_stops_on_curvature_breakdown():
    x, residual, iterations = conjugate_gradient(lambda v: -v, torch.ones(3), iters=10)
    assert iterations == 1 and not x.any() and residual == pytest.approx(math.sqrt(3))


def _damped_score_fisher(damping: float):
    """A tiny categorical policy (60 samples), its dense damped score Fisher F and the matching
    Fisher-vector product."""
    policy = _TinyPolicy("categorical", num_samples=60)
    F = policy.score_fisher() + damping * torch.eye(policy.n, dtype=DTYPE)
    params = policy.params.clone().requires_grad_(True)
    mvp = make_fisher_vector_product(policy.log_prob(params), params, damping=damping)
    return policy, F, mvp


# ---------------------------------------------------------------------------------------------
# batched conjugate gradient: every row runs the single-vector iteration
# ---------------------------------------------------------------------------------------------
def test_batched_cg_equals_sequential_solves_and_dense_solve_of_explicit_fisher():
    """Rows of B against m calls of conjugate_gradient (same products) and torch.linalg.solve of the dense F."""
    torch.manual_seed(2)  # _TinyPolicy samples its actions from the global generator
    policy, F, mvp = _damped_score_fisher(damping=0.05)
    J = torch.autograd.functional.jacobian(policy.log_prob, policy.params)
    g = torch.Generator().manual_seed(5)
    B = torch.randn(4, J.shape[0], generator=g, dtype=DTYPE) @ J / J.shape[0]  # policy gradients J^T w
    B[2] = torch.randn(policy.n, generator=g, dtype=DTYPE)  # and a generic vector
    block_sizes = []

    def counted(V):
        block_sizes.append(V.shape[0])
        return mvp(V)

    # 7 iterations (stopped early, as in an update), then to a relative residual of 1e-6 (rows stop apart).
    # Tolerance: the same iterates up to float64 rounding (rtol 1e-8); the recurrence residuals agree
    # to 1e-6 while they are well above rounding (near 1e-8 * ||b|| they drift apart, as CG loses
    # orthogonality, while the solutions still agree to 1e-9).
    for iters, tol in ((7, 1e-10), (4 * policy.n, 1e-6)):
        block_sizes.clear()
        X, residuals, iterations, calls = batched_conjugate_gradient(counted, B, iters, tol)
        for i, b in enumerate(B):
            x, residual, used = conjugate_gradient(mvp, b, iters, tol)
            torch.testing.assert_close(X[i], x, rtol=1e-8, atol=1e-11)
            assert int(iterations[i]) == used
            assert float(residuals[i]) == pytest.approx(residual, rel=1e-6)
        assert calls == len(block_sizes) == int(iterations.max()) and sum(block_sizes) == int(iterations.sum())
    assert len(set(iterations.tolist())) > 1  # the rows did stop at different iterations
    # run to rounding level the rows are the dense solution
    X, residuals, _, _ = batched_conjugate_gradient(mvp, B, 4 * policy.n, 1e-13)
    torch.testing.assert_close(X, torch.linalg.solve(F, B.T).T, rtol=1e-9, atol=1e-11)
    assert (residuals <= 1e-13 * B.norm(dim=1) * 1.0001).all()


def test_batched_cg_stops_each_row_on_its_own():
    """Rows converge, break down or never start independently; finished rows are frozen and not multiplied."""
    n = 8
    eig = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, -1.0], dtype=DTYPE)
    A = torch.diag(eig)
    B = torch.zeros(5, n, dtype=DTYPE)
    B[0, 0] = 2.0  # one eigenvector: exact after 1 product
    B[1, :3] = torch.tensor([1.0, -1.0, 2.0])  # three eigenvalues: exact after 3
    B[2, :7] = 1.0  # seven eigenvalues: needs all 7
    B[3, 7] = 1.0  # negative curvature: breaks down at the first product, x stays 0
    # row 4 stays zero: never started
    seen = []

    def mvp_block(V):
        seen.append(V.clone())
        return V @ A

    X, residuals, iterations, calls = batched_conjugate_gradient(mvp_block, B, iters=20, tol=1e-12)
    assert iterations.tolist() == [1, 3, 7, 1, 0] and calls == 7
    assert [len(v) for v in seen] == [4, 2, 2, 1, 1, 1, 1]  # finished rows leave the block
    exact = B[:3, :7] / eig[:7]
    torch.testing.assert_close(X[:3, :7], exact, rtol=1e-10, atol=1e-12)
    assert not X[3].any() and not X[4].any()
    assert float(residuals[3]) == pytest.approx(1.0) and float(residuals[4]) == 0.0
    # each row is exactly the row solved alone (the converged rows did not move afterwards)
    for i in range(5):
        x, residual, used = conjugate_gradient(lambda v: A @ v, B[i], 20, 1e-12)
        torch.testing.assert_close(X[i], x, rtol=1e-12, atol=1e-14)
        assert used == int(iterations[i])
    # a non-finite right-hand side is not started and does not touch the others
    B[4, 0] = float("nan")
    X2, residuals2, iterations2, _ = batched_conjugate_gradient(lambda V: V @ A, B, iters=20, tol=1e-12)
    assert int(iterations2[4]) == 0 and not X2[4].any() and torch.isnan(residuals2[4])
    torch.testing.assert_close(X2[:4], X[:4])
    with pytest.raises(ValueError, match="block"):
        batched_conjugate_gradient(lambda V: V, torch.ones(3))
    with pytest.raises(ValueError, match="shape"):
        batched_conjugate_gradient(lambda V: V[:1], torch.ones(2, 3))


def test_batched_cg_in_float32_tracks_float64_sequential_solves():
    g = torch.Generator().manual_seed(6)
    n = 30
    Q, _ = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=DTYPE))
    A = Q @ torch.diag(torch.logspace(-1, 1, n, dtype=DTYPE)) @ Q.T
    B = torch.randn(3, n, generator=g, dtype=DTYPE)
    X32, _, iterations, _ = batched_conjugate_gradient(lambda V: V @ A.float(), B.float(), iters=10)
    for i in range(3):
        x64, _, used = conjugate_gradient(lambda v: A @ v, B[i], 10)
        torch.testing.assert_close(X32[i].double(), x64, rtol=1e-4, atol=1e-5)
        assert used == int(iterations[i]) == 10


# ---------------------------------------------------------------------------------------------
# closed-form score Jacobian of linear layers
# ---------------------------------------------------------------------------------------------
def _tiny_mlp_score_pieces(policy):
    """Inputs H and per-sample deltas d log pi_k / d z_k of _TinyPolicy's two linear layers."""
    params = policy.params.clone().requires_grad_(True)
    w1, b1, w2, b2 = (c.view(s) for c, s in zip(params.split([math.prod(s) for s in policy.shapes]), policy.shapes))
    z1 = policy.obs @ w1.T + b1
    h1 = torch.tanh(z1)
    z2 = h1 @ w2.T + b2
    if policy.kind == "categorical":
        dist = torch.distributions.Categorical(logits=z2)
    else:
        mean, log_std = z2.chunk(2, -1)
        dist = torch.distributions.Independent(torch.distributions.Normal(mean, log_std.exp()), 1)
    d1, d2 = torch.autograd.grad(dist.log_prob(policy.actions).sum(), [z1, z2])  # one backward: every sample
    return [policy.obs, h1.detach()], [d1, d2]


@pytest.mark.parametrize("kind", ["categorical", "gaussian"])
def test_linear_score_jacobian_equals_autograd_jacobian_and_dense_fisher(kind):
    policy = _TinyPolicy(kind)
    inputs, deltas = _tiny_mlp_score_pieces(policy)
    segments = [(0, "weight"), (0, "bias"), (1, "weight"), (1, "bias")]  # _TinyPolicy's flat layout
    jac = LinearScoreJacobian(inputs, deltas, segments)
    J = torch.autograd.functional.jacobian(policy.log_prob, policy.params)  # [N, n]
    assert jac.num_params == policy.n and jac.num_samples == J.shape[0]
    g = torch.Generator().manual_seed(7)
    V = torch.randn(3, policy.n, generator=g, dtype=DTYPE)
    S = torch.randn(J.shape[0], 3, generator=g, dtype=DTYPE)
    torch.testing.assert_close(jac.jvp(V), J @ V.T, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(jac.jvp(V[0]), J @ V[0], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(jac.vjp(S), S.T @ J, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(jac.vjp(S[:, 0]), J.T @ S[:, 0], rtol=1e-10, atol=1e-12)
    F = J.T @ J / J.shape[0] + 0.1 * torch.eye(policy.n, dtype=DTYPE)
    product = jac.fisher_product(damping=0.1)
    torch.testing.assert_close(product(V), V @ F, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(product(V[1]), F @ V[1], rtol=1e-10, atol=1e-12)
    # and so is the autograd product it replaces
    params = policy.params.clone().requires_grad_(True)
    mvp = make_fisher_vector_product(policy.log_prob(params), params, damping=0.1)
    torch.testing.assert_close(product(V), mvp(V), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("blocks", [1, 3, 8])
def test_linear_score_gram_is_the_explicit_j_jt(blocks):
    """K = J J^T from the layer pieces, against J formed explicitly; weight-only and bias-only layers too."""
    g = torch.Generator().manual_seed(9)
    N = 13  # not a multiple of the tiling
    H = [torch.randn(N, 4, generator=g, dtype=DTYPE), torch.randn(N, 2, generator=g, dtype=DTYPE)]
    D = [torch.randn(N, 3, generator=g, dtype=DTYPE), torch.randn(N, 5, generator=g, dtype=DTYPE)]
    for segments in ([(0, "weight"), (0, "bias"), (1, "weight"), (1, "bias")], [(1, "bias"), (0, "weight")]):
        jac = LinearScoreJacobian(H, D, segments)
        J = jac.vjp(torch.eye(N, dtype=DTYPE))  # row k: the score of sample k
        torch.testing.assert_close(jac.gram(blocks), J @ J.T, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="blocks"):
        jac.gram(0)


def test_damped_solve_makes_the_parameter_space_iterates():
    """CG in sample space against batched_conjugate_gradient on the explicit M = a J^T J + c I: the same
    solutions, iterations and residuals after every iteration count, rows in and out of J's row
    space, a zero and a non-finite row; the dense solve at convergence."""
    g = torch.Generator().manual_seed(10)
    N = 40
    H = [torch.randn(N, 4, generator=g, dtype=DTYPE), torch.randn(N, 6, generator=g, dtype=DTYPE)]
    D = [torch.randn(N, 6, generator=g, dtype=DTYPE), torch.randn(N, 3, generator=g, dtype=DTYPE)]
    jac = LinearScoreJacobian(H, D, [(0, "weight"), (0, "bias"), (1, "weight"), (1, "bias")])
    J = jac.vjp(torch.eye(N, dtype=DTYPE))
    n = jac.num_params  # 51 > N: J^T J is singular, M is not
    scale, shift = 1.0 / N, 0.05
    M = scale * J.T @ J + shift * torch.eye(n, dtype=DTYPE)
    B = torch.randn(5, n, generator=g, dtype=DTYPE)
    B[1] = torch.randn(N, generator=g, dtype=DTYPE) @ J / N  # a policy gradient J^T w
    B[3] = 0.0  # never started
    B[4, 2] = float("inf")  # not started, and must not spoil the other rows
    # Tolerance: while the residuals are far above rounding, the same iterates to float64 rounding
    # (rtol 1e-8). Run to convergence, both lose orthogonality differently (as two parameter-space
    # runs of other summation orders would): compare them with the dense solve instead.
    for iters in (1, 4, 9):
        ref = batched_conjugate_gradient(lambda V: V @ M, B, iters, 1e-10)
        got = jac.damped_solve(B, scale, shift, iters, 1e-10)
        torch.testing.assert_close(got.solution[:4], ref.solution[:4], rtol=1e-8, atol=1e-12)
        assert not got.solution[4].any() and torch.isnan(got.residual_norms[4])
        assert got.iterations.tolist() == ref.iterations.tolist() == [iters, iters, iters, 0, 0]
        torch.testing.assert_close(got.residual_norms[:4], ref.residual_norms[:4], rtol=1e-8, atol=1e-14)
    got = jac.damped_solve(B, scale, shift, 200, 1e-9)
    rows = [0, 1, 2]
    dense = torch.linalg.solve(M, B[rows].T).T  # relative error <= cond(M) (~100 here) x the residual's 1e-9
    assert ((got.solution[rows] - dense).norm(dim=1) <= 1e-6 * dense.norm(dim=1)).all()
    assert (got.residual_norms[rows] <= 1e-9 * B[rows].norm(dim=1) * 1.0001).all()
    with pytest.raises(ValueError, match="B must be"):
        jac.damped_solve(B[:, :-1], scale, shift)


def test_linear_score_jacobian_layouts_and_bad_input():
    g = torch.Generator().manual_seed(8)
    N = 6
    H = [torch.randn(N, 4, generator=g, dtype=DTYPE), torch.randn(N, 2, generator=g, dtype=DTYPE)]
    D = [torch.randn(N, 3, generator=g, dtype=DTYPE), torch.randn(N, 5, generator=g, dtype=DTYPE)]
    # explicit per-sample scores of each piece: weights delta h^T (row-major), biases delta
    piece = {
        (0, "weight"): (D[0][:, :, None] * H[0][:, None, :]).reshape(N, -1),
        (0, "bias"): D[0],
        (1, "weight"): (D[1][:, :, None] * H[1][:, None, :]).reshape(N, -1),  # out > in: the other branch
        (1, "bias"): D[1],
    }
    for segments in ([(1, "weight"), (0, "bias"), (0, "weight")], [(0, "weight"), (1, "weight"), (1, "bias")]):
        jac = LinearScoreJacobian(H, D, segments)
        J = torch.cat([piece[s] for s in segments], 1)
        V = torch.randn(2, J.shape[1], generator=g, dtype=DTYPE)
        S = torch.randn(N, 2, generator=g, dtype=DTYPE)
        torch.testing.assert_close(jac.jvp(V), J @ V.T, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(jac.vjp(S), S.T @ J, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="segment"):
        LinearScoreJacobian(H, D, [(2, "weight")])
    with pytest.raises(ValueError, match="segment"):
        LinearScoreJacobian(H, D, [(0, "scale")])
    with pytest.raises(ValueError, match="layer 1"):
        LinearScoreJacobian(H, [D[0], D[1][:3]], [(0, "bias")])
    with pytest.raises(ValueError, match="one delta per layer"):
        LinearScoreJacobian(H, D[:1], [(0, "bias")])
    jac = LinearScoreJacobian(H, D, [(0, "bias")])
    with pytest.raises(ValueError, match="parameters"):
        jac.jvp(torch.ones(2, 4, dtype=DTYPE))
    with pytest.raises(ValueError, match="S must be"):
        jac.vjp(torch.ones(5, 1, dtype=DTYPE))
    with pytest.raises(ValueError, match="damping"):
        jac.fisher_product(float("nan"))


# ---------------------------------------------------------------------------------------------
# NCR direction (Eq. 6-9) against a dense solve
# ---------------------------------------------------------------------------------------------
def _dense_ncr(G, F, xi, psi1, psi2, v0, rng):
    """Dense Eq. 8-9: explicit M^{-1}, scipy on the simplex for lambda, torch.linalg.solve for d."""
    n = G.shape[1]
    M = psi1 * F + psi2 * torch.eye(n, dtype=DTYPE)
    XG = xi[:, None] * G  # rows xi_i g_i
    minv_xg = torch.linalg.solve(M, XG.T)  # [n, m]
    K = (XG @ minv_xg).numpy()
    b = (psi2 * v0 @ minv_xg).numpy()
    lam = torch.tensor(_slsqp_reference(K, b, rng, restarts=6))
    d = torch.linalg.solve(M, lam @ XG + psi2 * v0)
    return d, lam, np.linalg.eigvalsh(K).min()


def _eq6_primal(G, F, xi, psi1, psi2, v0, d):
    return (xi * (G @ d)).min() - psi1 / 2 * d @ F @ d - psi2 / 2 * (d - v0) @ (d - v0)


@pytest.mark.parametrize(
    "psi1, psi2, custom_v0", [(1.0, 0.0, False), (1.0, 0.5, False), (0.7, 2.0, True), (0.0, 1.0, False)]
)
def test_ncr_direction_equals_dense_solve(psi1, psi2, custom_v0):
    rng = np.random.default_rng(3)
    policy, F, mvp = _damped_score_fisher(damping=0.05)
    # three surrogate gradients J^T A_i / N from random advantages
    J = torch.autograd.functional.jacobian(policy.log_prob, policy.params)
    G = (torch.tensor(rng.standard_normal((3, J.shape[0]))) @ J) / J.shape[0]
    xi = torch.tensor([1.0, 2.0, 0.5], dtype=DTYPE)
    v0 = torch.tensor(rng.standard_normal(policy.n)) * 0.1 if custom_v0 else (xi / xi.sum()) @ G
    d, lam, info = ncr_direction(
        G, mvp, xi, psi1, psi2, v0=v0 if custom_v0 else None, cg_iters=4 * policy.n, cg_tol=1e-14
    )
    d_ref, lam_ref, min_eig = _dense_ncr(G, F, xi, psi1, psi2, v0, rng)
    torch.testing.assert_close(d, d_ref, rtol=1e-5, atol=1e-7)
    if min_eig > 1e-6:
        torch.testing.assert_close(lam, lam_ref, rtol=0, atol=1e-4)
    # strong duality: the Eq. 6 objective at d* equals the optimal dual value
    primal = _eq6_primal(G, F, xi, psi1, psi2, v0, d)
    assert float(primal) == pytest.approx(float(info["dual_value"]), rel=1e-6, abs=1e-10)
    # and d* is the maximiser of the (concave) Eq. 6 objective: no random perturbation beats it
    for _ in range(50):
        delta = torch.randn(policy.n, dtype=DTYPE) * d.norm() * 0.05
        assert _eq6_primal(G, F, xi, psi1, psi2, v0, d + delta) <= primal + 1e-12
    solves = 0 if psi1 == 0 else 3 + int(custom_v0 and psi2 > 0)
    assert len(info["cg_iterations"]) == solves
    assert info["num_mvp"] == int(info["cg_iterations"].sum())
    # the solves share one block product per CG iteration
    assert info["num_mvp_calls"] == (int(info["cg_iterations"].max()) if solves else 0)


@pytest.mark.parametrize("psi2", [0.0, 0.3])
def test_ncr_direction_equalises_weighted_gain_on_active_objectives(psi2):
    """KKT: xi_i g_i^T d* = mu for lambda_i > 0 and >= mu for lambda_i = 0, with or without psi2."""
    g = torch.Generator().manual_seed(4)
    n, m = 6, 4
    B = torch.randn(n, n, generator=g, dtype=DTYPE)
    F = B @ B.T / n + 0.1 * torch.eye(n, dtype=DTYPE)
    inactive_seen = 0
    for _ in range(60):
        G = torch.randn(m, n, generator=g, dtype=DTYPE)
        G[3] = G[0] + 0.5 * G[1] + 0.3 * torch.randn(n, generator=g, dtype=DTYPE)  # often dominated
        xi = torch.rand(m, generator=g, dtype=DTYPE) + 0.5
        d, lam, info = ncr_direction(G, lambda V: V @ F, xi, 1.0, psi2, cg_iters=50, cg_tol=1e-14)
        gain = xi * (G @ d)
        torch.testing.assert_close(info["weighted_gain"], gain)
        active = lam > 1e-8
        mu = gain[active].mean()
        assert (gain[active] - mu).abs().max() < 1e-8 * (1 + mu.abs())
        assert (gain[~active] >= mu - 1e-8 * (1 + mu.abs())).all()
        if psi2 == 0:  # min-norm point in the M^{-1} metric: the common gain is d*^T M d* >= 0
            assert float(mu) == pytest.approx(float(d @ F @ d), rel=1e-8)
        inactive_seen += int((~active).any())
    assert inactive_seen > 0  # the ">= mu off the support" branch was exercised


def test_ncr_direction_rejects_bad_arguments():
    G = torch.randn(2, 3)
    with pytest.raises(ValueError, match="psi1"):
        ncr_direction(G, lambda v: v, psi1=0.0, psi2=0.0)
    with pytest.raises(ValueError, match="xi"):
        ncr_direction(G, lambda v: v, xi=torch.tensor([1.0, -1.0]))
    with pytest.raises(ValueError, match="grads"):
        ncr_direction(torch.randn(3), lambda v: v)
    with pytest.raises(ValueError, match="v0"):
        ncr_direction(G, lambda v: v, psi2=1.0, v0=torch.zeros(5))


# ---------------------------------------------------------------------------------------------
# KL-bounded step, natural gradient, line search, cosines
# ---------------------------------------------------------------------------------------------
def test_kl_step_scale_makes_quadratic_model_equal_bound():
    g = torch.Generator().manual_seed(5)
    B = torch.randn(5, 5, generator=g, dtype=DTYPE)
    F = B @ B.T + 0.1 * torch.eye(5, dtype=DTYPE)
    d = torch.randn(5, generator=g, dtype=DTYPE)
    step = kl_bounded_step(d, lambda v: F @ v, max_kl=0.02)
    assert float(0.5 * step.step @ F @ step.step) == pytest.approx(0.02, rel=1e-12)
    assert step.step_size == pytest.approx(math.sqrt(2 * 0.02 / float(d @ F @ d)))
    assert math.isnan(float(kl_step_scale(0.0, 0.01)))
    assert math.isnan(float(kl_step_scale(-1.0, 0.01)))
    assert math.isnan(float(kl_step_scale(float("inf"), 0.01)))


def test_natural_gradient_step_is_scaled_inverse_fisher_gradient():
    g = torch.Generator().manual_seed(6)
    B = torch.randn(8, 8, generator=g, dtype=DTYPE)
    F = B @ B.T + 0.5 * torch.eye(8, dtype=DTYPE)
    grad = torch.randn(8, generator=g, dtype=DTYPE)
    step = natural_gradient_step(grad, lambda v: F @ v, max_kl=0.01, cg_iters=30, cg_tol=1e-14)
    nat = torch.linalg.solve(F, grad)
    torch.testing.assert_close(step.step, math.sqrt(2 * 0.01 / float(nat @ grad)) * nat, rtol=1e-8, atol=1e-10)
    assert step.cg_iterations <= 30 and step.cg_residual < 1e-10


def test_backtracking_line_search_accepts_first_safe_fraction():
    calls = []

    def evaluate(step):  # KL grows with the step, improvement is linear: only fraction <= 1/4 is safe
        calls.append(float(step[0]))
        return float(step[0]), float(step[0]) ** 2

    result = backtracking_line_search(evaluate, torch.tensor([1.0]), max_kl=0.1, decay=0.5, max_steps=10)
    assert result.accepted and result.step_fraction == 0.25 and result.num_evaluations == 3
    assert calls == [1.0, 0.5, 0.25] and result.kl == pytest.approx(0.0625)
    # the expected-improvement test rejects steps that improve too little
    result = backtracking_line_search(
        lambda s: (0.1 * float(s[0]), 0.0), torch.tensor([1.0]), 0.1, expected_improvement=1.0, accept_ratio=0.5
    )
    assert not result.accepted and result.step_fraction == 0.0 and result.num_evaluations == 10
    # non-finite or non-improving evaluations are never accepted
    for bad in [(float("nan"), 0.0), (1.0, float("nan")), (0.0, 0.0), (-1.0, 0.0)]:
        assert not backtracking_line_search(lambda s, bad=bad: bad, torch.ones(1), 0.1, max_steps=3).accepted


def test_gradient_cosine_matrix():
    g = torch.Generator().manual_seed(7)
    G = torch.randn(4, 9, generator=g, dtype=DTYPE)
    G[2] = 0
    C = gradient_cosine_matrix(G)
    for i, j in itertools.product(range(4), repeat=2):
        expected = 0.0 if 2 in (i, j) else float(torch.nn.functional.cosine_similarity(G[i], G[j], dim=0))
        assert float(C[i, j]) == pytest.approx(expected, abs=1e-12)
    assert gradient_cosine_matrix(G[:1], G).shape == (1, 4)
