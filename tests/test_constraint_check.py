import numpy as np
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


# ---------------------------------------------------------------------------------------------
# The windowed estimate and its standard error
def episodes_batch(episode_costs):
    """A flat batch in which each given episode (k costs) finishes on its own step."""
    costs = [list(c) for c in episode_costs]
    return batch_from(costs, [True] * len(costs), episode_cost=costs, step_count=[10] * len(costs))


BATCHES = [[[0.0, 1.0], [2.0, 0.0]], [[0.0, 0.0], [0.0, 3.0], [4.0, 0.0]], [[2.0, 2.0]], [[1.0, 0.0], [0.0, 0.0]]]


def test_window_pools_the_last_k_batches_and_the_se_is_std_over_sqrt_n():
    check = ConstraintCheck(cost_limits=[1.0, 1.0], window=2)
    reports = [check(episodes_batch(b)) for b in BATCHES]
    for i, r in enumerate(reports):
        pooled = np.array([e for b in BATCHES[max(0, i - 1):i + 1] for e in b])  # the last 2 batches, by hand
        assert r.n_episodes == len(pooled) and r.n_batch_episodes == len(BATCHES[i])
        np.testing.assert_allclose(r.j_cost.numpy(), pooled.mean(0), rtol=1e-6)
        np.testing.assert_allclose(r.std_error.numpy(), pooled.std(0, ddof=1) / np.sqrt(len(pooled)), rtol=1e-6)
        np.testing.assert_allclose(r.j_batch.numpy(), np.array(BATCHES[i]).mean(0), rtol=1e-6)
        logged = r.to_dict()
        assert logged["constraint/j_se_1"] == pytest.approx(float(r.std_error[1]))
        assert logged["constraint/j_batch_0"] == pytest.approx(float(r.j_batch[0]))
        assert logged["constraint/n_episodes"] == len(pooled)


def test_window_1_and_z_0_are_the_single_batch_check():
    check = ConstraintCheck(cost_limits=[1.0, 1.0], tolerance=0.05)
    assert (check.window, check.z) == (1, 0.0)
    for b in BATCHES:
        r = check(episodes_batch(b))
        mean = torch.tensor(b, dtype=torch.float64).mean(0)
        assert torch.equal(r.j_cost, mean.float()) and torch.equal(r.j_batch, r.j_cost)
        assert r.violated.tolist() == (mean - 1.0 > 0.05).tolist()
    assert torch.isnan(check(episodes_batch([[3.0, 0.0]])).std_error).all()  # one episode: no SE


def test_the_standard_error_margin_flips_the_decision():
    # J = 0.3 over 4 episodes (0, 0, 0.6, 0.6): SE = 0.3464 / 2 = 0.1732; d + tol = 0.25
    batch = episodes_batch([[0.0], [0.0], [0.6], [0.6]])
    point = ConstraintCheck(cost_limits=0.2, tolerance=0.05)(batch)
    assert point.j_cost.item() == pytest.approx(0.3) and point.most_violated == 0
    assert point.std_error.item() == pytest.approx(np.std([0, 0, 0.6, 0.6], ddof=1) / 2, rel=1e-6)
    careful = ConstraintCheck(cost_limits=0.2, tolerance=0.05, z=1.0)(batch)  # 0.3 - 0.173 < 0.25: holds
    assert careful.most_violated is None and not careful.any_violated
    assert careful.violation.item() == pytest.approx(0.1)  # the reported violation stays J - d
    clear = ConstraintCheck(cost_limits=0.2, tolerance=0.05, z=1.0)(episodes_batch([[0.6], [0.6], [0.8], [0.6]]))
    assert clear.most_violated == 0  # far above the limit: violated with the margin too
    # no SE (one episode): the margin is 0, the point estimate decides
    assert ConstraintCheck(cost_limits=0.2, z=3.0)(episodes_batch([[1.0]])).most_violated == 0


def test_most_violated_ranks_by_the_confidence_adjusted_violation():
    # constraint 0: J = 1.5 from noisy episodes (SE 1.5); constraint 1: J = 1.2 from steady ones (SE 0)
    batch = episodes_batch([[0.0, 1.2], [3.0, 1.2]])
    assert ConstraintCheck(cost_limits=[0.0, 0.0])(batch).most_violated == 0
    assert ConstraintCheck(cost_limits=[0.0, 0.0], z=1.0)(batch).most_violated == 1


