"""Cost of one policy update: NCR-PG (Eq. 8-9), its rectification branch (Eq. 10), NPG/TRPO, PPO.

All methods see the same batch and the same actor (obs 7x5 flattened = 35 features, MLP 2x256 tanh,
5 discrete actions, batch 2048 by default) in one process, so the ratios are measured side by side.

What is measured:
- time: median wall time of ``--repeats`` updates after one warm-up, one CPU thread; the actor's
  parameters are restored before every update (outside the timed region).
- peak memory: peak of the running sum of tensor allocations minus frees made by torch's CPU
  allocator during one update, from ``torch.profiler.profile(profile_memory=True)`` events sorted by
  time, relative to the start of the update. Python objects and allocator caching are not counted,
  and temporaries allocated and freed inside one aten op are netted out.
- Fisher-vector products (FVP) and line-search evaluations (forward passes), as reported by the
  updaters' diagnostics.

PPO is ``torchrl.objectives.ClipPPOLoss`` (actor loss only, no critic, no entropy bonus: the other
updaters do not train a value either) with Adam (lr 3e-4), run two ways: one full-batch step, and
10 epochs x 4 minibatches of 512 (40 steps).

Usage: ``OMP_NUM_THREADS=1 python benchmarks/bench_update.py [--batch 2048] [--repeats 5]``
"""
from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule
from torch.profiler import ProfilerActivity, profile
from torchrl.modules import MLP, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss

from dsmop_torchrl.objectives.ncrpg import NCRPGUpdater
from dsmop_torchrl.objectives.trpo import NaturalGradientUpdater


def make_actor(obs_dim: int, num_actions: int, hidden: int) -> ProbabilisticActor:
    net = TensorDictModule(
        MLP(in_features=obs_dim, out_features=num_actions, num_cells=[hidden, hidden], activation_class=torch.nn.Tanh),
        in_keys=["observation"],
        out_keys=["logits"],
    )
    return ProbabilisticActor(
        net,
        in_keys=["logits"],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )


def make_batch(actor: ProbabilisticActor, batch_size: int, obs_dim: int) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        batch = actor(TensorDict({"observation": torch.randn(batch_size, obs_dim, generator=g)}, [batch_size]))
    a = batch["action"].float()
    # four heads (eff, flow, comf, cost) with some structure so that the steps are accepted
    heads = torch.stack([a == 0, a == 1, a != 4, a == 4], -1).float()
    batch["advantage"] = heads - heads.mean(0) + 0.3 * torch.randn(batch_size, 4, generator=g)
    batch["ppo_advantage"] = batch["advantage"][:, :1]
    return batch


def ppo_update(actor, batch, epochs: int, minibatches: int) -> dict:
    loss = ClipPPOLoss(actor, critic_network=None, critic_coeff=0.0, entropy_bonus=False)
    loss.set_keys(advantage="ppo_advantage")
    optim = torch.optim.Adam(actor.parameters(), lr=3e-4)
    size = batch.shape[0] // minibatches
    for _ in range(epochs):
        perm = torch.randperm(batch.shape[0])
        for k in range(minibatches):
            out = loss(batch[perm[k * size : (k + 1) * size]])
            optim.zero_grad()
            out["loss_objective"].backward()
            optim.step()
    return {"num_fvp": 0, "line_search_steps": 0, "steps": epochs * minibatches}


def peak_tensor_bytes(fn) -> int:
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    deltas = []
    for event in prof.events():
        delta = event.cpu_memory_usage if event.name == "[memory]" else event.self_cpu_memory_usage
        if delta:
            deltas.append((event.time_range.start, delta))
    running = peak = 0
    for _, delta in sorted(deltas):
        running += delta
        peak = max(peak, running)
    return peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=2048)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--cg-iters", type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    obs_dim, num_actions = 7 * 5, 5
    actor = make_actor(obs_dim, num_actions, args.hidden)
    batch = make_batch(actor, args.batch, obs_dim)
    initial = {k: v.clone() for k, v in actor.state_dict().items()}
    ncr = NCRPGUpdater(actor, max_kl=0.01, psi2=0.01, cg_iters=args.cg_iters)
    npg = NaturalGradientUpdater(actor, advantage_head=0, max_kl=0.01, cg_iters=args.cg_iters)

    def as_dict(info):
        return {"num_fvp": int(info["num_fvp"]), "line_search_steps": int(info["line_search_steps"]),
                "accepted": bool(info["accepted"])}

    methods = {
        "NCR-PG, 3 objectives (Eq. 8-9)": lambda: as_dict(ncr(batch)),
        "NCR-PG rectification (Eq. 10)": lambda: as_dict(ncr(batch, rectify=0)),
        "NPG/TRPO, 1 head": lambda: as_dict(npg(batch)),
        "PPO, 1 full-batch step": lambda: ppo_update(actor, batch, 1, 1),
        "PPO, 10 epochs x 4 minibatches": lambda: ppo_update(actor, batch, 10, 4),
    }
    results = {}
    for name, fn in methods.items():
        actor.load_state_dict(initial)
        info = fn()  # warm-up
        times = []
        for _ in range(args.repeats):
            actor.load_state_dict(initial)
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        actor.load_state_dict(initial)
        results[name] = (statistics.median(times), peak_tensor_bytes(fn), info)
    actor.load_state_dict(initial)

    num_params = sum(p.numel() for p in actor.parameters())
    print(
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}, 1 thread; actor MLP "
        f"{obs_dim}-{args.hidden}-{args.hidden}-{num_actions} ({num_params} parameters), batch {args.batch}, "
        f"cg_iters {args.cg_iters}, median of {args.repeats}\n"
    )
    t_npg = results["NPG/TRPO, 1 head"][0]
    t_ppo = results["PPO, 1 full-batch step"][0]
    print("| update | time (ms) | x NPG/TRPO | x PPO 1 step | peak tensor memory (MiB) | FVPs | line-search evals |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, (seconds, peak, info) in results.items():
        evals = info["line_search_steps"] if "accepted" in info else "-"
        print(
            f"| {name} | {seconds * 1e3:.1f} | {seconds / t_npg:.2f} | {seconds / t_ppo:.2f} | "
            f"{peak / 2**20:.1f} | {info['num_fvp']} | {evals} |"
        )


if __name__ == "__main__":
    main()
