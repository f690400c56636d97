"""EnvObjectives: any env's info keys or vector reward -> objectives [*, K] and cost [*, k], through GymEnv."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymWrapper, RewardSum, TransformedEnv

from dsmop_torchrl.transforms import EnvObjectives


class TwoRewardEnv(gym.Env):
    """MO-Gymnasium's convention (a vector reward, its reward_space) plus Safety-Gymnasium's
    (Python scalars in info: ``cost`` a float, ``hazard`` a bool). Step t gives reward [t, -t]."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.reward_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {"cost": 0.0, "hazard": False}

    def step(self, action):
        self.t += 1
        reward = np.array([self.t, -self.t], np.float32)
        info = {"cost": float(action), "hazard": bool(self.t % 2)}
        return np.zeros(2, np.float32), reward, self.t >= 4, False, info


def make_env(transform: EnvObjectives, extra_info=()) -> TransformedEnv:
    env = GymWrapper(TwoRewardEnv(), categorical_action_encoding=True)
    env.set_info_dict_reader(transform.info_reader(extra=extra_info))
    return TransformedEnv(env, transform)


def test_vector_reward_and_info_cost_with_scale_and_shift():
    t = EnvObjectives([("reward", 0), ("reward", 1)], ["cost", "hazard"], objective_scale=[1.0, 0.5],
                      objective_shift=[0.0, 1.0], cost_scale=2.0)
    env = make_env(t)
    td = env.rollout(4, lambda td: td.set("action", torch.tensor(1)))
    t_ = torch.arange(1.0, 5.0)
    torch.testing.assert_close(td["next", "objectives"], torch.stack([t_, -t_ * 0.5 + 1.0], -1))
    hazard = (t_ % 2).float()
    torch.testing.assert_close(td["next", "cost"], torch.stack([torch.full((4,), 2.0), 2.0 * hazard], -1))
    assert env.reward_spec["objectives"].shape == (2,) and env.reward_spec["cost"].shape == (2,)
    # the info's "cost" became the output: no observation of that name with another shape
    assert "cost" not in env.observation_spec.keys()
    assert td["next", "reward"].shape == (4, 2)  # the env's vector reward, untouched


def test_a_collector_runs_the_env_and_the_reset_carries_no_info_cost():
    """The info reader reads reset's info too; "cost" named like the output stays out of the root."""
    from torchrl.collectors import Collector

    env = make_env(EnvObjectives([("reward", 0), ("reward", 1)], ["cost"]))
    assert "cost" not in env.reset().keys()
    collector = Collector(env, lambda td: td.set("action", torch.tensor(1)), frames_per_batch=6, total_frames=12)
    batches = list(collector)
    collector.shutdown()
    assert [b["next", "cost"].shape for b in batches] == [(6, 1), (6, 1)]
    torch.testing.assert_close(batches[1]["next", "cost"], torch.ones(6, 1))


def test_info_objectives_with_a_utility_and_episode_sums():
    t = EnvObjectives(["hazard", ("reward", 0)], ["cost"], utility_weights=[1.0, 0.1])
    env = make_env(t).append_transform(RewardSum(in_keys=["reward", "objectives", "cost"]))
    td = env.rollout(4, lambda td: td.set("action", torch.tensor(0)))
    t_ = torch.arange(1.0, 5.0)
    torch.testing.assert_close(td["next", "reward"], ((t_ % 2) + 0.1 * t_).unsqueeze(-1))
    torch.testing.assert_close(td["next", "episode_objectives"][-1], torch.tensor([2.0, 10.0]))
    torch.testing.assert_close(td["next", "cost"], torch.zeros(4, 1))


def test_a_missing_info_key_is_named():
    t = EnvObjectives([("reward", 0)], ["cost", "speeding"])
    env = make_env(t)  # its info reader asks the env for "speeding", which the env's info lacks
    with pytest.raises(KeyError, match="'speeding'"):
        env.rollout(2)
    # read but absent from the step: named too
    t = EnvObjectives([("reward", 0)], ["speeding"])
    td = TensorDict(next=TensorDict(reward=torch.ones(3, 2), batch_size=[3]), batch_size=[3])
    with pytest.raises(KeyError, match="'speeding'.*info_reader"):
        t._step(td, td["next"])


def test_wrong_shapes_are_named():
    t = EnvObjectives([("reward", 0)], ["cost"])
    td = TensorDict(next=TensorDict(reward=torch.ones(3, 2), cost=torch.ones(3, 2), batch_size=[3]), batch_size=[3])
    with pytest.raises(ValueError, match="'cost' has shape \\[3, 2\\]"):
        t._step(td, td["next"])
    t = EnvObjectives([("reward", 2)], ["cost"])
    td = TensorDict(next=TensorDict(reward=torch.ones(3, 2), cost=torch.ones(3), batch_size=[3]), batch_size=[3])
    with pytest.raises(ValueError, match="'reward'\\[2\\]"):
        t._step(td, td["next"])
    # against the env's reward spec, when the transform is appended
    with pytest.raises(ValueError, match="'reward'\\[2\\] is out of range"):
        make_env(EnvObjectives([("reward", 2)], ["cost"])).reward_spec


@pytest.mark.parametrize("kwargs, match", [
    (dict(objectives=[], costs=["cost"]), "objectives must be a non-empty"),
    (dict(objectives=[("reward", 0)], costs=[]), "costs must be a non-empty"),
    (dict(objectives="reward", costs=["cost"]), "objectives must be a non-empty"),
    (dict(objectives=[("reward", -1)], costs=["cost"]), "column of 'reward' must be >= 0"),
    (dict(objectives=[("reward", 0), ("reward", 0)], costs=["cost"]), "one column only"),
    (dict(objectives=[("reward", 0)], costs=["cost"], cost_scale=[1.0, 2.0]), "cost_scale"),
    (dict(objectives=[("reward", 0)], costs=["cost"], objective_shift=float("nan")), "objective_shift"),
    (dict(objectives=[("reward", 0)], costs=[3]), "a source is a key"),
])
def test_bad_settings_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EnvObjectives(**kwargs)
