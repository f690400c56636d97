"""The kept configuration computes what it computed before the study levers left the code.

tests/data/kept_updates.json holds these cases as the code of commit 05cf0b7 (the levers still in,
at their defaults) computed them on one thread: five DSMOP-Drive updates per case on fixed batches
(NCR-PG, rectification, both ablations, the paper's configuration; updater.reuse_batches 4 and
critic.cost_lmbda 0.2 where the default has them), and two NCR-PG / NPG steps of a 32-32 actor under
each Fisher operator (closed form with CG in parameter or sample space, autograd, and ``auto``).
On the machine that recorded them they agree bit for bit; elsewhere within 1e-4 (other CPUs'
kernels), which any change of the algorithm (a branch, a target, a step) exceeds.
"""
import json
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule
from torchrl.modules import MLP, ProbabilisticActor

from dsmop_torchrl.objectives import NaturalGradientUpdater, NCRPGUpdater
from recipe_helpers import ROOT, recipe_config
from test_agent import build_agent, fixed_batch

RECORDED = json.loads((ROOT / "tests" / "data" / "kept_updates.json").read_text())
#: the discrete entries, compared exactly
EXACT = ("branch", "accepted", "most_violated", "n_episodes", "n_batch_episodes", "reused_batches", "skip_reason",
         "rectified_index", "sample_space", "closed_form", "line_search_steps", "cg_iterations", "num_fvp",
         "any_violated")
AGENT_CASES = {
    "dsmop_rectify": ("dsmop", {}),  # the default cost limit is violated on these batches
    "dsmop_ncr": ("dsmop", {"constraint.cost_limit": 10.0}),
    "dsmop_no_dsrmopo": ("dsmop_no_dsrmopo", {}),
    "dsmop_no_jepa": ("dsmop_no_jepa", {"constraint.cost_limit": 10.0}),
    # recorded as algo=dsmop with head_rewards raw, reward_scale [0.0333, 0.1, 1, 1], cost_lmbda null and
    # updater.reuse_batches 1: algo/dsmop_paper.yaml composes to exactly that
    "paper_ncr": ("dsmop_paper", {"constraint.cost_limit": 10.0}),
}
#: the Fisher operator's choices (TrustRegionUpdaterBase's closed_form and cg_space)
OPERATORS = {"parameter": dict(cg_space="parameter"), "sample": dict(cg_space="sample"),
             "autograd": dict(closed_form=False), "auto": dict()}


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def close(actual, expected, key: str) -> bool:
    if isinstance(expected, list):
        return len(actual) == len(expected) and all(close(a, e, key) for a, e in zip(actual, expected))
    if isinstance(expected, bool) or any(key.endswith(name) for name in EXACT):
        return actual == expected
    if isinstance(expected, float) and math.isnan(expected):
        return isinstance(actual, float) and math.isnan(actual)
    return math.isclose(actual, expected, rel_tol=1e-4, abs_tol=1e-6)


def small_config(algo: str, overrides: dict) -> dict:
    """The recipe's composed config for ``algo`` with small networks and two critic passes (the rest as shipped)."""
    c = recipe_config("merge_dsmop", algo)
    c["reward"]["crash_penalty"] = 0.0
    c["model"].update(critic_hidden=[32], latent_dim=16, head_hidden=[16], predictor_hidden=[32], action_embed=8,
                      actor_hidden=[16])
    c["critic"].update(k_v=2, minibatch=48)
    for key, value in overrides.items():
        section, name = key.split(".")
        c[section][name] = value
    return c


@pytest.mark.parametrize("case", list(AGENT_CASES))
def test_agent_updates_are_those_of_the_code_before(case):
    algo, overrides = AGENT_CASES[case]
    actor, agent = build_agent(small_config(algo, overrides))
    for epoch, expected in enumerate(RECORDED["agent"][case]):
        batch = fixed_batch(actor)
        torch.manual_seed(100 + epoch)
        row = agent.update(batch)
        row["actor_sum"] = float(sum(p.detach().double().sum() for p in actor.parameters()))
        row["actor_sq"] = float(sum(p.detach().double().square().sum() for p in actor.parameters()))
        row["critic_sum"] = float(sum(p.detach().double().sum()
                                      for p in agent.value_loss.value_network_params.values(True, True)))
        assert set(row) == set(expected), (case, epoch, set(row) ^ set(expected))
        for key, value in expected.items():
            assert close(row[key], value, key), (case, epoch, key, row[key], value)


def linear_actor(hidden=(32, 32)):
    torch.manual_seed(0)
    net = TensorDictModule(MLP(in_features=3, out_features=4, num_cells=list(hidden)), in_keys=["observation"],
                           out_keys=["logits"])
    return ProbabilisticActor(net, in_keys=["logits"], distribution_class=torch.distributions.Categorical,
                              return_log_prob=True, default_interaction_type=InteractionType.RANDOM)


def step_batch(actor, n=256, seed=1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        batch = actor(TensorDict({"observation": torch.randn(n, 3, generator=g)}, [n]))
    a = batch["action"]
    advantage = torch.stack([(a == 0).float(), (a == 1).float(), (a != 3).float(), (a == 3).float()], -1)
    batch["advantage"] = advantage + 0.1 * torch.randn(advantage.shape, generator=g)
    return batch


CASES = [f"ncrpg_{op}_{branch}" for op in OPERATORS for branch in ("ncr", "rectify")] + [f"npg_{op}_ncr" for op in OPERATORS]


@pytest.mark.parametrize("case", CASES)
def test_policy_steps_are_those_of_the_code_before_under_every_fisher_operator(case):
    kind, operator, branch = case.split("_")
    actor = linear_actor()
    common = dict(max_kl=0.01, cg_iters=10, cg_damping=0.1, line_search_steps=10, **OPERATORS[operator])
    if kind == "ncrpg":
        updater = NCRPGUpdater(actor, psi1=1.0, psi2=0.1, **common)
    else:
        updater = NaturalGradientUpdater(actor, advantage_head=0, **common)
    for step, expected in enumerate(RECORDED["updater"][case]):
        batch = step_batch(actor, seed=1 + step)
        info = updater.update(batch, rectify=None if branch == "ncr" else 0) if kind == "ncrpg" else updater.update(batch)
        row = {key: value.tolist() for key, value in info.items()}
        row["actor_sum"] = float(sum(p.detach().double().sum() for p in actor.parameters()))
        row["actor_sq"] = float(sum(p.detach().double().square().sum() for p in actor.parameters()))
        assert set(row) == set(expected), (case, step, set(row) ^ set(expected))
        for key, value in expected.items():
            assert close(row[key], value, key), (case, step, key, row[key], value)


def flat(config: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update(flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def test_the_paper_configuration_is_one_choice_away():
    """algo=dsmop_paper is algo=dsmop with the paper's choice where the default departs from it, nothing else."""
    default, paper = flat(recipe_config("merge_dsmop", "dsmop")), flat(recipe_config("merge_dsmop", "dsmop_paper"))
    assert default.keys() == paper.keys()
    assert {k: paper[k] for k in paper if paper[k] != default[k]} == {
        "algo": "dsmop_paper", "output_dir": "outputs/dsmop_paper/seed0", "critic.head_rewards": "raw",
        "critic.reward_scale": [0.0333, 0.1, 1.0, 1.0], "critic.cost_lmbda": None, "updater.reuse_batches": 1}
