"""The SAC family's gradient step against its floor: SAC-Lag's and NCR-SAC's step next to a minimal
hand-written plain-PyTorch discrete SAC-Lagrangian step on the same networks, side by side in one run.

The networks, batch size, optimizer settings and the merge ramp's observation / action shapes are
the recipes' (``recipes/merge_baselines.py algo=sac_lag`` / ``algo=ncr_sac`` defaults: a 64-64 tanh
actor, twin 256-256 ReLU Q networks with targets, one 256-256 cost Q network with its target,
batch 256, Adam at lr 1e-3, global gradient norm clipped at 10). Variants:

* ``floor``: the minimal step, written here in plain PyTorch (``nn.Sequential`` networks, one
  forward of each, one backward, ``torch.optim.Adam``'s default, ``clip_grad_norm_``, target lerps),
  sampling its minibatch by ``torch.randint`` from plain tensors. It is the same SAC-Lag update
  (soft TD(0) targets over the twins' min, the cost critic's expected-value target, the actor's
  ``(L_SAC + lambda E_pi[Q_c]) / (1 + lambda)``, the temperature's loss).
* ``sac_lag``, ``ncr_sac_ncrpg``, ``ncr_sac_rectify``: this checkout's agents (``SACAgent``,
  ``NCRSACAgent``), built as the recipe builds them, NCR-SAC once with a cost limit that always
  holds (every step takes the NCR-PG direction of the three heads' gradients) and once with one that
  is always violated (every step takes the rectification direction); timed through ``agent.update(batch)`` on a batch of ``4 x --steps`` frames
  (``utd_ratio`` 0.25: ``--steps`` gradient steps per update), i.e. everything an epoch's update pays per step:
  the replay buffer's sampling, the step, the target updates, the metrics (and the buffer's extend
  and the constraint check, once per update).
* ``<variant>@before`` (with ``--before TREE``): the same agents from another
  checkout's ``dsmop_torchrl/objectives/{cost_critic,multihead_sac}.py`` and
  ``train/baselines/{sac,ncr_sac}.py`` (e.g. ``git worktree add /tmp/sac-old 05cf0b7``), loaded
  beside this checkout's in the same process; every other module is this checkout's.

The batch is one collection of the recipe's env at seed 0 (the head rewards added for NCR-SAC); every
agent's buffer is filled by warm-up updates first. The repetitions are interleaved: each times every
variant once, in an order rotated per repetition, each variant between two runs of the floor, one
CPU thread. Printed: the median ms per step of each variant and the median over repetitions of its
ratio to the mean of the two floor runs around it (on a shared machine a load change moves a
variant and its neighbouring floor runs alike).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_sac_step.py                       # ~1 min
    OMP_NUM_THREADS=1 python benchmarks/bench_sac_step.py --steps 64 --reps 9 --before /tmp/sac-old
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import itertools
import math
import os
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
#: the files the --before tree's copies replace, in import order (each imports the ones before it)
BEFORE_MODULES = ("dsmop_torchrl.objectives.cost_critic", "dsmop_torchrl.objectives.multihead_sac",
                  "dsmop_torchrl.train.baselines.sac", "dsmop_torchrl.train.baselines.ncr_sac")


def load_before(tree: Path) -> dict:
    """The ``BEFORE_MODULES`` of another checkout, loaded beside this checkout's (the rest is this one's)."""
    saved = {name: importlib.import_module(name) for name in BEFORE_MODULES}  # (their packages imported first)
    loaded = {}
    try:
        for name in BEFORE_MODULES:
            path = tree / (name.replace(".", "/") + ".py")
            if not path.is_file():
                raise FileNotFoundError(f"--before {tree}: no {path}")
            spec = importlib.util.spec_from_file_location(f"before_{name.rsplit('.', 1)[-1]}", path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = sys.modules[spec.name] = module  # the later files import this copy
            spec.loader.exec_module(module)
            loaded[name.rsplit(".", 1)[-1]] = module
    finally:
        sys.modules.update(saved)
    return loaded


#: variant -> (recipe algo, extra overrides, the NCR-SAC branch it must take (policy/branch) or None)
VARIANTS = {
    "sac_lag": ("sac_lag", [], None),
    # the check's limit decides NCR-SAC's branch for the whole update: the two are timed apart
    "ncr_sac_ncrpg": ("ncr_sac", ["constraint.cost_limit=1000000"], 0.0),  # the constraint holds: NCR-PG
    "ncr_sac_rectify": ("ncr_sac", ["constraint.cost_limit=0", "constraint.tolerance=0"], 1.0),  # violated
}


def recipe_config(algo: str, frames: int, overrides=()) -> dict:
    sys.path.insert(0, str(ROOT / "recipes"))
    import merge_baselines
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        cfg = compose(config_name="merge_baselines",
                      overrides=[f"algo={algo}", f"collector.frames_per_epoch={frames}", *overrides])
    return merge_baselines.validate(cfg)


def build_agent(algo: str, c: dict, obs_shape, spec, modules: dict):
    """The recipe's agent (recipes/merge_baselines.py's build) from ``modules``' classes, at seed 0."""
    from dsmop_torchrl.hooks import ConstraintCheck
    from dsmop_torchrl.modules import make_actor
    from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
    from dsmop_torchrl.train.dsmop import HeadRewards, episode_horizon

    torch.manual_seed(0)
    m, s, hidden = c["model"], c["sac"], tuple(c["model"]["critic_hidden"])
    actor = make_actor(tuple(obs_shape), action_spec=spec, hidden=tuple(m["actor_hidden"]))
    check = ConstraintCheck.from_config(c["constraint"])
    make_q = modules["sac"].make_qvalue_module
    if algo == "sac_lag":
        lagrange = LagrangeMultiplier(c["constraint"]["cost_limit"], **c["lagrangian"])
        return modules["sac"].SACAgent(actor, make_q(obs_shape, spec, hidden), spec, check, lagrange=lagrange,
                                       cost_qvalues=[make_q(obs_shape, spec, hidden, cost=True)], **s)
    r, n = c["reward"], spec.shape[-1]
    heads = HeadRewards(c["ncr"]["head_rewards"], v_max=r["v_max"], flow_scale=r["flow_scale"], w_steer=r["w_steer"],
                        horizon=episode_horizon(c), gamma=s["gamma"])
    qnets = [modules["multihead_sac"].make_multihead_qvalue_network(obs_shape, n, 3, hidden)
             for _ in range(s["num_qvalue_nets"])]
    return modules["ncr_sac"].NCRSACAgent(actor, qnets, make_q(obs_shape, spec, hidden, cost=True), n, check, heads,
                                          xi=r["xi"], psi2=c["ncr"]["psi2"],
                                          **{k: v for k, v in s.items() if k != "num_qvalue_nets"})


