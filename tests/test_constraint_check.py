import pytest
import torch
from tensordict import TensorDict

from dsmop_torchrl.hooks import ConstraintCheck


def batch_from(costs, dones, episode_cost=None, step_count=None):
    nxt = {"cost": torch.tensor(costs, dtype=torch.float32), "done": torch.tensor(dones).unsqueeze(-1)}
    if episode_cost is not None:
        nxt["episode_cost"] = torch.tensor(episode_cost, dtype=torch.float32)
    if step_count is not None:
        nxt["step_count"] = torch.tensor(step_count).unsqueeze(-1)
    return TensorDict({"next": nxt}, batch_size=[len(dones)])


def test_mean_episodic_cost_from_running_sum():
    # RewardSum's running sum: the first episode began before the batch (its cost 3.0 counts whole)
    b = batch_from([[0.0], [1.0], [0.0], [0.0]], [True, False, False, True],
                   episode_cost=[[3.0], [1.0], [1.0], [1.0]], step_count=[10, 1, 2, 3])
    check = ConstraintCheck(cost_limits=1.5)
    r = check(b)
    assert r.j_cost.tolist() == [2.0] and r.n_episodes == 2 and r.estimate == "episodes"
    assert r.violated.tolist() == [True] and r.most_violated == 0
    assert check.horizon == pytest.approx(6.5)


def test_sums_within_batch_without_episode_key_and_2d_batches():
    costs = torch.tensor([[[1.0], [0.0], [2.0]], [[0.0], [0.0], [0.0]]])
    dones = torch.tensor([[False, True, True], [False, False, True]])
    b = TensorDict({"next": {"cost": costs, "done": dones.unsqueeze(-1)}}, batch_size=[2, 3])
    r = ConstraintCheck(cost_limits=[1.0])(b)
    # episodes: (1+0)=1, 2, 0 -> mean 1.0
    assert r.j_cost.tolist() == [1.0] and r.n_episodes == 3 and not r.any_violated and r.most_violated is None


def test_tolerance_and_most_violated_of_several():
    b = batch_from([[1.0, 5.0, 0.5]], [True])
    check = ConstraintCheck(cost_limits=[0.8, 2.0, 0.0], tolerance=[0.5, 0.0, 0.6])
    r = check(b)
    assert r.violated.tolist() == [False, True, False]  # 1.0 <= 0.8+0.5; 5 > 2; 0.5 <= 0.6
    assert r.most_violated == 1
    torch.testing.assert_close(r.violation, torch.tensor([0.2, 3.0, 0.5]))


def test_fallback_when_no_episode_finished():
    check = ConstraintCheck(cost_limits=1.0, default_horizon=50)
    r = check(batch_from([[0.1]] * 4, [False] * 4))
    assert r.estimate == "per_step_rate" and r.n_episodes == 0
    assert r.j_cost.item() == pytest.approx(0.1 * 50) and r.most_violated == 0
    # once an episode of 20 steps finished, the horizon is its length
    check(batch_from([[0.0]], [True], step_count=[20]))
    r = check(batch_from([[0.1]] * 4, [False] * 4))
    assert r.j_cost.item() == pytest.approx(0.1 * 20)


def test_history_state_dict_round_trip_and_errors():
    check = ConstraintCheck(cost_limits=[1.0, 2.0], history=3)
    for c in range(5):
        check(batch_from([[float(c), 0.0]], [True], step_count=[7]))
    assert len(check.history) == 3 and check.last.j_cost.tolist() == [4.0, 0.0]
    other = ConstraintCheck(cost_limits=[0.0, 0.0])
    other.load_state_dict(check.state_dict())
    # running statistics restored; the limits stay the constructor's (the config owns them)
    assert other.limits.tolist() == [0.0, 0.0] and other.horizon == 7 and other.last.most_violated == 0
    with pytest.raises(ValueError, match="constraints"):
        ConstraintCheck(cost_limits=1.0).load_state_dict(check.state_dict())
    with pytest.raises(ValueError, match="constraints in its last dim"):
        check(batch_from([[1.0]], [True]))
    with pytest.raises(KeyError, match="cost"):
        check(TensorDict({"next": {"done": torch.ones(1, 1, dtype=torch.bool)}}, [1]))
    with pytest.raises(ValueError, match="cost_limits"):
        ConstraintCheck(cost_limits=-1.0)


