"""Small reference policies and a tiny actor builder, importable by spawned evaluation workers.

Every class here is a *policy factory*: a picklable zero-argument callable that returns
``policy(obs: np.ndarray) -> action`` (the contract of :func:`dsmop_torchrl.eval.evaluate`).
They are what the tests and sanity checks evaluate; they have no learned parameters.

* :class:`ConstantPolicy` -- always the same action. ``ConstantPolicy(1)`` (IDLE) keeps the ego on
  the acceleration lane until it hits the obstacle at its end: success 0, crash 1 on an empty road.
* :class:`ScriptedMergePolicy` -- IDLE, then LANE_LEFT while on the acceleration lane.  On an empty
  road (``vehicles_count=0``) it always merges (success 1, cost 0).  It reads the ego's absolute
  ``x``/``y`` from row 0 of the Kinematics observation, so the env needs
  ``"observation": {"type": "FastKinematics", "normalize": False}`` (features start with
  presence, x, y: the default feature list).
* :func:`make_linear_actor` -- a ``ProbabilisticActor`` (linear logits -> ``OneHotCategorical``, or
  linear mean -> ``IndependentNormal``) with the same interface as
  ``dsmop_torchrl.modules.make_actor``; used to test checkpoint loading independently of it.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from dsmop_torchrl.envs.geometry import ACCEL_LANE_START_X, ACCEL_LANE_Y, LANE_WIDTH

# DiscreteMetaAction indices of highway-env.
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)


class ConstantPolicy:
    """Factory of a policy that always returns ``action`` (an int, or a sequence for continuous)."""

    def __init__(self, action: int | Sequence[float] = IDLE) -> None:
        if isinstance(action, (int, np.integer)):
            self.action: int | tuple[float, ...] = int(action)
        else:
            try:
                self.action = tuple(float(a) for a in action)
            except TypeError:
                raise TypeError(f"action must be an int or a sequence of floats, got {action!r}") from None

    def __call__(self):
        action = self.action
        if isinstance(action, int):
            return lambda obs: action
        arr = np.asarray(action, dtype=np.float32)
        return lambda obs: arr.copy()

    def __repr__(self) -> str:
        return f"ConstantPolicy({self.action!r})"


class ScriptedMergePolicy:
    """Factory of the scripted merge: LANE_LEFT when on the acceleration lane, IDLE otherwise.

    Needs un-normalized observations (see the module docstring); raises ``ValueError`` on an
    observation whose ego row is not ``[presence=1, x, y, ...]`` in metres.
    """

    def __call__(self):
        def policy(obs: np.ndarray) -> int:
            obs = np.asarray(obs)
            if obs.ndim != 2 or obs.shape[1] < 3:
                raise ValueError(
                    f"ScriptedMergePolicy needs a [vehicles, features>=3] Kinematics observation, got shape {obs.shape}"
                )
            presence, x, y = (float(v) for v in obs[0, :3])
            if presence != 1.0 or (abs(x) <= 1.0 and abs(y) <= 1.0):  # ego starts at x = 30 m
                raise ValueError(
                    "ScriptedMergePolicy needs un-normalized observations: set "
                    "env config observation={'type': 'FastKinematics', 'normalize': False}"
                )
            # on the acceleration lane: past its start, and nearer its centre than the main road's
            on_accel_lane = x > ACCEL_LANE_START_X and y > ACCEL_LANE_Y - LANE_WIDTH / 2
            return LANE_LEFT if on_accel_lane else IDLE

        return policy

    def __repr__(self) -> str:
        return "ScriptedMergePolicy()"


def make_linear_actor(
    obs_shape: int | Sequence[int],
    *,
    n_actions: int | None = None,
    action_dim: int | None = None,
    preferred_action: int | None = None,
    obs_key: str = "observation",
):
    """A one-layer ``ProbabilisticActor`` reading ``obs_key`` and writing ``"action"``.

    Discrete (``n_actions``): linear logits, ``OneHotCategorical`` (one-hot actions). Continuous
    (``action_dim``): linear mean, fixed unit scale, ``IndependentNormal``.  With
    ``preferred_action`` the weights are zero and the bias is the one-hot of that action, so the
    deterministic (mode) action is ``preferred_action`` whatever the observation.
    """
    import torch
    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.modules import IndependentNormal, OneHotCategorical, ProbabilisticActor

    if (n_actions is None) == (action_dim is None):
        raise ValueError("give exactly one of n_actions (discrete) or action_dim (continuous)")
    shape = (obs_shape,) if isinstance(obs_shape, int) else tuple(int(d) for d in obs_shape)
    in_features = math.prod(shape)
    out = int(n_actions if n_actions is not None else action_dim)
    linear = nn.Linear(in_features, out)
    if preferred_action is not None:
        if n_actions is None or not 0 <= preferred_action < n_actions:
            raise ValueError(f"preferred_action must be in [0, n_actions), got {preferred_action!r}")
        with torch.no_grad():
            linear.weight.zero_()
            linear.bias.zero_()
            linear.bias[preferred_action] = 1.0
    flatten = nn.Flatten(-len(shape)) if len(shape) > 1 else nn.Identity()
    if n_actions is not None:
        module = TensorDictModule(nn.Sequential(flatten, linear), in_keys=[obs_key], out_keys=["logits"])
        return ProbabilisticActor(module, in_keys=["logits"], out_keys=["action"], distribution_class=OneHotCategorical)

    class _LocScale(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = nn.Sequential(flatten, linear)

        def forward(self, observation):
            loc = self.body(observation)
            return loc, torch.ones_like(loc)

    module = TensorDictModule(_LocScale(), in_keys=[obs_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], out_keys=["action"], distribution_class=IndependentNormal
    )


__all__ = [
    "ConstantPolicy",
    "FASTER",
    "IDLE",
    "LANE_LEFT",
    "LANE_RIGHT",
    "SLOWER",
    "ScriptedMergePolicy",
    "make_linear_actor",
]
