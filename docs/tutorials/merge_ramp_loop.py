"""Tutorial: DSMOP-Drive's parts on the merge ramp, in a plain TorchRL loop.

    python docs/tutorials/merge_ramp_loop.py                     # 20 epochs of 2,048 frames, one line per epoch
    python docs/tutorials/merge_ramp_loop.py --epochs 5 --frames-per-epoch 1024

``recipes/merge_dsmop.py`` trains DSMOP-Drive through an agent (``DSMOPAgent.update(batch)``) and a run
that handles seeding, workers, checkpoints and evaluation. This file builds the same parts from the
public components, with the recipe's settings (``recipes/config/algo/dsmop.yaml`` and the shared
groups), and writes one epoch of the paper's Fig. 1 out by hand:

* the env: :func:`~dsmop_torchrl.envs.make_merge_env` on ``dsmop/MergeRamp-v1`` with ``num_envs``
  episodes stepped together (the native batched env the recipes collect from). Its objectives
  ``("next", "objectives")`` = (r_eff, r_flow, r_comf), cost ``("next", "cost")`` = C_total and utility
  ``("next", "reward")`` are :class:`~dsmop_torchrl.transforms.MultiObjectiveReward`'s (Eq. 11-14), with
  the recipes' reward settings (its defaults: ``crash_penalty = 0``, a constrained method sees crashes
  through the cost only); ``StepCounter`` and ``RewardSum`` add ``step_count`` and ``episode_*``;
* (A) policy evaluation: :class:`~dsmop_torchrl.objectives.MultiHeadValueLoss` over the heads eff,
  flow, comf and cost, learning the ``absorbing`` head rewards
  (:class:`~dsmop_torchrl.objectives.shaping.HeadRewards`: the utility's [0, 1] objectives, and an
  episode end that continues at the best reward after a success, the worst after a crash), plus
  lambda_JEPA times :class:`~dsmop_torchrl.objectives.JEPALoss` on the shared encoder (Eq. 15-18), one Adam
  over both; GAE targets from the lagged target critic (``SoftUpdate``, per pass) and the JEPA target
  encoder's EMA (per minibatch);
* the :class:`~dsmop_torchrl.hooks.ConstraintCheck` estimates the episodic cost J against d = 0.2;
* (B) one NCR-PG step of :class:`~dsmop_torchrl.objectives.NCRPGUpdater` if the constraint holds, else
  (C) the rectification step that descends the cost (Eq. 3-10).

Two choices differ from the recipe's ``algo=dsmop``, to keep the loop short: the policy step learns
from this epoch's batch only (the paper's; the recipe's ``updater.reuse_batches: 4`` also reuses three
earlier ones), and the minibatch loop calls the losses' ``forward`` (the agent runs the same equations
on plain tensors, faster).

Each epoch's line reports the critic's loss on the batch before and after stage A's passes, DC-JEPA's
loss, ``explained_<head>``: how well the critic trained on the *earlier* batches predicts this batch's
Monte Carlo returns (the discounted return of each step whose episode terminated within the batch,
:func:`finished_returns`), the batch's mean step utility and cost, its episodes, crashes and successes,
the check's J_c and branch, and the policy step's KL.

What a short run learns, and what it does not (``--epochs 10 --frames-per-epoch 1024 --num-envs 8
--seed S`` for S = 0, 1, 2, ~23 s of one core each; tests/test_tutorials.py runs seed 0 and asserts the
first three points):

* stage A fits each batch: the critic's loss on the batch's targets falls 1.4-4.3x over the passes
  (4x at epoch 0);
* DC-JEPA's predictor learns the latent dynamics: its loss falls from 0.24-0.27 at epoch 0 to
  0.009-0.014 (mean of the last 3 epochs);
* the random start crashes in most of its 10-20 episodes per epoch (J_c 2.0-3.3 at epoch 0 against
  d = 0.2), so every epoch rectifies, each step within its trust region (KL 0.003-0.007, limit 0.01);
* the policy does not measurably improve in 10 epochs: J_c ends at 1.7-2.4 (mean of the last 3),
  within its epoch-to-epoch noise, and the critic does not yet predict returns on new batches
  (``explained_<head>`` between -0.13 and 0.24 for every head and epoch): TD targets bootstrapped
  from a lagged critic need many more epochs. ``recipes/merge_dsmop.py`` trains 250 epochs of
  2,048 frames.
"""
from __future__ import annotations

