"""MultiHeadValueLoss (Eq. 1-2): per-head GAE with target params, summed MSE, diagnostics, updaters, keys."""
import copy

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import HardUpdate, SoftUpdate

from dsmop_torchrl.modules import make_value_module
from dsmop_torchrl.objectives.value import MultiHeadValueLoss

OBS_SHAPE = (3, 2)
GAMMA, LMBDA = 0.9, 0.8


def make_value(seed=0):
    torch.manual_seed(seed)
    return make_value_module(OBS_SHAPE, latent_dim=8, encoder_hidden=(16,), head_hidden=(8,))


def make_trajectories(n=3, t=9, seed=1, cost_dim=1):
    """Time-ordered batch [n, t] with a termination, truncations (done & ~terminated) and auto-resets inside.

    next obs of step s is the true successor; after a done step the root obs is a fresh reset obs.
    """
    g = torch.Generator().manual_seed(seed)
    terminated = torch.zeros(n, t, dtype=torch.bool)
    truncated = torch.zeros(n, t, dtype=torch.bool)
    terminated[0, 3] = True
    truncated[1, 4] = True
    truncated[2, 2] = True
    terminated[2, 6] = True
    done = terminated | truncated
    obs = torch.empty(n, t, *OBS_SHAPE)
    next_obs = torch.randn(n, t, *OBS_SHAPE, generator=g)
    obs[:, 0] = torch.randn(n, *OBS_SHAPE, generator=g)
    for s in range(1, t):
        reset = torch.randn(n, *OBS_SHAPE, generator=g)
        obs[:, s] = torch.where(done[:, s - 1, None, None], reset, next_obs[:, s - 1])
    return TensorDict(
        {
            "observation": obs,
            "next": {
                "observation": next_obs,
                "objectives": torch.randn(n, t, 3, generator=g) * torch.tensor([25.0, 3.0, 1.0]),
                "cost": torch.rand(n, t, cost_dim, generator=g),
                "reward": torch.rand(n, t, 1, generator=g),
                "done": done[..., None],
                "terminated": terminated[..., None],
                "truncated": truncated[..., None],
            },
        },
        batch_size=[n, t],
        names=[None, "time"],
    )


def reference_gae(values, next_values, rewards, done, terminated, gamma, lmbda):
    """Plain python GAE, one trajectory row and one head at a time. Arrays [n, t, H]; flags [n, t]."""
    n, t, heads = rewards.shape
    adv = np.zeros_like(rewards)
    for i in range(n):
        for h in range(heads):
            running = 0.0
            for s in reversed(range(t)):
                delta = rewards[i, s, h] + gamma * (1 - terminated[i, s]) * next_values[i, s, h] - values[i, s, h]
                running = delta + gamma * lmbda * (1 - done[i, s]) * running
                adv[i, s, h] = running
    return adv, adv + values


def values_of(module, obs):
    with torch.no_grad():
        return module.module(obs).double().numpy()


def perturb_(module, scale=0.5, seed=3):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


def max_diff(a, b):
    return max((a.get(k) - b.get(k)).abs().max().item() for k in a.keys(True, True))


def expected_gae(module, td, scale):
    if td.ndim == 1:  # the reference loops over [n, t]
        adv, target = expected_gae(module, td.unsqueeze(0), scale)
        return adv[0], target[0]
    rewards = (torch.cat([td["next", "objectives"], td["next", "cost"]], -1) * scale).double().numpy()
    return reference_gae(
        values_of(module, td["observation"]),
        values_of(module, td["next", "observation"]),
        rewards,
        td["next", "done"][..., 0].double().numpy(),
        td["next", "terminated"][..., 0].double().numpy(),
        GAMMA,
        LMBDA,
    )


