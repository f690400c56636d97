"""Glue shared by the baseline agents: the constraint check + multiplier step, minibatches, grad clipping."""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import torch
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


def minibatches(flat: TensorDictBase, size: int, epochs: int) -> Iterator[TensorDictBase]:
    """``epochs`` shuffled passes over a flat batch in ``ceil(n / size)`` minibatches of (nearly) equal
    size, at most ``size``: no tiny remainder (a minibatch of 1 has no std to normalise by)."""
    n = flat.numel()
    for _ in range(epochs):
        for idx in torch.randperm(n).tensor_split(math.ceil(n / size)):
            yield flat[idx]


def optimizer_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, params: Sequence[torch.Tensor],
                   max_grad_norm: float | None) -> None:
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if max_grad_norm:
        torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
    optimizer.step()
