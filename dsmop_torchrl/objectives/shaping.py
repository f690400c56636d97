"""What the objective heads learn: the head rewards (``critic.head_rewards``) and the absorbing end they rest on.

:class:`HeadRewards` writes the heads' reward into a batch before the advantages are estimated;
:func:`absorbing_terminal_rewards` is the value of an absorbing end at terminal steps, shared with
the baselines' ``success_end=absorbing`` (docs/method_map.md, "Episode ends").
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from dsmop_torchrl import rewards

__all__ = ["NORMALIZED_BOUNDS", "HeadRewards", "absorbing_terminal_rewards"]

#: per-step bounds of the normalized objectives (rewards.normalized_objectives clips to [0, 1])
NORMALIZED_BOUNDS = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))


class HeadRewards:
    """What the three objective heads learn (``critic.head_rewards``), written into the batch before GAE.

    ``raw`` (the paper): the objectives as the env gives them (``("next", "objectives")``, Eq. 11-13),
    nothing written. ``absorbing``: the [0, 1] normalized objectives of the utility, plus the value of
    an absorbing end at terminal steps (:func:`absorbing_terminal_rewards`), at
    ``("next", "objectives_absorbing")``: a success continues at the best per-step reward (1) to the
    horizon, a crash or off-road end at the worst (0), so no head prefers a crash to a success, nor
    dawdling to succeeding (docs/method_map.md, "Episode ends").

    Args:
        mode: ``"raw"`` or ``"absorbing"``.
        v_max, flow_scale, w_steer: the utility's normalizations (``reward.*``).
        horizon: the most decisions an episode can have (``absorbing`` only).
        gamma: the critic's discount (``absorbing`` only).
    """

    KEYS = {"raw": "objectives", "absorbing": "objectives_absorbing"}

    def __init__(self, mode: str = "raw", *, v_max: float = 30.0, flow_scale: float = 10.0, w_steer: float = 0.5,
                 horizon: int = 150, gamma: float = 0.99) -> None:
        if mode not in self.KEYS:
            raise ValueError(f"head rewards must be one of {list(self.KEYS)}, got {mode!r}")
        self.mode, self.v_max, self.flow_scale, self.w_steer = mode, v_max, flow_scale, w_steer
        self.horizon, self.gamma = horizon, gamma

    @property
    def key(self) -> str:
        """The key (relative: read under ``"next"``) the value loss reads the objectives from."""
        return self.KEYS[self.mode]

    def __call__(self, batch: TensorDictBase) -> None:
        if self.mode == "raw":
            return
        raw = batch["next", "objectives"]
        normalized = torch.stack(rewards.normalized_objectives(
            raw[..., 0], raw[..., 1], raw[..., 2], self.v_max, self.flow_scale, self.w_steer), -1)
        nxt = batch["next"]
        batch["next", self.key] = absorbing_terminal_rewards(
            normalized, nxt["terminated"], nxt["is_success"], nxt["step_count"], low=NORMALIZED_BOUNDS[0],
            high=NORMALIZED_BOUNDS[1], horizon=self.horizon, gamma=self.gamma)


def absorbing_terminal_rewards(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    success: torch.Tensor,
    step_count: torch.Tensor,
    *,
    low: Sequence[float] | torch.Tensor,
    high: Sequence[float] | torch.Tensor,
    horizon: int,
    gamma: float,
) -> torch.Tensor:
    r"""Per-head rewards ``[*, H]`` with the value of an absorbing end added at terminal steps.

    A head whose per-step reward lies in ``[low_i, high_i]`` is told how an episode ended: a
    *success* termination gets the best continuation, ``high_i`` for each of the ``R`` steps left
    to the horizon, a *failure* termination (crash, off-road: terminated and not a success) the
    worst, ``low_i`` for each, both discounted and added to the terminal step's reward:

    .. math::  r'_T = r_T + \gamma\, b_i \sum_{k=0}^{R-1} \gamma^k = r_T + \gamma\, b_i \frac{1-\gamma^R}{1-\gamma},
       \qquad R = \max(\text{horizon} - \text{step\_count}_T, 0),\ b_i \in \{\text{low}_i, \text{high}_i\}.

    The GAE then zeroes the bootstrap at the termination as before; truncations and ordinary steps
    are unchanged. Every episode's return is thereby one over the full horizon, so for each head:
    a failure at step t is worth no more than any continuation from t (a crash never pays), and a
    success at t no less (dawdling never pays); in particular a crash at t is worth no more than a
    success at t, strictly less where ``low_i < high_i`` and R > 0. ``low = high = 0`` leaves a
    head as it was (the cost head: crashes are already costed per step).

    Args:
        reward: per-head rewards ``[*, H]``.
        terminated, success: ``[*]`` or ``[*, 1]`` bools of the step (``("next", "terminated")``,
            ``("next", "is_success")``).
        step_count: ``[*]`` or ``[*, 1]`` steps taken in the episode including this one
            (``("next", "step_count")`` of TorchRL's ``StepCounter``).
        low, high: per-step bounds of each head, ``[H]`` (``low <= high``).
        horizon: the most steps an episode can have (time limit x decisions per second).
        gamma: the discount of the value estimator.

    Example:
        >>> r = torch.tensor([[0.5], [0.5]])   # two terminal steps, one head in [0, 1]
        >>> out = absorbing_terminal_rewards(r, torch.tensor([True, True]), torch.tensor([True, False]),
        ...                                  torch.tensor([8, 8]), low=[0.0], high=[1.0], horizon=10, gamma=0.5)
        >>> out.squeeze(-1).tolist()   # success: 0.5 + 0.5 * (1 + 0.5); crash: 0.5 + 0
        [1.25, 0.5]
    """
    low_t = torch.as_tensor(low, dtype=reward.dtype, device=reward.device).reshape(-1)
    high_t = torch.as_tensor(high, dtype=reward.dtype, device=reward.device).reshape(-1)
    heads = reward.shape[-1] if reward.ndim else 0
    if low_t.shape != (heads,) or high_t.shape != (heads,):
        raise ValueError(f"low and high need one bound per head ({heads}), got {tuple(low_t.shape)} and "
                         f"{tuple(high_t.shape)}")
    if not (torch.isfinite(low_t).all() and torch.isfinite(high_t).all()) or bool((low_t > high_t).any()):
        raise ValueError(f"need finite bounds with low <= high, got low={low_t.tolist()} high={high_t.tolist()}")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1 (steps), got {horizon!r}")
    if not 0 < gamma <= 1:
        raise ValueError(f"gamma must lie in (0, 1], got {gamma!r}")

    def flag(x: torch.Tensor, name: str) -> torch.Tensor:
        if x.shape == reward.shape[:-1] + (1,):
            x = x.squeeze(-1)
        if x.shape != reward.shape[:-1]:
            raise ValueError(f"{name} has shape {tuple(x.shape)}, expected {tuple(reward.shape[:-1])} [+ 1]")
        return x

    terminated, success = flag(terminated, "terminated").bool(), flag(success, "success").bool()
    left = (horizon - flag(step_count, "step_count").to(torch.float64)).clamp(min=0)
    # gamma * sum_{k < R} gamma^k, in float64 (gamma = 1: R)
    steps_value = gamma * (left if gamma == 1 else (1 - gamma ** left) / (1 - gamma))
    bound = torch.where(success[..., None], high_t, low_t)
    bonus = torch.where(terminated[..., None], steps_value[..., None].to(reward.dtype) * bound, 0.0)
    return reward + bonus
