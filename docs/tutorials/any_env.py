"""Tutorial: DSMOP-Drive's parts on an env of your own (2 objectives, 1 cost), in a plain TorchRL loop.

    python docs/tutorials/any_env.py                 # ~30 epochs, prints one line per epoch
    python docs/tutorials/any_env.py --epochs 5      # shorter

Nothing here is specific to the merge ramp. The env is a tiny gymnasium env written below that
follows the two community conventions a third-party env would:

* MO-Gymnasium's: ``step`` returns a *vector* reward ``[K]`` (here K = 2: progress and smoothness)
  and the env has a ``reward_space`` (TorchRL's ``GymWrapper`` takes the reward's shape from it);
* Safety-Gymnasium's: the safety cost is a Python float in ``info["cost"]``.

:class:`~dsmop_torchrl.transforms.EnvObjectives` maps both onto the keys every DSMOP-Drive part reads,
``("next", "objectives")`` ``[*, K]`` and ``("next", "cost")`` ``[*, k]``. The loop then composes the
parts by hand, one epoch being the paper's Fig. 1:

1. collect a batch with the current policy (TorchRL ``Collector``);
2. (A) policy evaluation: :class:`~dsmop_torchrl.objectives.MultiHeadValueLoss`, one value head per
   objective and per cost, regressed on GAE targets from a lagged target critic;
3. the :class:`~dsmop_torchrl.hooks.ConstraintCheck` estimates the episodic cost J_c against its limit;
4. (B) if the constraint holds, one NCR-PG step of :class:`~dsmop_torchrl.objectives.NCRPGUpdater`
   (a trust-region step along the direction that improves every objective, Eq. 6-9), else (C) a
   rectification step that descends the cost (Eq. 10).

``dsmop_torchrl.train.dsmop.DSMOPAgent`` packs steps 2-4 (with DC-JEPA) into one ``update(batch)``
for any K >= 1 objectives and k >= 1 costs; this file writes them out so that each part shows.
tests/test_tutorials.py runs it with a small budget and asserts that the objectives' returns rose
and the constraint holds at the end.

What to expect (15 epochs, seeds 0-2): the random start drives ~25 m (progress return ~12.5, in
units of 0.5 per metre) at a cost of ~4, above the limit of 1, so the first epochs rectify; then
the branches alternate, and the stochastic policy's cost hovers about the limit while progress
rises to ~19.5 and smoothness from -23 to -5. Acting greedily, the trained policy covers 38 m
(19.0) at cost 0: full speed outside the hazard zone, 1 m per step inside, the best policy under the limit.
"""
from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, GymWrapper, RewardSum, set_exploration_type
from torchrl.objectives import SoftUpdate

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import make_actor, make_value_module
from dsmop_torchrl.objectives import MultiHeadValueLoss, NCRPGUpdater
from dsmop_torchrl.transforms import EnvObjectives


class HazardRoad(gym.Env):
    """A car on a straight road for 25 steps, choosing its speed: stop, 1 or 2 m per step.

    Objectives (the vector reward): progress (metres this step) and smoothness (minus the speed
    change). Cost (``info["cost"]``): 1 for each step driven at full speed inside the hazard zone
    (metres 10 to 22). Full speed everywhere covers 50 m at a cost of 6; a random policy about 25 m
    at a cost of 4; the best policy under a cost limit of 1 slows to 1 m per step in the zone.
    """

    SPEEDS = (0.0, 1.0, 2.0)
    HORIZON, HAZARD = 25, (10.0, 22.0)

    def __init__(self):
        self.observation_space = gym.spaces.Box(-10.0, 10.0, (3,), np.float32)
        self.action_space = gym.spaces.Discrete(len(self.SPEEDS))
        self.reward_space = gym.spaces.Box(-2.0, 2.0, (2,), np.float32)  # MO-Gymnasium's convention
        self.x = self.speed = 0.0
        self.t = 0

    def _in_hazard(self) -> bool:
        return self.HAZARD[0] <= self.x < self.HAZARD[1]

    def _observation(self):
        return np.array([self.x / self.HORIZON, float(self._in_hazard()), self.speed / 2], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.speed, self.t = 0.0, 0.0, 0
        return self._observation(), {"cost": 0.0}

    def step(self, action):
        speed = self.SPEEDS[int(action)]
        cost = float(speed == 2.0 and self._in_hazard())  # a Python float, as Safety-Gymnasium gives it
        reward = np.array([speed, -abs(speed - self.speed)], np.float32)
        self.x, self.speed, self.t = self.x + speed, speed, self.t + 1
        return self._observation(), reward, False, self.t >= self.HORIZON, {"cost": cost}


def make_env(seed: int):
    # vector reward columns -> objectives, info["cost"] -> cost; progress scaled to [0, 1] per step
    objectives = EnvObjectives(objectives=[("reward", 0), ("reward", 1)], costs=["cost"], objective_scale=[0.5, 1.0])
    env = GymWrapper(HazardRoad())
    # TorchRL's default info reader fails on Python floats: the transform's reader knows the keys
    env.set_info_dict_reader(objectives.info_reader())
    env = env.append_transform(objectives)
    # episode sums, for logging and for the ConstraintCheck (it reads ("next", "episode_cost"))
    env = env.append_transform(RewardSum(in_keys=["objectives", "cost"], out_keys=["episode_objectives", "episode_cost"]))
    env.set_seed(seed)
    return env


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--frames-per-epoch", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cost-limit", type=float, default=1.0, help="d: the episodic cost allowed")
    parser.add_argument("--max-kl", type=float, default=0.05, help="the policy step's trust region (Eq. 3)")
    parser.add_argument("--value-passes", type=int, default=5, help="K_v: passes of stage A per epoch")
    return parser.parse_args(argv)


