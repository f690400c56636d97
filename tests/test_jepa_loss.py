"""JEPALoss (DC-JEPA, Eq. 15-18): hand-computed value, terminal masking, EMA by exactly tau, gradients, joint training."""
import copy
import re

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import HardUpdate, SoftUpdate

from dsmop_torchrl.modules import ActionEncoder, LatentPredictor, SharedStateEncoder, make_value_module
from dsmop_torchrl.objectives.jepa import JEPALoss
from dsmop_torchrl.objectives.value import MultiHeadValueLoss

OBS_SHAPE = (3, 2)
EPS = 1e-6


def make_parts(seed=0):
    torch.manual_seed(seed)
    encoder = SharedStateEncoder(OBS_SHAPE, latent_dim=6, hidden=(8,))
    return encoder, ActionEncoder(5, out_dim=4, hidden=(8,)), LatentPredictor(6, 4, hidden=(8,))


def make_batch(n=10, seed=1, terminal=(2, 7)):
    g = torch.Generator().manual_seed(seed)
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    terminated[list(terminal)] = True
    return TensorDict(
        {
            "observation": torch.randn(n, *OBS_SHAPE, generator=g),
            "action": torch.eye(5, dtype=torch.long)[torch.randint(5, (n,), generator=g)],
            "next": {"observation": torch.randn(n, *OBS_SHAPE, generator=g), "terminated": terminated},
        },
        [n],
    )


def perturb_(module, scale=0.3, seed=4):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


def max_diff(a, b):
    return max((a.get(k) - b.get(k)).abs().max().item() for k in a.keys(True, True))


def unit(x):
    return x / (np.linalg.norm(x, axis=-1, keepdims=True) + EPS)


def test_loss_matches_hand_computation_with_target_encoder():
    encoder, action_encoder, predictor = make_parts()
    loss = JEPALoss(encoder, action_encoder, predictor, jepa_coeff=0.3, eps=EPS)
    SoftUpdate(loss, eps=0.99)
    target_encoder = copy.deepcopy(encoder)  # phi^- == phi at creation
    perturb_(encoder)  # now phi != phi^-: z^- must come from the target copy
    td = make_batch()
    out = loss(td)

    with torch.no_grad():
        z_pred = predictor(encoder(td["observation"]), action_encoder(td["action"].float())).double().numpy()
        z_target = target_encoder(td["next", "observation"]).double().numpy()
        z_online_next = encoder(td["next", "observation"]).double().numpy()
    per_t = ((unit(z_pred) - unit(z_target)) ** 2).sum(-1)
    keep = ~td["next", "terminated"][:, 0].numpy()
    expected = per_t[keep].mean()  # mean over the non-terminal transitions
    np.testing.assert_allclose(out["jepa_error"].item(), expected, rtol=1e-5)
    np.testing.assert_allclose(out["loss_jepa"].item(), 0.3 * expected, rtol=1e-5)
    with_online = ((unit(z_pred) - unit(z_online_next)) ** 2).sum(-1)[keep].mean()
    assert abs(with_online - expected) > 1e-3
    assert not out["jepa_error"].requires_grad


def test_terminal_transitions_contribute_nothing():
    encoder, action_encoder, predictor = make_parts()
    loss = JEPALoss(encoder, action_encoder, predictor)
    SoftUpdate(loss, eps=0.99)
    td = make_batch()
    base = loss(td)["loss_jepa"].item()

    changed = td.clone()
    changed["next", "observation"][[2, 7]] = 1e4 * torch.randn(2, *OBS_SHAPE)
    assert loss(changed)["loss_jepa"].item() == pytest.approx(base, rel=1e-6)
    changed = td.clone()
    changed["next", "observation"][3] += 5.0  # a non-terminal one does count
    assert abs(loss(changed)["loss_jepa"].item() - base) > 1e-4

    all_terminal = td.clone()
    all_terminal["next", "terminated"][:] = True
    out = loss(all_terminal)
    assert out["loss_jepa"].item() == 0.0
    out["loss_jepa"].backward()
    assert all(torch.isfinite(p.grad).all() for p in predictor.parameters() if p.grad is not None)


