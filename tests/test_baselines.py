"""The baselines: their pieces, their behaviour on a tiny constrained problem, and recipes/merge_baselines.py
end to end (tiny budgets)."""
import functools
import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Composite, OneHot, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import make_actor, make_value_module
from dsmop_torchrl.objectives import NaturalGradientUpdater
from dsmop_torchrl.objectives.cost_critic import CostQValueLoss
from dsmop_torchrl.objectives.crpo import CRPOUpdater
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
from dsmop_torchrl.train.baselines import (
    PPOAgent, SACAgent, TrustRegionAgent, ValueCritics, make_qvalue_module, penalized_advantage,
)
from recipe_helpers import ROOT, assert_same_metrics, metrics, run_recipe

RECIPE = ROOT / "recipes" / "merge_baselines.py"

# ---------------------------------------------------------------------------------- the tiny problem
# One state (plus the time left), three actions per step for H steps: action 0 pays 1 and costs 1,
# action 1 pays 0.5 for free, action 2 pays nothing. Unconstrained optimum: always 0 (cost H).
# With the limit d = 0.2 H the constrained optimum mixes 0 (20% of the steps) and 1 (cost d, reward 0.6 H).
REWARDS, COSTS = torch.tensor([1.0, 0.5, 0.0]), torch.tensor([1.0, 0.0, 0.0])
HORIZON, N_ENVS, LIMIT = 10, 32, 2.0


class CostlyChoiceEnv(EnvBase):
    """``N_ENVS`` episodes of ``HORIZON`` steps in parallel; observation (1, t / H), one-hot actions,
    ``"reward"`` and ``"cost"`` ``[*, 1]`` -- the keys of the merge env that the agents read."""

    def __init__(self):
        super().__init__(batch_size=torch.Size([N_ENVS]))
        self.observation_spec = Composite(observation=Unbounded((N_ENVS, 2)), shape=(N_ENVS,))
        self.action_spec = OneHot(3, shape=(N_ENVS, 3))
        self.reward_spec = Composite(reward=Unbounded((N_ENVS, 1)), cost=Unbounded((N_ENVS, 1)), shape=(N_ENVS,))
        self.t = torch.zeros(N_ENVS, dtype=torch.long)

    def _obs(self):
        return torch.stack([torch.ones(N_ENVS), self.t / HORIZON], -1)

    def _reset(self, td):
        mask = None if td is None else td.get("_reset", None)
        if mask is None:
            self.t.zero_()
        else:
            self.t[mask.reshape(-1)] = 0
        done = torch.zeros(N_ENVS, 1, dtype=torch.bool)
        return TensorDict(observation=self._obs(), done=done, terminated=done.clone(), truncated=done.clone(),
                          batch_size=self.batch_size)

    def _step(self, td):
        a = td["action"].argmax(-1)
        self.t += 1
        done = (self.t >= HORIZON).unsqueeze(-1)
        return TensorDict(observation=self._obs(), reward=REWARDS[a].unsqueeze(-1), cost=COSTS[a].unsqueeze(-1),
                          done=done, terminated=done.clone(), truncated=torch.zeros_like(done),
                          batch_size=self.batch_size)

    def _set_seed(self, seed):
        return seed


def expected_cost_and_reward(actor):
    """Exact expected episodic cost and reward of the (stochastic) policy."""
    obs = torch.stack([torch.ones(HORIZON), torch.arange(HORIZON) / HORIZON], -1)
    with torch.no_grad():
        probs = actor.get_dist(TensorDict(observation=obs, batch_size=[HORIZON])).probs
    return float((probs * COSTS).sum()), float((probs * REWARDS).sum())