@pytest.mark.parametrize("one_trajectory", [False, True])
def test_gae_per_head_matches_python_loop_with_target_params(one_trajectory):
    value = make_value()
    scale = torch.tensor([0.04, 1.0, 2.0, 10.0])
    loss = MultiHeadValueLoss(value, reward_scale=scale).make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
    HardUpdate(loss, value_network_update_interval=1000)  # target params = a copy of the current online ones
    target_snapshot = copy.deepcopy(value)
    perturb_(value)  # online params move; the target ones must be the ones GAE uses
    td = make_trajectories()
    if one_trajectory:
        td = td[2].clone()  # a single [t] trajectory: time is the last (only) dim
    reward_before = td["next", "reward"].clone()

    loss.compute_advantage(td)
    adv, target = expected_gae(target_snapshot, td, scale)
    np.testing.assert_allclose(td["advantage"].double().numpy(), adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(td["value_target"].double().numpy(), target, rtol=1e-5, atol=1e-5)
    # value_target = advantage + V(s; target params)
    np.testing.assert_allclose(
        (td["value_target"] - td["advantage"]).double().numpy(), values_of(target_snapshot, td["observation"]), atol=1e-5
    )
    online_adv, _ = expected_gae(value, td, scale)
    assert not np.allclose(online_adv, adv, atol=1e-3), "perturbation too small to tell target from online params"
    # the user's batch gets only advantage/value_target: no target values under state_value, reward untouched
    assert "state_value" not in td.keys()
    assert torch.equal(td["next", "reward"], reward_before)

    loss.compute_advantage(td, use_target=False)  # refined values V̄ for the policy's advantages
    np.testing.assert_allclose(td["advantage"].double().numpy(), online_adv, rtol=1e-5, atol=1e-5)


def test_loss_value_is_summed_per_head_mse_and_explained_variance_matches_numpy():
    value = make_value()
    loss = MultiHeadValueLoss(value)
    HardUpdate(loss, value_network_update_interval=10)
    g = torch.Generator().manual_seed(5)
    obs = torch.randn(8, *OBS_SHAPE, generator=g)
    value_target = torch.randn(8, 4, generator=g) * torch.tensor([3.0, 1.0, 0.5, 0.1])
    td = TensorDict({"observation": obs, "value_target": value_target}, [8])
    out = loss(td)

    v = values_of(value, obs)
    r = value_target.double().numpy()
    per_head = ((v - r) ** 2).mean(0)
    np.testing.assert_allclose(out["loss_value"].item(), per_head.sum(), rtol=1e-5)
    heads = ["eff", "flow", "comf", "cost"]
    np.testing.assert_allclose([out[f"value_loss_{h}"].item() for h in heads], per_head, rtol=1e-5)
    np.testing.assert_allclose(sum(out[f"value_loss_{h}"] for h in heads).item(), out["loss_value"].item(), rtol=1e-6)
    explained = 1 - np.var(r - v, axis=0) / np.var(r, axis=0)
    np.testing.assert_allclose([out[f"explained_variance_{h}"].item() for h in heads], explained, rtol=1e-4, atol=1e-6)
    assert set(out.keys()) == set(loss.out_keys)
    assert all(not out[k].requires_grad for k in out.keys() if not k.startswith("loss_"))

    out["loss_value"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in value.parameters())


def test_padding_mask_excludes_rows():
    loss = MultiHeadValueLoss(make_value())
    HardUpdate(loss, value_network_update_interval=10)
    g = torch.Generator().manual_seed(6)
    td = TensorDict({"observation": torch.randn(6, *OBS_SHAPE, generator=g), "value_target": torch.randn(6, 4, generator=g)}, [6])
    valid = torch.tensor([True, True, False, True, False, True])
    masked = td.clone()
    masked["value_target"][~valid] = 1e6
    masked["collector", "mask"] = valid
    np.testing.assert_allclose(loss(masked)["loss_value"].item(), loss(td[valid])["loss_value"].item(), rtol=1e-6)


def test_hard_update_copies_after_interval_and_soft_update_moves_by_eps():
    value = make_value()
    loss = MultiHeadValueLoss(value)
    hard = HardUpdate(loss, value_network_update_interval=3)
    initial = loss.target_value_network_params.clone()
    perturb_(value)
    online = loss.value_network_params.detach().clone()
    assert max_diff(online, initial) > 0.1
    hard.step()
    hard.step()
    assert max_diff(loss.target_value_network_params, initial) == 0
    hard.step()
    assert max_diff(loss.target_value_network_params, online) == 0

    value = make_value()
    loss = MultiHeadValueLoss(value)
    soft = SoftUpdate(loss, eps=0.9)
    old = loss.target_value_network_params.clone()
    perturb_(value)
    online = loss.value_network_params.detach().clone()
    soft.step()
    expected = old.apply(lambda t, s: 0.9 * t + 0.1 * s, online)
    assert max_diff(loss.target_value_network_params, expected) < 1e-6
    assert max_diff(loss.target_value_network_params, online) > 0.01


def test_key_errors_and_set_keys():
    loss = MultiHeadValueLoss(make_value()).make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
    HardUpdate(loss, value_network_update_interval=10)
    with pytest.raises(ValueError, match=r"unknown key name\(s\) \['reward'\].*state_value.*terminated"):
        loss.set_keys(reward="r")
    td = make_trajectories()
    with pytest.raises(KeyError, match="value_target.*compute_advantage"):
        loss(td)
    del td["next", "cost"]
    with pytest.raises(KeyError, match=r"\('next', 'cost'\)"):
        loss.compute_advantage(td)

    td = make_trajectories()
    td["next", "my_cost"] = td["next", "cost"].clone()
    del td["next", "cost"]
    with pytest.raises(ValueError, match=r"\"next\" is implied.*set_keys\(cost='my_cost'\)"):
        loss.set_keys(cost=("next", "my_cost"))
    loss.set_keys(cost="my_cost", advantage="adv_heads")  # relative: read at ("next", "my_cost")
    loss.compute_advantage(td)
    assert td["adv_heads"].shape == (3, 9, 4)


def test_set_keys_state_value_reaches_the_gae():
    """A value network writing another key: set_keys(state_value=...) is passed on to the GAE."""
    torch.manual_seed(0)
    renamed = make_value_module(OBS_SHAPE, latent_dim=8, encoder_hidden=(16,), head_hidden=(8,), out_key="v")
    loss = MultiHeadValueLoss(renamed).make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
    HardUpdate(loss, value_network_update_interval=10)
    td = make_trajectories()
    with pytest.raises(KeyError, match=r"writes \['v'\], not the state_value key 'state_value'.*set_keys"):
        loss.compute_advantage(td.clone())
    loss.set_keys(state_value="v")
    loss.compute_advantage(td)
    reference = MultiHeadValueLoss(make_value()).make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
    HardUpdate(reference, value_network_update_interval=10)
    expected = reference.compute_advantage(make_trajectories())
    torch.testing.assert_close(td["advantage"], expected["advantage"])  # same weights (seed 0), same GAE
    assert "v" not in td.keys()  # the GAE's values stay in its private view
    assert loss(td)["loss_value"].item() >= 0


def test_value_network_heads_must_match_head_names():
    one_head = make_value_module(OBS_SHAPE, num_heads=1, latent_dim=8, encoder_hidden=(16,))
    with pytest.raises(ValueError, match=r"value network has 1 heads but head_names has 4"):
        MultiHeadValueLoss(one_head)
    # a network that does not declare num_heads: refused when its output is seen
    from tensordict.nn import TensorDictModule

    plain = TensorDictModule(torch.nn.Sequential(torch.nn.Flatten(-2), torch.nn.Linear(6, 3)),
                             in_keys=["observation"], out_keys=["state_value"])
    loss = MultiHeadValueLoss(plain).make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
    HardUpdate(loss, value_network_update_interval=10)
    with pytest.raises(ValueError, match=r"value network gives 3 heads .* but head_names has 4"):
        loss.compute_advantage(make_trajectories())
    td = make_trajectories()
    td["value_target"] = torch.zeros(3, 9, 4)
    with pytest.raises(ValueError, match=r"value network gives 3 heads .* but head_names has 4"):
        loss(td)


def test_head_count_mismatch_and_average_gae_are_refused():
    loss = MultiHeadValueLoss(make_value())
    HardUpdate(loss, value_network_update_interval=10)
    with pytest.raises(ValueError, match="give 5 heads, but head_names has 4"):
        loss.compute_advantage(make_trajectories(cost_dim=2))
    td = make_trajectories()
    td["next", "cost"] = td["next", "cost"][..., 0]
    with pytest.raises(ValueError, match=r"\('next', 'cost'\) \(3, 9\)"):
        loss.compute_advantage(td)
    with pytest.raises(ValueError, match="average_gae"):
        loss.make_value_estimator(gamma=0.9, lmbda=0.9, average_gae=True)
    with pytest.raises(ValueError, match="reward_scale must have shape"):
        MultiHeadValueLoss(make_value(), reward_scale=[1.0, 2.0])


def test_k_constraints_need_head_names():
    torch.manual_seed(0)
    value = make_value_module(OBS_SHAPE, num_heads=5, latent_dim=8, encoder_hidden=(16,))
    names = ("eff", "flow", "comf", "cost_crash", "cost_action")
    loss = MultiHeadValueLoss(value, head_names=names).make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
    HardUpdate(loss, value_network_update_interval=10)
    td = loss.compute_advantage(make_trajectories(cost_dim=2))
    out = loss(td)
    assert td["value_target"].shape == (3, 9, 5)
    assert "explained_variance_cost_action" in out.keys()


# ---------------------------------------------------------------------------------------------
# Episode ends: absorbing terminal values (critic.head_rewards=absorbing)
from dsmop_torchrl import rewards  # noqa: E402
from dsmop_torchrl.objectives.shaping import absorbing_terminal_rewards  # noqa: E402

HORIZON = 12
RAW_STEP = (20.0, -2.0, -0.1)  # r_eff, r_flow, r_comf of every step: the same driving in every episode


def ending_batch(ends, t=6, seed=5):
    """Rows [n, t] with identical observations and objectives; row i ends at step ends[i] = (step, how)
    with how "crash" | "success" (terminated) and is continued by a fresh episode afterwards."""
    n = len(ends)
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(t + 1, *OBS_SHAPE, generator=g).expand(n, t + 1, *OBS_SHAPE).clone()
    terminated = torch.zeros(n, t, 1, dtype=torch.bool)
    success = torch.zeros(n, t, 1, dtype=torch.bool)
    step_count = torch.zeros(n, t, 1, dtype=torch.long)
    for i, (step, how) in enumerate(ends):
        terminated[i, step - 1] = True
        success[i, step - 1] = how == "success"
        step_count[i, :step, 0] = torch.arange(1, step + 1)
        step_count[i, step:, 0] = torch.arange(1, t - step + 1)  # the next episode
    objectives = torch.tensor(RAW_STEP).expand(n, t, 3).clone()
    return TensorDict({"observation": obs[:, :-1], "next": {
        "observation": obs[:, 1:], "objectives": objectives, "cost": torch.zeros(n, t, 1),
        "done": terminated.clone(), "terminated": terminated, "is_success": success, "step_count": step_count,
    }}, batch_size=[n, t], names=[None, "time"])


def returns_at_step_0(td, mode, lmbda=LMBDA, seed=0, gamma=GAMMA):
    """Each head's lambda-return R^0 = A_0 + V(s_0) [n, 4] under head_rewards=mode, a random critic
    (``normalized``: the [0, 1] objectives without the absorbing end, for comparison)."""
    nxt = td["next"]
    normalized = torch.stack(rewards.normalized_objectives(*nxt["objectives"].unbind(-1), 30.0, 10.0, 0.5), -1)
    if mode == "normalized":
        nxt["objectives_mode"] = normalized
    elif mode == "absorbing":
        nxt["objectives_mode"] = absorbing_terminal_rewards(
            normalized, nxt["terminated"], nxt["is_success"], nxt["step_count"],
            low=[0.0] * 3, high=[1.0] * 3, horizon=HORIZON, gamma=gamma)
    else:
        nxt["objectives_mode"] = nxt["objectives"]
    loss = MultiHeadValueLoss(make_value(seed)).make_value_estimator(gamma=gamma, lmbda=lmbda)
    loss.set_keys(objectives="objectives_mode")
    loss.compute_advantage(td, use_target=False)  # the online critic (the same as its target here)
    return td["value_target"][:, 0]


@pytest.mark.parametrize("step", [1, 3, 6])
def test_absorbing_heads_value_a_crash_below_a_success_at_the_same_step(step):
    """The hand-built pair: a crash at step t and a success at step t, same states and objectives."""
    td = ending_batch([(step, "crash"), (step, "success")])
    absorbing = returns_at_step_0(td.clone(), "absorbing")
    assert (absorbing[0, :3] < absorbing[1, :3]).all(), absorbing  # every objective head tells them apart
    assert absorbing[0, 3] == absorbing[1, 3]  # the cost head is left as it was
    for mode in ("raw", "normalized"):  # neither tells a success from a crash
        other = returns_at_step_0(td.clone(), mode)
        torch.testing.assert_close(other[0], other[1])


def test_absorbing_heads_prefer_no_early_crash_and_no_dawdling():
    """Monte Carlo returns (lambda = 1): an earlier crash is worth less than a later success, and an
    earlier success no less than a later one, for every objective head; raw and normalized fail one each."""
    td = ending_batch([(2, "crash"), (6, "success"), (3, "success")])
    absorbing = returns_at_step_0(td.clone(), "absorbing", lmbda=1.0)[:, :3]
    assert (absorbing[0] < absorbing[1]).all() and (absorbing[2] >= absorbing[1]).all(), absorbing
    raw = returns_at_step_0(td.clone(), "raw", lmbda=1.0)
    assert (raw[0, 1:3] > raw[1, 1:3]).all()  # raw flow and comfort heads prefer the early crash
    normalized = returns_at_step_0(td.clone(), "normalized", lmbda=1.0)
    assert (normalized[1, :3] > normalized[2, :3]).all()  # normalized heads prefer the later success


def test_absorbing_terminal_rewards_adds_the_discounted_bound_for_the_steps_left():
    reward = torch.tensor([[0.2, 0.4], [0.2, 0.4], [0.2, 0.4], [0.2, 0.4]])
    terminated = torch.tensor([[True], [True], [False], [True]])
    success = torch.tensor([[True], [False], [True], [True]])
    steps = torch.tensor([[7], [7], [7], [15]])  # the last: at (past) the horizon, nothing left
    out = absorbing_terminal_rewards(reward, terminated, success, steps, low=[-1.0, 0.0], high=[1.0, 2.0],
                                     horizon=10, gamma=0.9)
    left = 0.9 * sum(0.9 ** k for k in range(3))  # gamma * (1 + gamma + gamma^2) for R = 3
    expected = reward.double() + torch.tensor([[left, 2 * left], [-left, 0.0], [0.0, 0.0], [0.0, 0.0]],
                                              dtype=torch.float64)
    torch.testing.assert_close(out.double(), expected, rtol=1e-6, atol=1e-6)
    undiscounted = absorbing_terminal_rewards(reward, terminated, success, steps, low=[0.0, 0.0],
                                              high=[1.0, 1.0], horizon=10, gamma=1.0)
    assert undiscounted[0].tolist() == pytest.approx([0.2 + 3, 0.4 + 3])
    for kwargs, message in [({"low": [0.0], "high": [1.0, 1.0]}, "one bound per head"),
                            ({"low": [2.0, 0.0], "high": [1.0, 1.0]}, "low <= high"),
                            ({"horizon": 0}, "horizon"), ({"gamma": 0.0}, "gamma")]:
        args = {"low": [0.0, 0.0], "high": [1.0, 1.0], "horizon": 10, "gamma": 0.9, **kwargs}
        with pytest.raises(ValueError, match=message):
            absorbing_terminal_rewards(reward, terminated, success, steps, **args)


PER_HEAD_LMBDA = (0.8, 0.95, 0.5, 0.3)


def expected_gae_per_head(module, td, lmbdas):
    """The one-lambda reference run once per head, each head's column taken from its own run."""
    columns = []
    for head, lmbda in enumerate(lmbdas):
        batch = td if td.ndim == 2 else td.unsqueeze(0)
        rewards = torch.cat([batch["next", "objectives"], batch["next", "cost"]], -1).double().numpy()
        adv, _ = reference_gae(values_of(module, batch["observation"]), values_of(module, batch["next", "observation"]),
                               rewards, batch["next", "done"][..., 0].double().numpy(),
                               batch["next", "terminated"][..., 0].double().numpy(), GAMMA, lmbda)
        columns.append(adv[..., head])
    adv = np.stack(columns, -1)
    return adv.reshape(*td.shape, len(lmbdas))


@pytest.mark.parametrize("one_trajectory", [False, True])
def test_gae_with_one_lambda_per_head_matches_the_loop_per_head(one_trajectory):
    """lmbda=[...] gives head h the advantage of the one-lambda GAE at lambda_h, with the target params."""
    value = make_value()
    loss = MultiHeadValueLoss(value).make_value_estimator(gamma=GAMMA, lmbda=list(PER_HEAD_LMBDA))
    HardUpdate(loss, value_network_update_interval=1000)
    target_snapshot = copy.deepcopy(value)
    perturb_(value)
    td = make_trajectories()
    if one_trajectory:
        td = td[2].clone()
    loss.compute_advantage(td)
    adv = expected_gae_per_head(target_snapshot, td, PER_HEAD_LMBDA)
    np.testing.assert_allclose(td["advantage"].double().numpy(), adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose((td["value_target"] - td["advantage"]).double().numpy(),
                               values_of(target_snapshot, td["observation"]), atol=1e-5)
    # the heads differ where their lambdas do: a shared lambda would not give these columns
    one = expected_gae_per_head(target_snapshot, td, (PER_HEAD_LMBDA[0],) * 4)
    assert not np.allclose(one[..., 1:], adv[..., 1:], atol=1e-3)


def test_equal_lambdas_per_head_are_the_one_lambda_estimator():
    """[l, l, l, l] is lmbda=l bit for bit, with the same state (no per-head buffer), so checkpoints
    of one-lambda runs load into it and vice versa."""
    td = make_trajectories()
    scalar = MultiHeadValueLoss(make_value()).make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
    listed = MultiHeadValueLoss(make_value()).make_value_estimator(gamma=GAMMA, lmbda=[LMBDA] * 4)
    a, b = scalar.compute_advantage(td.clone()), listed.compute_advantage(td.clone())
    assert torch.equal(a["advantage"], b["advantage"]) and torch.equal(a["value_target"], b["value_target"])
    assert set(scalar.state_dict()) == set(listed.state_dict())
    assert "head_lmbda" not in listed.state_dict()
    # back to one lambda after a per-head one: the per-head buffer goes
    listed.make_value_estimator(gamma=GAMMA, lmbda=list(PER_HEAD_LMBDA))
    assert torch.equal(listed.state_dict()["head_lmbda"], torch.tensor(PER_HEAD_LMBDA))
    listed.make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
    assert "head_lmbda" not in listed.state_dict()


def test_per_head_lambda_is_state_and_loads_back():
    """The per-head lambda is a buffer: a checkpoint carries it, and loading it sets it."""
    source = MultiHeadValueLoss(make_value()).make_value_estimator(gamma=GAMMA, lmbda=list(PER_HEAD_LMBDA))
    target = MultiHeadValueLoss(make_value()).make_value_estimator(gamma=GAMMA, lmbda=[0.1, 0.2, 0.3, 0.4])
    target.load_state_dict(source.state_dict())
    td = make_trajectories()
    assert torch.equal(source.compute_advantage(td.clone())["advantage"], target.compute_advantage(td.clone())["advantage"])


@pytest.mark.parametrize("lmbda, message", [
    ([0.9, 0.9, 0.9], r"lmbda must be one number or one per head \('eff', 'flow', 'comf', 'cost'\) \(shape \[4\]\), got shape \(3,\)"),
    ([0.9, 0.9, 0.9, 1.5], r"lmbda must lie in \[0, 1\] for every head"),
    ([[0.9, 0.9], [0.9, 0.9]], r"got shape \(2, 2\)"),
])
def test_bad_per_head_lambdas_are_refused_naming_the_heads(lmbda, message):
    with pytest.raises(ValueError, match=message):
        MultiHeadValueLoss(make_value()).make_value_estimator(gamma=GAMMA, lmbda=lmbda)


@pytest.mark.parametrize("key, bad", [("value_target", float("nan")), ("value_target", float("inf")),
                                      ("observation", float("nan")), ("observation", -float("inf"))])
def test_a_non_finite_input_is_refused_naming_the_key(key, bad):
    loss = MultiHeadValueLoss(make_value()).make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
    td = loss.compute_advantage(make_trajectories())
    assert torch.isfinite(loss(td)["loss_value"])  # the clean batch passes
    entry = td.get(key).clone()
    entry.view(-1)[5] = bad
    td.set(key, entry)
    with pytest.raises(ValueError, match=rf"MultiHeadValueLoss: the input entry '{key}' holds 1 non-finite value"):
        loss(td)


@pytest.mark.parametrize("gamma", [1.5, 0.0, -0.1, float("nan"), float("inf"), True, "0.9"])
def test_a_discount_outside_zero_one_is_refused(gamma):
    with pytest.raises(ValueError, match=r"gamma must be a discount in \(0, 1\]"):
        MultiHeadValueLoss(make_value()).make_value_estimator(gamma=gamma, lmbda=LMBDA)
    MultiHeadValueLoss(make_value()).make_value_estimator(gamma=1.0, lmbda=LMBDA)  # 1 is a discount
