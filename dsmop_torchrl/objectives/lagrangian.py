"""``LagrangeMultiplier``: the dual variable of the Lagrangian baselines (PPO-Lag, SAC-Lag).

One multiplier ``lambda_j >= 0`` per constraint, moved by the episodic cost ``J_j`` of the latest batch
against its limit ``d_j`` (OmniSafe ``common/lagrange.py`` and ``common/pid_lagrange.py`` style):

* ``method="gradient"`` (dual ascent): minimise ``-lambda (J - d)`` with its own optimizer, so
  ``lambda`` grows while ``J > d`` and shrinks while ``J < d``. Adam (OmniSafe's choice, the
  default) moves ``lambda`` by about ``lr`` per update whatever the size of the violation, and its
  momentum keeps it moving the same way for a few updates after the sign of ``J - d`` flips;
  ``optimizer="sgd"`` is the textbook ``lambda += lr (J - d)``: proportional, no memory.
  ``lambda >= 0`` by projection (``max(0, .)`` after each step, the default: ``lambda`` can
  return to exactly 0) or by the parameterisation ``lambda = softplus(rho)`` (always > 0, smooth).
* ``method="pid"`` (PID Lagrangian, Stooke, Achiam & Abbeel 2020, Alg. 2): the integral term is dual
  ascent with step ``ki``; ``kp`` reacts to the (EMA of the) current violation and ``kd`` to the rise
  of the (EMA of the) cost over the last ``d_delay`` updates, which damps the overshoot and the
  oscillation of plain dual ascent.

Nothing divides by ``d``: a cost limit of 0 is valid.
"""
from __future__ import annotations

import copy
import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

__all__ = ["LagrangeMultiplier"]

METHODS = ("gradient", "pid")
PARAMETERIZATIONS = ("projection", "softplus")
OPTIMIZERS = ("adam", "sgd")
_SOFTPLUS_FLOOR = 1e-2  # softplus cannot reach 0: an initial 0 starts at this value