def make_agent(algo):
    spec = OneHot(3)
    actor = make_actor(2, action_spec=spec, hidden=(32,))
    check = ConstraintCheck(cost_limits=LIMIT, tolerance=0.0)
    lagrange = LagrangeMultiplier(LIMIT, lr=0.1) if algo.endswith("_lag") else None

    def critic(out_key):
        return make_value_module(2, num_heads=1, latent_dim=16, encoder_hidden=(32,), head_hidden=(), out_key=out_key)

    if algo in ("sac", "sac_lag"):
        agent = SACAgent(actor, make_qvalue_module(2, spec, (32,)), spec, check, lagrange=lagrange,
                         cost_qvalues=[make_qvalue_module(2, spec, (32,), cost=True)] if lagrange else None,
                         gamma=0.9, lr=3e-3, batch_size=128, utd_ratio=0.1, tau=0.05, target_entropy_weight=0.4)
        return actor, agent, lagrange
    critics = ValueCritics(critic("state_value"), critic("cost_value") if algo in ("ppo_lag", "crpo") else None,
                           lr=3e-3, epochs=5, minibatch=64)
    if algo in ("ppo", "ppo_lag"):
        agent = PPOAgent(actor, critics, check, lagrange=lagrange, lr=3e-3, epochs=5, minibatch=64)
    elif algo == "npg":
        agent = TrustRegionAgent(actor, critics, check, NaturalGradientUpdater(actor, max_kl=0.05))
    else:
        agent = TrustRegionAgent(actor, critics, check, CRPOUpdater(actor, max_kl=0.05))
    return actor, agent, lagrange


@functools.lru_cache(maxsize=None)  # the two behaviour tests share a run
def train(algo, epochs=40, seed=0):
    """``epochs`` epochs of ``algo`` on the tiny problem; per epoch the agent's metrics and the exact
    expected cost and reward of the policy after the update."""
    torch.manual_seed(seed)
    actor, agent, lagrange = make_agent(algo)
    collector = Collector(CostlyChoiceEnv(), actor, frames_per_batch=N_ENVS * HORIZON, total_frames=-1,
                          reset_at_each_iter=True)
    history = []
    for _, batch in zip(range(epochs), collector):
        metrics = agent.update(batch)
        collector.update_policy_weights_()
        history.append(dict(metrics, exact=expected_cost_and_reward(actor)))
    collector.shutdown()
    return history


@pytest.mark.slow
@pytest.mark.parametrize("algo, constrained", [
    ("ppo_lag", True), ("sac_lag", True), ("crpo", True), ("ppo", False), ("sac", False), ("npg", False),
])
def test_constrained_methods_end_under_the_limit_unconstrained_ones_do_not(algo, constrained):
    history = train(algo)
    last = history[-15:]  # the Lagrangian methods oscillate around d: judge the last 15 policies
    cost = sum(h["exact"][0] for h in last) / len(last)
    reward = sum(h["exact"][1] for h in last) / len(last)
    if constrained:
        assert cost <= LIMIT + 0.5, (algo, cost)
        assert reward >= 4.5, (algo, reward)  # not collapsed onto the worthless action 2
    else:
        assert cost >= 8.0, (algo, cost)  # always the costly action (cost 10 at the optimum)
    for h in history:
        assert h["constraint/j_cost_0"] >= 0


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo_lag", "sac_lag"])
def test_multiplier_rises_while_violated_and_falls_once_satisfied(algo):
    history = train(algo)
    lam = [h["lagrangian/lambda"] for h in history]
    violated = [h["constraint/violation_0"] > 0 for h in history]
    assert violated[0] and lam[0] > 0
    first_ok = violated.index(False)
    assert all(b > a for a, b in zip(lam[:first_ok], lam[1:first_ok]))  # rising through the violated start
    peak = max(lam)
    assert peak > 0.5 and min(lam[lam.index(peak):]) < peak - 0.2  # then falling when satisfied


# ---------------------------------------------------------------------------------- the pieces
def test_penalized_advantage_is_one_column_and_trades_reward_for_cost():
    a_r = torch.tensor([[1.0], [0.0], [-1.0], [0.0]])
    a_c = torch.tensor([[2.0], [0.0], [0.0], [-2.0]])
    free = penalized_advantage(a_r, a_c, torch.tensor([0.0]))
    assert free.shape == (4, 1) and torch.allclose(free, (a_r - a_r.mean()) / a_r.std(correction=0))
    strict = penalized_advantage(a_r, a_c, torch.tensor([1e6]))
    assert torch.allclose(strict, -(a_c - a_c.mean()) / a_c.std(correction=0), atol=1e-4)
    assert torch.isfinite(penalized_advantage(a_r, torch.zeros(4, 1), torch.tensor([1.0]))).all()  # no cost seen
    with pytest.raises(ValueError, match="reward advantage"):
        penalized_advantage(torch.zeros(4, 2), a_c, torch.tensor([1.0]))


