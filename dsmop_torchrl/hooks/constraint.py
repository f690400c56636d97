"""``ConstraintCheck``: J_cost per constraint over a window of collected batches, its standard error,
violations and j* (Eq. 10)."""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from numbers import Real
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.trainers import TrainerHookBase

from dsmop_torchrl.keys import check_key_names
from dsmop_torchrl.keys import next_key as _next


@dataclass
class ConstraintKeys:
    """Batch keys read by :class:`ConstraintCheck`, all at ``("next", key)`` (TorchRL's convention:
    relative keys, ``"next"`` implied, the names of the losses' keys).

    Attributes:
        cost: per-step costs ``[*, k]`` (``[*]`` for one constraint). Defaults to ``"cost"``.
        done: end of trajectory ``[*, 1]`` or ``[*]``. Defaults to ``"done"``.
        episode_cost: RewardSum's running episodic cost ``[*, k]``, optional. Defaults to ``"episode_cost"``.
        step_count: StepCounter's step count ``[*, 1]``, optional. Defaults to ``"step_count"``.
    """

    cost: NestedKey = "cost"
    done: NestedKey = "done"
    episode_cost: NestedKey = "episode_cost"
    step_count: NestedKey = "step_count"


@dataclass
class ConstraintReport:
    """What one check found.  ``most_violated`` is j* = argmax_j (J_j - z SE_j - d_j) over the
    violated constraints, ``None`` when every constraint holds within its tolerance.

    ``j_cost`` is the estimate the decision used (over the check's window of batches); ``j_batch``
    and ``n_batch_episodes`` are the current batch's own estimate and episode count (equal to
    ``j_cost`` and ``n_episodes`` for ``window=1``). ``std_error`` is the standard error of
    ``j_cost`` from the per-episode costs, nan where it is undefined (fewer than 2 episodes, or the
    per-step-rate fallback). Reports restored from checkpoints written before the window existed
    have ``None`` in the last three fields.
    """

    j_cost: torch.Tensor  # [k] estimated expected episodic cost per constraint
    limits: torch.Tensor  # [k] d_j
    violation: torch.Tensor  # [k] J_j - d_j
    violated: torch.Tensor  # [k] bool, J_j - z SE_j > d_j + tolerance_j
    most_violated: int | None
    n_episodes: int  # finished episodes the estimate is from (0: the fallback estimate)
    estimate: str = field(default="episodes")  # "episodes" or "per_step_rate"
    std_error: torch.Tensor | None = None  # [k] SE of j_cost (nan: undefined)
    j_batch: torch.Tensor | None = None  # [k] the current batch's own estimate
    n_batch_episodes: int | None = None  # episodes that finished in the current batch

    @property
    def any_violated(self) -> bool:
        return bool(self.violated.any())

    def to_dict(self) -> dict[str, float]:
        """Flat scalars for a logger."""
        out: dict[str, float] = {"constraint/any_violated": float(self.any_violated),
                                 "constraint/n_episodes": float(self.n_episodes)}
        if self.n_batch_episodes is not None:
            out["constraint/n_batch_episodes"] = float(self.n_batch_episodes)
        for j in range(self.j_cost.numel()):
            out[f"constraint/j_cost_{j}"] = float(self.j_cost[j])
            out[f"constraint/violation_{j}"] = float(self.violation[j])
            if self.std_error is not None:
                out[f"constraint/j_se_{j}"] = float(self.std_error[j])
            if self.j_batch is not None:
                out[f"constraint/j_batch_{j}"] = float(self.j_batch[j])
        out["constraint/most_violated"] = -1.0 if self.most_violated is None else float(self.most_violated)
        return out


def _numbers(name: str, value) -> torch.Tensor:
    """``value`` (a number or a flat sequence of numbers) as a float64 vector; a ``ValueError``
    naming ``name`` for anything else (a string, a bool, a nested list), not torch's own error."""
    if hasattr(value, "ndim") and value.ndim > 0:  # a tensor or an array
        try:
            return torch.as_tensor(value, dtype=torch.float64).reshape(-1)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"{name} must be a number or a list of numbers, got {value!r}") from None
    items = list(value) if isinstance(value, Sequence) and not isinstance(value, (str, bytes)) else [value]
    items = [v.item() if hasattr(v, "ndim") and v.ndim == 0 else v for v in items]  # 0-d tensors and arrays
    if not all(isinstance(v, Real) and not isinstance(v, bool) for v in items):
        raise ValueError(f"{name} must be a number or a list of numbers, got {value!r}")
    return torch.tensor([float(v) for v in items], dtype=torch.float64)