def test_window_uses_earlier_episodes_when_the_batch_has_none():
    check = ConstraintCheck(cost_limits=1.0, window=3, default_horizon=50)
    check(episodes_batch([[2.0], [4.0]]))
    r = check(batch_from([[0.1]] * 4, [False] * 4))
    assert r.estimate == "episodes" and r.n_episodes == 2 and r.j_cost.item() == pytest.approx(3.0)
    assert r.n_batch_episodes == 0 and r.j_batch.item() == pytest.approx(0.1 * 10)  # rate x horizon (10 steps)
    fresh = ConstraintCheck(cost_limits=1.0, window=3, default_horizon=50)(batch_from([[0.1]] * 4, [False] * 4))
    assert fresh.estimate == "per_step_rate" and fresh.j_cost.item() == pytest.approx(5.0)


def test_window_buffer_round_trips_through_state_dict_and_resume_is_exact():
    def make():
        return ConstraintCheck(cost_limits=[1.0, 1.0], window=3, z=1.0)

    full = make()
    expected = [full(episodes_batch(b)).to_dict() for b in BATCHES]
    first = make()
    first(episodes_batch(BATCHES[0]))
    first(episodes_batch(BATCHES[1]))
    resumed = make()
    resumed.load_state_dict(first.state_dict())
    got = [resumed(episodes_batch(b)).to_dict() for b in BATCHES[2:]]
    assert got == expected[2:]
    # a state dict from before the window existed: the buffer starts empty
    old = first.state_dict()
    del old["window"]
    for r in old["history"]:
        for name in ("std_error", "j_batch", "n_batch_episodes"):
            del r[name]
    legacy = make()
    legacy.load_state_dict(old)
    assert len(legacy._window) == 0 and "constraint/j_se_0" not in legacy.last.to_dict()


@pytest.mark.parametrize("kwargs, message", [
    ({"window": 0}, "window must be an integer >= 1"), ({"window": 2.0}, "window"), ({"window": True}, "window"),
    ({"z": -1.0}, "z must be a finite number >= 0"), ({"z": float("nan")}, "z must be"), ({"z": "1"}, "z must be"),
])
def test_bad_window_and_z_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ConstraintCheck(cost_limits=1.0, **kwargs)


@pytest.mark.parametrize("kwargs, message", [
    ({"cost_limits": "0.2"}, "cost_limits must be a number or a list of numbers, got '0.2'"),
    ({"cost_limits": [0.2, "x"]}, "cost_limits must be a number or a list of numbers"),
    ({"cost_limits": [[0.2], [0.3]]}, "cost_limits must be a number or a list of numbers"),
    ({"cost_limits": True}, "cost_limits must be a number or a list of numbers"),
    ({"cost_limits": []}, "cost_limits must hold at least one limit"),
    ({"cost_limits": [0.2, 0.3], "tolerance": [0.1, 0.1, 0.1]}, r"tolerance must be one number or one per constraint \(2\)"),
    ({"cost_limits": 0.2, "tolerance": None}, "tolerance must be a number or a list of numbers, got None"),
    ({"cost_limits": float("nan")}, "cost_limits must be finite and >= 0"),
])
def test_wrong_types_and_shapes_of_limits_are_refused_by_name(kwargs, message):
    """It used to be torch's own TypeError or RuntimeError (expand_as) from inside the constructor."""
    with pytest.raises(ValueError, match=message):
        ConstraintCheck(**kwargs)


def test_limits_as_numbers_lists_tensors_and_arrays_alike():
    import numpy as np

    for limits in (0.2, [0.2], (0.2,), torch.tensor([0.2]), np.array([0.2]), torch.tensor(0.2), np.float32(0.2)):
        check = ConstraintCheck(cost_limits=limits, tolerance=0.05)
        assert check.num_constraints == 1 and check.limits.tolist() == pytest.approx([0.2])
    assert ConstraintCheck(cost_limits=[0.2, 0.3], tolerance=[0.1, 0.0]).tolerance.tolist() == [0.1, 0.0]