def test_logged_utility_adds_the_crash_penalty_back():
    from dsmop_torchrl.train import episode_metrics

    # two 2-step episodes of utility 0.5 per step; the second ends in a crash penalised by 1.0
    crashed = torch.tensor([[False], [False], [False], [True]])
    reward = torch.full((4, 1), 0.5) - 1.0 * crashed
    episode_reward = torch.stack([reward[0], reward[:2].sum(0), reward[2], reward[2:].sum(0)])
    nxt = TensorDict(reward=reward, episode_reward=episode_reward, crashed=crashed, cost=crashed.float(),
                     episode_cost=crashed.float(), done=torch.tensor([[False], [True], [False], [True]]),
                     step_count=torch.tensor([[1], [2], [1], [2]]), is_success=~crashed,
                     episode_objectives=torch.zeros(4, 3), batch_size=[4])
    batch = TensorDict(next=nxt, batch_size=[4])
    m = episode_metrics(batch, crash_penalty=1.0)
    assert m["train/avg_step_reward"] == pytest.approx(0.5) and m["train/step_reward"] == pytest.approx(0.5)
    assert m["train/avg_step_reward_penalized"] == pytest.approx((0.5 + 0.0) / 2)  # episode means 0.5 and 0
    assert episode_metrics(batch)["train/avg_step_reward"] == pytest.approx(m["train/avg_step_reward_penalized"])



def _end_batch(reward, terminated, success, step_count):
    col = lambda v, dtype: torch.tensor(v, dtype=dtype).unsqueeze(-1)  # noqa: E731
    nxt = TensorDict(reward=col(reward, torch.float32), terminated=col(terminated, torch.bool),
                     is_success=col(success, torch.bool), step_count=col(step_count, torch.int64),
                     batch_size=[len(reward)])
    return TensorDict(next=nxt, batch_size=[len(reward)])


def test_absorbing_success_continues_a_success_and_leaves_every_other_step():
    from dsmop_torchrl.train.baselines.common import absorbing_success_utility

    # a success at decision 148 of 150; a crash; a time-out (truncated, not terminated); an ordinary
    # step; a success at the horizon itself (no decision left)
    batch = _end_batch([0.4, 0.3, 0.6, 0.7, 0.5], [True, True, False, False, True],
                       [True, False, False, False, True], [148, 40, 150, 12, 150])
    absorbing_success_utility(batch, horizon=150, gamma=0.5)
    # by hand: 0.4 + gamma * (1 + gamma) for the two decisions left, at the utility's best value 1
    assert batch["next", "reward"].squeeze(-1).tolist() == pytest.approx([0.4 + 0.5 * 1.5, 0.3, 0.6, 0.7, 0.5])
    with pytest.raises(KeyError, match="is_success"):
        absorbing_success_utility(TensorDict(next=TensorDict(reward=torch.zeros(2, 1), terminated=torch.ones(2, 1).bool(),
                                                             batch_size=[2]), batch_size=[2]), horizon=150, gamma=0.5)


@pytest.mark.parametrize("success_end, quick_merge_wins", [("terminal", False), ("absorbing", True)])
def test_absorbing_success_makes_a_quick_merge_worth_more_than_a_time_out(success_end, quick_merge_wins):
    from dsmop_torchrl.train.baselines.common import absorbing_success_utility

    # the same utility per step, 0.65: a success after 80 decisions against a time-out after 150
    # (its bootstrap left out); gamma = 0.99, the baselines' discount
    gamma, horizon, u = 0.99, 150, 0.65

    def episode_return(length, success):
        batch = _end_batch([u] * length, [False] * (length - 1) + [success], [False] * (length - 1) + [success],
                           list(range(1, length + 1)))
        if success_end == "absorbing":
            absorbing_success_utility(batch, horizon=horizon, gamma=gamma)
        r = batch["next", "reward"].squeeze(-1).double()
        return float((r * gamma ** torch.arange(length, dtype=torch.float64)).sum())

    quick, time_out = episode_return(80, True), episode_return(150, False)
    assert time_out == pytest.approx(u * (1 - gamma ** 150) / (1 - gamma))  # 77.9 u
    assert (quick > time_out) is quick_merge_wins, (quick, time_out)


