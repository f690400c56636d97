"""Tests of NCRPGUpdater / NaturalGradientUpdater on real TorchRL actors.

Independent references: the per-sample score of a linear-softmax policy in closed form
(``d log pi(a|s) = (e_a - p) s^T``), dense Fisher matrices, scipy SLSQP on the simplex, and
``torch.distributions.kl_divergence`` on the actor's distributions before and after a step.
"""
import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize
from tensordict import TensorDict
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal
from torchrl.modules import OneHotCategorical as TorchRLOneHotCategorical

from dsmop_torchrl.modules.networks import make_actor
from dsmop_torchrl.objectives.functional import conjugate_gradient, make_fisher_vector_product, solve_simplex_qp
from dsmop_torchrl.objectives.ncrpg import NCRPGUpdater
from dsmop_torchrl.objectives.trpo import NaturalGradientUpdater, SkipReason

torch.set_num_threads(1)
OBS, ACTIONS = 3, 4


def _linear_actor(seed=0, obs_dim=OBS, num_actions=ACTIONS):
    torch.manual_seed(seed)
    net = TensorDictModule(torch.nn.Linear(obs_dim, num_actions), in_keys=["observation"], out_keys=["logits"])
    return ProbabilisticActor(
        net,
        in_keys=["logits"],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,  # sample actions, as a collector does
    )


def _one_hot_actor(seed=0):
    """A linear actor over TorchRL's OneHotCategorical, as the recipes build theirs (one-hot actions)."""
    torch.manual_seed(seed)
    net = TensorDictModule(torch.nn.Linear(OBS, ACTIONS), in_keys=["observation"], out_keys=["logits"])
    return ProbabilisticActor(net, in_keys=["logits"], distribution_class=TorchRLOneHotCategorical, return_log_prob=True,
                              default_interaction_type=InteractionType.RANDOM)