def test_ema_target_moves_by_exactly_tau():
    encoder, action_encoder, predictor = make_parts()
    loss = JEPALoss(encoder, action_encoder, predictor)
    tau = 0.9
    ema = SoftUpdate(loss, eps=tau)  # SoftUpdate keeps eps on the target: phi^- <- tau phi^- + (1 - tau) phi
    for step in range(2):
        perturb_(encoder, seed=10 + step)
        old = loss.target_encoder_params.clone()
        online = loss.encoder_params.detach().clone()
        assert max_diff(old, online) > 0.05
        ema.step()
        expected = old.apply(lambda t, s: tau * t + (1 - tau) * s, online)
        assert max_diff(loss.target_encoder_params, expected) < 1e-6
    assert max_diff(loss.encoder_params.detach(), online) == 0  # the online encoder is not moved by the EMA


def test_gradients_reach_encoder_predictor_action_encoder_not_target():
    value_module = make_value_module(OBS_SHAPE, latent_dim=6, encoder_hidden=(8,))
    encoder = value_module.module.encoder
    action_encoder, predictor = ActionEncoder(5, 4, hidden=(8,)), LatentPredictor(6, 4, hidden=(8,))
    loss = JEPALoss(value_module, action_encoder, predictor)  # resolves the shared encoder
    SoftUpdate(loss, eps=0.99)
    perturb_(encoder)
    loss(make_batch())["loss_jepa"].backward()
    for module in (encoder, action_encoder, predictor):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
    for target in loss.target_encoder_params.values(True, True):
        assert not target.requires_grad and target.grad is None
    assert all(p.grad is None for head in value_module.module.heads for p in head.parameters())


def test_encoder_is_shared_with_the_value_loss():
    value_module = make_value_module(OBS_SHAPE, latent_dim=6, encoder_hidden=(8,))
    jepa = JEPALoss(value_module, ActionEncoder(5, 4), LatentPredictor(6, 4))
    value_loss = MultiHeadValueLoss(value_module)
    encoder_ids = {id(p) for p in value_module.module.encoder.parameters()}
    shared = {id(p) for p in jepa.parameters()} & {id(p) for p in value_loss.parameters()}
    assert shared == encoder_ids


def test_set_keys_and_missing_keys():
    loss = JEPALoss(*make_parts())
    SoftUpdate(loss, eps=0.99)
    with pytest.raises(ValueError, match=r"unknown key name\(s\) \['done'\].*observation.*terminated"):
        loss.set_keys(done="done")
    with pytest.raises(ValueError, match=r"\"next\" is implied.*set_keys\(terminated='done'\)"):
        loss.set_keys(terminated=("next", "done"))
    td = make_batch()
    del td["action"]
    with pytest.raises(KeyError, match="no entry 'action'"):
        loss(td)
    td = make_batch()
    td["act"] = td["action"]
    td["next", "done"] = td["next", "terminated"].clone()
    del td["next", "terminated"]
    loss.set_keys(action="act", terminated="done")  # relative: read at ("next", "done")
    assert loss(td)["loss_jepa"].item() > 0
    td["next", "done"] = torch.zeros(10, 2, dtype=torch.bool)
    with pytest.raises(ValueError, match="done"):
        loss(td)


def make_linear_dynamics_batch(n_env=8, t=32, seed=0):
    """s' = A s + B a with one-hot a; objectives and cost linear in s; ~3% terminations with resets."""
    g = torch.Generator().manual_seed(seed)
    dim = 6
    a_mat = 0.9 * torch.linalg.qr(torch.randn(dim, dim, generator=g))[0]
    b_mat = 0.5 * torch.randn(5, dim, generator=g)
    w_obj = torch.randn(dim, 4, generator=g)
    state = torch.randn(n_env, dim, generator=g)
    steps = []
    for _ in range(t):
        action = torch.eye(5)[torch.randint(5, (n_env,), generator=g)]
        next_state = state @ a_mat.T + action @ b_mat
        terminated = torch.rand(n_env, 1, generator=g) < 0.03
        rewards = next_state @ w_obj
        steps.append(TensorDict({
            "observation": state.reshape(n_env, *OBS_SHAPE), "action": action,
            "next": {"observation": next_state.reshape(n_env, *OBS_SHAPE), "objectives": rewards[:, :3],
                     "cost": rewards[:, 3:], "done": terminated, "terminated": terminated},
        }, [n_env]))
        state = torch.where(terminated, torch.randn(n_env, dim, generator=g), next_state)
    return torch.stack(steps, dim=1).refine_names(None, "time")


