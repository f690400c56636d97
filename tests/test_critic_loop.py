"""DSMOP-Drive's stage A on tensors (DSMOPAgent.policy_evaluation): the same updates, bit for bit, as the
loop over TensorDict minibatches through the losses' forward that it replaced, and the pieces it is made
of (the value network called directly, the JEPA target encoder bound to the target tensors, the
SoftUpdate as one foreach lerp) each equal to what they stand for."""
import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from dsmop_torchrl.train.agent import loss_inputs, optimizer_step, shuffled_passes
from test_agent import OBS, build_agent, fixed_batch, small_config


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def td_loop_policy_evaluation(agent, batch) -> dict:
    """Stage A as commit 8004f50 ran it: TensorDict minibatches through MultiHeadValueLoss.forward and
    JEPALoss.forward, TorchRL's SoftUpdate for both targets."""
    value_loss, jepa_loss, value_target, jepa_target = agent.value_loss, agent.jepa_loss, agent.value_target, agent.jepa_target
    agent.head_rewards(batch)
    value_loss.compute_advantage(batch)
    flat = batch.reshape(-1)
    use_jepa = agent.uses_jepa
    sums, steps = {"loss_value": 0.0, "loss_jepa": 0.0}, 0
    inputs = loss_inputs(flat, [*value_loss.in_keys, *(jepa_loss.in_keys if use_jepa else ())],
                         [value_loss, jepa_loss] if use_jepa else [value_loss])
    for one_pass in shuffled_passes(inputs, agent.minibatch, agent.k_v, equal=False):
        for sub in one_pass:
            out = value_loss(sub)
            loss = out["loss_value"]
            if use_jepa:
                latent = out.get(jepa_loss.tensor_keys.latent, None)
                if latent is not None:
                    sub.set(jepa_loss.tensor_keys.latent, latent)
                out_j = jepa_loss(sub)
                loss = loss + out_j["loss_jepa"]
                sums["loss_jepa"] += out_j["loss_jepa"].item()
            optimizer_step(agent.optimizer, loss, agent.params, agent.max_grad_norm)
            if use_jepa:
                jepa_target.step()
            sums["loss_value"] += out["loss_value"].item()
            steps += 1
        value_target.step()
    with torch.no_grad():
        diag = value_loss(flat)
    out = {f"critic/{k}": v / steps for k, v in sums.items()}
    out.update({f"critic/{k}": float(v) for k, v in diag.items() if k.startswith("explained_variance")})
    return out


def td_reference(c: dict):
    """The agent of ``c`` with TorchRL's SoftUpdate for both targets (made right after the build, when
    every target still equals its source, so their init's copy changes nothing)."""
    _, agent = build_agent(c)
    agent.value_target = SoftUpdate(agent.value_loss, eps=agent.value_target.eps)
    agent.jepa_target = SoftUpdate(agent.jepa_loss, eps=agent.jepa_target.eps)
    return agent


def state_tensors(agent) -> dict:
    state = agent.state_dict()
    return {"value": state["value_loss"], "jepa": state["jepa_loss"], "adam": state["optimizer"]["state"]}


def assert_bit_equal(a, b, path=""):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            assert_bit_equal(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), path
    else:
        assert a == b or (a != a and b != b), path  # nan == nan for the explained variance of a constant head


@pytest.mark.parametrize("algo, overrides", [("dsmop", {}), ("dsmop", {"critic.cost_lmbda": 0.2}),
                                             ("dsmop_no_jepa", {}), ("dsmop_paper", {})])
def test_stage_a_on_tensors_is_the_tensordict_loop_bit_for_bit(algo, overrides):
    c = small_config(algo, **overrides)
    _, agent = build_agent(c)
    reference = td_reference(c)
    for epoch in range(2):
        torch.manual_seed(100 + epoch)
        metrics = agent.policy_evaluation(fixed_batch(agent.actor))
        torch.manual_seed(100 + epoch)
        expected = td_loop_policy_evaluation(reference, fixed_batch(reference.actor))
        assert_bit_equal(metrics, expected)
        assert_bit_equal(state_tensors(agent), state_tensors(reference))