def test_trainer_hook_registration():
    calls = {}

    class FakeTrainer:
        def register_op(self, dest, op):
            calls["dest"], calls["op"] = dest, op

        def register_module(self, name, module):
            calls["name"] = name

    check = ConstraintCheck(cost_limits=0.5)
    check.register(FakeTrainer())
    assert calls["dest"] == "batch_process" and calls["name"] == "constraint_check"
    b = batch_from([[1.0]], [True])
    assert calls["op"](b) is b and check.last.most_violated == 0


@pytest.mark.parametrize("cost_shape, done_shape", [((4,), (4,)), ((4,), (4, 1)), ((4, 1), (4,)), ((4, 1), (4, 1))])
def test_flat_and_trailing_dim_shapes_agree(cost_shape, done_shape):
    """cost [N] or [N, 1] and done [N] or [N, 1] (one constraint) give the same report."""
    cost = torch.tensor([0.0, 1.0, 0.0, 2.0]).reshape(cost_shape)
    done = torch.tensor([False, True, False, True]).reshape(done_shape)
    r = ConstraintCheck(cost_limits=1.0, tolerance=0.1)(TensorDict({"next": {"cost": cost, "done": done}}, [4]))
    assert r.j_cost.tolist() == [1.5] and r.n_episodes == 2 and r.most_violated == 0


def test_shape_mismatch_names_keys_and_shapes():
    check = ConstraintCheck(cost_limits=[1.0, 1.0])
    b = TensorDict({"next": {"cost": torch.zeros(4), "done": torch.zeros(4, dtype=torch.bool)}}, [4])
    with pytest.raises(ValueError, match=r"\('next', 'cost'\) has shape \(4,\) and \('next', 'done'\) \(4,\).*k = 2"):
        check(b)
    b = TensorDict({"next": {"cost": torch.zeros(4, 1), "done": torch.zeros(3, dtype=torch.bool)}}, [])
    with pytest.raises(ValueError, match=r"\('next', 'cost'\) has shape \(4, 1\) and \('next', 'done'\) \(3,\)"):
        ConstraintCheck(cost_limits=1.0)(b)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_cost_is_refused_not_judged_satisfied(bad):
    check = ConstraintCheck(cost_limits=1.0)
    with pytest.raises(ValueError, match=r"\('next', 'cost'\) holds 1 non-finite"):
        check(batch_from([[0.0], [bad]], [False, True]))
    with pytest.raises(ValueError, match=r"\('next', 'episode_cost'\) holds 1 non-finite"):
        check(batch_from([[0.0], [0.0]], [False, True], episode_cost=[[0.0], [bad]]))
    assert check.last is None  # nothing was reported
    with pytest.raises(ValueError, match="default_horizon"):
        ConstraintCheck(cost_limits=1.0, default_horizon=bad)
    with pytest.raises(ValueError, match="cost_limits"):
        ConstraintCheck(cost_limits=bad)


def test_set_keys_relative_with_next_implied():
    check = ConstraintCheck(cost_limits=1.0)
    b = TensorDict({"next": {"c": torch.tensor([[2.0]]), "d": torch.tensor([[True]])}}, [1])
    check.set_keys(cost="c", done="d")
    assert check(b).j_cost.tolist() == [2.0]
    with pytest.raises(ValueError, match=r"\"next\" is implied.*set_keys\(cost='c'\)"):
        check.set_keys(cost=("next", "c"))
    with pytest.raises(ValueError, match=r"unknown key name\(s\) \['reward'\].*cost.*done"):
        check.set_keys(reward="r")
    check.set_keys(cost=None)  # back to the default
    assert check.tensor_keys.cost == "cost"
    with pytest.raises(KeyError, match=r"\('next', 'cost'\).*set_keys\(cost=...\)"):
        check(b)