class ConstraintCheck(TrainerHookBase):
    """Estimates each constraint's J_cost = E[sum_t c_t] over the last ``window`` batches, with its
    standard error, and names the most violated constraint.

    Each call takes the episodes that *finished* in its batch, with their episodic cost (read from
    ``episode_cost_key`` — RewardSum's running sum, so episodes that began in an earlier batch count
    whole — or, when that key is absent, summed from ``cost_key`` within the batch), and keeps them
    in a buffer of the last ``window`` batches. J_j is the mean episodic cost over all episodes in
    the buffer (n of them), and SE_j = std_j / sqrt(n) (sample std, ddof 1; nan for n < 2).

    Decision: constraint j is violated iff ``J_j - z * SE_j > d_j + tolerance_j`` (the margin
    ``z * SE_j`` is 0 where SE_j is nan). ``z = 0`` rectifies on the point estimate; ``z > 0``
    rectifies only when the window shows the limit exceeded beyond its noise (one-sided confidence
    about Phi(z): 84% for z = 1). ``window=1, z=0`` (the defaults) is the single-batch check of
    earlier versions, value for value.

    When no episode finished in the whole window, J_j is estimated as (mean per-step cost in the
    current batch) x ``horizon``, where ``horizon`` is the mean length of the finished episodes seen
    so far (or ``default_horizon`` before any); ``report.estimate`` says which estimate was used.

    The buffer is learned state: :meth:`state_dict` holds it, so a resumed run decides as the
    uninterrupted one would. The window trades noise for lag: the episodes of the last ``window``
    batches come from the last ``window`` policies, and the SE treats them as one i.i.d. sample.

    Usable as a plain callable (``report = check(batch)``) or as a TorchRL trainer hook
    (``check.register(trainer)`` runs it at ``batch_process``; the last report is ``check.last``).

    Keys (:class:`ConstraintKeys`, renamed with :meth:`set_keys`) are read at ``("next", key)``:
    ``cost`` ``[*, k]`` (or ``[*]`` for one constraint), ``done`` ``[*, 1]`` or ``[*]``, and the optional
    ``episode_cost`` and ``step_count``. A cost that is not finite (nan/inf) is refused with a
    ``ValueError``: a nan J would otherwise compare as "not violated".

    Args:
        cost_limits: d_j per constraint (a float for one constraint).
        tolerance: slack per constraint: violated iff J_j - z SE_j > d_j + tolerance_j.
        history: how many past reports ``history`` keeps.
        default_horizon: episode length (steps) assumed before any episode finished.
        window: how many of the most recent batches (calls) the estimate pools; 1: this batch only.
        z: how many standard errors the estimate must exceed the limit (plus tolerance) by; 0: the
            point estimate decides.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({"next": {"cost": torch.tensor([[0.], [1.], [0.], [2.]]),
        ...                              "done": torch.tensor([[False], [True], [False], [True]])}}, [4])
        >>> check = ConstraintCheck(cost_limits=1.0, tolerance=0.1)
        >>> report = check(batch)   # episodes with cost 1 and 2: J = 1.5 > 1.1
        >>> report.j_cost.tolist(), report.most_violated
        ([1.5], 0)
        >>> check.set_keys(cost="cost_total")   # reads ("next", "cost_total") from now on
        >>> windowed = ConstraintCheck(cost_limits=1.0, tolerance=0.1, window=2, z=1.0)
        >>> _ = windowed(batch)                   # episodes 1, 2
        >>> report = windowed(batch)              # episodes 1, 2, 1, 2: J = 1.5, SE = 0.577 / 2
        >>> round(float(report.j_cost), 3), round(float(report.std_error), 3), report.most_violated
        (1.5, 0.289, 0)
    """

    def __init__(
        self,
        cost_limits: float | Sequence[float],
        tolerance: float | Sequence[float] = 0.0,
        history: int = 100,
        default_horizon: float = 100.0,
        window: int = 1,
        z: float = 0.0,
    ) -> None:
        limits = _numbers("cost_limits", cost_limits)
        if limits.numel() == 0:
            raise ValueError("cost_limits must hold at least one limit, got none")
        tol = _numbers("tolerance", tolerance)
        if tol.numel() not in (1, limits.numel()):
            raise ValueError(f"tolerance must be one number or one per constraint ({limits.numel()}), got {tolerance!r}")
        tol = tol.expand_as(limits).clone()
        if not torch.isfinite(limits).all() or (limits < 0).any():
            raise ValueError(f"cost_limits must be finite and >= 0, got {cost_limits!r}")
        if not torch.isfinite(tol).all() or (tol < 0).any():
            raise ValueError(f"tolerance must be finite and >= 0, got {tolerance!r}")
        if not (isinstance(default_horizon, (int, float)) and math.isfinite(default_horizon) and default_horizon > 0):
            raise ValueError(f"default_horizon must be a finite number > 0, got {default_horizon!r}")
        if isinstance(history, bool) or not isinstance(history, int) or history < 1:
            raise ValueError(f"history must be an integer >= 1, got {history!r}")
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be an integer >= 1 (batches), got {window!r}")
        if isinstance(z, bool) or not isinstance(z, (int, float)) or not math.isfinite(z) or z < 0:
            raise ValueError(f"z must be a finite number >= 0 (standard errors), got {z!r}")
        self.limits, self.tolerance = limits, tol
        self.window, self.z = window, float(z)
        # per-episode costs [n_b, k] (float64) of the last `window` batches: learned state
        self._window: deque[torch.Tensor] = deque(maxlen=window)
        self.tensor_keys = ConstraintKeys()
        self.default_horizon = float(default_horizon)
        self.history: deque[ConstraintReport] = deque(maxlen=history)
        self._finished_steps = 0.0  # sum of finished episode lengths, for the fallback horizon
        self._finished_count = 0

    @classmethod
    def from_config(cls, constraint: Mapping[str, Any]) -> "ConstraintCheck":
        """The check of a recipe config's ``constraint`` section (``cost_limit``, ``tolerance``,
        ``window``, ``z``): the one place every method's check is built from."""
        return cls(cost_limits=constraint["cost_limit"], tolerance=constraint["tolerance"],
                   window=constraint["window"], z=constraint["z"])

    @property
    def num_constraints(self) -> int:
        return self.limits.numel()

    @property
    def last(self) -> ConstraintReport | None:
        return self.history[-1] if self.history else None

    @property
    def horizon(self) -> float:
        if self._finished_count:
            return self._finished_steps / self._finished_count
        return self.default_horizon

    def set_keys(self, **kwargs: NestedKey) -> None:
        """Renames the batch keys (see :class:`ConstraintKeys`, read under ``"next"``); ``None`` restores a default."""
        names = [f.name for f in fields(ConstraintKeys)]
        check_key_names(self, kwargs, names, accepted=names)
        for name, key in kwargs.items():
            setattr(self.tensor_keys, name, getattr(ConstraintKeys(), name) if key is None else key)

    def _get(self, batch: TensorDictBase, name: str, required: bool = True):
        key = _next(getattr(self.tensor_keys, name))
        value = batch.get(key, None)
        if value is None and required:
            raise KeyError(f"ConstraintCheck needs {key!r} in the batch (rename it with set_keys({name}=...))")
        return value

    def _shaped(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """cost ``[R, T, k]`` float64 and done ``[R, T]`` bool (R rows of T time steps) from the batch."""
        cost, done = self._get(batch, "cost"), self._get(batch, "done")
        k = self.num_constraints
        if done.shape == cost.shape[:-1] + (1,) or done.shape == cost.shape[:-1]:
            pass  # cost [*, k] and done [*, 1] or [*]
        elif k == 1 and done.shape in (cost.shape, cost.shape + (1,)):
            cost = cost.unsqueeze(-1)  # one constraint, cost [*]
        else:
            raise ValueError(
                f"ConstraintCheck: {_next(self.tensor_keys.cost)!r} has shape {tuple(cost.shape)} and "
                f"{_next(self.tensor_keys.done)!r} {tuple(done.shape)}; expected cost [*, k] (k = {k} "
                f"constraints{', or [*]' if k == 1 else ''}) and done [*, 1] or [*] with the same leading dims"
            )
        if cost.shape[-1] != k:
            raise ValueError(
                f"{_next(self.tensor_keys.cost)!r} has {cost.shape[-1]} constraints in its last dim "
                f"(shape {tuple(cost.shape)}), cost_limits has {k}"
            )
        done = done.reshape(cost.shape[:-1])
        if cost.dim() == 1:  # a single step
            cost, done = cost.unsqueeze(0), done.unsqueeze(0)
        steps = cost.shape[-2]
        return cost.to(torch.float64).reshape(-1, steps, k), done.bool().reshape(-1, steps)

    @staticmethod
    def _check_finite(name: str, key, value: torch.Tensor) -> None:
        if not torch.isfinite(value).all():
            bad = int((~torch.isfinite(value)).sum())
            raise ValueError(
                f"ConstraintCheck: {name} {key!r} holds {bad} non-finite value(s) (nan/inf); "
                "J_cost cannot be judged against the limits"
            )

    def _episodes(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """(episodic costs ``[n, k]`` float64 of the episodes that finished in ``batch``, per-step
        cost ``[R, T, k]``); counts the finished episodes' lengths for the fallback horizon."""
        cost, done = self._shaped(batch)
        self._check_finite("cost", _next(self.tensor_keys.cost), cost)
        episode_cost = self._get(batch, "episode_cost", required=False)
        if episode_cost is not None:
            if episode_cost.numel() != cost.numel():
                raise ValueError(
                    f"{_next(self.tensor_keys.episode_cost)!r} has shape {tuple(episode_cost.shape)}, "
                    f"expected one value per step and constraint like the cost ({cost.numel()} values)"
                )
            episode_cost = episode_cost.to(torch.float64).reshape(cost.shape)
            self._check_finite("episode cost", _next(self.tensor_keys.episode_cost), episode_cost)
        else:  # sum the cost of each finished episode within its row (episodes cut at row start are partial)
            episode_cost = torch.zeros_like(cost)
            running = torch.zeros_like(cost[:, 0])
            for t in range(cost.shape[1]):
                running = running + cost[:, t]
                episode_cost[:, t] = running
                running = torch.where(done[:, t, None], torch.zeros_like(running), running)
        n = int(done.sum())
        if n:
            steps = self._get(batch, "step_count", required=False)
            if steps is not None:
                if steps.numel() != done.numel():
                    raise ValueError(
                        f"{_next(self.tensor_keys.step_count)!r} has shape {tuple(steps.shape)}, "
                        f"expected one count per step like the done flags {tuple(done.shape)}"
                    )
                steps = steps.reshape(done.shape)
                self._finished_steps += float(steps[done].sum())
                self._finished_count += n
        return episode_cost[done], cost

    def _rate_estimate(self, cost: torch.Tensor) -> torch.Tensor:
        return cost.reshape(-1, self.num_constraints).mean(0) * self.horizon

    def estimate(self, batch: TensorDictBase) -> tuple[torch.Tensor, int, str]:
        """(J [k], number of finished episodes, estimate kind) of ``batch`` alone ([*, T] or flat
        [T]), whatever the window; it does not enter the window."""
        episodes, cost = self._episodes(batch)
        if episodes.shape[0]:
            return episodes.mean(0), episodes.shape[0], "episodes"
        return self._rate_estimate(cost), 0, "per_step_rate"

    def __call__(self, batch: TensorDictBase) -> ConstraintReport:
        episodes, cost = self._episodes(batch)
        n_batch = episodes.shape[0]
        j_batch = episodes.mean(0) if n_batch else self._rate_estimate(cost)
        self._window.append(episodes)
        pooled = torch.cat(list(self._window)) if len(self._window) > 1 else episodes
        n = pooled.shape[0]
        if n:
            j_cost, kind = pooled.mean(0), "episodes"
        else:
            j_cost, kind = j_batch, "per_step_rate"
        std_error = pooled.std(0, correction=1) / math.sqrt(n) if n >= 2 else torch.full_like(j_cost, math.nan)
        violation = j_cost - self.limits
        if self.z:
            margin = torch.where(torch.isfinite(std_error), self.z * std_error, torch.zeros_like(std_error))
            judged = violation - margin
        else:  # the point estimate decides (bit for bit the single-batch rule for window=1)
            judged = violation
        violated = judged > self.tolerance
        most = int(torch.where(violated, judged, torch.full_like(judged, -torch.inf)).argmax()) \
            if violated.any() else None
        report = ConstraintReport(j_cost.float(), self.limits.float(), violation.float(), violated, most, n, kind,
                                  std_error.float(), j_batch.float(), n_batch)
        self.history.append(report)
        return report

    # ------------------------------------------------------------------ TorchRL trainer hook API
    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        self(batch)
        return batch

    def register(self, trainer, name: str = "constraint_check"):
        trainer.register_op("batch_process", self.process_batch)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {
            "limits": self.limits.clone(),
            "tolerance": self.tolerance.clone(),
            "finished_steps": self._finished_steps,
            "finished_count": self._finished_count,
            "window": [episodes.clone() for episodes in self._window],
            "history": [{f.name: getattr(r, f.name) for f in fields(ConstraintReport)} for r in self.history],
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore the learned state: the window's per-episode costs, the episode lengths and the
        report history. The configuration (``cost_limits``, ``tolerance``, ``window``, ``z``) is the
        constructor's: the state dict's ``limits`` and ``tolerance`` record what the saved check used
        and only their number is checked, so a resumed run applies the settings it was built with
        (one owner: the config); the buffer keeps its last ``window`` batches. A state dict written
        before the window existed has none: the buffer starts empty."""
        if state_dict["limits"].shape != self.limits.shape:
            raise ValueError(
                f"checkpoint has {state_dict['limits'].numel()} constraints, this check has {self.num_constraints}"
            )
        self._finished_steps = float(state_dict["finished_steps"])
        self._finished_count = int(state_dict["finished_count"])
        k = self.num_constraints
        self._window.clear()
        for episodes in state_dict.get("window", []):
            self._window.append(torch.as_tensor(episodes, dtype=torch.float64).reshape(-1, k).clone())
        self.history.clear()
        for r in state_dict["history"]:
            self.history.append(ConstraintReport(**r))
