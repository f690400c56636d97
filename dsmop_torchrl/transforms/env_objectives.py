"""``EnvObjectives``: any env's step output -> the ``objectives`` [*, K] and ``cost`` [*, k] the DSMOP-Drive parts read.

Two conventions are covered, and may be mixed entry by entry:

* named info entries, Safety-Gymnasium's ``info["cost"]`` (or several cost keys), read into the step
  TensorDict by :meth:`EnvObjectives.info_reader` (TorchRL 0.15's default info reader calls ``.dtype``
  on every value and so crashes on the Python floats and bools such envs put in ``info``);
* columns of a vector reward, MO-Gymnasium's ``reward`` of shape ``[K]`` (TorchRL's ``GymEnv`` takes
  its shape from the env's ``reward_space``).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from dsmop_torchrl.transforms.info_reader import ScalarInfoReader

__all__ = ["EnvObjectives"]


def _entry(source) -> tuple[NestedKey, int | None]:
    """``(key, column)`` of one source: a key (a scalar entry), or ``(key, column)`` of a vector entry."""
    if isinstance(source, str):
        return source, None
    if isinstance(source, tuple) and len(source) == 2 and isinstance(source[1], int) and not isinstance(source[1], bool):
        if source[1] < 0:
            raise ValueError(f"the column of {source[0]!r} must be >= 0, got {source[1]}")
        return source[0], source[1]
    if isinstance(source, tuple) and source and all(isinstance(s, str) for s in source):
        return source, None  # a nested key
    raise ValueError(f"a source is a key (e.g. 'cost') or (key, column) (e.g. ('reward', 0)), got {source!r}")


def _affine(values, count: int, name: str, default: float) -> torch.Tensor:
    """One finite number per entry (a single number is broadcast)."""
    try:
        out = torch.full((count,), float(default)) if values is None else torch.as_tensor(values, dtype=torch.float32)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name} must be a number or {count} numbers, got {values!r}") from None
    if out.ndim == 0:
        out = out.expand(count).clone()
    if out.shape != (count,) or not bool(torch.isfinite(out).all()):
        raise ValueError(f"{name} must be a finite number or {count} finite numbers (one per entry), got {values!r}")
    return out


def _label(key: NestedKey, column: int | None) -> str:
    return f"{key!r}" if column is None else f"{key!r}[{column}]"


class EnvObjectives(Transform):
    """Writes ``"objectives"`` ``[*, K]`` and ``"cost"`` ``[*, k]`` from entries of any env's step output.

    Each output column comes from one *source* read under ``"next"`` (what the step produced): a key
    naming a scalar entry (``"cost"``: a Safety-Gymnasium info value, ``[*]`` or ``[*, 1]``), or
    ``(key, column)`` naming one column of a vector entry (``("reward", 0)``: MO-Gymnasium's vector
    reward ``[*, n]``). Each column is then ``value * scale + shift`` (per entry; ones and zeros by
    default), e.g. to bring objectives of different units to similar sizes. Like
    :class:`~dsmop_torchrl.transforms.MultiObjectiveReward`, both go into the reward spec (so
    ``RewardSum(in_keys=["reward", "objectives", "cost"])`` sums them per episode); ``"reward"`` is
    left as the env gives it, unless ``utility_weights`` is given: then ``"reward"`` becomes the
    ``[*, 1]`` weighted sum of the (scaled) objectives, the scalar a baseline learns.

    A missing source raises ``KeyError`` naming it, a source of the wrong shape ``ValueError``; the
    vector reward's width is also checked against the env's reward spec when the transform is appended.

    Args:
        objectives: the K >= 1 objective sources, in column order.
        costs: the k >= 1 cost sources, in column order (Safety-Gymnasium's ``("cost",)`` by default).
        objective_scale, objective_shift, cost_scale, cost_shift: the per-entry normalisation.
        utility_weights: K weights; if given, ``"reward"`` is replaced by ``objectives @ weights``.

    Example:
        >>> t = EnvObjectives(objectives=[("reward", 0), ("reward", 1)], costs=["cost"], cost_scale=2.0)
        >>> from tensordict import TensorDict
        >>> td = TensorDict(next=TensorDict(reward=torch.tensor([[1.0, 2.0]]), cost=torch.tensor([0.5]),
        ...                                 batch_size=[1]), batch_size=[1])
        >>> out = t._step(td, td["next"])
        >>> out["objectives"].tolist(), out["cost"].tolist()
        ([[1.0, 2.0]], [[1.0]])
    """

    def __init__(self, objectives: Sequence, costs: Sequence = ("cost",), *,
                 objective_scale=None, objective_shift=None, cost_scale=None, cost_shift=None,
                 utility_weights: Sequence[float] | None = None) -> None:
        for name, sources in (("objectives", objectives), ("costs", costs)):
            if isinstance(sources, (str, bytes)) or not isinstance(sources, Sequence) or len(sources) < 1:
                raise ValueError(f"{name} must be a non-empty list of sources (keys or (key, column)), got {sources!r}")
        self.objective_sources = [_entry(s) for s in objectives]
        self.cost_sources = [_entry(s) for s in costs]
        sources = self.objective_sources + self.cost_sources
        if len(set(sources)) != len(sources):
            raise ValueError(f"each source may feed one column only, got objectives={list(objectives)} costs={list(costs)}")
        num_objectives, num_costs = len(self.objective_sources), len(self.cost_sources)
        in_keys = list(dict.fromkeys(key for key, _ in sources))
        self.utility = utility_weights is not None
        super().__init__(in_keys=in_keys, out_keys=["objectives", "cost", *(["reward"] if self.utility else [])])
        self.register_buffer("objective_scale", _affine(objective_scale, num_objectives, "objective_scale", 1.0))
        self.register_buffer("objective_shift", _affine(objective_shift, num_objectives, "objective_shift", 0.0))
        self.register_buffer("cost_scale", _affine(cost_scale, num_costs, "cost_scale", 1.0))
        self.register_buffer("cost_shift", _affine(cost_shift, num_costs, "cost_shift", 0.0))
        if self.utility:
            self.register_buffer("utility_weights", _affine(utility_weights, num_objectives, "utility_weights", 1.0))

    @property
    def num_objectives(self) -> int:
        return len(self.objective_sources)

    @property
    def num_costs(self) -> int:
        return len(self.cost_sources)

    def info_reader(self, dtype: torch.dtype = torch.float32, extra: Sequence[str] = ()) -> ScalarInfoReader:
        """A :class:`~dsmop_torchrl.transforms.ScalarInfoReader` for the scalar sources other than
        ``"reward"`` (the info keys), plus ``extra`` keys: ``env.set_info_dict_reader(t.info_reader())``."""
        keys = [key for key, column in self.objective_sources + self.cost_sources if column is None and key != "reward"]
        return ScalarInfoReader({key: dtype for key in dict.fromkeys([*keys, *extra])})

    def _columns(self, next_tensordict: TensorDictBase, sources) -> torch.Tensor:
        batch = tuple(next_tensordict.batch_size)
        columns = []
        for key, column in sources:
            value = next_tensordict.get(key, None)
            if value is None:
                hint = " (an info key: read it with EnvObjectives.info_reader())" if column is None else ""
                raise KeyError(f"EnvObjectives needs the step entry {key!r} under 'next'{hint}; the step has "
                               f"{sorted(map(str, next_tensordict.keys()))}")
            shape = tuple(value.shape)
            if column is None:
                if shape not in (batch, (*batch, 1)):
                    raise ValueError(f"EnvObjectives: {key!r} has shape {list(shape)}, expected a scalar per step "
                                     f"{list(batch)} or {list(batch) + [1]}; name a column of a vector entry as ({key!r}, i)")
                columns.append(value.reshape(batch).to(torch.float32))
            else:
                if len(shape) != len(batch) + 1 or shape[:-1] != batch or column >= shape[-1]:
                    raise ValueError(f"EnvObjectives: {_label(key, column)} needs {key!r} of shape "
                                     f"{list(batch)} + [n > {column}], got {list(shape)}")
                columns.append(value[..., column].to(torch.float32))
        return torch.stack(columns, -1)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        objectives = self._columns(next_tensordict, self.objective_sources) * self.objective_scale + self.objective_shift
        cost = self._columns(next_tensordict, self.cost_sources) * self.cost_scale + self.cost_shift
        next_tensordict.set("objectives", objectives)
        next_tensordict.set("cost", cost)
        if self.utility:
            next_tensordict.set("reward", (objectives * self.utility_weights).sum(-1, keepdim=True))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # an info reader also reads the reset's info: a source named like an output (info "cost") is
        # no observation (transform_observation_spec), so it leaves the reset's output too
        present = [key for key in self.out_keys if key in tensordict_reset.keys()]
        return tensordict_reset.exclude(*present) if present else tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        # a source named like an output (Safety-Gymnasium's info "cost") is replaced by the output,
        # which lives in the reward spec: it stays no observation
        for key in self.out_keys:
            if key in observation_spec.keys(True):
                del observation_spec[key]
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        shape, device = reward_spec.shape, reward_spec.device
        for key, column in self.objective_sources + self.cost_sources:
            spec = reward_spec.get(key, None) if key == "reward" else None
            if spec is not None and column is not None and (spec.shape[len(shape):] == () or column >= spec.shape[-1]):
                raise ValueError(f"EnvObjectives: {_label(key, column)} is out of range for the env's reward spec "
                                 f"of shape {list(spec.shape)} (a vector reward needs a reward_space of shape [n])")
        reward_spec["objectives"] = Unbounded(shape=(*shape, self.num_objectives), dtype=torch.float32, device=device)
        reward_spec["cost"] = Unbounded(shape=(*shape, self.num_costs), dtype=torch.float32, device=device)
        if self.utility:
            reward_spec["reward"] = Unbounded(shape=(*shape, 1), dtype=torch.float32, device=device)
        return reward_spec
