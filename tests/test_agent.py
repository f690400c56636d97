"""The agent protocol (dsmop_torchrl.train.agent): every algorithm satisfies it, and DSMOP-Drive's agent
reproduces, update for update, what its recipe computed before it became a library agent."""
import copy
import json
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import OneHot
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dsmop_torchrl.modules import make_actor
from dsmop_torchrl.train.agent import Agent, loss_inputs, minibatches, shuffled_passes, standardize
from dsmop_torchrl.train.dsmop import ALGOS, DSMOPAgent
from recipe_helpers import ROOT, metrics, recipe_config, run_recipe

OBS, ACTIONS = (5, 5), OneHot(5)
#: DSMOPAgent.update on fixed_batch(), two epochs per case, as recipes/merge_dsmop.py's policy_evaluation +
#: policy_improvement computed them at commit 0a57fc9 (before the agent existed); see fixed_batch_run.
#: dsmop_limit0_absorbing as commit 05cf0b7 computed it (the last with the study levers)
REFERENCE = ROOT / "tests" / "data" / "dsmop_fixed_batch.json"
#: the paper's head settings (algo/dsmop_paper.yaml), those of the references
RAW_HEADS = {"critic.head_rewards": "raw", "critic.reward_scale": [0.0333, 0.1, 1.0, 1.0]}
CASES = {
    "dsmop": ("dsmop", {**RAW_HEADS, "constraint.cost_limit": 10.0}),  # NCR-PG (no violation)
    "dsmop_rectify": ("dsmop", RAW_HEADS),  # the default limit is violated: rectification
    "dsmop_no_jepa": ("dsmop_no_jepa", RAW_HEADS),
    "dsmop_no_dsrmopo": ("dsmop_no_dsrmopo", RAW_HEADS),
    "dsmop_limit0_absorbing": ("dsmop", {"constraint.cost_limit": 0.0, "critic.head_rewards": "absorbing",
                                         "critic.reward_scale": [1, 1, 1, 1]}),
}


def small_config(algo: str, **overrides) -> dict:
    c = recipe_config("merge_dsmop", algo)
    c["reward"]["crash_penalty"] = 0.0
    c["model"].update(critic_hidden=[32], latent_dim=16, head_hidden=[16], predictor_hidden=[32], action_embed=8,
                      actor_hidden=[16])
    # one GAE lambda for every head: the recorded references (tests/data/dsmop_fixed_batch.json) predate
    # critic.cost_lmbda; test_cost_lmbda_gives_the_cost_head_its_own_gae_lambda covers it
    c["critic"].update(k_v=2, minibatch=48, cost_lmbda=None)
    # the policy step on this epoch's batch only: the references predate updater.reuse_batches;
    # tests/test_reuse_batches.py covers it
    c["updater"]["reuse_batches"] = 1
    for key, value in overrides.items():
        section, name = key.split(".")
        c[section][name] = value
    return c


def fixed_batch(actor, B=4, T=30) -> TensorDict:
    """A synthetic batch [B, T] in the merge env's layout: episodes end at t = 9, 19 (terminated) and 29
    (truncated), a crash-like cost of 2 at 5% of the steps; actions sampled from ``actor``."""
    g = torch.Generator().manual_seed(7)
    obs = torch.rand(B, T + 1, *OBS, generator=g)
    td = TensorDict({"observation": obs[:, :-1]}, [B, T])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(11)
        actor(td)
    done = torch.zeros(B, T, 1, dtype=torch.bool)
    done[:, 9] = done[:, 19] = done[:, -1] = True
    term = done.clone()
    term[:, -1] = False
    cost = (torch.rand(B, T, 1, generator=g) < 0.05).float() * 2
    ep_cost, running = torch.zeros_like(cost), torch.zeros(B, 1)
    step, s = torch.zeros(B, T, 1, dtype=torch.long), torch.zeros(B, 1, dtype=torch.long)
    for t in range(T):
        running, s = running + cost[:, t], s + 1
        ep_cost[:, t], step[:, t] = running, s
        running = torch.where(done[:, t], torch.zeros_like(running), running)
        s = torch.where(done[:, t], torch.zeros_like(s), s)
    objectives = torch.stack([torch.rand(B, T, generator=g) * 30, -torch.rand(B, T, generator=g) * 5,
                              -torch.rand(B, T, generator=g)], -1)
    td["next"] = TensorDict({"observation": obs[:, 1:], "objectives": objectives, "cost": cost, "done": done,
                             "terminated": term, "truncated": done & ~term, "episode_cost": ep_cost,
                             "step_count": step, "is_success": term & (torch.rand(B, T, 1, generator=g) < 0.5)}, [B, T])
    return td


