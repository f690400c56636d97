"""``MultiObjectiveReward``: the env's raw info -> the paper's objectives, cost and [0, 1] utility."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from dsmop_torchrl import rewards


class MultiObjectiveReward(Transform):
    """Writes ``"objectives"`` = [r_eff, r_flow, r_comf] (Eq. 11-13), ``"cost"`` = C_total (Eq. 14)
    and ``"reward"`` = the xi-weighted utility in [0, 1] from the info entries of ``MergeRampEnv``.

    The three go into the reward spec (``env.reward_keys`` lists them), so ``RewardSum`` with
    ``in_keys=["reward", "objectives", "cost"]`` yields episode sums of each.

    Every setting must be finite (:func:`dsmop_torchrl.rewards.check_settings`; a nan weight would
    make every reward nan): a bad one raises ``ValueError`` (``TypeError`` for a non-number) naming it.

    Args:
        w_steer: weight of |steering| in r_comf (Eq. 13).
        lambda_c: penalty of a prohibited action in a restricted zone (Eq. 14).
        xi: weights of (eff, flow, comf) in the utility.
        v_max: progress rate [m/s] normalized to 1 in the utility.
        flow_scale: speed mismatch [m/s] normalized to 0 in the utility.
        crash_penalty: subtracted from ``"reward"`` on an ego crash.  0 by default: the constrained
            methods see crashes only through the cost; an unconstrained baseline may set it
            explicitly (then ``"reward"`` leaves [0, 1] on crash steps).

    Example:
        >>> from dsmop_torchrl.envs import make_merge_env
        >>> env = make_merge_env()
        >>> td = env.rollout(3)
        >>> td["next", "objectives"].shape, td["next", "cost"].shape
        (torch.Size([3, 3]), torch.Size([3, 1]))
    """

    #: info entries read, under "next".
    INFO_IN_KEYS = (
        "ego_x", "ego_x_prev", "dt", "ego_vx", "neighbour_vx", "abs_accel", "abs_steering",
        "crashed", "other_crashes", "in_zone", "invalid_action",
    )

    def __init__(
        self,
        w_steer: float = 0.5,
        lambda_c: float = 1.0,
        xi: Sequence[float] = (1.0, 1.0, 1.0),
        v_max: float = 30.0,
        flow_scale: float = 10.0,
        crash_penalty: float = 0.0,
    ) -> None:
        rewards.check_settings(w_steer=w_steer, lambda_c=lambda_c, xi=xi, v_max=v_max, flow_scale=flow_scale,
                               crash_penalty=crash_penalty)
        super().__init__(in_keys=list(self.INFO_IN_KEYS), out_keys=["objectives", "cost", "reward"])
        self.w_steer, self.lambda_c, self.xi = float(w_steer), float(lambda_c), tuple(map(float, xi))
        self.v_max, self.flow_scale, self.crash_penalty = float(v_max), float(flow_scale), float(crash_penalty)

    def step_rewards(self, get) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(objectives [*, 3], cost [*, 1], reward [*, 1])`` from ``get(info key) -> tensor [*]``:
        the one computation of this transform, shared with the native ``MergeRampBatchEnv``."""

        def read(key):
            return get(key).to(torch.float32)

        eff, flow, comf = rewards.objectives(
            read("ego_x"), read("ego_x_prev"), read("dt"), read("ego_vx"), read("neighbour_vx"),
            read("abs_accel"), read("abs_steering"), self.w_steer,
        )
        objectives = torch.stack([eff, flow, comf], -1)
        crashed = read("crashed")
        cost = rewards.safety_cost(
            crashed, read("other_crashes"), read("in_zone") * read("invalid_action"), self.lambda_c
        )
        reward = rewards.utility(objectives, self.xi, self.v_max, self.flow_scale, self.w_steer)
        reward = reward - self.crash_penalty * crashed
        return objectives, cost.unsqueeze(-1), reward.unsqueeze(-1)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        def get(key):
            value = next_tensordict.get(key, None)
            if value is None:
                raise KeyError(f"MultiObjectiveReward needs the info entry {key!r}; read it with ScalarInfoReader")
            return value

        objectives, cost, reward = self.step_rewards(get)
        next_tensordict.set("objectives", objectives)
        next_tensordict.set("cost", cost)
        next_tensordict.set("reward", reward)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        shape = reward_spec.shape
        device = reward_spec.device
        reward_spec["objectives"] = Unbounded(shape=(*shape, 3), dtype=torch.float32, device=device)
        reward_spec["cost"] = Unbounded(shape=(*shape, 1), dtype=torch.float32, device=device)
        reward_spec["reward"] = Unbounded(shape=(*shape, 1), dtype=torch.float32, device=device)
        return reward_spec
