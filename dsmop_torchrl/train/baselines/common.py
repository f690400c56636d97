"""Glue shared by the baseline agents: the constraint check + multiplier step, and how a success ends
the utility's return (``success_end``). The batch helpers every agent shares (minibatches, grad
clipping, standardisation) live in :mod:`dsmop_torchrl.train.agent`."""
from __future__ import annotations

from tensordict import TensorDictBase

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
from dsmop_torchrl.objectives.shaping import absorbing_terminal_rewards


def constraint_step(check: ConstraintCheck, lagrange: LagrangeMultiplier | None, batch: TensorDictBase):
    """``(report, metrics)``: J_cost of the batch's episodes and, with a multiplier, its update from them.

    Called on the batch the current policy has just collected, *before* the policy update: the
    multiplier the update uses has reacted to the current policy's cost, not to an older epoch's.
    """
    report = check(batch)
    metrics = report.to_dict()
    if lagrange is not None:
        lam = lagrange.update(report.j_cost)
        metrics["lagrangian/lambda"] = float(lam.sum())
        if lam.numel() > 1:
            metrics.update({f"lagrangian/lambda_{j}": float(v) for j, v in enumerate(lam)})
    return report, metrics


def absorbing_success_utility(batch: TensorDictBase, *, horizon: int, gamma: float) -> None:
    """``success_end=absorbing``: rewrite ``("next", "reward")`` so that a success is worth finishing.

    The utility lies in [0, 1] per step and a success terminates the episode, so with the plain
    return a success after t decisions is worth less than staying on the road to the time limit
    (at gamma = 0.99: 55.3 u for a success after 80 decisions, 77.9 u for a time-out after 150).
    Here a success continues at the utility's best per-step value, 1, for the decisions left to
    ``horizon``, discounted at the agent's ``gamma`` and added to the success step's reward
    (:func:`~dsmop_torchrl.objectives.shaping.absorbing_terminal_rewards`, the one implementation, also
    behind DSMOP-Drive's ``critic.head_rewards=absorbing``). A crash or off-road end continues at 0:
    its reward is unchanged, as are truncations and ordinary steps. Reads ``("next", "terminated")``,
    ``("next", "is_success")`` and ``("next", "step_count")``.

    Called on the collected batch after its metrics are logged and before the agent's update (the
    SAC agents store the rewritten reward in their replay buffer).
    """
    nxt = batch.get("next")
    for key in ("reward", "terminated", "is_success", "step_count"):
        if key not in nxt.keys():
            raise KeyError(f"success_end=absorbing needs ('next', {key!r}) in the batch")
    batch.set(("next", "reward"), absorbing_terminal_rewards(
        nxt.get("reward"), nxt.get("terminated"), nxt.get("is_success"), nxt.get("step_count"),
        low=[0.0], high=[1.0], horizon=horizon, gamma=gamma))
