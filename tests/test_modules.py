"""Networks: observation layouts, independent value heads, actors' exact log-probs, action encoder, predictor."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dsmop_torchrl.modules import (
    ActionEncoder,
    LatentPredictor,
    MultiHeadValue,
    SharedStateEncoder,
    make_actor,
    make_value_module,
)

OBS_SHAPE = (7, 5)


def test_encoder_accepts_stacked_and_flat_observations():
    torch.manual_seed(0)
    encoder = SharedStateEncoder(OBS_SHAPE, latent_dim=16, hidden=(32,))
    obs = torch.randn(4, 3, *OBS_SHAPE)
    z = encoder(obs)
    assert z.shape == (4, 3, 16)
    assert torch.equal(z, encoder(obs.reshape(4, 3, 35)))
    assert encoder(obs[0, 0]).shape == (16,)  # unbatched sample
    with pytest.raises(ValueError, match=r"observation of shape \(4, 6, 5\)"):
        encoder(torch.randn(4, 6, 5))


def test_value_heads_are_independent_and_share_the_encoder():
    torch.manual_seed(0)
    value = MultiHeadValue(SharedStateEncoder(OBS_SHAPE, latent_dim=8, hidden=(16,)), num_heads=4, head_hidden=(8,))
    out = value(torch.randn(5, *OBS_SHAPE))
    assert out.shape == (5, 4)
    out[:, 2].sum().backward()
    for i, head in enumerate(value.heads):
        grads = [p.grad for p in head.parameters()]
        if i == 2:
            assert all(g is not None and g.abs().sum() > 0 for g in grads)
        else:
            assert all(g is None or g.abs().sum() == 0 for g in grads)
    assert all(p.grad.abs().sum() > 0 for p in value.encoder.parameters())


def test_value_module_reads_observation_writes_state_value():
    value_module = make_value_module(OBS_SHAPE, num_heads=5, latent_dim=8, encoder_hidden=(16,))
    td = value_module(TensorDict(observation=torch.randn(2, 3, *OBS_SHAPE), batch_size=[2, 3]))
    assert td["state_value"].shape == (2, 3, 5)
    assert isinstance(value_module.module.encoder, SharedStateEncoder)


def test_discrete_actor_one_hot_exact_log_prob_and_mode():
    torch.manual_seed(0)
    actor = make_actor(OBS_SHAPE, action_spec=OneHot(5))
    with set_exploration_type(ExplorationType.RANDOM):  # what collectors use; the module default is deterministic
        td = actor(TensorDict(observation=torch.randn(64, *OBS_SHAPE), batch_size=[64]))
    action = td["action"]
    assert action.shape == (64, 5) and (action.sum(-1) == 1).all()
    assert len(set(action.argmax(-1).tolist())) > 1  # sampled, not the mode
    expected = torch.log_softmax(td["logits"], -1).gather(-1, action.argmax(-1, keepdim=True)).squeeze(-1)
    torch.testing.assert_close(td["action_log_prob"], expected)
    torch.testing.assert_close(actor.get_dist(td).log_prob(action), td["action_log_prob"])
    # near-uniform initial policy (last layer scaled down)
    assert (td["logits"].softmax(-1) - 0.2).abs().max() < 0.05
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = actor(td.select("observation"))
    assert torch.equal(det["action"].argmax(-1), det["logits"].argmax(-1))


def test_continuous_actor_gaussian_exact_log_prob_unclipped_and_mean():
    torch.manual_seed(0)
    actor = make_actor(OBS_SHAPE, action_spec=Bounded(-1.0, 1.0, shape=(2,)), init_scale=0.8)
    with set_exploration_type(ExplorationType.RANDOM):
        td = actor(TensorDict(observation=torch.randn(256, *OBS_SHAPE), batch_size=[256]))
    action = td["action"]
    assert action.shape == (256, 2)
    torch.testing.assert_close(td["scale"], torch.full_like(td["scale"], 0.8))
    expected = torch.distributions.Normal(td["loc"], td["scale"]).log_prob(action).sum(-1)
    torch.testing.assert_close(td["action_log_prob"], expected)
    torch.testing.assert_close(actor.get_dist(td).log_prob(action), td["action_log_prob"])
    assert action.abs().max() > 1.0  # not clipped by the actor: the env clips, the log-prob stays exact
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = actor(td.select("observation"))
    torch.testing.assert_close(det["action"], det["loc"])
    dist_a, dist_b = actor.get_dist(td), actor.get_dist(det)
    assert torch.distributions.kl_divergence(dist_a, dist_b).shape == (256,)  # closed form for NPG/TRPO


def test_make_actor_argument_checks():
    assert make_actor(35, n_actions=5)(TensorDict(observation=torch.randn(3, 35), batch_size=[3]))["action"].shape == (3, 5)
    assert make_actor(35, action_dim=2)(TensorDict(observation=torch.randn(3, 35), batch_size=[3]))["action"].shape == (3, 2)
    with pytest.raises(ValueError, match="exactly one"):
        make_actor(35, n_actions=5, action_dim=2)
    with pytest.raises(ValueError, match="Categorical is not supported"):
        make_actor(35, action_spec=Categorical(5))


def test_actor_has_its_own_trunk():
    value_module = make_value_module(OBS_SHAPE, latent_dim=8, encoder_hidden=(16,))
    actor = make_actor(OBS_SHAPE, n_actions=5)
    assert not {id(p) for p in actor.parameters()} & {id(p) for p in value_module.parameters()}


def test_action_encoder_and_predictor():
    torch.manual_seed(0)
    action_encoder = ActionEncoder(5, out_dim=4, hidden=(8,))
    one_hot = torch.eye(5, dtype=torch.long)[[1, 4, 0]]
    u = action_encoder(one_hot)
    assert u.shape == (3, 4)
    torch.testing.assert_close(u, action_encoder(one_hot.float()))
    with pytest.raises(ValueError, match=r"action of shape \(3, 2\)"):
        action_encoder(torch.randn(3, 2))
    predictor = LatentPredictor(6, 4, hidden=(8,))
    assert predictor(torch.randn(3, 6), u).shape == (3, 6)
    with pytest.raises(ValueError, match="expected z"):
        predictor(torch.randn(3, 5), u)


def test_diagnostics_metrics_names_matrix_entries_by_row_and_column():
    from dsmop_torchrl.train.metrics import diagnostics_metrics

    diag = TensorDict({"kl": torch.tensor(0.5), "lr": torch.tensor([1.0]),
                       "w": torch.tensor([0.1, 0.2]),
                       "grad_cosine_cost": torch.tensor([[1.0, -0.5, 0.25]])}, [])
    out = diagnostics_metrics(diag, "policy/")
    assert out == {"policy/kl": 0.5, "policy/lr": 1.0, "policy/w_0": pytest.approx(0.1),
                   "policy/w_1": pytest.approx(0.2), "policy/grad_cosine_cost_0_0": 1.0,
                   "policy/grad_cosine_cost_0_1": -0.5, "policy/grad_cosine_cost_0_2": 0.25}
