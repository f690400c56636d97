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


@pytest.mark.parametrize("config, message", [
    ({"goal_x": math.nan}, "goal_x must be finite, got nan"),
    ({"ego_speed": math.inf}, "ego_speed must be finite"),
    ({"main_road_speed": (21.0, math.nan)}, r"main_road_speed\[1\] must be finite"),
    ({"observation": {"type": "MergeKinematics", "vehicles_count": 8, "features_range": {"x": [-math.inf, 1]}}},
     r"observation.features_range.x\[0\] must be finite"),
    ({"goal_x": 1e30}, r"goal_x must be a number in \(0, 460\]"),
    ({"goal_x": 0.0}, r"goal_x must be a number in \(0, 460\]"),
    ({"ego_speed": -5.0}, r"ego_speed must be a number in \[0, 100\]"),
    ({"main_road_speed": (25.0, 21.0)}, "main_road_speed must be a pair"),
    ({"main_road_speed": (-1.0, 21.0)}, "main_road_speed must be a pair"),
    ({"main_road_speed": 21.0}, "main_road_speed must be a pair"),
    ({"traffic_start": 500.0, "traffic_end": 440.0}, r"traffic_end must be >= traffic_start \(500\)"),
    ({"end_zone_length": 200.0}, r"end_zone_length must be a number in \[0, 80\]"),
    ({"neighbour_range": 0.0}, "neighbour_range must be a number in"),
    ({"time_limit": 1e30}, r"time_limit must be a positive number of seconds \(at most 3600\)"),
])
def test_env_refuses_a_config_that_makes_the_task_impossible(config, message):
    """A nan or inf anywhere in the config, or a goal, speed or traffic layout no episode can
    complete, is refused by name at construction (it used to run, every episode failing)."""
    from dsmop_torchrl.envs import make_merge_env

    with pytest.raises(ValueError, match=message):
        MergeRampEnv(config=config)
    with pytest.raises(ValueError, match=message):
        make_merge_env("medium", config=config)


@pytest.mark.parametrize("density", [0.7, (0.5, 0.6, 0.7), ("a", "b"), None])
def test_a_density_that_is_no_level_or_pair_is_refused_by_name(density):
    from dsmop_torchrl.envs import make_merge_env, resolve_density

    with pytest.raises(ValueError, match=r"density must be a level name \['high', 'low', 'medium'\] or a \(lo, hi\) pair"):
        resolve_density(density)
    with pytest.raises(ValueError, match="density must be a level name"):
        make_merge_env(density)
    assert resolve_density([0.5, 0.6]) == (0.5, 0.6)


def test_the_agents_critic_loop_refuses_a_non_finite_batch():
    """DSMOPAgent's stage A runs the losses' equations without their forward: the input guard runs
    once per update instead, naming the entry."""
    from test_agent import build_agent, fixed_batch, small_config

    actor, agent = build_agent(small_config("dsmop"))
    batch = fixed_batch(actor)
    batch["observation"][3, 0] = float("nan")
    with pytest.raises(ValueError, match=r"MultiHeadValueLoss: the input entry 'observation' holds \d+ non-finite"):
        agent.update(batch)


def _sizes_1e12():
    from torchrl.data import OneHot

    from dsmop_torchrl.modules import MultiHeadValue, SharedStateEncoder, make_actor
    from dsmop_torchrl.objectives.multihead_sac import make_multihead_qvalue_network
    from dsmop_torchrl.train.baselines.sac import make_qvalue_module

    huge = 10**12
    return [
        ("actor hidden", lambda: make_actor((7, 5), n_actions=5, hidden=[huge])),
        ("encoder latent_dim", lambda: SharedStateEncoder((7, 5), latent_dim=huge, hidden=(32,))),
        ("encoder obs_shape", lambda: SharedStateEncoder((huge, 5), latent_dim=16, hidden=(32,))),
        ("head hidden", lambda: MultiHeadValue(SharedStateEncoder((7, 5), latent_dim=16, hidden=(32,)), num_heads=4,
                                               head_hidden=[huge])),
        ("SAC Q hidden", lambda: make_qvalue_module((7, 5), OneHot(5), hidden=[256, huge])),
        ("multi-head Q hidden", lambda: make_multihead_qvalue_network((7, 5), 5, 4, hidden=[huge])),
    ]


@pytest.mark.parametrize("index", range(6), ids=[n for n, _ in _sizes_1e12()])
def test_a_size_of_1e12_is_refused_by_name_not_by_the_allocator(index):
    _, build = _sizes_1e12()[index]
    with pytest.raises(ValueError, match=r"would hold [\d,]+ weights .* more than 2,147,483,648; widths"):
        build()


@pytest.mark.parametrize("num_heads", [0, 10**12, 2.0, True])
def test_num_heads_outside_its_range_is_refused(num_heads):
    from dsmop_torchrl.modules import MultiHeadValue, SharedStateEncoder

    with pytest.raises(ValueError, match=r"num_heads must be an int in \[1, 1024\]"):
        MultiHeadValue(SharedStateEncoder((7, 5), latent_dim=16, hidden=(32,)), num_heads=num_heads)
