"""``CRPOUpdater``: Constraint-Rectified Policy Optimization (Xu, Liang & Lan, ICML 2021).

Each iteration takes one KL-bounded natural-gradient (TRPO) step: on the reward advantage when every
constraint holds within its tolerance, otherwise *descending* the cost advantage of the violated
constraint (the most violated one, as named by :class:`~dsmop_torchrl.hooks.ConstraintCheck`).
Both steps are :class:`~dsmop_torchrl.objectives.trpo.NaturalGradientUpdater` steps.
"""
from __future__ import annotations

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from dsmop_torchrl.objectives.trpo import NaturalGradientUpdater

__all__ = ["CRPOUpdater"]


class CRPOUpdater:
    """One CRPO step per call: ``update(batch, rectify=None | j)``.

    Args:
        actor: a ``tensordict.nn`` probabilistic actor.
        num_constraints: ``k``, the width of the cost advantage.
        reward_advantage_key: scalar reward advantage ``[*, 1]``.
        cost_advantage_key: cost advantages ``[*, k]``.
        **trust_region: :class:`~dsmop_torchrl.objectives.trpo.NaturalGradientUpdater` arguments
            (``max_kl``, ``cg_iters``, ``cg_damping``, ``fisher``, ``line_search_steps``, ...).

    ``rectify=None`` -> reward ascent; ``rectify=j`` -> descent of cost ``j``. The returned
    diagnostics are the ``NaturalGradientUpdater``'s plus ``branch`` (0 reward, 1 rectify) and
    ``rectified_index`` (``j`` or -1), the names :class:`~dsmop_torchrl.objectives.NCRPGUpdater` uses.

    Example:
        >>> import torch
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from dsmop_torchrl.modules import make_actor
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <...>
        >>> actor = make_actor(3, n_actions=3)
        >>> with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # sampled actions
        ...     batch = actor(TensorDict({"observation": torch.randn(256, 3)}, [256]))
        >>> a = batch["action"].argmax(-1)
        >>> batch["advantage"] = (a == 0).float().unsqueeze(-1)        # action 0: rewarding ...
        >>> batch["cost_advantage"] = (a == 0).float().unsqueeze(-1)   # ... and costly
        >>> crpo = CRPOUpdater(actor, max_kl=0.01)
        >>> info = crpo.update(batch, rectify=0)   # constraint 0 violated: reduce its cost
        >>> int(info["branch"]), bool(info["accepted"]), bool(info["head_improvement"][0] < 0)
        (1, True, True)
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        *,
        num_constraints: int = 1,
        reward_advantage_key: NestedKey = "advantage",
        cost_advantage_key: NestedKey = "cost_advantage",
        **trust_region,
    ) -> None:
        if num_constraints < 1:
            raise ValueError(f"num_constraints must be >= 1, got {num_constraints}")
        self.reward = NaturalGradientUpdater(actor, **trust_region)
        self.reward.set_keys(advantage=reward_advantage_key)
        self.costs = []
        for j in range(num_constraints):
            updater = NaturalGradientUpdater(actor, advantage_head=j, maximize=False, **trust_region)
            updater.set_keys(advantage=cost_advantage_key)
            self.costs.append(updater)

    @property
    def num_constraints(self) -> int:
        return len(self.costs)

    def update(self, batch: TensorDictBase, rectify: int | None = None) -> TensorDict:
        """Reward step (``rectify=None``) or descent of constraint ``rectify``'s cost."""
        if rectify is None:
            info = self.reward.update(batch)
        else:
            if not 0 <= rectify < self.num_constraints:
                raise ValueError(f"rectify must be None or in [0, {self.num_constraints}), got {rectify!r}")
            info = self.costs[rectify].update(batch)
        info["branch"] = info["skip_reason"].new_tensor(0 if rectify is None else 1)
        info["rectified_index"] = info["skip_reason"].new_tensor(-1 if rectify is None else rectify)
        return info

    __call__ = update

    def state_dict(self) -> dict:
        return {"reward": self.reward.state_dict(), "costs": [u.state_dict() for u in self.costs]}

    def load_state_dict(self, state: dict) -> None:
        if len(state["costs"]) != self.num_constraints:
            raise ValueError(f"checkpoint has {len(state['costs'])} constraints, this updater has {self.num_constraints}")
        self.reward.load_state_dict(state["reward"])
        for updater, s in zip(self.costs, state["costs"]):
            updater.load_state_dict(s)