import argparse

import torch
from torchrl.collectors import Collector
from torchrl.objectives import SoftUpdate

from dsmop_torchrl.envs import ENV_ID_V1, MergeRampV1Env, make_merge_env
from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import ActionEncoder, LatentPredictor, make_actor, make_value_module
from dsmop_torchrl.objectives import JEPALoss, MultiHeadValueLoss, NCRPGUpdater
from dsmop_torchrl.objectives.shaping import HeadRewards


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--frames-per-epoch", type=int, default=2048)
    parser.add_argument("--num-envs", type=int, default=16, help="episodes stepped together")
    parser.add_argument("--density", default="medium", help="low | medium | high: the traffic on the main road")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cost-limit", type=float, default=0.2, help="d: the episodic C_total allowed")
    parser.add_argument("--max-kl", type=float, default=0.01, help="the policy step's trust region (Eq. 3)")
    parser.add_argument("--value-passes", type=int, default=10, help="K_v: passes of stage A per epoch")
    parser.add_argument("--jepa-coef", type=float, default=1.0, help="lambda_JEPA of Eq. 18 (0: w/o DC-JEPA)")
    return parser.parse_args(argv)


def make_env(args: argparse.Namespace):
    # MultiObjectiveReward's defaults are the recipes' reward settings (xi = 1, 1, 1; crash_penalty = 0)
    return make_merge_env(args.density, seed=args.seed, env_id=ENV_ID_V1, num_envs=args.num_envs)


def finished_returns(reward: torch.Tensor, done: torch.Tensor, terminated: torch.Tensor, gamma: float):
    """``(G, mask)``: each step's discounted return to its episode's end, ``G`` ``[R, T, H]``, and ``mask``
    ``[R, T]``, the steps whose episode *terminated* later in the same row (a crash, a success, off the
    road), where ``G`` is the exact target a value head estimates, with no bootstrap. ``reward`` ``[R, T, H]``,
    ``done`` and ``terminated`` ``[R, T]``. Steps of episodes cut by the batch's end or the time limit are masked out."""
    returns, mask = torch.zeros_like(reward), torch.zeros_like(done)
    running, ends_terminated = torch.zeros_like(reward[:, 0]), torch.zeros_like(done[:, 0])
    for t in reversed(range(reward.shape[1])):
        running = reward[:, t] + gamma * (~done[:, t, None]) * running
        ends_terminated = torch.where(done[:, t], terminated[:, t], ends_terminated)
        returns[:, t], mask[:, t] = running, ends_terminated
    return returns, mask