def test_cost_critic_learns_the_cost_not_the_reward():
    # one-step episodes: V_cost(s) = E[cost], V_reward(s) = E[reward]; reward and cost are independent
    torch.manual_seed(0)
    n = 256
    obs = torch.randn(n, 1, 2)
    done = torch.ones(n, 1, 1, dtype=torch.bool)
    batch = TensorDict(observation=obs, next=TensorDict(
        observation=obs, reward=torch.rand(n, 1, 1) * 10, cost=torch.full((n, 1, 1), 3.0), done=done,
        terminated=done.clone(), batch_size=[n, 1]), batch_size=[n, 1])
    critics = ValueCritics(make_value_module(2, num_heads=1, latent_dim=8, encoder_hidden=(16,)),
                           make_value_module(2, num_heads=1, latent_dim=8, encoder_hidden=(16,), out_key="cost_value"),
                           epochs=200, minibatch=256, lr=1e-2)
    critics.compute_advantages(batch)
    assert torch.equal(batch["cost_value_target"], batch["cost_advantage"] + batch["cost_value"])
    assert torch.allclose(batch["cost_value_target"], torch.full_like(batch["cost_value_target"], 3.0))
    critics.fit(batch)
    with torch.no_grad():
        v_cost = critics.networks["cost"](batch.select("observation"))["cost_value"]
    assert torch.allclose(v_cost, torch.full_like(v_cost, 3.0), atol=0.2)


def test_cost_q_critic_learns_each_actions_cost_and_penalises_the_actor_only():
    torch.manual_seed(0)
    spec = OneHot(3)
    actor = make_actor(2, action_spec=spec, hidden=(16,))
    loss = CostQValueLoss(actor, make_qvalue_module(2, spec, (32,), cost=True), discrete=True, gamma=0.9)
    n = 256
    obs = torch.randn(n, 2)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = actor(TensorDict(observation=obs, batch_size=[n]))
    a = td["action"].argmax(-1)
    terminated = torch.ones(n, 1, dtype=torch.bool)
    td["next"] = TensorDict(observation=obs, cost=COSTS[a].unsqueeze(-1), reward=torch.randn(n, 1) * 100,
                            terminated=terminated, done=terminated.clone(), batch_size=[n])
    params = list(loss.cost_qvalue_network_params.values(True, True))
    opt = torch.optim.Adam(params, lr=1e-2)
    for _ in range(300):
        opt.zero_grad()
        loss(td)["loss_cost_qvalue"].backward()
        opt.step()
    with torch.no_grad(), loss.cost_qvalue_network_params.to_module(loss.cost_qvalue_network):
        q = loss.cost_qvalue_network(td.select("observation"))["cost_action_value"]
    assert torch.allclose(q.mean(0), COSTS, atol=0.1)  # the reward (~N(0, 100^2)) never leaked in
    opt.zero_grad()
    loss.penalty(td).backward()
    assert all(p.grad is None or not p.grad.any() for p in params)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())


def test_crpo_ascends_the_reward_when_feasible_and_descends_the_cost_when_violated():
    torch.manual_seed(0)
    actor = make_actor(3, n_actions=3, hidden=(16,))
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        batch = actor(TensorDict(observation=torch.randn(512, 3), batch_size=[512]))
    a = batch["action"].argmax(-1)
    batch["advantage"] = (a == 0).float().unsqueeze(-1)
    batch["cost_advantage"] = (a == 0).float().unsqueeze(-1)
    p0 = lambda: float(actor.get_dist(batch.select("observation")).probs[:, 0].mean())  # noqa: E731
    crpo, before = CRPOUpdater(actor, max_kl=0.01), p0()
    info = crpo.update(batch, rectify=None)
    assert int(info["branch"]) == 0 and int(info["rectified_index"]) == -1 and p0() > before
    before = p0()
    info = crpo.update(batch, rectify=0)
    assert int(info["branch"]) == 1 and int(info["rectified_index"]) == 0 and p0() < before
    with pytest.raises(ValueError, match="rectify"):
        crpo.update(batch, rectify=1)


