"""Tutorial: DSMOP-Drive's parts through TorchRL's ``Trainer`` and its hooks.

    python docs/tutorials/trainer_hooks.py                 # ~30 epochs, prints one line per epoch
    python docs/tutorials/trainer_hooks.py --epochs 5      # shorter

docs/tutorials/any_env.py writes DSMOP-Drive's epoch as a plain loop on a tiny env of its own (two
objectives, one cost: ``HazardRoad``, imported from there). This file trains the same parts on the
same env with :class:`torchrl.trainers.Trainer` (TorchRL 0.15), which owns the loop and calls the
parts at its hook stages (``register_op``). One collected batch goes through:

- ``batch_process``: the :class:`~dsmop_torchrl.hooks.ConstraintCheck` (``check.register(trainer)``:
  J_c of the batch's episodes against the limit; the report is ``check.last``); GAE targets from the
  lagged target critic (:meth:`MultiHeadValueLoss.compute_advantage`); the policy step's hook keeps
  the batch (:class:`PolicyStep`).
- the optimization loop: (A) ``num_epochs = K_v`` passes of ``optim_steps_per_batch`` steps of
  :class:`~dsmop_torchrl.objectives.MultiHeadValueLoss` on random minibatches
  (``process_optim_batch``: TorchRL's ``BatchSubSampler``; the step: ``DefaultOptimizationStepper``),
  the lagged target's ``SoftUpdate`` after each pass (``post_epoch``).
- ``post_steps``: (B) one NCR-PG step of :class:`~dsmop_torchrl.objectives.NCRPGUpdater` if the
  check found the constraint holds, else (C) the rectification step, on the kept batch with
  advantages from the refined critic (:class:`PolicyStep`); then the collector's weights
  (``UpdateWeights``).
- ``post_steps_log``: the epoch's returns, J_c and branch, for the trainer's logger and the returned
  history.

The policy step needs the batch, and the ``post_steps`` stage is given none (it runs after the
optimization loop, which sees only minibatches): so :class:`PolicyStep` registers two ops, one at
``batch_process`` that keeps a reference to the batch, one at ``post_steps`` that steps on it.

tests/test_tutorials.py runs it with a small budget and asserts what any_env.py's test asserts: the
objectives' returns rose and the constraint holds at the end.
"""
from __future__ import annotations

import argparse
import math

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate
from torchrl.trainers import BatchSubSampler, DefaultOptimizationStepper, Trainer, TrainerHookBase, UpdateWeights

from any_env import HazardRoad, make_env  # the tiny env of docs/tutorials/any_env.py (run from this folder's copy)
from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import make_actor, make_value_module
from dsmop_torchrl.objectives import MultiHeadValueLoss, NCRPGUpdater


class PolicyStep(TrainerHookBase):
    """DSR-MOPO's policy step (B or C) as a trainer hook: keeps the batch at ``batch_process``, steps at ``post_steps``.

    At ``post_steps`` the critic has had its passes, so the advantages are computed again with the
    refined online critic; the branch is the one the check (run at ``batch_process``) decided.
    ``last`` holds the step's diagnostics.
    """

    def __init__(self, updater: NCRPGUpdater, value_loss: MultiHeadValueLoss, check: ConstraintCheck) -> None:
        self.updater, self.value_loss, self.check = updater, value_loss, check
        self.batch: TensorDictBase | None = None
        self.last = None

    def keep(self, batch: TensorDictBase) -> TensorDictBase:
        self.batch = batch
        return batch

    def step(self) -> None:
        if self.batch is None:
            raise RuntimeError("PolicyStep.step ran before any batch: register it with register(trainer)")
        self.value_loss.compute_advantage(self.batch, use_target=False)
        self.last = self.updater.update(self.batch, rectify=self.check.last.most_violated)
        self.batch = None  # one step per batch

    def register(self, trainer: Trainer, name: str = "policy_step") -> None:
        trainer.register_op("batch_process", self.keep)
        trainer.register_op("post_steps", self.step)
        trainer.register_module(name, self)

    def state_dict(self) -> dict:
        return {"updater": self.updater.state_dict()}

    def load_state_dict(self, state_dict: dict) -> None:
        self.updater.load_state_dict(state_dict["updater"])


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--frames-per-epoch", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cost-limit", type=float, default=1.0, help="d: the episodic cost allowed")
    parser.add_argument("--max-kl", type=float, default=0.05, help="the policy step's trust region (Eq. 3)")
    parser.add_argument("--value-passes", type=int, default=5, help="K_v: passes of stage A per epoch")
    parser.add_argument("--minibatch", type=int, default=250)
    return parser.parse_args(argv)