def train(args: argparse.Namespace, log=print) -> dict:
    """The loop. Returns ``history``: per epoch the critic's losses, the batch's mean step utility,
    episodes, crashes and successes, the check's J_c and its branch, and the policy step's KL."""
    torch.manual_seed(args.seed)
    env = make_env(args)
    obs_shape, action_spec = env.observation_spec_unbatched["observation"].shape, env.action_spec_unbatched
    actor = make_actor(obs_shape, action_spec=action_spec, hidden=(64, 64))

    # (A) heads eff, flow, comf (the objectives) and cost; the value net also writes its latent z_t
    value_module = make_value_module(obs_shape, num_heads=4, latent_dim=128, encoder_hidden=(256, 256),
                                     head_hidden=(64,), latent_key="latent")
    value_loss = MultiHeadValueLoss(value_module, head_names=("eff", "flow", "comf", "cost"))
    config = MergeRampV1Env.default_config()  # the horizon: the most decisions an episode can have
    head_rewards = HeadRewards("absorbing", horizon=round(config["time_limit"] * config["policy_frequency"]),
                               gamma=0.99)
    value_loss.set_keys(objectives=head_rewards.key)
    # one GAE lambda per head: 0.95 for the objectives, a short 0.2 for the sparse cost
    value_loss.make_value_estimator(gamma=0.99, lmbda=[0.95, 0.95, 0.95, 0.2])
    jepa_loss = JEPALoss(value_module, ActionEncoder(action_spec.shape[-1], 32), LatentPredictor(128, 32, hidden=(256,)),
                         jepa_coeff=args.jepa_coef)
    # the encoder is in both losses: one Adam over the deduplicated parameters (Eq. 18)
    params = list(dict.fromkeys([*value_loss.parameters(), *jepa_loss.parameters()]))
    optimizer = torch.optim.Adam(params, lr=1e-3)
    value_target = SoftUpdate(value_loss, eps=0.8)  # phi_targ <- 0.8 phi_targ + 0.2 phi, after each pass
    jepa_target = SoftUpdate(jepa_loss, eps=0.99)  # Eq. 16, after each minibatch step

    # (B, C) NCR-PG over heads 0-2, the rectification of head 3
    updater = NCRPGUpdater(actor, xi=(1.0, 1.0, 1.0), psi1=1.0, psi2=0.1, max_kl=args.max_kl, cg_iters=10,
                           cg_damping=0.1, line_search_steps=10)
    check = ConstraintCheck(cost_limits=args.cost_limit)

    collector = Collector(env, actor, frames_per_batch=args.frames_per_epoch,
                          total_frames=args.epochs * args.frames_per_epoch)
    history = []
    for epoch, batch in enumerate(collector):  # batch [num_envs, frames / num_envs]
        # (A) policy evaluation: the heads' rewards, GAE targets from the lagged critic, K_v shuffled passes
        head_rewards(batch)
        value_loss.compute_advantage(batch)
        # how well the critic so far (trained on earlier batches only) predicts this batch's returns:
        # the explained variance of the finished episodes' Monte Carlo returns, per head
        nxt = batch["next"]
        with torch.no_grad():
            values = value_module(batch.select(*value_module.in_keys).copy())["state_value"]
        returns, finished = finished_returns(value_loss.head_reward(batch), nxt["done"].squeeze(-1),
                                             nxt["terminated"].squeeze(-1), gamma=0.99)
        returns, values = returns[finished], values[finished]
        explained = 1 - (returns - values).var(0) / returns.var(0)

        flat = batch.reshape(-1)
        with torch.no_grad():  # the critic's loss on this batch's targets before stage A's passes (and after, below)
            loss_before = float(value_loss(flat)["loss_value"])
        jepa_losses = []
        for _ in range(args.value_passes):
            for index in torch.randperm(flat.numel()).split(256):
                minibatch = flat[index]
                loss_value = value_loss(minibatch)["loss_value"]
                loss_jepa = jepa_loss(minibatch)["loss_jepa"] if args.jepa_coef > 0 else torch.zeros(())
                optimizer.zero_grad()
                (loss_value + loss_jepa).backward()
                torch.nn.utils.clip_grad_norm_(params, 1.0)
                optimizer.step()
                jepa_target.step()
                jepa_losses.append(loss_jepa.item())
            value_target.step()
        with torch.no_grad():
            loss_after = float(value_loss(flat)["loss_value"])
        # the advantages again, from the refined online critic, for the policy step
        value_loss.compute_advantage(batch, use_target=False)

        # the constraint check, then (B) NCR-PG if it holds or (C) the rectification of the cost
        report = check(batch)
        info = updater.update(batch, rectify=report.most_violated)

        done = nxt["done"].squeeze(-1)
        record = {"epoch": epoch, "loss_value_before": loss_before, "loss_value_after": loss_after,
                  "loss_jepa": sum(jepa_losses) / len(jepa_losses),
                  **{f"explained_{name}": float(ev) for name, ev in zip(value_loss.head_names, explained)},
                  "finished_steps": int(finished.sum()),
                  "utility": float(nxt["reward"].mean()), "cost_per_step": float(nxt["cost"].mean()),
                  "episodes": int(done.sum()), "episode_cost": float(nxt["episode_cost"][done].mean()),
                  "crashes": int((done & nxt["crashed"].squeeze(-1)).sum()),
                  "successes": int((done & nxt["is_success"].squeeze(-1)).sum()),
                  "j_cost": float(report.j_cost[0]), "branch": "NCR-PG" if report.most_violated is None else "rectify",
                  "kl": float(info["kl"]), "accepted": bool(info["accepted"])}
        history.append(record)
        log(" ".join(f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in record.items()))
        collector.update_policy_weights_()
    collector.shutdown()
    return {"history": history, "limit": args.cost_limit}


if __name__ == "__main__":
    train(parse_args())
