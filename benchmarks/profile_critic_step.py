"""Where one of DSMOP-Drive's critic minibatch steps goes (policy evaluation, Eq. 2 + Eq. 15-18).

Builds the recipe's DSMOP-Drive agent from its default config at seed 0, collects one 2048-frame
batch with the recipe's env, computes the critic targets as ``policy_evaluation`` does, and times
the pieces of one minibatch step on a fixed 256-row minibatch: the value loss's forward, value +
DC-JEPA forward, forward + backward, clipping, Adam, the DC-JEPA target EMA, and the whole step
(``optimizer_step`` + EMA, as the agent runs it). Each is the mean of ``--repeats`` calls after one
warm-up, one CPU thread (``--threads``: more). The steps change the agent's weights (it is a profile, not a training).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/profile_critic_step.py
    OMP_NUM_THREADS=2 python benchmarks/profile_critic_step.py --threads 2
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as the recipes' update)")
    args = parser.parse_args()
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT / "recipes"))
    from hydra import compose, initialize_config_dir

    import merge_dsmop
    from dsmop_torchrl.train.agent import loss_inputs, optimizer_step
    from dsmop_torchrl.train.loop import env_factory

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        c = merge_dsmop.validate(compose(config_name="merge_dsmop"))
    torch.manual_seed(c["seed"])
    make_env, obs_shape, action_spec = env_factory(c)
    parts = merge_dsmop.build(c, obs_shape, action_spec)
    env = make_env()
    with torch.no_grad():
        batch = env.rollout(2048 // env.batch_size[0], parts["actor"], break_when_any_done=False)
    env.close()
    agent = parts["agent"]
    value_loss, jepa_loss = agent.value_loss, agent.jepa_loss
    agent.head_rewards(batch)
    value_loss.compute_advantage(batch)
    flat = batch.reshape(-1)
    inputs = loss_inputs(flat, [*value_loss.in_keys, *jepa_loss.in_keys], [value_loss, jepa_loss])
    sub = inputs[: c["critic"]["minibatch"]].clone()

    def forward():
        out = value_loss(sub)
        sub.set(jepa_loss.tensor_keys.latent, out.get(jepa_loss.tensor_keys.latent))
        return out["loss_value"] + jepa_loss(sub)["loss_jepa"]

    def forward_backward():
        loss = forward()
        agent.optimizer.zero_grad(set_to_none=True)
        loss.backward()

    def step():
        optimizer_step(agent.optimizer, forward(), agent.params, agent.max_grad_norm)
        agent.jepa_target.step()

    pieces = {
        "value loss forward": lambda: value_loss(sub),
        "value + DC-JEPA forward": forward,
        "forward + backward": forward_backward,
        "gradient clipping": lambda: torch.nn.utils.clip_grad_norm_(agent.params, agent.max_grad_norm),
        "Adam step": agent.optimizer.step,
        "DC-JEPA target EMA": agent.jepa_target.step,
        "whole step (optimizer_step + EMA)": step,
    }
    print(f"torch {torch.__version__}, {args.threads} thread(s); minibatch {sub.shape[0]}, mean of {args.repeats} calls\n")
    print("| piece | ms |\n|---|---:|")
    for name, fn in pieces.items():
        fn()
        start = time.perf_counter()
        for _ in range(args.repeats):
            fn()
        print(f"| {name} | {(time.perf_counter() - start) / args.repeats * 1e3:.2f} |")


if __name__ == "__main__":
    main()
