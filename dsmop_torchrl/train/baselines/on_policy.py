"""On-policy baselines: PPO, PPO-Lagrangian (:class:`PPOAgent`), NPG/TRPO and CRPO (:class:`TrustRegionAgent`).

One ``update(batch)`` per collected batch ``[*B, T]`` (time-ordered, from the current policy):

1. :class:`ValueCritics` writes the GAE advantages and value targets with the current critics
   (reward: ``"advantage"``; cost: ``"cost_advantage"``);
2. :func:`~dsmop_torchrl.train.baselines.common.constraint_step`: J_cost of the batch, and the
   multiplier's update from it (Lagrangian variants) -- before the policy update;
3. the policy update (clipped PPO epochs, or one natural-gradient step);
4. the critics regress on the value targets of step 1.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.objectives.crpo import CRPOUpdater
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
from dsmop_torchrl.objectives.trpo import NaturalGradientUpdater
from dsmop_torchrl.train.agent import loss_inputs, make_adam, minibatches, optimizer_step, standardize
from dsmop_torchrl.train.baselines.common import constraint_step
from dsmop_torchrl.train.metrics import diagnostics_metrics

#: per signal: the GAE keys (reward read under "next"; value written by the critic; advantage and target written by GAE)
SIGNAL_KEYS = {
    "reward": dict(reward="reward", value="state_value", advantage="advantage", value_target="value_target"),
    "cost": dict(reward="cost", value="cost_value", advantage="cost_advantage", value_target="cost_value_target"),
}


def penalized_advantage(reward_advantage: Tensor, cost_advantage: Tensor, lam: Tensor) -> Tensor:
    """The Lagrangian surrogate advantage ``(A_r - sum_j lambda_j A_c_j) / (1 + sum_j lambda_j)`` ``[*, 1]``.

    ``reward_advantage`` ``[*, 1]`` and ``cost_advantage`` ``[*, k]`` are each standardised over the
    batch first (:func:`standardize`), so ``lambda`` ``[k]`` (>= 0) weighs commensurate signals
    (``lambda = 1``: one cost std against one reward std) whatever the reward and cost scales.
    Dividing by ``1 + sum lambda`` keeps the scale bounded however large ``lambda`` grows (OmniSafe).
    """
    if reward_advantage.shape[-1] != 1:
        raise ValueError(f"the reward advantage must be [*, 1], got {tuple(reward_advantage.shape)}")
    lam = lam.to(cost_advantage.dtype)
    if cost_advantage.shape[-1] != lam.numel():
        raise ValueError(f"cost advantage {tuple(cost_advantage.shape)} has not one column per multiplier ({lam.numel()})")
    combined = standardize(reward_advantage) - (standardize(cost_advantage) * lam).sum(-1, keepdim=True)
    return combined / (1 + lam.sum())


class ValueCritics:
    """State-value critics -- ``"reward"`` and, optionally, ``"cost"`` -- with TorchRL's GAE and their regression.

    Each signal has its own network and its own ``GAE`` (keys in ``SIGNAL_KEYS``): the reward critic
    writes ``"state_value"`` and learns ``("next", "reward")``; the cost critic writes ``"cost_value"``
    ``[*, k]`` and learns ``("next", "cost")``. Advantages are not standardised here.

    Args:
        reward_critic: TensorDict module writing ``"state_value"`` ``[*, 1]`` (e.g. ``make_value_module(num_heads=1)``).
        cost_critic: TensorDict module writing ``"cost_value"`` ``[*, k]``, or ``None``.
        gamma, lmbda: GAE parameters.
        lr, epochs, minibatch, max_grad_norm: the regression (Adam, MSE on the GAE value targets).
    """

    def __init__(self, reward_critic: TensorDictModuleBase, cost_critic: TensorDictModuleBase | None = None, *,
                 gamma: float = 0.99, lmbda: float = 0.95, lr: float = 1e-3, epochs: int = 10,
                 minibatch: int = 256, max_grad_norm: float | None = 1.0) -> None:
        from torchrl.objectives.value import GAE

        self.networks = {"reward": reward_critic}
        if cost_critic is not None:
            self.networks["cost"] = cost_critic
        self.estimators = {}
        for name, net in self.networks.items():
            value_key = SIGNAL_KEYS[name]["value"]
            if value_key not in net.out_keys:
                raise ValueError(f"the {name} critic must write {value_key!r}, it writes {net.out_keys}")
            gae = GAE(gamma=gamma, lmbda=lmbda, value_network=net, average_gae=False)
            gae.set_keys(**SIGNAL_KEYS[name])
            self.estimators[name] = gae
        self.epochs, self.minibatch, self.max_grad_norm = int(epochs), int(minibatch), max_grad_norm
        self.params = [p for net in self.networks.values() for p in net.parameters()]
        self.optimizer = make_adam(self.params, lr)

    @property
    def has_cost(self) -> bool:
        return "cost" in self.networks

    @torch.no_grad()
    def compute_advantages(self, batch: TensorDictBase) -> TensorDictBase:
        """Writes each signal's value, advantage and value target into ``batch`` (in place)."""
        for name, gae in self.estimators.items():
            keys = SIGNAL_KEYS[name]
            signal = batch.get(("next", keys["reward"]), None)
            if signal is None:
                raise KeyError(f"the {name} critic needs {('next', keys['reward'])!r} in the batch")
            width = signal.shape[-1]
            if width == 1:
                gae(batch)
                continue
            # TorchRL's GAE wants done/terminated shaped like a vector signal: a private view with them expanded
            obs = list(self.networks[name].in_keys)
            work = batch.select(*obs, *(("next", k) for k in obs), ("next", keys["reward"]))
            for flag in ("done", "terminated"):
                work.set(("next", flag), batch.get(("next", flag)).expand(*signal.shape))
            gae(work)
            for key in ("value", "advantage", "value_target"):
                batch.set(keys[key], work.get(keys[key]))
        return batch

    def _value(self, name: str, td: TensorDictBase) -> Tensor:
        net = self.networks[name]
        return net(td.select(*net.in_keys)).get(SIGNAL_KEYS[name]["value"])

    def fit(self, batch: TensorDictBase) -> dict[str, float]:
        """``epochs`` passes of MSE regression on the value targets; returns ``critic/*`` metrics."""
        targets = {name: SIGNAL_KEYS[name]["value_target"] for name in self.networks}
        flat = loss_inputs(batch.reshape(-1), [*(k for net in self.networks.values() for k in net.in_keys),
                                               *targets.values()])
        sums, steps = dict.fromkeys(self.networks, 0.0), 0
        for sub in minibatches(flat, self.minibatch, self.epochs):
            losses = {name: (self._value(name, sub) - sub.get(key)).pow(2).mean() for name, key in targets.items()}
            optimizer_step(self.optimizer, sum(losses.values()), self.params, self.max_grad_norm)
            for name, loss in losses.items():
                sums[name] += loss.item()
            steps += 1
        out = {"critic/loss_value": sum(sums.values()) / max(steps, 1)}
        with torch.no_grad():
            for name, key in targets.items():
                out[f"critic/loss_{name}"] = sums[name] / max(steps, 1)
                target, value = flat.get(key), self._value(name, flat)
                out[f"critic/explained_variance_{name}"] = float(1 - (target - value).var() / target.var().clamp_min(1e-12))
        return out

    def state_dict(self) -> dict:
        return {"networks": {n: net.state_dict() for n, net in self.networks.items()},
                "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: Mapping) -> None:
        if set(state["networks"]) != set(self.networks):
            raise ValueError(f"checkpoint critics {sorted(state['networks'])} differ from {sorted(self.networks)}")
        for name, net in self.networks.items():
            net.load_state_dict(state["networks"][name])
        self.optimizer.load_state_dict(state["optimizer"])


class PPOAgent:
    """PPO with TorchRL's ``ClipPPOLoss``; with ``lagrange``, PPO-Lagrangian.

    PPO feeds ``ClipPPOLoss`` the reward advantage ``[*, 1]``; PPO-Lag feeds it
    :func:`penalized_advantage` of the reward and cost advantages at the multiplier just updated from
    the batch's episodic cost (``"lagrangian_advantage"``). ``normalize_advantage`` standardises the
    advantage ClipPPOLoss receives, per minibatch. The critics are regressed after the policy epochs.

    Args:
        actor: the ``ProbabilisticActor`` (the batch holds its sampled actions and log-probs).
        critics: :class:`ValueCritics` (with a cost critic for PPO-Lag).
        check: the :class:`~dsmop_torchrl.hooks.ConstraintCheck` (also logged for plain PPO).
        lagrange: a :class:`~dsmop_torchrl.objectives.lagrangian.LagrangeMultiplier`, or ``None`` (PPO).
        lr, epochs, minibatch, clip_epsilon, entropy_coeff, normalize_advantage, max_grad_norm: PPO's.
    """

    def __init__(self, actor, critics: ValueCritics, check: ConstraintCheck, *,
                 lagrange: LagrangeMultiplier | None = None, lr: float = 3e-4, epochs: int = 10,
                 minibatch: int = 256, clip_epsilon: float = 0.2, entropy_coeff: float = 0.01,
                 normalize_advantage: bool = True, max_grad_norm: float | None = 0.5) -> None:
        from torchrl.objectives import ClipPPOLoss

        if lagrange is not None and not critics.has_cost:
            raise ValueError("PPO-Lagrangian needs a cost critic (ValueCritics(cost_critic=...))")
        self.actor, self.critics, self.check, self.lagrange = actor, critics, check, lagrange
        self.loss = ClipPPOLoss(actor, None, critic_coeff=None, clip_epsilon=clip_epsilon,
                                entropy_coeff=entropy_coeff, normalize_advantage=normalize_advantage)
        if lagrange is not None:
            self.loss.set_keys(advantage="lagrangian_advantage")
        self.params = [p for p in actor.parameters() if p.requires_grad]
        self.optimizer = make_adam(self.params, lr)
        self.epochs, self.minibatch, self.max_grad_norm = int(epochs), int(minibatch), max_grad_norm

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        self.critics.compute_advantages(batch)
        _, metrics = constraint_step(self.check, self.lagrange, batch)
        if self.lagrange is not None:
            batch.set("lagrangian_advantage",
                      penalized_advantage(batch.get("advantage"), batch.get("cost_advantage"), self.lagrange.value))
        keys = self.loss.tensor_keys
        flat = loss_inputs(batch.reshape(-1), [*self.actor.in_keys, keys.action, keys.sample_log_prob, keys.advantage],
                           [self.loss])
        sums, steps = {}, 0
        for sub in minibatches(flat, self.minibatch, self.epochs):
            out = self.loss(sub)
            optimizer_step(self.optimizer, out["loss_objective"] + out["loss_entropy"], self.params, self.max_grad_norm)
            for key in ("loss_objective", "entropy", "kl_approx", "clip_fraction"):
                sums[key] = sums.get(key, 0.0) + float(out[key].detach())
            steps += 1
        metrics.update({f"policy/{k}": v / steps for k, v in sums.items()})
        metrics.update(self.critics.fit(batch))
        return metrics

    def state_dict(self) -> dict:
        state = {"critics": self.critics.state_dict(), "optimizer": self.optimizer.state_dict(),
                 "check": self.check.state_dict()}
        if self.lagrange is not None:
            state["lagrange"] = self.lagrange.state_dict()
        return state

    def load_state_dict(self, state: Mapping) -> None:
        self.critics.load_state_dict(state["critics"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.check.load_state_dict(state["check"])
        if self.lagrange is not None:
            self.lagrange.load_state_dict(state["lagrange"])


class TrustRegionAgent:
    """NPG/TRPO (``NaturalGradientUpdater`` on the reward advantage) or CRPO (``CRPOUpdater``).

    One KL-bounded natural-gradient step per batch. CRPO gets ``rectify=j`` from the
    ConstraintCheck (the most violated constraint beyond its tolerance) and then descends that
    constraint's cost advantage instead of ascending the reward's.
    """

    def __init__(self, actor, critics: ValueCritics, check: ConstraintCheck,
                 updater: NaturalGradientUpdater | CRPOUpdater) -> None:
        if isinstance(updater, CRPOUpdater) and not critics.has_cost:
            raise ValueError("CRPO needs a cost critic (ValueCritics(cost_critic=...))")
        self.actor, self.critics, self.check, self.updater = actor, critics, check, updater

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        self.critics.compute_advantages(batch)
        report, metrics = constraint_step(self.check, None, batch)
        if isinstance(self.updater, CRPOUpdater):
            diagnostics = self.updater.update(batch, rectify=report.most_violated)
        else:
            diagnostics = self.updater.update(batch)
        metrics.update(diagnostics_metrics(diagnostics, "policy/"))
        metrics.update(self.critics.fit(batch))
        return metrics

    def state_dict(self) -> dict:
        return {"critics": self.critics.state_dict(), "updater": self.updater.state_dict(),
                "check": self.check.state_dict()}

    def load_state_dict(self, state: Mapping) -> None:
        self.critics.load_state_dict(state["critics"])
        self.updater.load_state_dict(state["updater"])
        self.check.load_state_dict(state["check"])
