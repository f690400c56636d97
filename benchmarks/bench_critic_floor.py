"""DSMOP-Drive's stage A (``agent.policy_evaluation``) against a minimal hand-written PyTorch loop of the
same minibatch steps, side by side in one process: how far the critic's K_v passes are from the floor
of this CPU.

Builds the recipe's default agent (``--algo``, seed 0), collects one 2048-frame batch with the recipe's
env, then alternates, ``--rounds`` times: the agent's ``policy_evaluation`` on a copy of the batch (the
targets' GAE, K_v passes of Eq. 2 + Eq. 15-17 with Adam, clipping and both EMAs, the explained-variance
pass), and the floor: the same number of minibatch steps written with ``torch.nn.functional`` on plain
tensors (the agent's networks' parameters, copies; the target encoder's EMA by one foreach lerp), no GAE
and no diagnostics. Both start from the built state each round (outside the timed region). One thread.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_critic_floor.py
"""
from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]


def mlp(layers, params, x):
    """The agent's ``_mlp`` Sequentials (Linear, LayerNorm, ELU) on the tensors ``params`` (in layer order)."""
    it = iter(params)
    for layer in layers:
        if isinstance(layer, torch.nn.Linear):
            x = F.linear(x, next(it), next(it))
        elif isinstance(layer, torch.nn.LayerNorm):
            x = F.layer_norm(x, layer.normalized_shape, next(it), next(it), layer.eps)
        else:
            x = F.elu(x)
    return x


def floor_loop(agent, flat, steps: int) -> None:
    """``steps`` minibatch steps of L_V + L_JEPA, hand-written (the same networks, optimizer and clipping)."""
    value, jepa = agent.value_loss.value_network.module, agent.jepa_loss
    enc, heads = value.encoder.net, value.heads
    params = [p.detach().clone().requires_grad_() for p in agent.params]
    named = dict(zip([id(p) for p in agent.params], params))
    enc_p = [named[id(p)] for p in enc.parameters()]
    head_p = [[named[id(p)] for p in h.parameters()] for h in heads]
    act_p = [named[id(p)] for p in jepa.action_encoder.parameters()]
    pred_p = [named[id(p)] for p in jepa.predictor.parameters()]
    target = [p.detach().clone() for p in enc.parameters()]
    opt = torch.optim.Adam(params, lr=agent.optimizer.param_groups[0]["lr"], fused=True)
    obs, nobs = flat["observation"].flatten(1), flat["next", "observation"].flatten(1)
    action, value_target = flat["action"].float(), flat["value_target"]
    keep = ~flat["next", "terminated"].squeeze(-1)
    n, size = obs.shape[0], agent.minibatch
    for step in range(steps):
        if step % (n // size) == 0:
            perm = torch.randperm(n)
        idx = perm[(step % (n // size)) * size:][:size]
        z = mlp(enc, enc_p, obs[idx])
        v = torch.cat([mlp(h, hp, z) for h, hp in zip(heads, head_p)], -1)
        loss_value = (v - value_target[idx]).pow(2).sum(0).div(size).sum()
        with torch.no_grad():
            z_target = mlp(enc, target, nobs[idx])
        u = mlp(jepa.action_encoder.net, act_p, action[idx])
        z_pred = mlp(jepa.predictor.net, pred_p, torch.cat([z, u], -1))
        error = (z_pred / (z_pred.norm(dim=-1, keepdim=True) + 1e-6)
                 - z_target / (z_target.norm(dim=-1, keepdim=True) + 1e-6)).pow(2).sum(-1)
        k = keep[idx]
        loss = loss_value + torch.where(k, error, torch.zeros_like(error)).sum() / k.sum().clamp_min(1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, agent.max_grad_norm)
        opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(target, enc_p, 1 - agent.jepa_target.eps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", default="dsmop")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    sys.path[:0] = [str(ROOT / "recipes"), str(ROOT)]
    from hydra import compose, initialize_config_dir

    import merge_dsmop
    from dsmop_torchrl.train.loop import env_factory

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        c = merge_dsmop.validate(compose(config_name="merge_dsmop", overrides=[f"algo={args.algo}"]))
    torch.manual_seed(0)
    make_env, obs_shape, action_spec = env_factory(c)
    parts = merge_dsmop.build(c, obs_shape, action_spec)
    agent, actor = parts["agent"], parts["actor"]
    if not agent.uses_jepa:
        parser.error(f"algo {args.algo} trains no DC-JEPA; the floor loop is written for L_V + L_JEPA")
    env = make_env()
    env.set_seed(0)
    with torch.no_grad():
        batch = env.rollout(2048 // env.batch_size.numel(), actor, break_when_any_done=False)
    env.close()
    state = copy.deepcopy(agent.state_dict())
    steps = agent.k_v * (batch.numel() // agent.minibatch)
    if batch.numel() % agent.minibatch:
        parser.error("the floor loop takes whole minibatches: a batch of a multiple of the minibatch size")
    targets = batch.clone()
    agent.head_rewards(targets)
    agent.value_loss.compute_advantage(targets)
    flat = targets.reshape(-1)
    ours, floor = [], []
    for r in range(args.rounds + 1):  # the first round is a warm-up
        for which in ((0, 1) if r % 2 else (1, 0)):
            agent.load_state_dict(copy.deepcopy(state))
            work = batch.clone()
            torch.manual_seed(r)
            start = time.perf_counter()
            if which == 0:
                agent.policy_evaluation(work)
            else:
                floor_loop(agent, flat, steps)
            if r:
                (ours if which == 0 else floor).append(time.perf_counter() - start)
    ratio = statistics.median(o / f for o, f in zip(ours, floor))
    print(f"{args.algo}: {steps} minibatch steps of {agent.minibatch}; policy_evaluation "
          f"{1e3 * statistics.median(ours):.1f} ms (median of {args.rounds}), hand-written floor "
          f"{1e3 * statistics.median(floor):.1f} ms; ratio {ratio:.2f} (median of the rounds' ratios)")


if __name__ == "__main__":
    main()
