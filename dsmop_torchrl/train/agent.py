"""The one protocol every training algorithm follows, and the batch helpers the agents share.

An :class:`Agent` owns everything an algorithm learns besides the actor's weights it updates
(critics, losses, optimizers, multipliers, the constraint check, a replay buffer) and takes one
``update(batch)`` per collected batch; a recipe's epoch is then ``collect -> agent.update(batch) ->
log``, whatever the algorithm (``recipes/merge_dsmop.py``, ``recipes/merge_baselines.py``). The
agents: :class:`~dsmop_torchrl.train.dsmop.DSMOPAgent` (DSMOP-Drive and its two ablations),
:class:`~dsmop_torchrl.train.baselines.PPOAgent`, :class:`~dsmop_torchrl.train.baselines.TrustRegionAgent`
and :class:`~dsmop_torchrl.train.baselines.SACAgent`.

A checkpoint stores ``{"actor": actor.state_dict(), "agent": agent.state_dict()}``: loading both
into freshly built objects continues a run exactly (``tests/test_recipe.py``, ``tests/test_baselines.py``).
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Protocol, runtime_checkable

import torch
from tensordict import NestedKey, TensorDictBase
from torch import Tensor
from torchrl.objectives import SoftUpdate


@runtime_checkable
class Agent(Protocol):
    """What a recipe needs from an algorithm.

    - ``actor``: the policy the collector runs (a TorchRL ``ProbabilisticActor``); the agent updates
      its parameters in place, and its weights are checkpointed apart (``actor.pt``).
    - ``update(batch)``: one learning step on a batch ``[*B, T]`` that the current actor has just
      collected (time-ordered, with ``"next"`` entries); returns the epoch's metrics as a flat
      ``{name: float}`` dict (``critic/*``, ``policy/*``, ``constraint/*``, ...).
    - ``state_dict()`` / ``load_state_dict(state)``: the agent's learned state besides the actor
      (plain data, ``torch.save``-able); the settings stay the constructor's (the config owns them).
    """

    actor: torch.nn.Module

    def update(self, batch: TensorDictBase) -> dict[str, float]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: Mapping) -> None: ...


def standardize(x: Tensor, *, correction: int = 0, eps: float | None = None) -> Tensor:
    """Per column over the batch ``[*, k]``: mean 0, std 1.

    ``eps=None`` (the baselines): a constant column (std <= 1e-8) becomes 0, nothing to learn from it.
    ``eps`` given (DSMOP-Drive's ablation w/o DSR-MOPO): divide by ``std + eps``. ``correction``: the
    std's degrees-of-freedom correction (0: population std, 1: sample std).
    """
    flat = x.reshape(-1, x.shape[-1])
    std = flat.std(0, correction=correction)
    if eps is not None:
        return (x - flat.mean(0)) / (std + eps)
    return (x - flat.mean(0)) / torch.where(std > 1e-8, std, torch.ones_like(std))


def shuffled_passes(flat: TensorDictBase, size: int, passes: int, *,
                    equal: bool = True) -> Iterator[Iterator[TensorDictBase]]:
    """``passes`` shuffled passes over a flat batch; each pass an iterator of minibatches of at most ``size``.

    ``equal=True``: ``ceil(n / size)`` minibatches of (nearly) equal size, no tiny remainder (a
    minibatch of 1 has no std to normalise by). ``equal=False``: minibatches of exactly ``size`` and
    the remainder last (DSMOP-Drive's policy evaluation). One ``torch.randperm(n)`` per pass, drawn
    when the pass starts.
    """
    for chunks in shuffled_index_passes(flat.numel(), size, passes, equal=equal):
        yield (flat[idx] for idx in chunks)


def shuffled_index_passes(n: int, size: int, passes: int, *, equal: bool = True) -> Iterator[Sequence[Tensor]]:
    """The row indices of :func:`shuffled_passes`' minibatches of ``n`` rows: per pass, a list of index tensors."""
    for _ in range(passes):
        perm = torch.randperm(n)
        yield perm.tensor_split(math.ceil(n / size)) if equal else perm.split(min(size, n))


def loss_inputs(batch: TensorDictBase, keys: Iterable[NestedKey], losses: Iterable = ()) -> TensorDictBase:
    """The entries of ``batch`` that a minibatch loop's losses read: ``keys``, plus every validity mask
    the ``losses`` (TorchRL ``LossModule``) would look for (``_loss_mask_keys()``), where present.

    Indexing a TensorDict costs per entry, and a collected batch holds some 60 (observations, infos,
    objectives, ``"next"``, ...) where a loss reads 4-8; selecting them once before the minibatch
    loop makes each minibatch's indexing that much cheaper. The values the losses see are the same
    (a missing key fails in the loss as before: the selection is not strict). Mask keys are taken only
    where present: selecting an absent ``("collector", "mask")`` would leave an empty ``("collector",)``.
    """
    present = batch.keys(include_nested=True)
    masks = [k for loss in losses for k in loss._loss_mask_keys() if k in present]
    return batch.select(*dict.fromkeys([*keys, *masks]), strict=False)


def minibatches(flat: TensorDictBase, size: int, epochs: int) -> Iterator[TensorDictBase]:
    """``epochs`` shuffled passes over a flat batch, chained (:func:`shuffled_passes` with equal sizes)."""
    for one_pass in shuffled_passes(flat, size, epochs):
        yield from one_pass


def make_adam(params: Sequence[Tensor], lr: float) -> torch.optim.Adam:
    """Adam over ``params``: torch's fused kernel (each tensor updated in one C++ pass) where it runs,
    CPU or CUDA floating tensors, else the multi-tensor path (``foreach``; torch's default on the CPU is
    a Python loop over the tensors). Fused computes the same update as foreach in another order of
    float operations: the values differ in the last bits (docs/notebook/performance.md, "The update's
    optimizer and threads"). A checkpoint's optimizer state loads into either; its saved ``fused`` /
    ``foreach`` flags come with it, so a run resumed from a checkpoint written before this default
    goes on with the path it was trained with."""
    params = list(params)
    fused = bool(params) and all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params)
    return torch.optim.Adam(params, lr=lr, fused=True) if fused else torch.optim.Adam(params, lr=lr, foreach=True)


def optimizer_step(optimizer: torch.optim.Optimizer, loss: Tensor, params: Sequence[Tensor],
                   max_grad_norm: float | None) -> None:
    """zero_grad, backward, clip the gradients' global norm to ``max_grad_norm`` (if given), step."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if max_grad_norm:
        torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
    optimizer.step()


class LeafSoftUpdate(SoftUpdate):
    """TorchRL's ``SoftUpdate`` (``target <- eps target + (1 - eps) source``, the same ``lerp_``) as one
    ``torch._foreach_lerp_`` over the parameter tensors, paired once: its own step walks two TensorDicts
    per call, which costs more than the lerp on a critic's minibatch cadence."""

    def step(self) -> None:
        pairs = self.__dict__.get("_leaf_pairs")
        if pairs is None:
            sources, targets = [], []
            for key, source in self._sources.items(True, True):
                key = key if isinstance(key, tuple) else (key,)
                target = self._targets.get(("target_" + key[0], *key[1:]))
                if target.requires_grad:
                    raise RuntimeError("the target parameter is part of a graph.")
                sources.append(source)
                targets.append(target)
            pairs = self.__dict__["_leaf_pairs"] = (targets, sources)
        with torch.no_grad():
            torch._foreach_lerp_(pairs[0], pairs[1], 1 - self.eps)