def train(args: argparse.Namespace, log=print) -> dict:
    """The loop. Returns ``history`` (per epoch: the finished episodes' mean returns and the check's
    J_c) and ``final``: one episode of the trained policy taking its most likely action (the env is
    deterministic, so one episode is its return)."""
    torch.manual_seed(args.seed)
    env = make_env(args.seed)
    obs_shape = env.observation_spec["observation"].shape
    actor = make_actor(obs_shape, action_spec=env.action_spec, hidden=(32, 32))

    # (A) one value head per objective, then one per cost: H = K + k = 3; head_names name the metrics
    value_module = make_value_module(obs_shape, num_heads=3, latent_dim=32, encoder_hidden=(64,), head_hidden=(32,))
    value_loss = MultiHeadValueLoss(value_module, head_names=("progress", "smoothness", "hazard"))
    value_loss.make_value_estimator(gamma=0.99, lmbda=0.95)
    value_optimizer = torch.optim.Adam(value_loss.parameters(), lr=3e-3)
    target_update = SoftUpdate(value_loss, eps=0.8)  # the lagged target critic: phi_targ <- 0.8 phi_targ + 0.2 phi

    # (B, C) the policy step: the advantage's columns 0, 1 are the objectives, column 2 the cost
    updater = NCRPGUpdater(actor, objective_heads=(0, 1), cost_heads=(2,), max_kl=args.max_kl, psi2=0.01)
    check = ConstraintCheck(cost_limits=args.cost_limit)

    collector = Collector(env, actor, frames_per_batch=args.frames_per_epoch,
                          total_frames=args.epochs * args.frames_per_epoch)
    history = []
    for epoch, batch in enumerate(collector):
        # (A) policy evaluation: GAE targets from the lagged critic, K_v passes over minibatches of 250
        value_loss.compute_advantage(batch)
        flat = batch.reshape(-1)
        for _ in range(args.value_passes):
            for index in torch.randperm(flat.numel()).split(250):
                loss = value_loss(flat[index])["loss_value"]
                value_optimizer.zero_grad()
                loss.backward()
                value_optimizer.step()
            target_update.step()
        # the advantages again, from the refined online critic, for the policy step
        value_loss.compute_advantage(batch, use_target=False)

        # the constraint check, then (B) NCR-PG if it holds or (C) the rectification of the violated cost
        report = check(batch)
        info = updater.update(batch, rectify=report.most_violated)

        done = batch["next", "done"].squeeze(-1)
        returns = batch["next", "episode_objectives"][done].mean(0)
        record = {"epoch": epoch, "return_progress": float(returns[0]), "return_smoothness": float(returns[1]),
                  "j_cost": float(report.j_cost[0]), "branch": "NCR-PG" if report.most_violated is None else "rectify",
                  "kl": float(info["kl"]), "accepted": bool(info["accepted"])}
        history.append(record)
        log(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in record.items()))
        collector.update_policy_weights_()
    collector.shutdown()

    # the trained policy, acting greedily (as a deployed policy would): its returns and its cost
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        episode = env.rollout(HazardRoad.HORIZON, actor)
    returns, cost = episode["next", "episode_objectives"][-1], episode["next", "episode_cost"][-1]
    final = {"return_progress": float(returns[0]), "return_smoothness": float(returns[1]), "cost": float(cost)}
    log("greedy policy: " + " ".join(f"{k}={v:.3f}" for k, v in final.items()) + f" (cost limit {args.cost_limit})")
    return {"history": history, "final": final}


if __name__ == "__main__":
    train(parse_args())