def test_stage_a_on_tensors_keeps_a_padding_mask_out_of_both_losses():
    """A TorchRL padding mask (("collector", "mask")) reaches Eq. 2 and Eq. 17 on the tensor path as on the TD path."""
    c = small_config("dsmop")
    _, agent = build_agent(c)
    reference = td_reference(c)
    batches = []
    for a in (agent, reference):
        batch = fixed_batch(a.actor)
        mask = torch.ones(batch.shape, dtype=torch.bool)
        mask[:, 25:] = False
        batch.set(("collector", "mask"), mask)
        batches.append(batch)
    torch.manual_seed(3)
    metrics = agent.policy_evaluation(batches[0])
    torch.manual_seed(3)
    assert_bit_equal(metrics, td_loop_policy_evaluation(reference, batches[1]))
    assert_bit_equal(state_tensors(agent), state_tensors(reference))


def test_the_value_networks_direct_call_is_its_tensordict_call():
    _, agent = build_agent(small_config("dsmop"))
    value_loss = agent.value_loss
    assert value_loss._direct_value_module() is value_loss.value_network.module
    observation = torch.rand(7, *OBS)
    direct = value_loss.network_call()(observation)
    with value_loss.value_network_params.to_module(value_loss.value_network):
        td = value_loss.value_network(TensorDict(observation=observation, batch_size=[7]))
    assert set(direct) == set(value_loss.value_network.out_keys)
    for key, value in direct.items():
        assert torch.equal(value, td[key]) and value.requires_grad
    # parameters that are not the module's own: the TensorDict call under value_network_params
    other = copy.deepcopy(value_loss)
    layer = other.value_network.module.encoder.net[0]
    layer.weight = torch.nn.Parameter(torch.zeros_like(layer.weight))  # the module's own, apart from the params
    assert other._direct_value_module() is None
    with other.value_network_params.to_module(other.value_network):
        expected = other.value_network(TensorDict(observation=observation, batch_size=[7]))["state_value"]
    assert torch.equal(other.network_call()(observation)["state_value"], expected)


def test_the_jepa_target_encoder_follows_the_target_tensors():
    _, agent = build_agent(small_config("dsmop"))
    jepa = agent.jepa_loss
    observation = torch.rand(6, *OBS)

    def through_to_module():
        with torch.no_grad(), jepa.target_encoder_params.to_module(jepa.encoder):
            return jepa.encoder(observation)

    encoder = jepa.target_encoder()
    assert torch.equal(encoder(observation), through_to_module())
    agent.jepa_target.step()  # the EMA moves the target tensors in place: the same bound copy sees it
    jepa.target_encoder_params.apply(lambda t: t.add_(0.25))
    assert jepa.target_encoder() is encoder
    assert torch.equal(encoder(observation), through_to_module())
    state = copy.deepcopy(jepa.state_dict())
    jepa.target_encoder_params.apply(lambda t: t.mul_(3.0))
    jepa.load_state_dict(state)  # loads in place
    assert torch.equal(jepa.target_encoder()(observation), through_to_module())
    moved = copy.deepcopy(jepa)  # new tensors: a new bound copy, on the copy's own targets
    moved.target_encoder_params.apply(lambda t: t.mul_(-1.0))
    with torch.no_grad(), moved.target_encoder_params.to_module(moved.encoder):
        expected = moved.encoder(observation)
    assert torch.equal(moved.target_encoder()(observation), expected)
    assert not torch.equal(moved.target_encoder()(observation), jepa.target_encoder()(observation))
    assert not any(name.startswith("_target_copy") for name in jepa.state_dict())


@pytest.mark.parametrize("which", ["value", "jepa"])
def test_leaf_soft_update_is_torchrls_soft_update(which):
    _, agent = build_agent(small_config("dsmop"))
    reference = td_reference(small_config("dsmop"))
    ours = agent.value_target if which == "value" else agent.jepa_target
    theirs = reference.value_target if which == "value" else reference.jepa_target
    for a, r in ((agent.value_loss, reference.value_loss), (agent.jepa_loss, reference.jepa_loss)):
        torch.manual_seed(5)
        for p in a.parameters():
            p.data.add_(torch.randn_like(p))
        torch.manual_seed(5)
        for p in r.parameters():
            p.data.add_(torch.randn_like(p))
    for _ in range(3):
        ours.step()
        theirs.step()
    assert_bit_equal(state_tensors(agent), state_tensors(reference))


