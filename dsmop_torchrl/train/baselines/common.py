"""Glue shared by the baseline agents: the constraint check + multiplier step. The batch helpers every agent
shares (minibatches, grad clipping, standardisation) live in :mod:`dsmop_torchrl.train.agent`."""
from __future__ import annotations

from tensordict import TensorDictBase

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier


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
