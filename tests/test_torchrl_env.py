"""The TorchRL side: info reader, MultiObjectiveReward, make_merge_env in ParallelEnv and collectors."""
import functools

import pytest
import torch
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from dsmop_torchrl.envs import make_merge_env
from dsmop_torchrl.transforms import MultiObjectiveReward

SLOW_SIM = {"fast_simulation": False}


@pytest.mark.parametrize("action", ["DiscreteMetaAction", "ContinuousAction"])
def test_specs(action):
    env = make_merge_env("high", config={"action": {"type": action}}, seed=0)
    check_env_specs(env)
    assert set(env.reward_keys) == {"reward", "objectives", "cost"}


def test_transform_matches_equations_computed_from_info():
    w_steer, lambda_c, xi, v_max, flow_scale = 0.3, 2.0, (1.0, 2.0, 0.5), 30.0, 10.0
    # v0: its random-action episodes reach the invalid-action cost in 60 steps on every torch seed
    # tried (v1's, since the library default moved to it, on 3 of 5), which the last assert needs;
    # the random actions come from torch's global RNG, so it is seeded here
    torch.manual_seed(0)
    env = make_merge_env("high", reward=dict(w_steer=w_steer, lambda_c=lambda_c, xi=xi,
                                             v_max=v_max, flow_scale=flow_scale), seed=0, env_id="dsmop/MergeRamp-v0")
    td = env.rollout(60, break_when_any_done=False)
    nxt = td["next"]
    dt = 0.2
    for t in range(td.shape[0]):
        g = lambda k: float(nxt[k][t])  # noqa: E731
        eff = (g("ego_x") - g("ego_x_prev")) / dt
        flow = -abs(g("ego_vx") - g("neighbour_vx"))
        comf = -(g("abs_accel") + w_steer * g("abs_steering"))
        cost = float(nxt["crashed"][t]) + g("other_crashes") + lambda_c * float(nxt["in_zone"][t] and nxt["invalid_action"][t])
        torch.testing.assert_close(nxt["objectives"][t], torch.tensor([eff, flow, comf]), rtol=1e-5, atol=1e-4)
        assert float(nxt["cost"][t, 0]) == pytest.approx(cost)
        n = [min(max(eff / v_max, 0), 1), 1 - min(max(-flow / flow_scale, 0), 1), 1 - min(max(-comf / (1 + w_steer), 0), 1)]
        utility = sum(x * n_i for x, n_i in zip(xi, n)) / sum(xi)
        assert float(nxt["reward"][t, 0]) == pytest.approx(utility, abs=1e-5)
        assert 0.0 <= utility <= 1.0
    # the invalid-action cost does occur under random actions (lane changes on the ramp)
    assert float(nxt["cost"].sum()) > 0


def test_episode_sums_and_crash_penalty():
    env = make_merge_env("high", reward=dict(crash_penalty=1.0), seed=1)
    td = env.rollout(200, break_when_any_done=True)
    nxt = td["next"]
    assert nxt["done"][-1].item()
    torch.testing.assert_close(nxt["episode_cost"][-1], nxt["cost"].sum(0))
    torch.testing.assert_close(nxt["episode_objectives"][-1], nxt["objectives"].sum(0), rtol=1e-4, atol=1e-3)
    crashed = nxt["crashed"]
    if crashed.any():  # the crash step's reward has the penalty subtracted
        assert float(nxt["reward"][crashed.nonzero()[0, 0]]) < 0.0


def test_transform_rejects_bad_settings_and_missing_info():
    with pytest.raises(ValueError, match="xi"):
        MultiObjectiveReward(xi=(1.0, 1.0))
    with pytest.raises(ValueError, match="v_max"):
        MultiObjectiveReward(v_max=0.0)
    with pytest.raises(ValueError, match="lambda_c"):
        MultiObjectiveReward(lambda_c=-1.0)
    from tensordict import TensorDict

    with pytest.raises(KeyError, match="ego_x"):
        MultiObjectiveReward()._step(TensorDict(), TensorDict())


def test_unknown_density_level():
    with pytest.raises(ValueError, match="density level"):
        make_merge_env("extreme")


@pytest.mark.slow
def test_parallel_env_and_collectors_under_spawn():
    from torchrl.collectors import Collector, MultiSyncCollector

    create = functools.partial(make_merge_env, "medium", config=SLOW_SIM)
    penv = ParallelEnv(2, create, mp_start_method="spawn")
    try:
        penv.set_seed(0)
        td = penv.rollout(5, break_when_any_done=False)
        assert td.shape == (2, 5) and td["next", "objectives"].shape == (2, 5, 3)
    finally:
        penv.close()

    single = Collector(create, policy=None, frames_per_batch=20, total_frames=40)
    batches = [b for b in single]
    single.shutdown()
    assert len(batches) == 2 and batches[0]["next", "cost"].shape[-1] == 1

    multi = MultiSyncCollector([create, create], policy=None, frames_per_batch=40, total_frames=40)  # torchrl's default start method: spawn
    try:
        batch = next(iter(multi))
        assert batch.numel() == 40 and "objectives" in batch["next"].keys()
    finally:
        multi.shutdown()