def train(args: argparse.Namespace, log=print) -> dict:
    """Builds the parts and the trainer, trains. Returns ``history`` (per epoch: the finished
    episodes' mean returns, the check's J_c and branch, the critic's mean loss) and ``final``: one
    episode of the trained policy taking its most likely action, as any_env.py's ``train`` does."""
    torch.manual_seed(args.seed)
    env = make_env(args.seed)
    obs_shape = env.observation_spec["observation"].shape
    actor = make_actor(obs_shape, action_spec=env.action_spec, hidden=(32, 32))
    # the parts, as in any_env.py: H = K + k = 3 heads, progress and smoothness then the hazard cost
    value_module = make_value_module(obs_shape, num_heads=3, latent_dim=32, encoder_hidden=(64,), head_hidden=(32,))
    value_loss = MultiHeadValueLoss(value_module, head_names=("progress", "smoothness", "hazard"))
    value_loss.make_value_estimator(gamma=0.99, lmbda=0.95)
    value_optimizer = torch.optim.Adam(value_loss.parameters(), lr=3e-3)
    target_update = SoftUpdate(value_loss, eps=0.8)
    updater = NCRPGUpdater(actor, objective_heads=(0, 1), cost_heads=(2,), max_kl=args.max_kl, psi2=0.01)
    check = ConstraintCheck(cost_limits=args.cost_limit)

    total_frames = args.epochs * args.frames_per_epoch
    collector = Collector(env, actor, frames_per_batch=args.frames_per_epoch, total_frames=total_frames)
    trainer = Trainer(
        collector=collector, total_frames=total_frames, frame_skip=1,
        loss_module=value_loss, optimizer=value_optimizer,
        optimization_stepper=DefaultOptimizationStepper(loss_components=["loss_value"]),
        num_epochs=args.value_passes,  # K_v passes of stage A per collected batch ...
        optim_steps_per_batch=math.ceil(args.frames_per_epoch / args.minibatch),  # ... of this many minibatches
        progress_bar=False,
    )

    # batch_process, in order: the check (J_c of the batch), the GAE targets from the lagged critic,
    # and the policy step's hook keeping the batch for post_steps
    check.register(trainer)
    trainer.register_op("batch_process", value_loss.compute_advantage)
    policy_step = PolicyStep(updater, value_loss, check)
    policy_step.register(trainer)
    # (A): random minibatches of the batch, the lagged target after each pass
    BatchSubSampler(batch_size=args.minibatch).register(trainer)
    trainer.register_op("post_epoch", target_update.step)
    # post_steps runs after the policy step's: the collector acts with the stepped policy
    UpdateWeights(collector, update_weights_interval=1).register(trainer)

    history = []
    critic = {}

    def critic_loss(optim_steps: int, average_losses: TensorDictBase | None) -> dict:
        critic["loss_value"] = float(average_losses["loss_value"])
        return {"loss_value": critic["loss_value"]}

    def epoch_log(batch: TensorDictBase) -> dict:
        report, info = check.last, policy_step.last
        done = batch["next", "done"].squeeze(-1)
        returns = batch["next", "episode_objectives"][done].mean(0)
        record = {"epoch": len(history), "return_progress": float(returns[0]), "return_smoothness": float(returns[1]),
                  "j_cost": float(report.j_cost[0]), "branch": "NCR-PG" if report.most_violated is None else "rectify",
                  "loss_value": critic["loss_value"], "kl": float(info["kl"]), "accepted": bool(info["accepted"])}
        history.append(record)
        log(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in record.items()))
        # the trainer's logger takes numbers
        return {k: float(v) for k, v in record.items() if k != "branch"} | {"rectified": float(report.most_violated is not None)}

    trainer.register_op("post_optim_complete_log", critic_loss)
    trainer.register_op("post_steps_log", epoch_log)
    trainer.train()  # collects, runs the hooks, shuts the collector down

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        episode = env.rollout(HazardRoad.HORIZON, actor)
    returns, cost = episode["next", "episode_objectives"][-1], episode["next", "episode_cost"][-1]
    final = {"return_progress": float(returns[0]), "return_smoothness": float(returns[1]), "cost": float(cost)}
    log("greedy policy: " + " ".join(f"{k}={v:.3f}" for k, v in final.items()) + f" (cost limit {args.cost_limit})")
    return {"history": history, "final": final}


if __name__ == "__main__":
    train(parse_args())
