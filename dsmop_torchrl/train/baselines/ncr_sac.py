"""NCR-SAC (:class:`NCRSACAgent`): DSR-MOPO's policy step (Eq. 6-10) on discrete SAC's off-policy critic.

A deviation from the paper, built to test one reading of issue 11: that DSMOP-Drive trails SAC-Lag
because its policy takes one trust-region step per batch, where SAC takes 512 gradient steps per
2048 frames from a replay buffer (docs/method_map.md, "NCR-SAC"). Per epoch:

1. the batch's objective rewards are rewritten as DSMOP-Drive's heads learn them
   (:class:`~dsmop_torchrl.objectives.shaping.HeadRewards`, ``absorbing`` by default) and stored with the
   cost in a replay buffer;
2. the ConstraintCheck estimates J_cost from the batch's episodes (its window, z and tolerance);
3. ``round(utd_ratio * frames)`` gradient steps on sampled minibatches, each: the multi-head soft
   Q critics (:class:`~dsmop_torchrl.objectives.multihead_sac.MultiHeadDiscreteSACLoss`), the cost Q
   critic (:class:`~dsmop_torchrl.objectives.cost_critic.CostQValueLoss`) and the temperature learn
   as in SAC-Lag; the actor moves along
   * NCR-PG's direction (Eq. 6-9, :func:`~dsmop_torchrl.objectives.functional.ncr_direction`) of
     the heads' actor-objective gradients, in the Euclidean metric (``psi1 = 0``: Adam takes the
     place of the Fisher's scaling) with the consensus pull ``psi2``, when the constraint holds;
   * the rectification direction (Eq. 10's: descend the violated cost, here
     ``-grad E_pi[Q_c] + grad alpha H``), when the check found it violated: every step of that epoch.
   Both directions are :class:`~dsmop_torchrl.objectives.NCRSACUpdater`'s (``agent.updater``).
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.objectives.cost_critic import CostQValueLoss
from dsmop_torchrl.objectives.multihead_sac import MultiHeadDiscreteSACLoss
from dsmop_torchrl.objectives.ncr_sac import NCRSACUpdater
from dsmop_torchrl.train.baselines.sac import replay_gradient_steps, sample_minibatch

#: the entries the replay buffer keeps (the objectives' key is the head rewards')
BUFFER_KEYS = ("observation", "action", ("next", "observation"), ("next", "cost"), ("next", "done"),
               ("next", "terminated"))


class NCRSACAgent:
    """NCR-SAC: multi-head soft Q critics from a replay buffer, NCR-PG / rectification actor steps.

    Args:
        actor: the ``ProbabilisticActor`` (categorical over the meta-actions).
        qvalue_networks: the twin multi-head Q networks (``observation -> [*, n, H]``).
        cost_qvalue: the cost Q network (``make_qvalue_module(..., cost=True)``) of the one constraint, or
            a sequence of k >= 1 of them, network j learning column j of ``("next", "cost")``.
        check: the ConstraintCheck, one constraint per cost Q network; a rectification epoch descends
            the most violated one.
        head_rewards: a :class:`~dsmop_torchrl.objectives.shaping.HeadRewards`; the heads learn its key.
        xi: the objectives' weights ``[K]`` in NCR-PG's minimax (Eq. 6), one per head of the Q networks
            (K >= 1; the merge ramp's 3 by default).
        psi2: the consensus pull (> 0).
        head_names: K names of the objective heads for the logged ``policy/lambda_<name>``; ``None``
            (default, the recipes' metric names) logs ``policy/lambda_<i>``.
        gamma, lr, batch_size, buffer_size, utd_ratio, tau, alpha_init, warmup_frames: as
            :class:`~dsmop_torchrl.train.baselines.SACAgent`.
        target_entropy_weight: target entropy = weight * log n; as :class:`~dsmop_torchrl.train.baselines.SACAgent`.
        max_grad_norm: as :class:`~dsmop_torchrl.train.baselines.SACAgent`; the actor's direction and the
            critics' gradient are clipped apart.
    """

    def __init__(self, actor, qvalue_networks: Sequence[nn.Module], cost_qvalue, num_actions: int,
                 check: ConstraintCheck, head_rewards, *, xi: Sequence[float] = (1.0, 1.0, 1.0), psi2: float = 0.1,
                 gamma: float = 0.99, lr: float = 1e-3, batch_size: int = 256, buffer_size: int = 100_000,
                 utd_ratio: float = 0.25, tau: float = 0.005, alpha_init: float = 0.2,
                 target_entropy_weight: float = 0.5, max_grad_norm: float | None = 10.0,
                 warmup_frames: int = 0, head_names: Sequence[str] | None = None) -> None:
        from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

        cost_qvalues = [cost_qvalue] if isinstance(cost_qvalue, nn.Module) else list(cost_qvalue)
        if check.num_constraints != len(cost_qvalues):
            raise ValueError(f"NCR-SAC has one cost critic per constraint: got {len(cost_qvalues)} cost Q networks "
                             f"(cost_qvalue), the check has {check.num_constraints} constraints")
        self.actor, self.check, self.head_rewards = actor, check, head_rewards
        # the actor's step directions (NCR-PG and the rectification); it checks xi and psi2
        self.updater = NCRSACUpdater(actor, xi=xi, psi2=psi2)
        self.xi = self.updater.xi
        names = tuple(range(len(self.xi))) if head_names is None else tuple(head_names)
        if len(names) != len(self.xi) or len(set(names)) != len(names):
            raise ValueError(f"head_names must be {len(self.xi)} distinct names (one per weight of xi), got {head_names!r}")
        self._lambda_keys = [f"policy/lambda_{name}" for name in names]
        self.loss = MultiHeadDiscreteSACLoss(actor, qvalue_networks, target_entropy=target_entropy_weight * math.log(num_actions),
                                             alpha_init=alpha_init, gamma=gamma)
        self.loss.set_keys(reward=head_rewards.key)
        self.cost_losses = [CostQValueLoss(actor, q, discrete=True, gamma=gamma, cost_index=j)
                            for j, q in enumerate(cost_qvalues)]
        self.cost_loss = self.cost_losses[0]
        self.critic_params = [*self.loss.qvalue_network.parameters(), self.loss.log_alpha,
                              *(p for c in self.cost_losses for p in c.cost_qvalue_network_params.values(True, True))]
        self.optimizer = torch.optim.Adam([*self.actor_params, *self.critic_params], lr=lr, fused=True)
        # the target networks' soft update, both in one in-place lerp
        pairs = [self.loss.target_pairs(), *(c.target_pairs() for c in self.cost_losses)]
        self._targets = [t for targets, _ in pairs for t in targets]
        self._sources = [p for _, sources in pairs for p in sources]
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(buffer_size), batch_size=batch_size)
        self.batch_size, self.utd_ratio, self.tau, self.psi2 = int(batch_size), float(utd_ratio), float(tau), self.updater.psi2
        self.max_grad_norm, self.warmup_frames = max_grad_norm, int(warmup_frames)
        self._keys = (*BUFFER_KEYS, ("next", head_rewards.key))

    @property
    def actor_params(self) -> list[Tensor]:
        """The actor's parameters the updater moves (those that require grad)."""
        return self.updater.params

    @actor_params.setter
    def actor_params(self, params) -> None:
        self.updater.params = list(params)

    def _step_losses(self, sample: TensorDictBase) -> tuple[TensorDict, list[TensorDict], tuple[Tensor, Tensor]]:
        """``(critic entries, each cost critic's entries, the actor's (probs, log_probs) at the states)``:
        the actor evaluated once at the states (differentiable) and once at the next states, shared."""
        policy = self.loss.policy(sample)
        with torch.no_grad():
            next_policy = self.loss.policy(sample.get("next"))
        return (self.loss.losses(sample, policy, next_policy),
                [c.losses(sample, policy[0], next_policy[0]) for c in self.cost_losses], policy)

    def _direction(self, out: TensorDict, cost_outs: list[TensorDict], policy, rectify: int | None):
        return self.updater.direction(out["actor_objectives"], [c["penalty"] for c in cost_outs],
                                      self.loss.entropy_objective(None, policy) if rectify is not None else None,
                                      rectify=rectify)

    def actor_direction(self, sample: TensorDictBase, rectify: bool | int | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(d, lambda*)``: the ascent direction of the actor's flat parameters on ``sample``
        (``lambda*`` is ``None`` for a rectification). ``rectify``: ``False``/``None`` NCR-PG, ``True`` the
        rectification of constraint 0, an int ``j`` that of constraint ``j``."""
        if isinstance(rectify, bool):
            rectify = 0 if rectify else None
        out, cost_outs, policy = self._step_losses(sample)
        return self._direction(out, cost_outs, policy, rectify)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        self.head_rewards(batch)
        missing = [k for k in self._keys if k not in batch.keys(include_nested=True)]
        if missing:
            raise KeyError(f"NCRSACAgent needs {missing} in the batch")
        self.buffer.extend(batch.reshape(-1).select(*self._keys))
        report = self.check(batch)
        metrics = report.to_dict()
        rectify = report.most_violated  # None: every constraint holds
        steps = replay_gradient_steps(len(self.buffer), batch.numel(), batch_size=self.batch_size,
                                      warmup_frames=self.warmup_frames, utd_ratio=self.utd_ratio)
        sums = None
        for _ in range(steps):
            out, cost_outs, policy = self._step_losses(sample_minibatch(self.buffer, self.batch_size))
            direction, lam = self._direction(out, cost_outs, policy, rectify)
            self.optimizer.zero_grad(set_to_none=True)
            loss = out["loss_qvalue"] + out["loss_alpha"]
            for cost_out in cost_outs:
                loss = loss + cost_out["loss_cost_qvalue"]
            loss.backward()
            self.updater.set_ascent_gradients(direction)  # the step descends -d, i.e. ascends the direction
            if self.max_grad_norm:
                torch.nn.utils.clip_grad_norm_(self.actor_params, self.max_grad_norm)
                torch.nn.utils.clip_grad_norm_(self.critic_params, self.max_grad_norm)
            self.optimizer.step()
            with torch.no_grad():
                torch._foreach_lerp_(self._targets, self._sources, self.tau)
            values = {"critic/loss_qvalue": out["loss_qvalue"]}
            for j, cost_out in enumerate(cost_outs):  # one constraint (the recipes'): no suffix
                suffix = "" if len(cost_outs) == 1 else f"_{j}"
                values[f"critic/loss_cost_qvalue{suffix}"] = cost_out["loss_cost_qvalue"]
                values[f"critic/cost_qvalue{suffix}"] = cost_out["cost_qvalue"]
            values.update({"policy/alpha": out["alpha"], "policy/entropy": out["entropy"],
                           "policy/direction_norm": direction.norm()})
            if lam is not None:
                values.update(dict(zip(self._lambda_keys, lam)))
            with torch.no_grad():
                step_values = torch.stack([v.detach().to(torch.float64) for v in values.values()])
            sums = step_values if sums is None else sums + step_values
        if steps:
            metrics.update({k: float(v) / steps for k, v in zip(values, sums)})
        metrics.update({"policy/branch": float(rectify is not None), "sac/gradient_steps": float(steps),
                        "sac/buffer_frames": float(len(self.buffer))})
        return metrics

    def state_dict(self) -> dict:
        costs = ({"cost_loss": self.cost_loss.state_dict()} if len(self.cost_losses) == 1  # the recipes' checkpoints
                 else {"cost_losses": [c.state_dict() for c in self.cost_losses]})
        return {"loss": self.loss.state_dict(), **costs, "optimizer": self.optimizer.state_dict(),
                "buffer": self.buffer.state_dict(), "check": self.check.state_dict()}

    def load_state_dict(self, state: Mapping) -> None:
        self.loss.load_state_dict(state["loss"])
        costs = [state["cost_loss"]] if "cost_loss" in state else state["cost_losses"]
        if len(costs) != len(self.cost_losses):
            raise ValueError(f"the state has {len(costs)} cost critics, this agent {len(self.cost_losses)}")
        for cost_loss, cost_state in zip(self.cost_losses, costs):
            cost_loss.load_state_dict(cost_state)
        self.optimizer.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.check.load_state_dict(state["check"])