def build_agent(c: dict):
    torch.manual_seed(0)
    actor = make_actor(OBS, action_spec=ACTIONS, hidden=tuple(c["model"]["actor_hidden"]))
    return actor, DSMOPAgent.from_config(c, actor, OBS, ACTIONS)


def fixed_batch_run(c: dict, epochs: int = 2) -> list[dict]:
    """The agent in a custom loop: ``epochs`` updates on fixed_batch() of the current actor."""
    actor, agent = build_agent(c)
    rows = []
    for epoch in range(epochs):
        batch = fixed_batch(actor)
        torch.manual_seed(100 + epoch)
        row = agent.update(batch)
        row["actor_sum"] = float(sum(p.detach().double().sum() for p in actor.parameters()))
        rows.append(row)
    return rows


def same(a, b, exact: bool) -> bool:
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b if exact else math.isclose(a, b, rel_tol=1e-4, abs_tol=1e-6)


@pytest.mark.parametrize("case", list(CASES))
def test_update_on_a_fixed_batch_reproduces_the_pre_agent_recipe(case):
    """Every metric of two updates (and the actor after them) as the recipe's epoch gave them before the
    refactor. Bit for bit on the machine that recorded them; within 1e-4 elsewhere (other CPUs' kernels),
    which any change of the algorithm (minibatch order, targets, standardisation, branch) exceeds."""
    algo, overrides = CASES[case]
    expected = json.loads(REFERENCE.read_text())[case]
    rows = fixed_batch_run(small_config(algo, **overrides))
    for epoch, (row, ref) in enumerate(zip(rows, expected)):
        # logged since the references were recorded: which space CG ran in. These small batches take
        # sample space (cg_space="auto"): the same step within the tolerance, but its Fisher-product
        # counts are that path's (one product, the step's scale), not the recorded parameter space's.
        sample_space = bool(row.pop("policy/cg_sample_space"))
        assert set(row) == set(ref), (epoch, set(row) ^ set(ref))
        for key, value in ref.items():
            if sample_space and key in ("policy/num_fvp", "policy/num_fvp_calls"):
                assert row[key] == 1.0, (case, epoch, key, row[key])
                continue
            exact = key in ("policy/branch", "policy/accepted", "constraint/most_violated", "constraint/n_episodes")
            assert same(row[key], value, exact), (case, epoch, key, row[key], value)


def test_cost_lmbda_gives_the_cost_head_its_own_gae_lambda():
    """critic.cost_lmbda: the cost head's advantage is the GAE at that lambda, the objective heads'
    stay at critic.lmbda; null builds the one-lambda estimator, without a per-head buffer. The
    shipped config sets 0.2."""
    assert recipe_config("merge_dsmop", "dsmop")["critic"]["cost_lmbda"] == 0.2
    actor, agent = build_agent(small_config("dsmop", **{"critic.cost_lmbda": 0.5}))
    _, default = build_agent(small_config("dsmop"))
    assert torch.equal(agent.value_loss.head_lmbda, torch.tensor([0.95, 0.95, 0.95, 0.5]))
    assert "head_lmbda" not in default.value_loss.state_dict()
    batches = []
    for a in (agent, default):
        batch = fixed_batch(actor)
        a.head_rewards(batch)
        batches.append(a.value_loss.compute_advantage(batch)["advantage"])
    assert torch.equal(batches[0][..., :3], batches[1][..., :3])  # same initial critic (seeded), same heads
    assert not torch.allclose(batches[0][..., 3], batches[1][..., 3])