def test_joint_value_and_jepa_training_reduces_both_losses():
    torch.manual_seed(0)
    value_module = make_value_module(OBS_SHAPE, latent_dim=16, encoder_hidden=(64,), head_hidden=(32,))
    value_loss = MultiHeadValueLoss(value_module).make_value_estimator(gamma=0.9, lmbda=0.95)
    jepa = JEPALoss(value_module, ActionEncoder(5, 8, hidden=(32,)), LatentPredictor(16, 8, hidden=(64,)), jepa_coeff=1.0)
    HardUpdate(value_loss, value_network_update_interval=10_000)
    ema = SoftUpdate(jepa, eps=0.95)
    td = value_loss.compute_advantage(make_linear_dynamics_batch())
    params = list(dict.fromkeys([*value_loss.parameters(), *jepa.parameters()]))  # encoder appears in both
    optim = torch.optim.Adam(params, lr=1e-2)
    history = []
    for _ in range(300):
        value_out, jepa_out = value_loss(td), jepa(td)
        total = value_out["loss_value"] + jepa_out["loss_jepa"]  # Eq. 18
        optim.zero_grad()
        total.backward()
        optim.step()
        ema.step()
        history.append((value_out["loss_value"].item(), jepa_out["jepa_error"].item()))
    (v0, j0), (v1, j1) = history[0], history[-1]
    assert v1 < 0.15 * v0, (v0, v1)
    assert j1 < 0.05 * j0, (j0, j1)


def test_the_value_networks_latent_stands_in_for_the_online_encoding():
    """make_value_module(latent_key=...) passes z_t through MultiHeadValueLoss; JEPALoss given it computes
    the same loss, and the joint loss (Eq. 18) the same gradient on every parameter, as encoding s_t itself."""
    torch.manual_seed(0)
    value_module = make_value_module(OBS_SHAPE, latent_dim=6, encoder_hidden=(8,), latent_key="latent")
    value_loss = MultiHeadValueLoss(value_module)
    jepa = JEPALoss(value_module, ActionEncoder(5, 4), LatentPredictor(6, 4))
    perturb_(jepa.target_encoder_params)  # a target apart from the online encoder
    td = make_batch()
    td["value_target"] = torch.randn(10, 4, generator=torch.Generator().manual_seed(5))
    params = list(dict.fromkeys([*value_loss.parameters(), *jepa.parameters()]))

    def joint(share: bool):
        out = value_loss(td.clone())
        assert out["latent"].shape == (10, 6) and out["latent"].requires_grad
        sub = td.clone()
        if share:
            sub["latent"] = out["latent"]
        out_j = jepa(sub)
        grads = torch.autograd.grad(out["loss_value"] + out_j["loss_jepa"], params)
        return out_j["loss_jepa"].detach(), grads

    loss_own, grads_own = joint(False)
    loss_shared, grads_shared = joint(True)
    torch.testing.assert_close(loss_shared, loss_own, rtol=0, atol=0)
    for g_shared, g_own in zip(grads_shared, grads_own):
        torch.testing.assert_close(g_shared, g_own, rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="'latent' holds no graph"):
        jepa(td.clone().set("latent", torch.zeros(10, 6)))
    with pytest.raises(ValueError, match=r"'latent' has shape \(10, 2, 6\)"):
        jepa(td.clone().set("latent", torch.zeros(10, 2, 6, requires_grad=True)))


@pytest.mark.parametrize("key", ["observation", ("next", "observation")])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_non_finite_input_is_refused_naming_the_key(key, bad):
    encoder, action_encoder, predictor = make_parts()
    loss = JEPALoss(encoder, action_encoder, predictor)
    td = make_batch()
    assert torch.isfinite(loss(td)["loss_jepa"])
    entry = td.get(key).clone()
    entry[3, 0, 1] = bad
    td.set(key, entry)
    with pytest.raises(ValueError, match=rf"JEPALoss: the input entry {re.escape(repr(key))} holds 1 non-finite"):
        loss(td)
    td.set(key, make_batch().get(key))
    td.set("action", torch.full((10, 5), bad))  # a float action (continuous) is checked too
    with pytest.raises(ValueError, match="the input entry 'action' holds 50 non-finite"):
        loss(td)