def gae_batch(B=3, T=40, nan_next=False) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    done = torch.rand(B, T, 1, generator=g) < 0.1
    terminated = done & (torch.rand(B, T, 1, generator=g) < 0.5)
    next_obs = torch.rand(B, T, *OBS, generator=g)
    if nan_next:  # a compact_obs collector's absent next observations at trajectory ends
        next_obs[done[..., 0]] = float("nan")
    return TensorDict({"observation": torch.rand(B, T, *OBS, generator=g), "next": {
        "observation": next_obs, "objectives": torch.randn(B, T, 3, generator=g), "cost": torch.rand(B, T, 1, generator=g),
        "done": done, "terminated": terminated}}, [B, T])


@pytest.mark.parametrize("use_target", [True, False])
@pytest.mark.parametrize("lmbda, nan_next", [(0.95, False), ([0.95, 0.95, 0.95, 0.2], False), (0.95, True)])
def test_compute_advantage_with_one_network_call_is_gaes_own_up_to_rounding(lmbda, use_target, nan_next):
    """compute_advantage evaluates V(s_t), V(s_{t+1}) in one direct call of the network and runs GAE
    without a network; TorchRL's GAE evaluates them itself (vmapped over the two, one batched matmul per
    layer). The same advantages and targets up to float32 rounding of the values. (Per-head lambdas with
    NaN next observations have no such reference: the old path read the values GAE wrote into its own
    sanitized copy of the batch, and found none.)"""
    from dsmop_torchrl.modules import make_value_module
    from dsmop_torchrl.objectives import MultiHeadValueLoss

    torch.manual_seed(0)
    loss = MultiHeadValueLoss(make_value_module(OBS, latent_dim=16, encoder_hidden=(32,), latent_key="latent"))
    loss.make_value_estimator(gamma=0.99, lmbda=lmbda)
    with torch.no_grad():  # a lagged target apart from the online network
        for p in loss.target_value_network_params.values(True, True):
            p.add_(torch.randn_like(p) * 0.05)
    assert loss.network_call(target=use_target, direct_only=True) is not None
    ours = loss.compute_advantage(gae_batch(nan_next=nan_next), use_target=use_target)
    loss.network_call = lambda **kwargs: None  # TorchRL's GAE with the network, as before
    theirs = loss.compute_advantage(gae_batch(nan_next=nan_next), use_target=use_target)
    for key in ("advantage", "value_target"):
        assert torch.isfinite(ours[key]).all()
        scale = theirs[key].abs().max()
        assert (ours[key] - theirs[key]).abs().max() <= 1e-5 * scale, key


def test_the_bound_target_value_network_follows_the_target_tensors():
    _, agent = build_agent(small_config("dsmop"))
    value_loss = agent.value_loss
    observation = torch.rand(6, *OBS)

    def through_to_module():
        with torch.no_grad(), value_loss.target_value_network_params.to_module(value_loss.value_network):
            return value_loss.value_network(TensorDict(observation=observation, batch_size=[6]))["state_value"]

    network = value_loss.network_call(target=True)
    with torch.no_grad():
        assert torch.equal(network(observation)["state_value"], through_to_module())
        value_loss.target_value_network_params.apply(lambda t: t.add_(0.1))  # in place, as SoftUpdate moves it
        assert torch.equal(network(observation)["state_value"], through_to_module())
        assert not any("_target_value_copy" in name for name in value_loss.state_dict())


def test_compute_advantage_reads_nan_next_observations_as_the_root_ones_with_per_head_lambdas():
    """TorchRL's substitution (a NaN next observation is the root one, compact_obs collectors) holds on the
    one-call path with per-head lambdas too: the advantages of the batch with that substitution made."""
    from dsmop_torchrl.modules import make_value_module
    from dsmop_torchrl.objectives import MultiHeadValueLoss

    torch.manual_seed(0)
    loss = MultiHeadValueLoss(make_value_module(OBS, latent_dim=16, encoder_hidden=(32,)))
    loss.make_value_estimator(gamma=0.99, lmbda=[0.95, 0.95, 0.95, 0.2])
    batch, filled = gae_batch(nan_next=True), gae_batch(nan_next=True)
    nxt = filled["next", "observation"]
    filled["next", "observation"] = torch.where(nxt.isnan(), filled["observation"], nxt)
    ours = loss.compute_advantage(batch)["advantage"]
    assert torch.isfinite(ours).all() and batch["next", "observation"].isnan().any()  # the batch itself untouched
    assert torch.equal(ours, loss.compute_advantage(filled)["advantage"])