def mlp(sizes, activation) -> nn.Sequential:
    layers = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers += [nn.Linear(a, b)] + ([activation()] if i < len(sizes) - 2 else [])
    return nn.Sequential(*layers)


class FloorStep:
    """The minimal discrete SAC-Lagrangian gradient step in plain PyTorch (one cost constraint)."""

    def __init__(self, c: dict, obs_dim: int, n: int, data: dict, lam: float = 0.5) -> None:
        torch.manual_seed(0)
        s, m = c["sac"], c["model"]
        self.actor = mlp([obs_dim, *m["actor_hidden"], n], nn.Tanh)
        self.qs = [mlp([obs_dim, *m["critic_hidden"], n], nn.ReLU) for _ in range(3)]  # Q1, Q2, Q_cost
        self.targets = [mlp([obs_dim, *m["critic_hidden"], n], nn.ReLU).requires_grad_(False) for _ in range(3)]
        for q, t in zip(self.qs, self.targets):
            t.load_state_dict(q.state_dict())
        self.log_alpha = nn.Parameter(torch.tensor(math.log(s["alpha_init"])))
        self.params = [*self.actor.parameters(), *(p for q in self.qs for p in q.parameters()), self.log_alpha]
        self.optimizer = torch.optim.Adam(self.params, lr=s["lr"])
        self.target_entropy = s["target_entropy_weight"] * math.log(n)
        self.gamma, self.tau, self.max_grad_norm, self.batch_size = s["gamma"], s["tau"], s["max_grad_norm"], s["batch_size"]
        self.lam, self.data = lam, data
        self.pairs = [(t, p) for q, tq in zip(self.qs, self.targets) for p, t in zip(q.parameters(), tq.parameters())]

    def step(self) -> None:
        d = self.data
        i = torch.randint(d["obs"].shape[0], (self.batch_size,))
        obs, action, nobs = d["obs"][i], d["action"][i], d["next_obs"][i]
        reward, cost, alive = d["reward"][i], d["cost"][i], 1.0 - d["terminated"][i]
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_logp = torch.log_softmax(self.actor(nobs), -1)
            next_p = next_logp.exp()
            next_q = torch.min(self.targets[0](nobs), self.targets[1](nobs))
            y = reward + self.gamma * alive * (next_p * (next_q - alpha * next_logp)).sum(-1)
            y_cost = cost + self.gamma * alive * (next_p * self.targets[2](nobs)).sum(-1)
        q1, q2, qc = (q(obs) for q in self.qs)
        taken = action[:, None]
        critic_loss = sum(((q.gather(-1, taken).squeeze(-1) - t) ** 2).mean()
                          for q, t in ((q1, y), (q2, y), (qc, y_cost)))
        logp = torch.log_softmax(self.actor(obs), -1)
        p = logp.exp()
        sac_loss = (p * (alpha * logp - torch.min(q1, q2).detach())).sum(-1).mean()
        penalty = (p * qc.detach()).sum(-1).mean()
        actor_loss = (sac_loss + self.lam * penalty) / (1 + self.lam)
        entropy = -(p * logp).sum(-1).detach()
        alpha_loss = (self.log_alpha * (entropy - self.target_entropy)).mean()
        self.optimizer.zero_grad(set_to_none=True)
        (critic_loss + actor_loss + alpha_loss).backward()
        nn.utils.clip_grad_norm_(self.params, self.max_grad_norm)
        self.optimizer.step()
        with torch.no_grad():
            for t, p_ in self.pairs:
                t.lerp_(p_, self.tau)


