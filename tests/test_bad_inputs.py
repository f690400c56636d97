"""Bad inputs to the reward settings and the env config: a clear error naming the field, before any step."""
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import dsmop_torchrl  # noqa: F401  (registers the env ids)
from dsmop_torchrl import rewards
from dsmop_torchrl.envs import MergeRampEnv
from dsmop_torchrl.transforms import MultiObjectiveReward

BAD_REWARD_SETTINGS = [
    ({"xi": (1.0, math.nan, 1.0)}, ValueError, r"xi\[1\] must be finite"),
    ({"xi": (math.inf, 1.0, 1.0)}, ValueError, r"xi\[0\] must be finite"),
    ({"xi": (1.0, 1.0)}, ValueError, "xi must be 3 weights"),
    ({"xi": (0.0, 0.0, 0.0)}, ValueError, "positive sum"),
    ({"xi": ("a", 1, 1)}, TypeError, r"xi\[0\] must be a number"),
    ({"w_steer": math.nan}, ValueError, "w_steer must be finite"),
    ({"w_steer": -0.1}, ValueError, "w_steer must be >= 0"),
    ({"lambda_c": math.inf}, ValueError, "lambda_c must be finite"),
    ({"lambda_c": math.nan}, ValueError, "lambda_c must be finite"),
    ({"v_max": 0.0}, ValueError, "v_max must be > 0"),
    ({"flow_scale": "abc"}, TypeError, "flow_scale must be a number"),
]


@pytest.mark.parametrize("settings, error, message", BAD_REWARD_SETTINGS)
def test_transform_refuses_non_finite_or_out_of_range_settings(settings, error, message):
    with pytest.raises(error, match=message):
        MultiObjectiveReward(**settings)


@pytest.mark.parametrize("settings, error, message", [s for s in BAD_REWARD_SETTINGS if "crash_penalty" not in s[0]])
def test_env_refuses_the_same_reward_settings(settings, error, message):
    with pytest.raises(error, match=message):
        MergeRampEnv(config=settings)


def test_crash_penalty_and_the_utility_refuse_nan():
    with pytest.raises(ValueError, match="crash_penalty must be finite"):
        MultiObjectiveReward(crash_penalty=math.nan)
    objs = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="xi weights must be finite"):
        rewards.utility(objs, (1.0, math.nan, 1.0), 30.0, 10.0, 0.5)
    assert rewards.utility(objs, np.ones(3), 30.0, 10.0, 0.5).shape == (2,)  # array weights are fine


def test_env_refuses_unknown_top_level_keys_naming_them_and_the_valid_ones():
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['lanes', 'speed'\]; valid keys: .*density_range"):
        MergeRampEnv(config={"lanes": 3, "speed": 1, "density_range": (0.5, 0.6)})
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['lanes'\]"):
        gym.make("dsmop/MergeRamp-v0", config={"lanes": 3})
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['bogus'\]"):
        MergeRampEnv().configure({"bogus": 1})
    env = MergeRampEnv()
    env.configure({"time_limit": 10.0})  # every key of default_config() is valid
    assert all(key in MergeRampEnv.default_config() for key in env.config)
