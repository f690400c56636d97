"""The advantage estimators of the multi-head critic: GAE with one lambda per head, and its V-trace
form for batches an earlier policy collected (:func:`truncated_trace_gae`).

Pure functions on ``[*B, T, H]`` tensors (H heads along the last dimension); the value loss
(:class:`~dsmop_torchrl.objectives.value.MultiHeadValueLoss`) evaluates the critic and calls them.
"""
from __future__ import annotations

import torch
from torchrl.objectives.value.functional import generalized_advantage_estimate

__all__ = ["per_head_gae", "truncated_trace_gae"]


def per_head_gae(
    gamma: float,
    lmbda: torch.Tensor,
    value: torch.Tensor,
    next_value: torch.Tensor,
    reward: torch.Tensor,
    done: torch.Tensor,
    terminated: torch.Tensor,
    *,
    time_dim: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE(lambda_h) of each head ``h`` (TorchRL's recursion, one lambda per head): ``(advantage, value_target)``.

    Args:
        gamma: the discount.
        lmbda: one lambda per head ``[H]``.
        value, next_value, reward: ``[*B, T, H]``.
        done, terminated: bools of ``reward``'s shape.
        time_dim: the time dimension.

    Example:
        >>> v, r = torch.zeros(1, 3, 2), torch.ones(1, 3, 2)
        >>> flag = torch.zeros(1, 3, 2, dtype=torch.bool)
        >>> advantage, _ = per_head_gae(1.0, torch.tensor([1.0, 0.0]), v, v, r, flag, flag, time_dim=1)
        >>> advantage[0].tolist()   # lambda 1: the return; lambda 0: the TD error
        [[3.0, 1.0], [2.0, 1.0], [1.0, 1.0]]
    """
    return generalized_advantage_estimate(gamma, lmbda.to(value).expand(reward.shape), value, next_value, reward,
                                          done, terminated, time_dim=time_dim)


def truncated_trace_gae(
    gamma: float,
    lmbda: float | torch.Tensor,
    value: torch.Tensor,
    next_value: torch.Tensor,
    reward: torch.Tensor,
    done: torch.Tensor,
    terminated: torch.Tensor,
    log_ratio: torch.Tensor,
    *,
    time_dim: int = -2,
) -> torch.Tensor:
    r"""GAE of a batch another policy collected: each step's trace cut by the next action's ``min(1, rho)``.

    .. math::  \hat A_t = \delta_t + \gamma \lambda\, (1 - \text{done}_t)\, \min(1, \rho_{t+1})\, \hat A_{t+1},
       \qquad \delta_t = r_t + \gamma (1 - \text{terminated}_t) V(s_{t+1}) - V(s_t),
       \qquad \rho = \pi(a|s) / \mu(a|s) = e^{\text{log\_ratio}}

    with ``A_T = delta_T`` at the last step of the batch. These are Retrace's traces (Munos et al.,
    2016: ``c = lambda min(1, rho)``), V-trace's with ``c-bar = 1`` (Espeholt et al., 2018) on GAE's
    lambda-weighted TD errors: the correction stops where the current policy ``pi`` would not have
    taken the behaviour policy ``mu``'s action, so the variance stays that of GAE. On ``mu = pi``
    (``log_ratio = 0``) it is GAE(lambda). The action of step ``t`` itself is not corrected: its
    weight (``min(1, rho_t)`` for V-trace's policy gradient) is the caller's.

    Args:
        gamma: the discount.
        lmbda: one number, or one per head ``[H]``.
        value, next_value, reward: ``[*B, T, H]``.
        done, terminated: ``[*B, T, H]`` or ``[*B, T, 1]`` bools (``done``: the trajectory ends at the
            step, by termination or truncation; ``terminated``: no bootstrap).
        log_ratio: ``[*B, T]`` ``log pi - log mu`` of each step's action, shared by the heads.
        time_dim: the time dimension of ``value`` (``-2``: ``[*B, T, H]``).

    Example:
        >>> v, r = torch.zeros(1, 3, 1), torch.ones(1, 3, 1)
        >>> flag = torch.zeros(1, 3, 1, dtype=torch.bool)
        >>> truncated_trace_gae(1.0, 1.0, v, v, r, flag, flag, torch.zeros(1, 3))[0, :, 0].tolist()  # GAE
        [3.0, 2.0, 1.0]
        >>> log_ratio = torch.tensor([[1.0, 0.5, 2.0]]).log()  # pi / mu of each action; the 2 is cut to 1
        >>> [round(a, 4) for a in truncated_trace_gae(1.0, 1.0, v, v, r, flag, flag, log_ratio)[0, :, 0].tolist()]
        [2.0, 2.0, 1.0]
    """
    if not (value.shape == next_value.shape == reward.shape) or value.ndim < 2:
        raise ValueError(f"value, next_value and reward must share one shape [*B, T, H], got {tuple(value.shape)}, "
                         f"{tuple(next_value.shape)} and {tuple(reward.shape)}")
    time_dim = time_dim % value.ndim
    if time_dim == value.ndim - 1:
        raise ValueError("time_dim is the heads' dimension; the time dimension comes before it")
    flags = []
    for name, flag in (("done", done), ("terminated", terminated)):
        if flag.shape != value.shape:
            if flag.shape != value.shape[:-1] + (1,):
                raise ValueError(f"{name} has shape {tuple(flag.shape)}, expected {tuple(value.shape)} or "
                                 f"{tuple(value.shape[:-1]) + (1,)}")
            flag = flag.expand(value.shape)
        flags.append(flag.to(torch.bool))
    done, terminated = flags
    if log_ratio.shape != value.shape[:-1]:
        raise ValueError(f"log_ratio has shape {tuple(log_ratio.shape)}, expected {tuple(value.shape[:-1])}")
    lmbda = torch.as_tensor(lmbda, dtype=value.dtype, device=value.device)
    if lmbda.ndim and lmbda.shape != value.shape[-1:]:
        raise ValueError(f"lmbda must be one number or one per head ({value.shape[-1]}), got {tuple(lmbda.shape)}")
    # the truncated ratio of each step's action, per head
    trace = log_ratio.clamp(max=0.0).exp()[..., None].to(value.dtype).expand(value.shape)
    delta = reward + gamma * next_value.masked_fill(terminated, 0.0) - value  # in the values' dtype
    # along dim 0: time first
    delta, done, trace = (x.movedim(time_dim, 0) for x in (delta, done, trace))
    advantage = torch.empty_like(delta)
    running = torch.zeros_like(delta[0])
    for t in range(delta.shape[0] - 1, -1, -1):
        if t == delta.shape[0] - 1:
            running = delta[t]
        else:
            running = delta[t] + gamma * lmbda * (trace[t + 1] * running).masked_fill(done[t], 0.0)
        advantage[t] = running
    return advantage.movedim(0, time_dim)