# ---------------------------------------------------------------------------------- the recipe
TINY = ["epochs=2", "collector.frames_per_epoch=128", "collector.workers=1", "logger.backend=none",
        "logger.video=false", "progress=false", "model.critic_hidden=[32]", "model.latent_dim=16",
        "model.head_hidden=[]", "eval.run=false"]
#: the small settings of each algorithm's own sections (a run's config has only its algorithm's)
TINY_SECTIONS = {"critic": "critic.epochs=2", "ppo": "ppo.epochs=2", "sac": "sac.batch_size=32"}


def tiny(algo: str = "ppo") -> list[str]:
    from recipe_helpers import recipe_config

    c = recipe_config("merge_baselines", algo) if not algo.startswith("dsmop") else {}
    return [*TINY, f"algo={algo}", *(arg for section, arg in TINY_SECTIONS.items() if section in c)]
SHARED_METRICS = ("train/success_rate", "train/crash_ratio", "train/episode_cost", "train/avg_step_reward",
                  "train/step_reward", "train/episode_length", "constraint/j_cost_0", "time/frames_per_s",
                  "time/collect_s", "time/update_s")
ALGO_METRICS = {
    "ppo": ("policy/loss_objective", "policy/kl_approx", "critic/loss_reward", "train/avg_step_reward_penalized"),
    "ppo_lag": ("lagrangian/lambda", "critic/loss_cost", "critic/explained_variance_cost"),
    "sac": ("policy/alpha", "critic/loss_qvalue", "sac/gradient_steps"),
    "sac_lag": ("lagrangian/lambda", "critic/loss_cost_qvalue"),
    "crpo": ("policy/branch", "policy/kl", "critic/loss_cost"),
    "npg": ("policy/kl", "policy/accepted", "critic/loss_reward"),
    "ncr_sac": ("policy/branch", "policy/alpha", "critic/loss_qvalue", "critic/loss_cost_qvalue", "sac/gradient_steps"),
}


def run(args, timeout=300, check=True):
    return run_recipe(RECIPE, args, timeout=timeout, check=check)


CONTINUOUS = "+env.config.action={type: ContinuousAction}"