class LagrangeMultiplier:
    """Lagrange multipliers ``lambda [k] >= 0`` updated from the episodic costs ``J [k]`` of a batch.

    Args:
        cost_limit: ``d_j`` per constraint (a float for one constraint), finite and ``>= 0``.
        init: initial ``lambda`` (``>= 0``), a float or one value per constraint.
        method: ``"gradient"`` (Adam dual ascent) or ``"pid"``.
        optimizer: ``"adam"`` or ``"sgd"`` (``"gradient"`` method).
        lr, betas: learning rate, and Adam's betas (OmniSafe's defaults: 0.035 and torch's
            ``(0.9, 0.999)``). Adam's momentum keeps ``lambda`` rising for a few updates after the
            constraint becomes satisfied (and falling after it becomes violated);
            ``betas=(0.0, 0.999)`` reacts to the sign of the latest violation at once.
        parameterization: ``"projection"`` or ``"softplus"`` (``"gradient"`` method only).
        upper_bound: optional cap on ``lambda``.
        kp, ki, kd: PID gains (``"pid"`` method).
        pid_ema: EMA weight kept on the past for the P term's violation and the D term's cost.
        d_delay: the D term compares the cost EMA with its value ``d_delay`` updates ago.

    ``update(j_cost)`` applies one step and returns the new ``lambda``; ``value`` reads it.

    Example:
        >>> lag = LagrangeMultiplier(cost_limit=1.0, lr=0.1, betas=(0.0, 0.999))
        >>> [round(float(lag.update(3.0)), 2) for _ in range(3)]  # violated: lambda rises
        [0.1, 0.2, 0.3]
        >>> [round(float(lag.update(0.0)), 2) for _ in range(2)]  # satisfied: it falls
        [0.24, 0.18]
    """

    def __init__(
        self,
        cost_limit: float | Sequence[float],
        *,
        init: float | Sequence[float] = 0.0,
        method: str = "gradient",
        optimizer: str = "adam",
        lr: float = 0.035,
        betas: tuple[float, float] = (0.9, 0.999),
        parameterization: str = "projection",
        upper_bound: float | None = None,
        kp: float = 0.1,
        ki: float = 0.01,
        kd: float = 0.01,
        pid_ema: float = 0.95,
        d_delay: int = 10,
    ) -> None:
        limit = torch.as_tensor(cost_limit, dtype=torch.float64).reshape(-1)
        if limit.numel() == 0 or not torch.isfinite(limit).all() or (limit < 0).any():
            raise ValueError(f"cost_limit must be finite and >= 0, got {cost_limit!r}")
        init_t = torch.as_tensor(init, dtype=torch.float64).reshape(-1).expand_as(limit).clone()
        if not torch.isfinite(init_t).all() or (init_t < 0).any():
            raise ValueError(f"init must be finite and >= 0, got {init!r}")
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
        if parameterization not in PARAMETERIZATIONS:
            raise ValueError(f"parameterization must be one of {PARAMETERIZATIONS}, got {parameterization!r}")
        if not lr > 0:
            raise ValueError(f"lr must be > 0, got {lr!r}")
        if upper_bound is not None and not upper_bound > 0:
            raise ValueError(f"upper_bound must be None or > 0, got {upper_bound!r}")
        if min(kp, ki, kd) < 0:
            raise ValueError(f"PID gains must be >= 0, got kp={kp}, ki={ki}, kd={kd}")
        if not 0 <= pid_ema < 1:
            raise ValueError(f"pid_ema must lie in [0, 1), got {pid_ema!r}")
        if not (isinstance(d_delay, int) and d_delay >= 1):
            raise ValueError(f"d_delay must be an integer >= 1, got {d_delay!r}")
        self.cost_limit = limit
        self.method, self.parameterization = method, parameterization
        self.upper_bound = None if upper_bound is None else float(upper_bound)
        self.kp, self.ki, self.kd, self.pid_ema, self.d_delay = float(kp), float(ki), float(kd), float(pid_ema), d_delay
        if self.upper_bound is not None:
            init_t = init_t.clamp(max=self.upper_bound)
        if parameterization == "softplus" and method == "gradient":
            floor = init_t.clamp(min=_SOFTPLUS_FLOOR)
            raw = floor + torch.log(-torch.expm1(-floor))  # inverse softplus
        else:
            raw = init_t
        self.raw = torch.nn.Parameter(raw)
        if optimizer == "adam":
            self.optimizer = torch.optim.Adam([self.raw], lr=lr, betas=tuple(betas))
        else:
            self.optimizer = torch.optim.SGD([self.raw], lr=lr)
        # PID state (OmniSafe's PIDLagrangian): integral, EMA of the violation, EMA of the cost, its history
        self._pid_i = init_t.clone()
        self._delta_p = torch.zeros_like(limit)
        self._cost_d = torch.zeros_like(limit)
        self._cost_ds: deque[Tensor] = deque([torch.zeros_like(limit)], maxlen=d_delay)
        self._value = init_t.clone()
        self.num_updates = 0

    @property
    def num_constraints(self) -> int:
        return self.cost_limit.numel()

    @property
    def value(self) -> Tensor:
        """``lambda`` ``[k]`` (float64, detached)."""
        return self._value.clone()

    def _check_cost(self, j_cost) -> Tensor:
        j = torch.as_tensor(j_cost, dtype=torch.float64).detach().reshape(-1)
        if j.numel() == 1 and self.num_constraints > 1:
            raise ValueError(f"j_cost has 1 value, the multiplier has {self.num_constraints} constraints")
        if j.shape != self.cost_limit.shape:
            raise ValueError(f"j_cost has shape {tuple(j.shape)}, expected [{self.num_constraints}]")
        if not torch.isfinite(j).all():
            raise ValueError(f"j_cost must be finite, got {j.tolist()}")
        return j

    def update(self, j_cost: float | Sequence[float] | Tensor) -> Tensor:
        """One step from the episodic costs ``J`` of the batch; returns the new ``lambda`` ``[k]``."""
        j = self._check_cost(j_cost)
        if self.method == "gradient":
            self._gradient_step(j)
        else:
            self._pid_step(j)
        if self.upper_bound is not None:
            self._value = self._value.clamp(max=self.upper_bound)
        self.num_updates += 1
        return self.value

    def _gradient_step(self, j: Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        lam = torch.nn.functional.softplus(self.raw) if self.parameterization == "softplus" else self.raw
        loss = -(lam * (j - self.cost_limit)).sum()  # d loss / d lambda = -(J - d): ascent on the violation
        loss.backward()
        self.optimizer.step()
        with torch.no_grad():
            if self.parameterization == "projection":
                self.raw.clamp_(min=0.0, max=math.inf if self.upper_bound is None else self.upper_bound)
                self._value = self.raw.detach().clone()
            else:
                self._value = torch.nn.functional.softplus(self.raw).detach().clone()

    def _pid_step(self, j: Tensor) -> None:
        delta = j - self.cost_limit
        self._pid_i = (self._pid_i + self.ki * delta).clamp(min=0.0)
        self._delta_p = self.pid_ema * self._delta_p + (1 - self.pid_ema) * delta
        self._cost_d = self.pid_ema * self._cost_d + (1 - self.pid_ema) * j
        pid_d = (self._cost_d - self._cost_ds[0]).clamp(min=0.0)
        self._value = (self.kp * self._delta_p + self._pid_i + self.kd * pid_d).clamp(min=0.0)
        self._cost_ds.append(self._cost_d.clone())

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        return {
            "cost_limit": self.cost_limit.clone(), "raw": self.raw.detach().clone(),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()), "value": self._value.clone(),
            "pid_i": self._pid_i.clone(), "delta_p": self._delta_p.clone(), "cost_d": self._cost_d.clone(),
            "cost_ds": [c.clone() for c in self._cost_ds], "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the learned state (lambda, the optimizer's moments, the PID terms, the update
        count). The configuration is the constructor's: the state's ``cost_limit`` records what the
        saved multiplier used and only its number of constraints is checked, and the optimizer's
        hyperparameters (``lr``, ``betas``) stay the constructor's, so a resumed run applies the
        settings it was built with (one owner: the config)."""
        if state["cost_limit"].shape != self.cost_limit.shape:
            raise ValueError(
                f"checkpoint has {state['cost_limit'].numel()} constraints, this multiplier has {self.num_constraints}"
            )
        with torch.no_grad():
            self.raw.copy_(state["raw"])
        hyper = [{k: v for k, v in group.items() if k != "params"} for group in self.optimizer.param_groups]
        self.optimizer.load_state_dict(state["optimizer"])
        for group, own in zip(self.optimizer.param_groups, hyper):
            group.update(own)
        self._value = state["value"].clone()
        self._pid_i, self._delta_p, self._cost_d = state["pid_i"].clone(), state["delta_p"].clone(), state["cost_d"].clone()
        self._cost_ds = deque((c.clone() for c in state["cost_ds"]), maxlen=self.d_delay)
        self.num_updates = int(state["num_updates"])
