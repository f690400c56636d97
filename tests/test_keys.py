"""One key convention (TorchRL's: relative keys, "next" implied) across the losses and the constraint check."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import OneHot
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import ActionEncoder, LatentPredictor, make_actor, make_value_module
from dsmop_torchrl.objectives import CostQValueLoss, JEPALoss, MultiHeadValueLoss
from dsmop_torchrl.train.baselines import make_qvalue_module


def make_cost_loss():
    torch.manual_seed(0)
    spec = OneHot(3)
    actor = make_actor(2, action_spec=spec, hidden=(8,))
    return actor, CostQValueLoss(actor, make_qvalue_module(2, spec, (8,), cost=True), discrete=True, gamma=0.9)


def all_key_owners():
    value = make_value_module(4, latent_dim=4, encoder_hidden=(8,))
    return {
        "MultiHeadValueLoss": MultiHeadValueLoss(value),
        "JEPALoss": JEPALoss(value, ActionEncoder(3, 2), LatentPredictor(4, 2)),
        "CostQValueLoss": make_cost_loss()[1],
        "ConstraintCheck": ConstraintCheck(cost_limits=1.0),
    }


# the keys each class reads under "next" (by their relative names), as documented in docs/architecture.md
NEXT_KEYS = {
    "MultiHeadValueLoss": {"objectives": "objectives", "cost": "cost", "done": "done", "terminated": "terminated"},
    "JEPALoss": {"observation": "observation", "terminated": "terminated"},
    "CostQValueLoss": {"cost": "cost", "terminated": "terminated"},
    "ConstraintCheck": {"cost": "cost", "done": "done", "episode_cost": "episode_cost", "step_count": "step_count"},
}


@pytest.mark.parametrize("name", sorted(NEXT_KEYS))
def test_defaults_are_relative_and_next_prefix_is_refused(name):
    owner = all_key_owners()[name]
    for field, default in NEXT_KEYS[name].items():
        assert getattr(owner.tensor_keys, field) == default
        with pytest.raises(ValueError, match=rf"{name}\.set_keys\({field}=.*\"next\" is implied.*'x'"):
            owner.set_keys(**{field: ("next", "x")})
    with pytest.raises(ValueError, match=rf"{name}\.set_keys: unknown key name\(s\) \['bogus'\]"):
        owner.set_keys(bogus="x")


def test_cost_critic_set_keys_reads_under_next():
    actor, loss = make_cost_loss()
    n = 16
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = actor(TensorDict(observation=torch.randn(n, 2), batch_size=[n]))
    td["next"] = TensorDict(observation=torch.randn(n, 2), my_cost=torch.rand(n, 1),
                            my_end=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n])
    with pytest.raises(KeyError, match=r"no entry \('next', 'cost'\)"):
        loss(td)
    loss.set_keys(cost="my_cost", terminated="my_end")
    assert loss(td)["loss_cost_qvalue"].item() >= 0
    loss.cost_index = 1
    with pytest.raises(ValueError, match=r"cost_index 1 is out of range for \('next', 'my_cost'\) \(16, 1\)"):
        loss(td)