@pytest.mark.slow
@pytest.mark.parametrize("algo, continuous", [(algo, False) for algo in ALGO_METRICS] + [("sac_lag", True)])
def test_tiny_run_writes_an_evaluable_checkpoint_and_the_shared_metrics(tmp_path, algo, continuous):
    from dsmop_torchrl.checkpoint import CHECKPOINT_FORMAT, env_config_from_checkpoint, env_id_from_checkpoint
    from dsmop_torchrl.eval import make_eval_env
    from dsmop_torchrl.eval.checkpoint_policy import CheckpointPolicy

    out = tmp_path / algo
    evaluate = algo == "ppo_lag"  # the final evaluation once
    run([*tiny(algo), f"output_dir={out}", *([CONTINUOUS] if continuous else []),
         *(["eval.run=true", "eval.episodes=1", "eval.workers=1", "eval.levels=[high]"] if evaluate else [])])
    rows = metrics(out)
    assert [r["epoch"] for r in rows] == ([0, 1, 1] if evaluate else [0, 1]) and rows[1]["frames"] == 256
    for key in (*SHARED_METRICS, *ALGO_METRICS[algo]):
        assert key in rows[1], key
    assert rows[1]["algo"] == algo and 0 <= rows[1]["train/step_reward"] <= 1  # the utility, penalty or not
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)  # plain data (the SAC replay buffer too)
    assert ckpt["format"] == CHECKPOINT_FORMAT and ckpt["epoch"] == 1 and ckpt["algo"] == algo
    assert ckpt["actor_builder"] == "dsmop_torchrl.modules:make_actor"
    assert ckpt["config"]["reward"]["crash_penalty"] == (1.0 if algo in ("ppo", "sac", "npg") else 0.0)
    assert ckpt["env"]["id"] == "dsmop/MergeRamp-v1"  # the recipes' default scenario, in the env spec
    assert ckpt["env"]["discrete"] == (not continuous)
    env = make_eval_env(env_config_from_checkpoint(ckpt), "high", env_id_from_checkpoint(ckpt))
    obs, _ = env.reset(seed=0)
    action = CheckpointPolicy(str(out / "checkpoint.pt"))()(obs)
    if continuous:  # SACLoss on a Gaussian actor (acceleration, steering)
        assert action.shape == (2,) and env.action_space.contains(action.clip(-1, 1))
    else:  # DiscreteSACLoss / the discrete actors: a meta-action index
        assert action in range(5)
    env.close()
    if evaluate:
        assert "eval/high/success_rate" in rows[2]
        assert json.loads((out / "results.json").read_text())["levels"]["high"]["n_episodes"] == 1


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo_lag", "sac_lag"])
def test_success_end_absorbing_trains_and_logs_the_utility_itself(tmp_path, algo):
    run([*tiny(algo), "epochs=1", f"output_dir={tmp_path / 'terminal'}"])
    run([*tiny(algo), "epochs=1", "success_end=absorbing", f"output_dir={tmp_path / 'absorbing'}"])
    ckpt = torch.load(tmp_path / "absorbing" / "checkpoint.pt", weights_only=True)
    assert ckpt["config"]["success_end"] == "absorbing"
    a, b = metrics(tmp_path / "terminal")[0], metrics(tmp_path / "absorbing")[0]
    for key in ("train/step_reward", "train/avg_step_reward", "train/success_rate"):  # same episodes, logged alike
        assert a[key] == b[key], key


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo_lag", "sac_lag", "ncr_sac"])
def test_resume_reproduces_uninterrupted_run(tmp_path, algo):
    full, split = tmp_path / "full", tmp_path / "split"
    every = "checkpoint.every=2"  # epoch 1 carries epoch 0's episodes on; the resume starts at epoch 2
    run([*tiny(algo), every, "epochs=3", f"output_dir={full}"])
    run([*tiny(algo), every, "epochs=2", f"output_dir={split}"])
    run([*tiny(algo), every, "epochs=3", f"output_dir={split}", f"resume={split}"])
    assert [r["epoch"] for r in metrics(split)] == [0, 1, 2]
    assert_same_metrics(metrics(full), metrics(split))


@pytest.mark.slow
@pytest.mark.parametrize("algo, args, message", [
    ("dsmop", [], "algo=dsmop is DSMOP-Drive: run it with recipes/merge_dsmop.py"),
    ("sac", ["+sac.bogus=1"], "unknown config key 'sac.bogus'"),
    ("ppo", ["+sac.lr=0.1"], "unknown config key 'sac'"),  # PPO's config has no sac section
    ("sac", ["sac.tau=0"], "sac.tau"),
    ("ppo_lag", ["lagrangian.method=newton"], "lagrangian.method must be one of"),
    ("ppo", ["reward.crash_penalty=-1"], "crash_penalty"),
    ("sac_lag", ["success_end=halt"], "success_end must be one of ['terminal', 'absorbing']"),
    ("ncr_sac", ["ncr.psi2=0"], "ncr.psi2"),
    ("ncr_sac", ["ncr.head_rewards=raw"], "ncr.head_rewards"),
    ("ncr_sac", ["reward.xi=[1.0,0.0,1.0]"], "reward.xi must be positive for algo=ncr_sac"),
    ("ncr_sac", ["+env.config.action={type: ContinuousAction}"], "algo=ncr_sac needs the discrete meta-actions"),
])
def test_invalid_config_fails_before_training(tmp_path, algo, args, message):
    proc = run([*tiny(algo), f"output_dir={tmp_path / 'run'}", *args], timeout=120, check=False)
    assert proc.returncode == 2
    assert message in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "run" / "metrics.jsonl").exists()