def collect(c: dict, frames: int):
    from dsmop_torchrl.modules import make_actor
    from dsmop_torchrl.train.loop import env_factory

    make_env, obs_shape, spec = env_factory(c)
    torch.manual_seed(0)
    actor = make_actor(tuple(obs_shape), action_spec=spec, hidden=tuple(c["model"]["actor_hidden"]))
    env = make_env()
    env.set_seed(0)
    with torch.no_grad():
        batch = env.rollout(max(1, frames // env.batch_size.numel()), actor, break_when_any_done=False)
    env.close()
    return batch, obs_shape, spec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=64, help="gradient steps per timed update (its batch: 4x frames)")
    parser.add_argument("--reps", type=int, default=5, help="interleaved repetitions (medians reported)")
    parser.add_argument("--before", type=Path, help="another checkout whose SAC-family files to time beside this one's")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = parser.parse_args()
    if args.steps < 1 or args.reps < 1:
        parser.error("--steps and --reps must be >= 1")
    torch.set_num_threads(1)
    versions = {"": {name.rsplit(".", 1)[-1]: importlib.import_module(name) for name in BEFORE_MODULES}}
    if args.before is not None:
        versions["@before"] = load_before(args.before.resolve())
    configs = {v: recipe_config(algo, 4 * args.steps, extra) for v, (algo, extra, _) in VARIANTS.items()}
    batch, obs_shape, spec = collect(configs["sac_lag"], max(4 * args.steps, configs["sac_lag"]["sac"]["batch_size"]))
    if batch.numel() < configs["sac_lag"]["sac"]["batch_size"]:
        raise RuntimeError(f"the collected batch has {batch.numel()} frames, fewer than a minibatch")
    batch = batch.reshape(-1)[: 4 * args.steps]  # as many frames as a recipe epoch gives per args.steps steps
    flat = batch
    obs_dim = math.prod(obs_shape)
    data = {"obs": flat["observation"].reshape(len(flat), obs_dim), "action": flat["action"].argmax(-1),
            "next_obs": flat["next", "observation"].reshape(len(flat), obs_dim),
            "reward": flat["next", "reward"].reshape(-1), "cost": flat["next", "cost"][:, 0],
            "terminated": flat["next", "terminated"].reshape(-1).float()}
    floor = FloorStep(configs["sac_lag"], obs_dim, spec.shape[-1], data)

    def floor_run() -> float:  # ms per step
        start = time.perf_counter()
        for _ in range(args.steps):
            floor.step()
        return (time.perf_counter() - start) / args.steps * 1e3

    def agent_runner(agent, name, branch):
        def run() -> float:
            work = batch.clone()  # outside the timed region
            start = time.perf_counter()
            metrics = agent.update(work)
            seconds = time.perf_counter() - start
            if branch is not None and metrics["policy/branch"] != branch:
                raise RuntimeError(f"{name} took the branch {metrics['policy/branch']}, not {branch}")
            return seconds / metrics["sac/gradient_steps"] * 1e3
        return run

    runners = {"floor": floor_run}

    for suffix, modules in versions.items():
        for variant in args.variants:
            algo, _, branch = VARIANTS[variant]
            agent = build_agent(algo, configs[variant], obs_shape, spec, modules)
            while len(agent.buffer) < configs[variant]["sac"]["batch_size"]:  # warm-up: the buffer holds a minibatch
                agent.update(batch.clone())
            runners[variant + suffix] = agent_runner(agent, variant + suffix, branch)
    names = list(runners)
    times: dict[str, list[float]] = {name: [] for name in names}
    print(f"{len(data['obs'])}-frame batch, {args.steps} gradient steps per timed call, {args.reps} interleaved "
          f"repetitions, 1 thread, torch {torch.__version__}; load average {os.getloadavg()[0]:.2f}", flush=True)
    variants = names[1:]
    ratios: dict[str, list[float]] = {name: [] for name in variants}
    for r in range(-1, args.reps):  # r = -1: warm-up round, not counted
        # each variant between two floor runs (its ratio: to their mean, the load of its own moment);
        # the variants' order rotates from one repetition to the next
        order = variants[r % len(variants):] + variants[: r % len(variants)]
        floor_before = runners["floor"]()
        for name in order:
            ms = runners[name]()
            floor_after = runners["floor"]()
            if r >= 0:
                times[name].append(ms)
                times["floor"].append(floor_after)
                ratios[name].append(ms / ((floor_before + floor_after) / 2))
            floor_before = floor_after
    print("\n| variant | ms per step (median) | / floor (median over repetitions) | range of ratios |")
    print("|---|---:|---:|---:|")
    print(f"| floor | {statistics.median(times['floor']):.2f} | 1.00x | |")
    for name in variants:
        print(f"| {name} | {statistics.median(times[name]):.2f} | {statistics.median(ratios[name]):.2f}x | "
              f"{min(ratios[name]):.2f}-{max(ratios[name]):.2f} |")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")

if __name__ == "__main__":
    main()
