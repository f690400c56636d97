"""benchmarks/peer_baselines.py: the reference's MDP is our recipe's, step for step; a tiny pair runs end to end.

The reward tests need no stable-baselines3 (they run in CI); the training test is skipped without it
(the ``bench`` extra, which CI does not install).
"""
import importlib.util
import json
import math
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from dsmop_torchrl.train.baselines.common import absorbing_success_utility
from dsmop_torchrl.transforms import MultiObjectiveReward

ROOT = Path(__file__).resolve().parent.parent
LANE_LEFT, IDLE = 0, 1


@pytest.fixture(scope="module")
def peer():
    spec = importlib.util.spec_from_file_location("peer_baselines", ROOT / "benchmarks" / "peer_baselines.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def config(peer, tmp_path_factory):
    return peer.recipe_config("ppo", 2048, 0, "absorbing", tmp_path_factory.mktemp("run"), 2, 1)


# ------------------------------------------------------------------------------ a hand-built episode
def info(x: float, x_prev: float, vx: float, crashed: bool = False, success: bool = False) -> dict:
    return {"ego_x": x, "ego_x_prev": x_prev, "dt": 0.2, "ego_vx": vx, "neighbour_vx": 24.0, "abs_accel": 0.25,
            "abs_steering": 0.1, "crashed": crashed, "other_crashes": 0, "in_zone": False,
            "invalid_action": False, "is_success": success}


class ScriptedEnv(gymnasium.Env):
    """Replays (info, terminated, truncated) steps; episodes restart at the script's next entry."""

    observation_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gymnasium.spaces.Discrete(5)

    def __init__(self, script) -> None:
        self.script, self.i = script, 0

    def reset(self, *, seed=None, options=None):
        return np.zeros(2, np.float32), {}

    def step(self, action):
        step_info, terminated, truncated = self.script[self.i]
        self.i += 1
        return np.zeros(2, np.float32), 0.5, terminated, truncated, dict(step_info)


#: episode 1: three steps, a success at the third; episode 2: a crash at its second; episode 3: a time-out
SCRIPT = [(info(30.0, 25.0, 25.0), False, False), (info(35.0, 30.0, 26.0), False, False),
          (info(41.0, 35.0, 30.0, success=True), True, False),
          (info(30.0, 25.0, 25.0), False, False), (info(34.0, 30.0, 20.0, crashed=True), True, False),
          (info(30.0, 25.0, 25.0), False, False), (info(36.0, 30.0, 30.0), False, True)]
EPISODES = [3, 2, 2]
HORIZON, GAMMA, PENALTY = 10, 0.9, 1.0


def wrapper_rewards(peer, success_end: str) -> list[float]:
    reward = {"w_steer": 0.5, "lambda_c": 1.0, "xi": [1.0, 1.0, 1.0], "v_max": 30.0, "flow_scale": 10.0,
              "crash_penalty": PENALTY}
    env = peer.MergeRewardWrapper(ScriptedEnv(SCRIPT), reward, success_end, HORIZON, GAMMA)
    out = []
    for steps in EPISODES:
        env.reset()
        for _ in range(steps):
            out.append(env.step(IDLE)[1])
    return out


def recipe_rewards(success_end: str) -> torch.Tensor:
    """The same steps as our recipe shapes them: a [T] batch through MultiObjectiveReward's step
    rewards and, with the absorbing end, absorbing_success_utility (the recipe's own call)."""
    steps = [s for s, _, _ in SCRIPT]
    nxt = {key: torch.as_tensor([s[key] for s in steps]) for key in MultiObjectiveReward.INFO_IN_KEYS}
    _, _, reward = MultiObjectiveReward(crash_penalty=PENALTY).step_rewards(lambda key: nxt[key])
    count = torch.tensor([[k + 1] for n in EPISODES for k in range(n)])
    batch = TensorDict({"next": {"reward": reward, "terminated": torch.tensor([[t] for _, t, _ in SCRIPT]),
                                 "is_success": torch.tensor([[s["is_success"]] for s in steps]),
                                 "step_count": count}}, batch_size=[len(SCRIPT)])
    if success_end == "absorbing":
        absorbing_success_utility(batch, horizon=HORIZON, gamma=GAMMA)
    return batch.get(("next", "reward")).squeeze(-1)


@pytest.mark.parametrize("success_end", ["terminal", "absorbing"])
def test_wrapper_rewards_equal_the_recipe_shaping_on_a_hand_built_episode(peer, success_end):
    got = torch.tensor(wrapper_rewards(peer, success_end), dtype=torch.float32)
    assert torch.equal(got, recipe_rewards(success_end))


def test_wrapper_rewards_by_hand(peer):
    terminal, absorbing = wrapper_rewards(peer, "terminal"), wrapper_rewards(peer, "absorbing")
    # the success at step 3: R = 10 - 3 steps continue at 1, discounted from the next step on
    bonus = GAMMA * (1 - GAMMA**7) / (1 - GAMMA)
    assert absorbing[2] - terminal[2] == pytest.approx(bonus, abs=1e-5)
    # every other step (a crash, a time-out, ordinary steps) is the same under both ends
    assert [a for i, a in enumerate(absorbing) if i != 2] == [t for i, t in enumerate(terminal) if i != 2]
    # the crash step: its utility minus the penalty (no penalty: the same step is 1 higher)
    no_penalty = peer.MergeRewardWrapper(ScriptedEnv(SCRIPT[3:5]), {"crash_penalty": 0.0}, "terminal", HORIZON, GAMMA)
    no_penalty.reset()
    no_penalty.step(IDLE)
    assert terminal[4] == pytest.approx(no_penalty.step(IDLE)[1] - PENALTY, abs=1e-6)
    assert all(0.0 <= r <= 1.0 for i, r in enumerate(terminal) if i != 4)


def test_wrapper_refuses_an_unresolved_penalty_and_an_unknown_end(peer):
    with pytest.raises(ValueError, match="crash_penalty"):
        peer.MergeRewardWrapper(ScriptedEnv(SCRIPT), {"crash_penalty": "auto"}, "terminal", HORIZON, GAMMA)
    with pytest.raises(ValueError, match="success_end"):
        peer.MergeRewardWrapper(ScriptedEnv(SCRIPT), {"crash_penalty": 1.0}, "absorb", HORIZON, GAMMA)


# ------------------------------------------------------------------------------ the real env, both paths
@pytest.mark.parametrize("action, outcome, success_end", [(LANE_LEFT, "is_success", "absorbing"),
                                                           (IDLE, "crashed", "terminal")])
def test_training_env_is_the_recipes_mdp_step_for_step(peer, config, action, outcome, success_end):
    """Seed 0 of the recipe's training env (make_merge_env, the GymEnv path the native batched env
    reproduces), one fixed action to the episode's end: the same observations, flags and rewards as
    the gymnasium env SB3 trains on. LANE_LEFT merges (a success at step 69: the absorbing bonus),
    IDLE runs into the acceleration lane's end (a crash: the penalty). The hand-built episode above
    covers each end on every kind of step."""
    from dsmop_torchrl.envs import make_merge_env
    from dsmop_torchrl.train.dsmop import episode_horizon

    c = {**config, "success_end": success_end}
    ours = make_merge_env(c["env"]["density"], config=c["env"]["config"], reward=c["reward"], env_id=c["env"]["id"],
                          seed=0)
    onehot = torch.nn.functional.one_hot(torch.tensor(action), 5)
    rollout = ours.rollout(200, policy=lambda td: td.set("action", onehot))
    ours.close()
    if success_end == "absorbing":
        absorbing_success_utility(rollout, horizon=episode_horizon(c), gamma=c["critic"]["gamma"])

    env = peer.make_training_env(c)
    env.reset(seed=0)  # TorchRL's set_seed resets with the seed; its rollout's reset is the next episode
    obs, _ = env.reset()
    observations, rewards, info = [obs], [], {}
    for _ in range(len(rollout)):
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        rewards.append(reward)
    env.close()
    assert terminated and info[outcome]
    assert bool(rollout["next", outcome][-1])
    assert np.array_equal(np.stack(observations[:-1]), rollout["observation"].numpy())
    assert torch.equal(torch.tensor(rewards, dtype=torch.float32), rollout["next", "reward"].squeeze(-1))
    if success_end == "absorbing" and outcome == "is_success":
        assert rewards[-1] > 1.0  # the bonus is there
    if outcome == "crashed":
        assert rewards[-1] < 0.0  # the penalty is there


def test_mcnemar_exact_by_hand(peer):
    # 3 discordant pairs, all one way: p = 2 * (1/2)^3; 1 each way: p = 1; none: p = 1
    assert peer.discordant([True, True, True, False, True], [False, False, False, False, True]) == (3, 0, 0.25)
    assert peer.discordant([True, False], [False, True]) == (1, 1, 1.0)
    assert peer.discordant([False], [False]) == (0, 0, 1.0)
    with pytest.raises(ValueError, match="same episodes"):
        peer.discordant([True], [True, False])


def test_frames_must_be_whole_epochs(peer, tmp_path):
    with pytest.raises(ValueError, match="multiple of --frames-per-epoch"):
        peer.recipe_config("ppo", 3000, 0, "terminal", tmp_path, 2, 1)


# ------------------------------------------------------------------------------ a tiny pair, end to end
@pytest.mark.slow
def test_tiny_pair_trains_and_evaluates_both(peer, tmp_path):
    pytest.importorskip("stable_baselines3")
    pair = peer.main(["--impl", "both", "--frames", "256", "--frames-per-epoch", "128", "--episodes", "2",
                      "--seed", "3", "--success-end", "absorbing", "--out", str(tmp_path)])
    folder = tmp_path / "ppo_absorbing_f256" / "seed3"
    assert json.loads((folder / "pair.json").read_text())["runs"].keys() == {"sb3", "ours"}
    for impl in ("sb3", "ours"):
        results = json.loads((folder / impl / "results.json").read_text())
        assert results["frames"] == 256 and results["seed"] == 3 and results["success_end"] == "absorbing"
        assert results["crash_penalty"] == 1.0 and results["env_id"] == "dsmop/MergeRamp-v1"
        assert set(results["levels"]) == {"low", "medium", "high"}
        assert all(len(results["per_episode"][level]["success"]) == 2 for level in results["levels"])
        assert results["machine"]["cpu"] and results["protocol"]["deterministic"] is True
        assert math.isfinite(results["train_wall_s"]) and math.isfinite(pair["runs"][impl]["eval_wall_s"])
    sb3 = json.loads((folder / "sb3" / "results.json").read_text())
    assert sb3["impl"] == "stable-baselines3" and sb3["sb3_hyperparameters"]["n_steps"] == 128
    assert sb3["policy"].startswith("SB3Policy(")
    table = peer.summary_table(folder)
    assert table.count("| SB3 PPO |") == 3 and table.count("| our PPO |") == 3 and "McNemar" in table


# ------------------------------------------------------------------------------ pairs over seeds
def _fake_results(success: str, cost: float) -> dict:
    levels = {lv: {"n_episodes": len(success), "success_rate": success.count("1") / len(success), "avg_cost": cost}
              for lv in ("low", "medium", "high")}
    per_episode = {lv: {"first_seed": 1000 * i, "success": success, "cost": [cost] * len(success)}
                   for i, lv in enumerate(levels)}
    return {"protocol": {"deterministic": True}, "levels": levels, "per_episode": per_episode,
            "machine": {"cpu": "AMD EPYC", "cores": 2}}


def test_seeds_summary_decides_by_the_protocols_rule(peer, tmp_path):
    # ours succeeds in its first 36-38 of 40 episodes at cost 0.1, SB3 in the even ones at cost 0.5:
    # every resample of the seeds puts ours ahead (PoI 1); ours alone succeeds in the odd episodes
    # before its first failure (18, 18, 19), SB3 alone in the even ones after it (2, 1, 1)
    for i, seed in enumerate((100, 101, 102)):
        for impl, results in (("ours", _fake_results("1" * (36 + i) + "0" * (4 - i), 0.1)),
                              ("sb3", _fake_results("10" * 20, 0.5))):
            (tmp_path / f"seed{seed}" / impl).mkdir(parents=True)
            (tmp_path / f"seed{seed}" / impl / "results.json").write_text(json.dumps(results))
    (tmp_path / "seed103" / "ours").mkdir(parents=True)  # a pair whose SB3 side has not finished: left out
    (tmp_path / "seed103" / "ours" / "results.json").write_text(json.dumps(_fake_results("1" * 40, 0.0)))
    summary = peer.seeds_summary(tmp_path, reps=200)
    assert summary["seeds"] == [100, 101, 102] and summary["cpus"] == ["AMD EPYC"]
    c = summary["comparison"]
    assert c["outcome"] == "a better" and c["poi"]["poi"] == 1.0
    assert (c["mcnemar"]["a_only"], c["mcnemar"]["b_only"]) == (18 + 18 + 19, 2 + 1 + 1)
    assert c["cost_diff"]["diff"] == pytest.approx(-0.4)
    high = summary["intervals"]["ours"]["high"]["success_rate"]
    assert high["mean"] == pytest.approx(37 / 40) and high["mean_ci"][0] <= 37 / 40 <= high["mean_ci"][1]
    table = peer.seeds_table(summary)
    assert "| high | our PPO | 92.50%" in table and "| a better |" in table
    with pytest.raises(ValueError, match="no seed<s>/ folder holds both"):
        peer.seeds_summary(tmp_path / "seed103")


def test_summary_table_counts_the_discordant_episodes(peer, tmp_path):
    # per_episode holds "0" / "1" characters: SB3 alone succeeds in episodes 36 and 38, ours alone in
    # the odd episodes before 36; a reading that took "0" as a success would count no pair
    for impl, results in (("ours", _fake_results("1" * 36 + "0" * 4, 0.1)), ("sb3", _fake_results("10" * 20, 0.5))):
        (tmp_path / impl).mkdir()
        keys = ("success_rate", "crash_rate", "timeout_rate", "avg_cost", "avg_step_reward")
        for m in results["levels"].values():
            m.update({"crash_rate": 1 - m["success_rate"], "timeout_rate": 0.0, "avg_step_reward": 0.5})
            m["se"] = dict.fromkeys(keys, 0.0)
        (tmp_path / impl / "results.json").write_text(json.dumps({**results, "frames": 40}))
    table = peer.summary_table(tmp_path)
    p = 2 * sum(math.comb(20, k) for k in range(3)) / 2**20
    assert f"| high | 2 / 18 | {p:.3g} |" in table