def _gaussian_actor(seed=0, distribution_class=torch.distributions.Normal, distribution_kwargs=None):
    torch.manual_seed(seed)
    net = TensorDictModule(
        torch.nn.Sequential(MLP(in_features=OBS, out_features=4, num_cells=[16]), NormalParamExtractor()),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    return ProbabilisticActor(
        net,
        in_keys=["loc", "scale"],
        distribution_class=distribution_class,
        distribution_kwargs=distribution_kwargs,
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )


def _batch(actor, n=512, seed=1, heads=4):
    """Samples actions from the actor; advantages: head h rewards action h (last head = cost of action 3)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        batch = actor(TensorDict({"observation": torch.randn(n, OBS, generator=g)}, [n]))
    a = batch["action"]
    if a.dtype == torch.long:
        adv = torch.stack([(a == h % ACTIONS).float() for h in range(heads - 1)] + [(a == 3).float()], -1)
    else:  # continuous: objective heads like large first / second action coordinates, cost dislikes the sum
        adv = torch.stack([a[:, 0], a[:, 1], -a.abs().sum(-1), a.sum(-1)], -1)
    batch["advantage"] = adv + 0.1 * torch.randn(adv.shape, generator=g)
    return batch


def _params(actor):
    return torch.cat([p.detach().reshape(-1).clone() for p in actor.parameters()])


def _mean_kl(old_dist, actor, batch):
    with torch.no_grad():
        new = actor.get_dist(batch.select("observation").copy())
        kl = torch.distributions.kl_divergence(old_dist, new)
    return float(kl.reshape(batch.shape[0], -1).sum(-1).mean())


def _dist(actor, batch):
    with torch.no_grad():
        return actor.get_dist(batch.select("observation").copy())


def _linear_softmax_reference(actor, batch, damping):
    """Closed-form per-sample scores J [N, n] and the damped empirical Fisher of Eq. 5."""
    linear = actor.module[0].module
    obs, a = batch["observation"], batch["action"]
    with torch.no_grad():
        p = torch.softmax(linear(obs), -1)
    e = torch.nn.functional.one_hot(a, ACTIONS).float() - p  # d log pi / d logits
    J = torch.cat([(e[:, :, None] * obs[:, None, :]).reshape(len(a), -1), e], 1).double()  # weight then bias
    F = J.T @ J / len(a) + damping * torch.eye(J.shape[1], dtype=torch.float64)
    return J, F


def _slsqp_simplex(K, b):
    m = len(b)
    res = minimize(
        lambda x: 0.5 * x @ K @ x + b @ x,
        np.full(m, 1.0 / m),
        jac=lambda x: K @ x + b,
        bounds=[(0, 1)] * m,
        constraints=[{"type": "eq", "fun": lambda x: x.sum() - 1}],
        method="SLSQP",
        options={"ftol": 1e-15},
    )
    return torch.tensor(res.x)


def _assert_parallel(delta, direction, cos=0.9999):
    c = float(torch.nn.functional.cosine_similarity(delta.double(), direction.double(), dim=0))
    assert c > cos, f"applied step not along the reference direction (cosine {c:.6f})"


def _dense_ncr_reference(G, F, xi, psi1, psi2):
    """Eq. 6-9 by dense solves and SLSQP on the simplex: (lambda*, d*) for objective gradients G [m, n]."""
    XG = xi.double()[:, None] * G
    M = psi1 * F + psi2 * torch.eye(F.shape[0], dtype=torch.float64)
    v0 = (xi.double() / xi.sum()) @ G
    minv = torch.linalg.solve(M, XG.T)
    lam_ref = _slsqp_simplex((XG @ minv).numpy(), (psi2 * v0 @ minv).numpy())
    return lam_ref, torch.linalg.solve(M, lam_ref @ XG + psi2 * v0)


# ---------------------------------------------------------------------------------------------
def test_ncr_step_equals_dense_reference_on_linear_softmax_policy():
    actor = _linear_actor()
    batch = _batch(actor)
    max_kl, damping, psi1, psi2 = 0.01, 0.01, 1.0, 0.2
    xi = torch.tensor([1.0, 0.5, 2.0])
    updater = NCRPGUpdater(
        actor, xi=xi, psi1=psi1, psi2=psi2, max_kl=max_kl, cg_damping=damping, cg_iters=60, normalize_advantage=False
    )
    J, F = _linear_softmax_reference(actor, batch, damping)
    G = (batch["advantage"][:, :3].double().T @ J) / len(J)  # ratio = 1 at the behaviour policy
    lam_ref, d_ref = _dense_ncr_reference(G, F, xi, psi1, psi2)
    beta_ref = math.sqrt(2 * max_kl / float(d_ref @ F @ d_ref))

    before, old = _params(actor), _dist(actor, batch)
    info = updater(batch)
    assert int(info["skip_reason"]) == 0 and bool(info["accepted"]) and int(info["branch"]) == 0
    torch.testing.assert_close(info["lambda"].double(), lam_ref, atol=1e-4, rtol=0)
    delta = _params(actor) - before
    _assert_parallel(delta, d_ref)
    fraction = updater.line_search_decay ** (int(info["line_search_steps"]) - 1)
    assert float(delta.norm()) == pytest.approx(fraction * beta_ref * float(d_ref.norm()), rel=1e-3)
    assert float(info["step_size"]) == pytest.approx(fraction * beta_ref, rel=1e-3)
    kl = _mean_kl(old, actor, batch)
    assert kl <= max_kl and float(info["kl"]) == pytest.approx(kl, rel=1e-4)
    # reported diagnostics are consistent with the reference quantities
    torch.testing.assert_close(info["weighted_gain"].double(), xi.double() * (G @ d_ref), rtol=1e-3, atol=1e-6)
    cos = torch.nn.functional.cosine_similarity(G[:, None], G[None], dim=-1)
    torch.testing.assert_close(info["grad_cosine"].double(), cos, atol=1e-5, rtol=0)
    assert int(info["num_fvp"]) == int(info["cg_iterations"]) + 1  # 3 CG solves + one for d^T F d
    # the line search target is the lambda*-weighted surrogate (raw = scaled here: no normalisation)
    weights = info["lambda"] * xi
    assert float(info["target_improvement"]) == pytest.approx(float(weights @ info["objective_improvement"]), rel=1e-4)
    assert float(info["expected_improvement"]) == pytest.approx(
        float(fraction**-1 * (weights.double() @ (G @ delta.double()))), rel=1e-3
    )


def test_rectification_step_is_natural_cost_descent_and_lowers_cost_surrogate():
    actor = _linear_actor(seed=2)
    batch = _batch(actor, seed=3)
    damping = 0.01
    updater = NCRPGUpdater(actor, max_kl=0.005, cg_damping=damping, cg_iters=60, normalize_advantage=False)
    J, F = _linear_softmax_reference(actor, batch, damping)
    cost_grad = (batch["advantage"][:, 3].double() @ J) / len(J)
    before = _params(actor)
    info = updater(batch, rectify=0)
    assert int(info["branch"]) == 1 and int(info["rectified_index"]) == 0 and bool(info["accepted"])
    assert info["lambda"].abs().sum() == 0
    _assert_parallel(_params(actor) - before, -torch.linalg.solve(F, cost_grad))
    # independent measurement of the cost surrogate E[ratio * A_cost] before (= mean A) and after
    with torch.no_grad():
        new_log_prob = actor.get_dist(batch.select("observation").copy()).log_prob(batch["action"])
    ratio = torch.exp(new_log_prob - batch["action_log_prob"])
    change = float((ratio * batch["advantage"][:, 3]).mean() - batch["advantage"][:, 3].mean())
    assert change < 0
    assert float(info["cost_improvement"][0]) == pytest.approx(change, rel=1e-4)
    assert updater.state_dict()["num_rectified"] == 1


@pytest.mark.parametrize("actor_kind", ["categorical", "gaussian"])
@pytest.mark.parametrize("rectify", [None, 0])
def test_applied_step_keeps_measured_kl_within_bound(actor_kind, rectify):
    actor = _linear_actor(seed=4) if actor_kind == "categorical" else _gaussian_actor(seed=4)
    batch = _batch(actor, seed=5)
    updater = NCRPGUpdater(actor, max_kl=0.003, psi2=0.05)
    old = _dist(actor, batch)
    info = updater(batch, rectify=rectify)
    assert bool(info["accepted"])
    kl = _mean_kl(old, actor, batch)
    assert 0 < kl <= 0.003
    assert float(info["kl"]) == pytest.approx(kl, rel=1e-4)
    assert torch.isfinite(info["objective_improvement"]).all()


def test_surrogate_gradients_use_the_importance_ratio_off_policy():
    """After one step the batch is off-policy (ratio != 1): gradients must be those of E[ratio * A_i]."""
    actor = _linear_actor(seed=20)
    batch = _batch(actor, seed=21)
    updater = NCRPGUpdater(actor, normalize_advantage=False, max_kl=0.05)
    assert bool(updater(batch)["accepted"])
    ctx = updater._prepare(batch, updater.objective_heads + updater.cost_heads)
    params = list(actor.parameters())
    log_prob = actor.get_dist(batch.select("observation").copy()).log_prob(batch["action"])
    ratio = torch.exp(log_prob - batch["action_log_prob"])
    assert (ratio.detach() - 1).abs().max() > 0.05
    for head in range(4):
        surrogate = (ratio * batch["advantage"][:, head]).mean()
        expected = torch.cat([g.reshape(-1) for g in torch.autograd.grad(surrogate, params, retain_graph=True)])
        torch.testing.assert_close(ctx.grads[head], expected, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(ctx.surrogate0, (ratio.detach()[:, None] * batch["advantage"]).mean(0))


def test_natural_gradient_updater_matches_dense_npg_and_sign():
    damping = 0.01
    for maximize in (True, False):
        actor = _linear_actor(seed=6)
        batch = _batch(actor, seed=7)
        batch["reward_advantage"] = batch["advantage"][:, 1:2]  # [N, 1] scalar advantage
        updater = NaturalGradientUpdater(
            actor, maximize=maximize, max_kl=0.01, cg_damping=damping, cg_iters=60, normalize_advantage=False
        )
        updater.set_keys(advantage="reward_advantage")
        J, F = _linear_softmax_reference(actor, batch, damping)
        grad = (batch["reward_advantage"][:, 0].double() @ J) / len(J)
        before, old = _params(actor), _dist(actor, batch)
        info = updater(batch)
        assert bool(info["accepted"]) and _mean_kl(old, actor, batch) <= 0.01
        sign = 1.0 if maximize else -1.0
        _assert_parallel(_params(actor) - before, sign * torch.linalg.solve(F, grad))
        assert sign * float(info["head_improvement"][0]) > 0
        assert int(info["num_fvp"]) == int(info["cg_iterations"]) + 1
    # a head index into a [N, H] advantage gives the same step as the scalar column
    a1, a2 = _linear_actor(seed=8), _linear_actor(seed=8)
    batch = _batch(a1, seed=9)
    batch["scalar"] = batch["advantage"][:, 2]
    NaturalGradientUpdater(a1, advantage_head=2)(batch)
    scalar = NaturalGradientUpdater(a2)
    scalar.set_keys(advantage="scalar")
    scalar(batch)
    torch.testing.assert_close(_params(a1), _params(a2))


# ---------------------------------------------------------------------------------------------
# batched solves and the closed-form Fisher give the update of the sequential algorithm
# ---------------------------------------------------------------------------------------------
def _categorical_mlp(seed=0, make_body=None):
    torch.manual_seed(seed)
    body = MLP(in_features=OBS, out_features=ACTIONS, num_cells=[16, 16]) if make_body is None else make_body()
    return ProbabilisticActor(
        TensorDictModule(body, in_keys=["observation"], out_keys=["logits"]),
        in_keys=["logits"],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )


class _TiedWeight(torch.nn.Module):
    """A linear layer whose weight is used a second time outside the layer: no closed form."""

    def __init__(self):
        super().__init__()
        self.linear = torch.nn.Linear(OBS, ACTIONS)

    def forward(self, x):
        return self.linear(x) + 0.5 * torch.nn.functional.linear(x.flip(-1), self.linear.weight)


class _DistOf(torch.nn.Module):
    def __init__(self, actor):
        super().__init__()
        self.actor = actor

    def forward(self, td):
        return self.actor.get_dist(td.copy())


def _sequential_ncr_reference(actor, batch, *, xi, psi1, psi2, max_kl, damping, cg_iters, cg_tol=1e-10,
                              decay=0.5, steps=10):
    """The NCR-PG step before batching, compactly: autograd head gradients and Fisher-vector products,
    the m CG solves one after another (``conjugate_gradient``), then lambda*, d*, beta and the
    backtracking line search on the measured KL. Returns the new flat parameters and diagnostics."""
    wrapper = _DistOf(actor)
    named = [(k, p) for k, p in wrapper.named_parameters() if p.requires_grad]
    flat0 = torch.cat([p.detach().reshape(-1) for _, p in named])

    def dist_at(flat):
        chunks = flat.split([p.numel() for _, p in named])
        params = {k: c.view_as(p) for (k, p), c in zip(named, chunks)}
        return torch.func.functional_call(wrapper, params, (batch.select("observation"),))

    n, m = batch.shape[0], len(xi)
    adv = batch["advantage"]
    adv = (adv - adv.mean(0)) / adv.std(0, correction=0)
    flat = flat0.clone().requires_grad_(True)
    log_prob = dist_at(flat).log_prob(batch["action"])
    ratio = torch.exp(log_prob - batch["action_log_prob"]).detach()
    grads = torch.stack([torch.autograd.grad(log_prob, flat, ratio * a / n, retain_graph=True)[0] for a in adv.T])
    fvp = make_fisher_vector_product(log_prob, flat, damping=damping)
    solves = [conjugate_gradient(lambda v: psi1 * fvp(v) + psi2 * v, g, cg_iters, cg_tol) for g in grads[:m]]
    u = torch.stack([s.solution for s in solves])
    gram = grads[:m] @ u.T
    K = xi[:, None] * xi[None, :] * (gram + gram.T) / 2
    coef = xi / xi.sum()
    b = psi2 * xi * (u @ (coef @ grads[:m]))
    lam = solve_simplex_qp(K, b)
    d = (lam * xi) @ u + psi2 * (coef @ u)
    beta = math.sqrt(2 * max_kl / float(d @ fvp(d).detach()))
    with torch.no_grad():
        old = dist_at(flat0)
        surrogate0 = (ratio[:, None] * adv).mean(0)
        for k in range(steps):
            candidate = flat0 + decay**k * beta * d
            new = dist_at(candidate)
            kl = float(torch.distributions.kl_divergence(old, new).mean())
            surrogate = (torch.exp(new.log_prob(batch["action"]) - batch["action_log_prob"])[:, None] * adv).mean(0)
            if kl <= max_kl and float((lam * xi) @ (surrogate - surrogate0)[:m]) > 0:
                break
    return candidate, {
        "lambda": lam, "kl": kl, "step_size": decay**k * beta, "line_search_steps": k + 1,
        "weighted_gain": xi * (grads[:m] @ d), "cg_residual": max(s.residual_norm for s in solves),
        "cg_iterations": sum(s.iterations for s in solves),
    }


@pytest.mark.parametrize("closed_form", [True, False])
@pytest.mark.parametrize("body", ["mlp", "batch_norm", "tied"])
def test_ncr_update_matches_sequential_solves_on_a_fixed_seed(body, closed_form):
    """Batched CG (closed-form or autograd Fisher) against the sequential algorithm: same new
    parameters and diagnostics to float32 tolerance (parameters: rtol 1e-4, atol 1e-6)."""
    bodies = {
        "mlp": None,  # nn.Linear + Tanh: closed form
        "batch_norm": lambda: torch.nn.Sequential(  # samples interact through the batch statistics: autograd
            torch.nn.Linear(OBS, 16), torch.nn.BatchNorm1d(16), torch.nn.Tanh(), torch.nn.Linear(16, ACTIONS)
        ),
        "tied": _TiedWeight,  # a weight used outside its layer: autograd
    }
    xi, psi1, psi2, max_kl, damping, cg_iters = torch.tensor([1.0, 0.5, 2.0]), 1.0, 0.1, 0.01, 0.05, 10
    # the updater and the reference on identical actors and batches
    actor, ref_actor = (_categorical_mlp(seed=30, make_body=bodies[body]) for _ in range(2))
    batch = _batch(actor, n=400, seed=31)
    ref_batch = batch.clone()
    assert torch.equal(_params(actor), _params(ref_actor))
    updater = NCRPGUpdater(
        actor, xi=xi, psi1=psi1, psi2=psi2, max_kl=max_kl, cg_damping=damping, cg_iters=cg_iters, closed_form=closed_form
    )
    info = updater(batch)
    expected_params, expected = _sequential_ncr_reference(
        ref_actor, ref_batch, xi=xi, psi1=psi1, psi2=psi2, max_kl=max_kl, damping=damping, cg_iters=cg_iters
    )
    assert bool(info["accepted"]) and int(info["skip_reason"]) == 0
    assert bool(info["fisher_closed_form"]) == (closed_form and body == "mlp")
    torch.testing.assert_close(_params(actor), expected_params, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(info["lambda"], expected["lambda"], rtol=0, atol=1e-4)
    torch.testing.assert_close(info["weighted_gain"], expected["weighted_gain"], rtol=1e-3, atol=1e-7)
    assert float(info["kl"]) == pytest.approx(expected["kl"], rel=1e-3)
    assert float(info["step_size"]) == pytest.approx(expected["step_size"], rel=1e-4)
    assert int(info["line_search_steps"]) == expected["line_search_steps"]
    assert int(info["cg_iterations"]) == expected["cg_iterations"] == 3 * cg_iters
    # after 10 iterations the float32 recurrence residual is at rounding level: compare its size only
    assert float(info["cg_residual"]) <= 1e-5 * float(info["lambda"].new_tensor(1.0)) + 10 * expected["cg_residual"]
    # one Fisher product per CG iteration on the [3, n] block, plus one for d^T F d
    assert int(info["num_fvp"]) == 3 * cg_iters + 1 and int(info["num_fvp_calls"]) == cg_iters + 1


def test_closed_form_fisher_applies_to_the_package_actors_and_matches_autograd():
    """The recipe's discrete actor (one-hot int64 actions) takes the closed form; the continuous one
    (a state-independent log-std parameter) falls back to autograd. Both paths give the same step."""
    for kwargs, closed in (({"n_actions": 5}, True), ({"action_dim": 2}, False)):
        steps = []
        for closed_form in (True, False):
            torch.manual_seed(40)
            actor = make_actor((7, 5), hidden=(32, 32), **kwargs)
            g = torch.Generator().manual_seed(41)
            with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
                batch = actor(TensorDict({"observation": torch.randn(300, 7, 5, generator=g)}, [300]))
            batch["advantage"] = torch.randn(300, 4, generator=g)
            before = _params(actor)
            info = NCRPGUpdater(actor, closed_form=closed_form, cg_space="parameter")(batch)
            assert bool(info["accepted"])
            assert bool(info["fisher_closed_form"]) == (closed and closed_form)
            steps.append(_params(actor) - before)
        torch.testing.assert_close(steps[0], steps[1], rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("rectify", [None, 0])
def test_sample_space_cg_gives_the_parameter_space_step(rectify):
    """cg_space="sample" (CG on the Gram matrix J J^T) against "parameter" on the same batch: the same
    iterations, lambda and step up to float32 rounding; no Fisher product is spent on the solves."""
    results = {}
    for space in ("parameter", "sample"):
        torch.manual_seed(42)
        actor = make_actor((7, 5), hidden=(32, 32), n_actions=5)
        g = torch.Generator().manual_seed(43)
        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            batch = actor(TensorDict({"observation": torch.randn(300, 7, 5, generator=g)}, [300]))
        batch["advantage"] = torch.randn(300, 4, generator=g)
        before = _params(actor)
        info = NCRPGUpdater(actor, cg_space=space, cg_iters=10)(batch, rectify=rectify)
        assert bool(info["accepted"]) and bool(info["fisher_closed_form"])
        assert bool(info["cg_sample_space"]) == (space == "sample")
        results[space] = (_params(actor) - before, info)
    (step_p, info_p), (step_s, info_s) = results["parameter"], results["sample"]
    scale = float(step_p.abs().max())
    torch.testing.assert_close(step_s, step_p, rtol=1e-4, atol=1e-4 * scale)
    torch.testing.assert_close(info_s["lambda"], info_p["lambda"], rtol=0, atol=1e-5)
    assert int(info_s["cg_iterations"]) == int(info_p["cg_iterations"]) == (10 if rectify is not None else 30)
    assert int(info_s["line_search_steps"]) == int(info_p["line_search_steps"])
    assert int(info_s["num_fvp"]) == 1  # only d^T F d; the solves made coordinate products
    assert int(info_p["num_fvp"]) == int(info_s["cg_iterations"]) + 1


def test_auto_cg_space_takes_sample_space_only_where_it_costs_less():
    """"auto": NCR-PG's three solves on a wide actor run in sample space; the recipes' 64-64 actor on a
    2048-frame batch, and any single solve there (rectification), stay in parameter space."""

    def run(hidden, n, rectify=None):
        torch.manual_seed(44)
        actor = make_actor((7, 5), hidden=hidden, n_actions=5)
        g = torch.Generator().manual_seed(45)
        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            batch = actor(TensorDict({"observation": torch.randn(n, 7, 5, generator=g)}, [n]))
        batch["advantage"] = torch.randn(n, 4, generator=g)
        return NCRPGUpdater(actor)(batch, rectify=rectify)

    assert bool(run((256, 256), 512)["cg_sample_space"])
    assert not bool(run((64, 64), 2048)["cg_sample_space"])
    assert not bool(run((64, 64), 2048, rectify=0)["cg_sample_space"])
    with pytest.raises(ValueError, match="cg_space"):
        NCRPGUpdater(make_actor((7, 5), n_actions=5), cg_space="gram")


# ---------------------------------------------------------------------------------------------
# safety: bad input never corrupts the policy
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("rectify", [None, 0])
@pytest.mark.parametrize("where", ["advantage", "action_log_prob"])
def test_non_finite_input_skips_step_and_keeps_params(rectify, where):
    actor = _linear_actor(seed=10)
    batch = _batch(actor, seed=11)
    batch[where][7] = float("nan") if where == "action_log_prob" else batch[where][7] * float("inf")
    before = [p.detach().clone() for p in actor.parameters()]
    info = NCRPGUpdater(actor)(batch, rectify=rectify)
    assert int(info["skip_reason"]) == SkipReason.NON_FINITE and not bool(info["accepted"])
    assert float(info["kl"]) == 0 and float(info["step_size"]) == 0
    assert all(torch.equal(p, q) for p, q in zip(actor.parameters(), before))
    info = NaturalGradientUpdater(actor, advantage_head=3, maximize=False)(batch)
    assert int(info["skip_reason"]) == SkipReason.NON_FINITE and not bool(info["accepted"])
    assert all(torch.equal(p, q) for p, q in zip(actor.parameters(), before))


def test_failed_line_search_zero_gradient_and_degenerate_fisher_keep_params(monkeypatch):
    actor = _linear_actor(seed=12)
    batch = _batch(actor, seed=13)
    before = _params(actor)
    # demanding 100x the linear-model improvement can never be met
    info = NCRPGUpdater(actor, accept_ratio=100.0, line_search_steps=4)(batch)
    assert int(info["skip_reason"]) == SkipReason.LINE_SEARCH_FAILED and int(info["line_search_steps"]) == 4
    assert torch.equal(_params(actor), before)
    # constant advantages: zero gradients after normalisation
    flat = batch.clone()
    flat["advantage"] = torch.ones_like(flat["advantage"])  # standardised to zero
    for rectify in (None, 0):
        info = NCRPGUpdater(actor)(flat, rectify=rectify)
        assert int(info["skip_reason"]) == SkipReason.ZERO_GRADIENT
    assert torch.equal(_params(actor), before)
    # a Fisher product that returns nan (degenerate curvature)
    updater = NCRPGUpdater(actor)
    prepare = updater._prepare

    def broken_prepare(*args, **kwargs):
        ctx = prepare(*args, **kwargs)
        ctx.fisher._product = lambda v: torch.full_like(v, float("nan"))
        return ctx

    monkeypatch.setattr(updater, "_prepare", broken_prepare)
    for rectify in (None, 0):
        assert int(updater(batch, rectify=rectify)["skip_reason"]) == SkipReason.DEGENERATE_FISHER
    assert torch.equal(_params(actor), before)
    assert updater.state_dict() == {"num_calls": 2, "num_accepted": 0, "num_rectified": 0}


def test_integer_actions_and_misshaped_log_probs_raise_naming_the_key():
    """Issue 13's probes: these gave an accepted step before; now a ValueError before any work."""
    gaussian = _gaussian_actor(seed=22)
    batch = _batch(gaussian, seed=23)
    truncated = batch.clone()
    truncated["action"] = truncated["action"].round().long()
    before = _params(gaussian)
    for update in (NCRPGUpdater(gaussian), lambda b: NCRPGUpdater(gaussian)(b, rectify=0),
                   NaturalGradientUpdater(gaussian, advantage_head=0)):
        with pytest.raises(ValueError, match="action at key 'action' has dtype torch.int64.*continuous"):
            update(truncated)
    categorical = _linear_actor(seed=24)
    batch = _batch(categorical, seed=25)
    wide = batch.clone()
    wide["action_log_prob"] = torch.stack([wide["action_log_prob"]] * 2, -1)  # [N, 2] where [N] is expected
    with pytest.raises(ValueError, match=r"sample_log_prob at key 'action_log_prob' has shape \(512, 2\)"):
        NCRPGUpdater(categorical)(wide)
    integer = batch.clone()
    integer["action_log_prob"] = integer["action_log_prob"].long()
    with pytest.raises(ValueError, match="sample_log_prob at key 'action_log_prob' must be a float"):
        NCRPGUpdater(categorical)(integer)
    pairs = batch.clone()
    pairs["action"] = torch.stack([pairs["action"]] * 2, -1)  # two indices per sample for a Categorical
    with pytest.raises(ValueError, match=r"action at key 'action'.*shape \(512, 2\)"):
        NaturalGradientUpdater(categorical, advantage_head=1)(pairs)
    renamed = batch.clone().rename_key_("action", "act")
    renamed["act"] = renamed["act"].float()[:, None]  # the message names the renamed key
    updater = NCRPGUpdater(categorical)
    updater.set_keys(action="act")
    with pytest.raises(ValueError, match="action at key 'act'"):
        updater(renamed)
    # off the support, refused on every batch alike (issue 43): float noise on the indices, an index
    # out of range, and, for a one-hot actor, a noisy row and an all-zero row
    noisy = batch.clone()
    noisy["action"] = noisy["action"].double() + 1e-6
    out_of_range = batch.clone()
    out_of_range["action"] = out_of_range["action"].clone()
    out_of_range["action"][0] = 99
    for broken, count in ((noisy, 512), (out_of_range, 1)):
        with pytest.raises(ValueError, match=rf"action at key 'action': {count} of 512 actions are not on the support"):
            NCRPGUpdater(categorical)(broken)
    one_hot = _one_hot_actor(seed=27)
    one_hot_batch = _batch(one_hot, seed=28)
    assert bool(NCRPGUpdater(one_hot)(one_hot_batch)["accepted"])
    for fault in ("noise", "zeros"):
        broken = one_hot_batch.clone()
        broken["action"] = broken["action"].float() + 1e-3 if fault == "noise" else torch.zeros_like(broken["action"])
        broken["action"][1:] = one_hot_batch["action"][1:].to(broken["action"].dtype)  # one bad row
        with pytest.raises(ValueError, match="1 of 512 actions are not on the support of OneHotCategorical"):
            NCRPGUpdater(one_hot)(broken)
    assert torch.equal(_params(gaussian), before)
    # what is right stays accepted: integer indices for a Categorical, float actions with per-dimension
    # log-probs [N, 2] for a Normal without Independent (both are the batches of the other tests)
    assert bool(NCRPGUpdater(categorical)(batch)["accepted"])
    assert bool(NCRPGUpdater(gaussian)(_batch(gaussian, seed=26))["accepted"])


@pytest.mark.parametrize(
    "setting, value",
    [
        ("cg_damping", float("nan")),
        ("cg_damping", -0.1),
        ("cg_damping", float("inf")),
        ("max_kl", 0.0),
        ("max_kl", -0.01),
        ("max_kl", float("nan")),
        ("max_kl", float("inf")),
        ("cg_iters", 0),
        ("cg_iters", 2.5),
        ("cg_iters", True),
        ("cg_tol", float("nan")),
        ("cg_tol", -1e-10),
        ("accept_ratio", float("nan")),
    ],
)
def test_bad_trust_region_settings_raise_at_construction_naming_the_argument(setting, value):
    actor = _linear_actor()
    for cls in (NCRPGUpdater, NaturalGradientUpdater):
        with pytest.raises(ValueError, match=f"^{setting} must be"):
            cls(actor, **{setting: value})


def test_bad_ncr_regularisers_raise_at_construction():
    actor = _linear_actor()
    for psi in ({"psi1": float("nan")}, {"psi2": float("nan")}, {"psi2": -0.1}, {"psi1": 0.0, "psi2": 0.0}):
        with pytest.raises(ValueError, match="psi1 >= 0, psi2 >= 0"):
            NCRPGUpdater(actor, **psi)


# ---------------------------------------------------------------------------------------------
# keys, shapes, state
# ---------------------------------------------------------------------------------------------
def test_keys_defaults_renaming_and_errors():
    actor = _linear_actor()
    updater = NCRPGUpdater(actor)
    assert actor.log_prob_key == "action_log_prob"
    assert updater.tensor_keys.sample_log_prob == "action_log_prob"
    with pytest.raises(ValueError, match="Accepted keys are: \\['advantage', 'action', 'sample_log_prob'\\]"):
        updater.set_keys(advantages="adv")
    batch = _batch(actor)
    renamed = batch.clone().rename_key_("advantage", ("multi", "adv")).rename_key_("action_log_prob", "behaviour_lp")
    with pytest.raises(KeyError, match="'sample_log_prob' entry at key 'action_log_prob'"):
        updater(renamed)
    updater.set_keys(sample_log_prob="behaviour_lp")
    with pytest.raises(KeyError, match="'advantage' entry at key 'advantage'"):
        updater(renamed)
    updater.set_keys(advantage=("multi", "adv"), sample_log_prob="behaviour_lp")
    assert bool(updater(renamed)["accepted"])
    updater.set_keys(sample_log_prob=None)
    assert updater.tensor_keys.sample_log_prob == "action_log_prob"
    with pytest.raises(KeyError, match="in_keys"):
        updater(batch.exclude("observation"))
    with pytest.raises(ValueError, match="out of range"):
        NCRPGUpdater(actor, cost_heads=(7,))(batch)
    with pytest.raises(ValueError, match="rectify"):
        updater(renamed, rectify=1)
    with pytest.raises(ValueError, match="xi"):
        NCRPGUpdater(actor, xi=[1.0, 1.0])
    with pytest.raises(ValueError, match="distinct"):
        NCRPGUpdater(actor, objective_heads=(0, 1), cost_heads=(1,))
    with pytest.raises(ValueError, match="scalar"):
        NaturalGradientUpdater(actor)(batch)


def test_time_dimension_batches_and_state_dict_round_trip():
    actor = _linear_actor(seed=14)
    batch = _batch(actor, n=512, seed=15).reshape(16, 32)  # [N, T] like a collector batch
    updater = NCRPGUpdater(actor)
    batch["logits"] = torch.zeros(16, 32, ACTIONS)  # stale entry: the updater must neither read nor overwrite it
    keys_before = set(batch.keys(True))
    info = updater(batch)
    assert bool(info["accepted"]) and info.batch_size == torch.Size([])
    assert set(batch.keys(True)) == keys_before and not batch["logits"].any()
    state = updater.state_dict()
    assert state == {"num_calls": 1, "num_accepted": 1, "num_rectified": 0}
    other = NCRPGUpdater(actor)
    other.load_state_dict(state)
    assert other.state_dict() == state
    with pytest.raises(KeyError):
        other.load_state_dict({"num_calls": 1})


def test_tanh_normal_actor_uses_closed_form_kl():
    actor = _gaussian_actor(seed=16, distribution_class=TanhNormal)
    batch = _batch(actor, seed=17)
    old = _dist(actor, batch)
    info = NCRPGUpdater(actor, max_kl=0.005)(batch)
    assert bool(info["accepted"]) and float(info["kl"]) == pytest.approx(_mean_kl(old, actor, batch), rel=1e-4)


def test_monte_carlo_kl_for_distribution_without_closed_form():
    actor = _gaussian_actor(seed=18, distribution_class=torch.distributions.StudentT, distribution_kwargs={"df": 5.0})
    batch = _batch(actor, seed=19)
    old = _dist(actor, batch)
    info = NCRPGUpdater(actor, max_kl=0.005)(batch)
    assert bool(info["accepted"]) and 0 < float(info["kl"]) <= 0.005
    # independent estimate with 400 fresh samples per state
    new = _dist(actor, batch)
    a = old.sample((400,))
    kl = float((old.log_prob(a) - new.log_prob(a)).sum(-1).mean())
    assert kl == pytest.approx(float(info["kl"]), rel=0.2) and kl <= 0.006


# ---------------------------------------------------------------------------------------------
# integration: a constrained contextual bandit with conflicting reward and cost
# ---------------------------------------------------------------------------------------------
# five actions, rows: (eff, flow, comf), cost. Action 0 is best on every objective but costly;
# action 1 is safe and good; 2 is safe and poor; 3, 4 are costly and trade flow against comfort.
REWARDS = torch.tensor([[1.0, 1.0, 1.0], [0.8, 0.7, 0.9], [0.2, 0.1, 0.3], [0.0, 0.2, 0.0], [0.5, 0.9, 0.1]])
COSTS = torch.tensor([1.0, 0.0, 0.0, 0.5, 0.8])


def test_constrained_bandit_ends_feasible_with_improved_objectives():
    torch.manual_seed(0)
    contexts = torch.eye(4)
    perms = torch.stack([torch.randperm(5) for _ in range(4)])  # context c shows action k as perms[c, k]
    mlp = MLP(in_features=4, out_features=5, num_cells=[16])
    net = TensorDictModule(mlp, in_keys=["observation"], out_keys=["logits"])
    actor = ProbabilisticActor(
        net,
        in_keys=["logits"],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )
    limit, margin, max_kl = 0.2, 0.05, 0.005  # per step |dJ_cost| <= sqrt(max_kl / 2) = margin

    def expected():
        with torch.no_grad():
            p = actor.get_dist(TensorDict({"observation": contexts}, [4])).probs  # [4, 5]
        rewards, costs = REWARDS[perms], COSTS[perms]  # [4, 5, 3], [4, 5]
        return (p[..., None] * rewards).sum(1).mean(0), (p * costs).sum(1).mean()

    objectives_start, cost_start = expected()
    assert cost_start > limit  # starts infeasible
    updater = NCRPGUpdater(actor, max_kl=max_kl, psi2=0.05)
    branches, kls = [], []
    for it in range(40):
        obs_index = torch.randint(0, 4, (1024,))
        batch = actor(TensorDict({"observation": contexts[obs_index]}, [1024]))
        with torch.no_grad():
            probs = actor.get_dist(batch.select("observation").copy()).probs
        a = batch["action"]
        rewards, costs = REWARDS[perms[obs_index]], COSTS[perms[obs_index]]  # [N, 5, 3], [N, 5]
        baseline = torch.cat([(probs[..., None] * rewards).sum(1), (probs * costs).sum(1, keepdim=True)], -1)
        taken = torch.cat([rewards[torch.arange(1024), a], costs[torch.arange(1024), a, None]], -1)
        batch["advantage"] = taken - baseline
        _, cost_now = expected()
        violated = bool(cost_now > limit - margin)  # inline constraint check with a safety margin
        info = updater(batch, rectify=0 if violated else None)
        branches.append(int(info["branch"]))
        kls.append(float(info["kl"]))
    objectives_end, cost_end = expected()
    assert cost_end <= limit, f"expected cost {cost_end:.3f} above the limit {limit}"
    assert (objectives_end > objectives_start).all(), (objectives_start, objectives_end)
    assert 1 in branches and 0 in branches  # both the rectification and the NCR-PG branch ran
    assert max(kls) <= max_kl


@pytest.mark.parametrize("kwargs, message", [
    ({"xi": "abc"}, "xi must hold 3 positive weights"),
    ({"xi": [1.0, [2.0]]}, "xi must hold 3 positive weights"),
    ({"objective_heads": "012"}, "objective_heads must be a sequence of advantage column indices"),
    ({"objective_heads": (0, 1.5)}, "objective_heads must be a sequence"),
    ({"cost_heads": 3}, "cost_heads must be a sequence"),
    ({"cost_heads": (-1,)}, "cost_heads must be a sequence"),
])
def test_constructor_refuses_wrong_types_by_name(kwargs, message):
    """Issue 43: a clear ValueError naming the argument, not a raw TypeError from torch or int()."""
    with pytest.raises(ValueError, match=message):
        NCRPGUpdater(_linear_actor(seed=30), **kwargs)
    NCRPGUpdater(_linear_actor(seed=30), objective_heads=np.array([0, 1, 2]), cost_heads=[np.int64(3)])  # numpy ints