@pytest.mark.slow
def test_agent_in_a_custom_loop_matches_the_recipe_epoch(tmp_path):
    """The library agent driven by hand (seeded collector, one batch, update) logs exactly what
    recipes/merge_dsmop.py logged for that epoch, and leaves the same weights in the checkpoint."""
    from dsmop_torchrl.train.loop import env_factory, make_collector, start_episodes

    out = tmp_path / "run"
    tiny = ["epochs=1", "collector.frames_per_epoch=128", "collector.workers=1", "logger.backend=none",
            "logger.video=false", "progress=false", "model.critic_hidden=[64]", "model.latent_dim=32",
            "critic.k_v=2", "eval.run=false", "threads=1", f"output_dir={out}"]
    run_recipe(ROOT / "recipes" / "merge_dsmop.py", tiny)
    (logged,) = metrics(out)

    c = recipe_config("merge_dsmop")
    c["reward"]["crash_penalty"] = 0.0
    c["collector"].update(frames_per_epoch=128, workers=1)
    c["model"].update(critic_hidden=[64], latent_dim=32)
    c["critic"]["k_v"] = 2
    torch.manual_seed(c["seed"])
    make_env, obs_shape, action_spec = env_factory(c)
    actor = make_actor(tuple(obs_shape), action_spec=action_spec, hidden=tuple(c["model"]["actor_hidden"]))
    agent = DSMOPAgent.from_config(c, actor, obs_shape, action_spec)
    collector = make_collector(c, make_env, actor)
    try:
        start_episodes(collector, c, 0)
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    # the update's floats depend on its thread count: both sides run it on one thread (threads=1 above;
    # this process's own count is the machine's, whatever OMP_NUM_THREADS run_recipe gives the recipe)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        row = agent.update(batch)
    finally:
        torch.set_num_threads(threads)
    assert row, "no metrics"
    for key, value in row.items():
        assert same(logged[key], value, exact=True), key
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    for name, tensor in actor.state_dict().items():
        assert torch.equal(ckpt["state"]["actor"][name], tensor), name
    for name, tensor in agent.value_loss.state_dict().items():
        assert torch.equal(ckpt["state"]["agent"]["value_loss"][name], tensor), name


