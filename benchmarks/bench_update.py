"""Cost of one policy update: NCR-PG (Eq. 8-9), its rectification branch (Eq. 10), NPG/TRPO, PPO.

All methods see the same batch and the same actor (obs 7x5 flattened = 35 features, MLP 2x256 tanh,
5 discrete actions, batch 2048 by default) in one process, so the ratios are measured side by side.

What is measured:
- time: the methods run interleaved, one update each per round, for ``--repeats`` rounds after one
  warm-up round, one CPU thread; the actor's parameters are restored before every update (outside
  the timed region). The table gives each method's median; the NCR-PG / NPG ratio is the median of
  the per-round ratios, which a load change on a shared machine moves little (both updates of a
  round see about the same load).
- Fisher products: ``num_fvp`` (vectors multiplied by the Fisher) and ``num_fvp_calls`` (product
  evaluations; NCR-PG multiplies its m = 3 CG rows as one [3, n] block per iteration).
- Fisher path: the closed-form score Jacobian of the actor's ``nn.Linear`` layers (the default where
  it applies) or autograd products (``closed_form=False``, one vector at a time, as before batching),
  both timed, so each NCR-PG / NPG ratio compares two updates on the same path.
- peak memory: peak of the running sum of tensor allocations minus frees made by torch's CPU
  allocator during one update, from ``torch.profiler.profile(profile_memory=True)`` events sorted by
  time, relative to the start of the update. Python objects and allocator caching are not counted,
  and temporaries allocated and freed inside one aten op are netted out.
- line-search evaluations (forward passes), as reported by the updaters' diagnostics.
- CG space: with the closed form the solves run in parameter space (one Fisher product per row and
  iteration) or in sample space (CG on the Gram matrix ``J J^T``, built once per update and shared
  by the rows: ``LinearScoreJacobian.damped_solve``). The updaters' default ``cg_space="auto"``
  picks by a multiply-add model; the rows marked "parameter-space CG" / "sample-space CG" force
  one, so each update is also timed on the path it did not pick.

PPO is ``torchrl.objectives.ClipPPOLoss`` (actor loss only, no critic, no entropy bonus: the other
updaters do not train a value either) with Adam (lr 3e-4), run two ways: one full-batch step, and
10 epochs x 4 minibatches of 512 (40 steps).

Usage: ``OMP_NUM_THREADS=1 python benchmarks/bench_update.py [--batch 2048] [--hidden 256] [--repeats 7]``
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
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--cg-iters", type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    obs_dim, num_actions = 7 * 5, 5
    actor = make_actor(obs_dim, num_actions, args.hidden)
    batch = make_batch(actor, args.batch, obs_dim)
    initial = {k: v.clone() for k, v in actor.state_dict().items()}
    common = dict(max_kl=0.01, cg_iters=args.cg_iters)
    ncr = NCRPGUpdater(actor, psi2=0.01, **common)
    npg = NaturalGradientUpdater(actor, advantage_head=0, **common)
    ncr_parameter = NCRPGUpdater(actor, psi2=0.01, cg_space="parameter", **common)
    npg_sample = NaturalGradientUpdater(actor, advantage_head=0, cg_space="sample", **common)
    npg_parameter = NaturalGradientUpdater(actor, advantage_head=0, cg_space="parameter", **common)
    ncr_autograd = NCRPGUpdater(actor, psi2=0.01, closed_form=False, **common)
    npg_autograd = NaturalGradientUpdater(actor, advantage_head=0, closed_form=False, **common)

    def as_dict(info):
        return {
            "num_fvp": int(info["num_fvp"]),
            "num_fvp_calls": int(info["num_fvp_calls"]),
            "closed_form": bool(info["fisher_closed_form"]),
            "cg_space": "sample" if bool(info["cg_sample_space"]) else "parameter",
            "line_search_steps": int(info["line_search_steps"]),
            "accepted": bool(info["accepted"]),
        }

    methods = {
        "NCR-PG, 3 objectives (Eq. 8-9)": lambda: as_dict(ncr(batch)),
        "NCR-PG rectification (Eq. 10)": lambda: as_dict(ncr(batch, rectify=0)),
        "NPG/TRPO, 1 head": lambda: as_dict(npg(batch)),
        "NCR-PG, 3 objectives, parameter-space CG": lambda: as_dict(ncr_parameter(batch)),
        "NPG/TRPO, 1 head, parameter-space CG": lambda: as_dict(npg_parameter(batch)),
        "NPG/TRPO, 1 head, sample-space CG": lambda: as_dict(npg_sample(batch)),
        "NCR-PG, 3 objectives, autograd Fisher": lambda: as_dict(ncr_autograd(batch)),
        "NPG/TRPO, 1 head, autograd Fisher": lambda: as_dict(npg_autograd(batch)),
        "PPO, 1 full-batch step": lambda: ppo_update(actor, batch, 1, 1),
        "PPO, 10 epochs x 4 minibatches": lambda: ppo_update(actor, batch, 10, 4),
    }
    infos = {}
    times = {name: [] for name in methods}
    for round_index in range(args.repeats + 1):  # round 0 is the warm-up
        for name, fn in methods.items():
            actor.load_state_dict(initial)
            start = time.perf_counter()
            info = fn()
            elapsed = time.perf_counter() - start
            if round_index == 0:
                infos[name] = info
            else:
                times[name].append(elapsed)
    peaks = {}
    for name, fn in methods.items():
        actor.load_state_dict(initial)
        peaks[name] = peak_tensor_bytes(fn)
    actor.load_state_dict(initial)

    num_params = sum(p.numel() for p in actor.parameters())
    print(
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}, 1 thread; actor MLP "
        f"{obs_dim}-{args.hidden}-{args.hidden}-{num_actions} ({num_params} parameters), batch {args.batch}, "
        f"cg_iters {args.cg_iters}, {args.repeats} interleaved rounds\n"
    )
    median = {name: statistics.median(t) for name, t in times.items()}
    t_npg, t_ppo = median["NPG/TRPO, 1 head"], median["PPO, 1 full-batch step"]
    print(
        "| update | Fisher | CG space | time (ms) | x NPG/TRPO | x PPO 1 step | peak tensor memory (MiB) "
        "| FVPs (vectors) | Fisher calls | line-search evals |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, info in infos.items():
        fisher = "-" if "closed_form" not in info else ("closed form" if info["closed_form"] else "autograd")
        evals = info["line_search_steps"] if "accepted" in info else "-"
        print(
            f"| {name} | {fisher} | {info.get('cg_space', '-')} | {median[name] * 1e3:.1f} | {median[name] / t_npg:.2f} | "
            f"{median[name] / t_ppo:.2f} | {peaks[name] / 2**20:.1f} | {info['num_fvp']} | "
            f"{info.get('num_fvp_calls', 0)} | {evals} |"
        )

    def ratio(a: str, b: str) -> str:
        per_round = [x / y for x, y in zip(times[a], times[b])]
        return f"{statistics.median(per_round):.2f} (per-round range {min(per_round):.2f}-{max(per_round):.2f})"

    print()
    print(f"NCR-PG / NPG, defaults (cg_space=auto): {ratio('NCR-PG, 3 objectives (Eq. 8-9)', 'NPG/TRPO, 1 head')}")
    print(
        "NCR-PG default / NPG parameter space:  "
        f"{ratio('NCR-PG, 3 objectives (Eq. 8-9)', 'NPG/TRPO, 1 head, parameter-space CG')}"
    )
    print(
        "NCR-PG default / NPG sample space:     "
        f"{ratio('NCR-PG, 3 objectives (Eq. 8-9)', 'NPG/TRPO, 1 head, sample-space CG')}"
    )
    print(
        "NCR-PG / NPG, both parameter space:    "
        f"{ratio('NCR-PG, 3 objectives, parameter-space CG', 'NPG/TRPO, 1 head, parameter-space CG')}"
    )
    print(
        "NCR-PG / NPG, autograd Fisher:    "
        f"{ratio('NCR-PG, 3 objectives, autograd Fisher', 'NPG/TRPO, 1 head, autograd Fisher')}"
    )
    print(
        "NCR-PG closed form / NPG autograd: "
        f"{ratio('NCR-PG, 3 objectives (Eq. 8-9)', 'NPG/TRPO, 1 head, autograd Fisher')}"
    )


if __name__ == "__main__":
    main()