def baseline_agents(**constraint) -> dict:
    import importlib.util

    spec = importlib.util.spec_from_file_location("recipe_merge_baselines", ROOT / "recipes" / "merge_baselines.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    agents = {}
    for algo in recipe.ALGOS:
        c = recipe_config("merge_baselines", algo)
        c["reward"]["crash_penalty"] = 0.0
        c["constraint"].update(constraint)
        agents[algo] = recipe.build(c, OBS, ACTIONS)["agent"]
    return agents


def test_every_method_reads_the_shared_constraint_window_and_margin():
    """constraint.window and constraint.z (recipes/config/constraint/default.yaml) are one setting
    for every method: each agent's check pools the episodes of its last `window` batches, and a
    margin z * SE large enough clears the violation a point estimate would report."""
    batches = [fixed_batch(make_actor(OBS, action_spec=ACTIONS, hidden=(16,))) for _ in range(3)]
    per_batch = int(batches[0]["next", "done"].sum())
    checks = {algo: agent.check for algo, agent in baseline_agents(window=2, z=0.0).items()}
    checks["dsmop"] = build_agent(small_config("dsmop", **{"constraint.window": 2}))[1].check
    for algo, check in checks.items():
        reports = [check(b) for b in batches]
        assert [r.n_episodes for r in reports] == [per_batch, 2 * per_batch, 2 * per_batch], algo
    # cost limit 0: the point estimate (z = 0) is violated; a huge margin is not
    loose = baseline_agents(cost_limit=0.0, tolerance=0.0, z=0.0)["crpo"].check(batches[0])
    strict = baseline_agents(cost_limit=0.0, tolerance=0.0, z=1e6)["crpo"].check(batches[0])
    assert loose.any_violated and not strict.any_violated


def test_every_agent_satisfies_the_protocol():
    agents = {algo: build_agent(small_config(algo))[1] for algo in ALGOS}
    agents.update(baseline_agents())
    assert {type(a).__name__ for a in agents.values()} == {"DSMOPAgent", "PPOAgent", "TrustRegionAgent", "SACAgent", "NCRSACAgent"}
    for name, agent in agents.items():
        assert isinstance(agent, Agent), name
        assert isinstance(agent.actor, torch.nn.Module), name
        agent.load_state_dict(agent.state_dict())  # the state round-trips
    assert not isinstance(object(), Agent)


def test_dsmop_state_dict_continues_exactly():
    """A fresh agent loaded with another's state (and actor weights) makes the same next update."""
    c = small_config("dsmop", **{"constraint.cost_limit": 10.0, "constraint.window": 3})
    actor, agent = build_agent(c)
    agent.update(fixed_batch(actor))
    actor2, agent2 = build_agent(c)
    # a copy, as a checkpoint holds: torch.optim's load_state_dict keeps the tensors it is given
    actor2.load_state_dict(copy.deepcopy(actor.state_dict()))
    agent2.load_state_dict(copy.deepcopy(agent.state_dict()))
    torch.manual_seed(5)
    a = agent.update(fixed_batch(actor))
    torch.manual_seed(5)
    b = agent2.update(fixed_batch(actor2))
    assert all(same(a[k], b[k], exact=True) for k in a)
    assert all(torch.equal(p, q) for p, q in zip(actor.parameters(), actor2.parameters()))


def test_restore_refuses_a_state_without_the_agent():
    """The flat layout of early DSMOP-Drive checkpoints ({actor, value_loss, jepa_loss, ...}) is no
    longer read: restore names what is missing and what the checkpoint holds."""
    from dsmop_torchrl.checkpoint import rng_state
    from dsmop_torchrl.train.loop import restore

    c = small_config("dsmop")
    actor, agent = build_agent(c)
    flat = {"actor": actor.state_dict(), **agent.state_dict()}
    with pytest.raises(ValueError, match=r"no state for \['agent'\] \(it holds \['actor', "):
        restore({"state": flat, "rng": rng_state(), "epoch": 4, "frames": 640}, {"actor": actor, "agent": agent})


def test_shared_helpers():
    x = torch.tensor([[1.0, 5.0], [3.0, 5.0]])
    torch.testing.assert_close(standardize(x), torch.tensor([[-1.0, 0.0], [1.0, 0.0]]))  # constant column -> 0
    flat = x.reshape(-1, x.shape[-1])
    torch.testing.assert_close(standardize(x, correction=1, eps=1e-8), (x - flat.mean(0)) / (flat.std(0) + 1e-8))
    td = TensorDict({"i": torch.arange(10)}, [10])
    torch.manual_seed(0)
    sizes = [sub.numel() for sub in minibatches(td, 4, 2)]
    assert sizes == [4, 3, 3] * 2  # equal sizes: no remainder of 2
    passes = [[sub.numel() for sub in p] for p in shuffled_passes(td, 4, 2, equal=False)]
    assert passes == [[4, 4, 2]] * 2
    for p in shuffled_passes(td, 4, 1):
        assert sorted(torch.cat([sub["i"] for sub in p]).tolist()) == list(range(10))


def test_loss_inputs_keeps_what_the_losses_read_and_their_masks():
    """The minibatch loops index only the entries their losses read; a validity mask the losses would
    look for stays, so selecting first changes no loss (here: the masked value loss)."""
    c = small_config("dsmop")
    actor, agent = build_agent(c)
    batch = fixed_batch(actor)
    agent.head_rewards(batch)
    agent.value_loss.compute_advantage(batch)
    flat = batch.reshape(-1)
    mask = torch.rand(flat.shape, generator=torch.Generator().manual_seed(3)) < 0.7
    flat["collector", "mask"] = mask
    flat["junk"] = torch.zeros(flat.shape)
    keys = [*agent.value_loss.in_keys, *agent.jepa_loss.in_keys, "not_in_the_batch"]
    inputs = loss_inputs(flat, keys, [agent.value_loss, agent.jepa_loss])
    assert "junk" not in inputs.keys() and ("next", "episode_cost") not in inputs.keys(True)
    assert torch.equal(inputs["collector", "mask"], mask)
    for loss in (agent.value_loss, agent.jepa_loss):
        torch.testing.assert_close(loss(inputs), loss(flat), rtol=0, atol=0)
    unmasked = agent.value_loss(flat.exclude(("collector", "mask")))["loss_value"]
    assert not torch.equal(agent.value_loss(inputs)["loss_value"], unmasked)  # the mask was read
