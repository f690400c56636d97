"""MultiHeadValueLoss: the summed per-head MSE of Eq. 1-2 against targets from a lagged target value network.

The advantage estimators it calls (GAE with one lambda per head, its truncated-trace form) live in
:mod:`dsmop_torchrl.objectives.estimators`.
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from numbers import Real

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator

from dsmop_torchrl.keys import check_key_names as _check_key_names
from dsmop_torchrl.keys import next_key as _next
from dsmop_torchrl.objectives.estimators import per_head_gae, truncated_trace_gae
from dsmop_torchrl.objectives.finite import check_finite

DEFAULT_HEAD_NAMES = ("eff", "flow", "comf", "cost")


class MissingKeyError(KeyError):
    """KeyError whose message prints as written (KeyError's default str() is the repr of the message)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def _get_entry(loss: LossModule, tensordict: TensorDictBase, key: NestedKey, hint: str = "") -> torch.Tensor:
    value = tensordict.get(key, None)
    if value is None:
        present = sorted(str(k) for k in tensordict.keys(include_nested=True, leaves_only=True))
        raise MissingKeyError(
            f"{type(loss).__name__}: the input tensordict has no entry {key!r}{hint}. Present entries: {present}"
        )
    return value


def _loss_mask(loss: LossModule, tensordict: TensorDictBase, shape: torch.Size) -> torch.Tensor | None:
    """AND of the validity masks that ``loss.loss_mask_key`` names (TorchRL's padding masks), as ``shape`` bools."""
    mask = None
    for key in loss._loss_mask_keys():
        entry = tensordict.get(key, None)
        if entry is None:
            continue
        while entry.ndim > len(shape) and entry.shape[-1] == 1:
            entry = entry.squeeze(-1)
        if entry.dtype is not torch.bool or entry.shape != shape:
            raise ValueError(
                f"mask {key!r} must be a bool tensor of shape {tuple(shape)}[+1], got {entry.dtype} {tuple(entry.shape)}"
            )
        mask = entry if mask is None else mask & entry
    return mask


def bound_copy(owner: torch.nn.Module, slot: str, module: torch.nn.Module, params: TensorDictBase) -> torch.nn.Module:
    """A copy of ``module`` whose parameters and buffers are the very tensors of ``params`` (e.g. a loss's
    target parameters, which a ``SoftUpdate`` moves in place), kept in ``owner.__dict__[slot]`` (not a
    submodule: no state of its own) and made again when those tensors are replaced (a load that
    replaces them, a device move). Calling it is calling ``module`` under ``params.to_module``, without
    swapping the tensors in and out per call."""
    leaves = tuple(params.values(True, True))
    cached = owner.__dict__.get(slot)
    if cached is None or len(cached[0]) != len(leaves) or any(a is not b for a, b in zip(cached[0], leaves)):
        copied = copy.deepcopy(module)
        params.to_module(copied)
        cached = owner.__dict__[slot] = (leaves, copied)
    return cached[1]


def _network_heads(value_network: TensorDictModuleBase) -> int | None:
    """The number of heads the value network declares (``num_heads`` of its module), else ``None``."""
    heads = getattr(getattr(value_network, "module", value_network), "num_heads", None)
    return heads if isinstance(heads, int) else None


class MultiHeadValueLoss(LossModule):
    r"""Regression of a multi-head value network on per-head GAE targets (paper Eq. 1-2).

    The per-head reward is ``cat([("next","objectives"), ("next","cost")], -1) * reward_scale`` (H = K + k:
    K objectives, k costs; on the merge ramp K = 3, k = 1).
    :meth:`compute_advantage` runs TorchRL's :class:`~torchrl.objectives.value.GAE` on it with the
    *lagged target* parameters φ_targ and writes ``"advantage"`` Â and ``"value_target"``
    :math:`\hat R^i_t = \hat A^i_t + V_i(s_t; \phi_{targ})` ``[*, H]``. :meth:`forward` then returns
    ``loss_value`` :math:`= \sum_i \mathrm{mean}_t (V_i(s_t;\phi) - \hat R^i_t)^2` (Eq. 2) plus per-head
    diagnostics ``value_loss_<head>`` and ``explained_variance_<head>`` (detached, not losses). The value
    network's other outputs, e.g. the latent of ``make_value_module(latent_key="latent")``, are passed
    on in the result as they are (with their graph, not losses: :class:`~dsmop_torchrl.objectives.JEPALoss`
    reads that latent instead of encoding the observations again).

    The target params move only through a TorchRL updater: ``HardUpdate(loss, value_network_update_interval=N)``
    or ``SoftUpdate(loss, eps=...)`` (``eps`` is the weight kept on the target). After the K_v regression
    iterations, ``compute_advantage(td, use_target=False)`` recomputes the advantages with the refined
    online values V̄ for the policy update.

    Bootstrapping follows TorchRL: ``("next","terminated")`` zeroes the bootstrap value (true end of
    episode), ``("next","done")`` cuts the GAE recursion (end of trajectory, incl. truncation, where
    ``("next","observation")`` still holds the true next state and is bootstrapped). Both are broadcast to
    the H heads here. The batch must be time-ordered ``[*B, T]`` (time = dim named ``"time"``, else the last).
    Advantages are not standardised (TorchRL's ``average_gae`` would mix the heads, so it is refused).
    ``make_value_estimator(lmbda=[...])`` takes one λ per head (e.g. a shorter λ for a sparse cost
    whose critic is good): TorchRL's GAE takes one λ, so the recursion then runs once more with the
    per-head λ on the values the GAE computed (the values, the TD errors and the flags are the same).

    Keys follow TorchRL: relative, with ``"next"`` implied for what the step produced. ``objectives``,
    ``cost``, ``done`` and ``terminated`` are read at ``("next", key)``; ``state_value`` (the value
    network's output), ``advantage`` and ``value_target`` live at the root. Rename them with
    :meth:`set_keys`, e.g. ``set_keys(objectives="objectives_normalized")`` reads
    ``("next", "objectives_normalized")``; ``set_keys(state_value=...)`` is passed on to the GAE.

    Args:
        value_network: TensorDict module writing ``"state_value"`` ``[*, H]`` (e.g. ``make_value_module``).

    Keyword Args:
        head_names: one name per head, used for the diagnostic entries; its length is H and must
            match the value network's number of heads.
        reward_scale: per-head multiplier of the reward fed to GAE, shape ``[H]`` (raw r_eff is ~25 per
            step and would dominate the summed MSE). Defaults to ones.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import HardUpdate
        >>> from dsmop_torchrl.modules import make_value_module
        >>> loss = MultiHeadValueLoss(make_value_module(6, latent_dim=8, encoder_hidden=(16,)))
        >>> loss = loss.make_value_estimator(gamma=0.9, lmbda=0.95)
        >>> updater = HardUpdate(loss, value_network_update_interval=10)
        >>> n, t = 2, 5
        >>> td = TensorDict({"observation": torch.randn(n, t, 6), "next": {
        ...     "observation": torch.randn(n, t, 6), "objectives": torch.randn(n, t, 3),
        ...     "cost": torch.rand(n, t, 1), "done": torch.zeros(n, t, 1, dtype=torch.bool),
        ...     "terminated": torch.zeros(n, t, 1, dtype=torch.bool)}}, [n, t])
        >>> td = loss.compute_advantage(td)
        >>> td["advantage"].shape
        torch.Size([2, 5, 4])
        >>> out = loss(td)
        >>> out["loss_value"].backward()
        >>> updater.step()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read or written by the loss (TorchRL's: relative, ``"next"`` implied).

        Attributes:
            state_value: output of the value network, ``[*, H]``. Defaults to ``"state_value"``.
            advantage: per-head advantage written by :meth:`compute_advantage`. Defaults to ``"advantage"``.
            value_target: per-head regression target R̂, written by :meth:`compute_advantage` and read
                by :meth:`forward`. Defaults to ``"value_target"``.
            objectives: the K objectives ``[*, K]`` (the merge ramp's raw r_eff, r_flow, r_comf), read under
                ``"next"``. Defaults to ``"objectives"``.
            cost: safety costs ``[*, k]``, read under ``"next"``. Defaults to ``"cost"``.
            done: end of trajectory (termination or truncation) ``[*, 1]``, read under ``"next"``.
                Defaults to ``"done"``.
            terminated: end of episode, no bootstrap ``[*, 1]``, read under ``"next"``. Defaults to ``"terminated"``.
        """

        state_value: NestedKey = "state_value"
        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        objectives: NestedKey = "objectives"
        cost: NestedKey = "cost"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    #: the keys read at ``("next", key)``
    NEXT_KEYS = ("objectives", "cost", "done", "terminated")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.GAE
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.GAE,)

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        value_network: TensorDictModuleBase,
        *,
        head_names: Sequence[str] = DEFAULT_HEAD_NAMES,
        reward_scale: Sequence[float] | torch.Tensor | None = None,
    ):
        super().__init__()
        if not isinstance(value_network, TensorDictModuleBase):
            raise TypeError(
                "value_network must be a TensorDict module (e.g. make_value_module(...)), "
                f"got {type(value_network).__name__}"
            )
        self.head_names = tuple(head_names)
        if len(set(self.head_names)) != len(self.head_names) or not self.head_names:
            raise ValueError(f"head_names must be non-empty and unique, got {self.head_names}")
        num_heads = len(self.head_names)
        scale = torch.ones(num_heads) if reward_scale is None else torch.as_tensor(reward_scale, dtype=torch.float32)
        if scale.shape != (num_heads,):
            raise ValueError(
                f"reward_scale must have shape [{num_heads}] (one per head {self.head_names}), got {tuple(scale.shape)}"
            )
        heads = _network_heads(value_network)
        if heads is not None and heads != num_heads:
            raise ValueError(
                f"the value network has {heads} heads but head_names has {num_heads}: {self.head_names}; "
                "give one name per head"
            )
        self.convert_to_functional(value_network, "value_network", create_target_params=True)
        self.register_buffer("reward_scale", scale)

    @property
    def num_heads(self) -> int:
        return len(self.head_names)

    @property
    def in_keys(self) -> list[NestedKey]:
        obs = list(self.value_network.in_keys)
        k = self.tensor_keys
        return [*obs, *(_next(key) for key in obs), *(_next(getattr(k, name)) for name in self.NEXT_KEYS),
                k.value_target]

    @property
    def out_keys(self) -> list[str]:
        return [
            "loss_value",
            *(f"value_loss_{name}" for name in self.head_names),
            *(f"explained_variance_{name}" for name in self.head_names),
        ]

    def set_keys(self, **kwargs) -> None:
        """Renames tensordict keys (see ``_AcceptedKeys``); ``None`` restores a default."""
        _check_key_names(self, kwargs, self.NEXT_KEYS)
        super().set_keys(**kwargs)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # compute_advantage hands the estimator a private tensordict laid out with the estimator's
        # own key names for reward / done / terminated; the value network's output key, which the
        # estimator reads back, is passed on there (after checking the network writes it).
        pass

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams):
        """Builds the advantage estimator (GAE only; ``gamma``, ``lmbda`` and other GAE kwargs) and returns ``self``.

        ``lmbda`` is one number, or one per head (``[H]``, in the order of ``head_names``). Equal
        per-head values are the one-number estimator.
        """
        if hyperparams.get("average_gae"):
            raise ValueError("average_gae=True would standardise all heads together; standardise per head downstream")
        gamma = hyperparams.get("gamma")
        if gamma is not None and (isinstance(gamma, bool) or not isinstance(gamma, (Real, torch.Tensor))
                                  or not 0 < float(gamma) <= 1):  # nan fails the comparison too
            raise ValueError(f"gamma must be a discount in (0, 1], got {gamma!r}")
        head_lmbda = None
        lmbda = hyperparams.get("lmbda")
        if lmbda is not None and not isinstance(lmbda, Real) and not (isinstance(lmbda, torch.Tensor) and lmbda.ndim == 0):
            head_lmbda = self._per_head_lmbda(hyperparams["lmbda"])
            hyperparams["lmbda"] = float(head_lmbda[0])
            if bool((head_lmbda == head_lmbda[0]).all()):
                head_lmbda = None
        # a buffer, so a checkpoint carries it as it carries the GAE's own lmbda; absent for one λ,
        # so the state of such a loss is what it was before per-head λ existed
        self._buffers.pop("head_lmbda", None)
        if head_lmbda is not None:
            self.register_buffer("head_lmbda", head_lmbda)
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is not None:
            dispatch_value_estimator(self, value_type, supported=self.SUPPORTED_VALUE_ESTIMATORS, **hp)
        return self

    def _per_head_lmbda(self, lmbda) -> torch.Tensor:
        values = torch.as_tensor(lmbda, dtype=torch.float32)
        if values.shape != (self.num_heads,):
            raise ValueError(
                f"lmbda must be one number or one per head {self.head_names} (shape [{self.num_heads}]), "
                f"got shape {tuple(values.shape)}"
            )
        if not bool(((values >= 0) & (values <= 1)).all()):
            raise ValueError(f"lmbda must lie in [0, 1] for every head {self.head_names}, got {values.tolist()}")
        return values

    def head_reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The scaled per-head reward ``cat([objectives, cost], -1) * reward_scale`` ``[*, H]`` fed to GAE."""
        objectives_key, cost_key = _next(self.tensor_keys.objectives), _next(self.tensor_keys.cost)
        objectives = _get_entry(self, tensordict, objectives_key)
        cost = _get_entry(self, tensordict, cost_key)
        if objectives.ndim == 0 or objectives.shape[:-1] != cost.shape[:-1]:
            raise ValueError(
                f"{objectives_key!r} {tuple(objectives.shape)} and {cost_key!r} "
                f"{tuple(cost.shape)} must be [*, K] and [*, k] with the same leading dims "
                f"(K + k = {self.num_heads} heads: {self.head_names})"
            )
        reward = torch.cat([objectives, cost], dim=-1)
        if reward.shape[-1] != self.num_heads:
            raise ValueError(
                f"{objectives_key!r} {tuple(objectives.shape)} and {cost_key!r} "
                f"{tuple(cost.shape)} give {reward.shape[-1]} heads, "
                f"but head_names has {self.num_heads}: {self.head_names}"
            )
        return reward * self.reward_scale.to(reward.dtype)

    def _check_value_key(self) -> None:
        if self.tensor_keys.state_value not in self.value_network.out_keys:
            raise MissingKeyError(
                f"the value network writes {self.value_network.out_keys}, not the state_value key "
                f"{self.tensor_keys.state_value!r}; use set_keys(state_value=...)"
            )

    def _heads_message(self, value: torch.Tensor) -> str:
        heads = value.shape[-1] if value.ndim else 0
        return (
            f"the value network gives {heads} heads ({self.tensor_keys.state_value!r} {tuple(value.shape)}) "
            f"but head_names has {self.num_heads}: {self.head_names}"
        )

    @torch.no_grad()
    def compute_advantage(self, tensordict: TensorDictBase, *, use_target: bool = True,
                          log_ratio: torch.Tensor | None = None) -> TensorDictBase:
        """Writes per-head ``"advantage"`` and ``"value_target"`` ``[*, H]`` into ``tensordict`` in place; returns it.

        Args:
            tensordict: time-ordered batch ``[*B, T]`` (e.g. a collector batch).
            use_target: ``True`` (default) evaluates V with the lagged target params φ_targ (the
                regression target of Eq. 2); ``False`` uses the current online params (refined V̄).
            log_ratio: ``[*B, T]`` (or ``[*B, T, 1]``) ``log pi(a|s) - log mu(a|s)`` of a batch another
                policy ``mu`` collected: the advantages are then
                :func:`~dsmop_torchrl.objectives.estimators.truncated_trace_gae`'s (GAE with
                each trace cut by ``min(1, rho)``, the same gamma and per-head lambda), the targets
                ``advantage + V``. ``None`` (default): TorchRL's GAE of an on-policy batch.
        """
        estimator = self.value_estimator
        if getattr(estimator, "value_network", None) is None:
            raise ValueError("the value estimator must hold the value network (value_network=None is not supported)")
        if getattr(estimator, "average_gae", False):
            raise ValueError("average_gae=True would standardise all heads together; standardise per head downstream")
        reward = self.head_reward(tensordict)
        flags = {}
        for name in ("done", "terminated"):
            key = _next(getattr(self.tensor_keys, name))
            flag = _get_entry(self, tensordict, key)
            if flag.shape == reward.shape[:-1]:
                flag = flag.unsqueeze(-1)
            if flag.shape[:-1] != reward.shape[:-1] or flag.shape[-1] not in (1, self.num_heads):
                raise ValueError(f"{key!r} has shape {tuple(flag.shape)}, expected {tuple(reward.shape[:-1])} + [1]")
            # TorchRL's GAE needs done/terminated of the reward's shape for a vector reward
            flags[name] = flag.bool().expand(reward.shape)
        self._check_value_key()
        obs_keys = list(self.value_network.in_keys)
        for key in (*obs_keys, *(_next(k) for k in obs_keys)):
            _get_entry(self, tensordict, key)
        # A private view: GAE writes value and reward entries there, not into the user's batch
        # (which would otherwise get the target values under "state_value").
        work = tensordict.select(*obs_keys, *(_next(k) for k in obs_keys))
        keys = estimator.tensor_keys
        work.set(_next(keys.reward), reward)
        work.set(_next(keys.done), flags["done"])
        work.set(_next(keys.terminated), flags["terminated"])
        params = (self.target_value_network_params if use_target else self.value_network_params).detach()
        if log_ratio is not None:
            return self._off_policy_advantage(tensordict, work, params, reward, flags, log_ratio)
        if keys.value != self.tensor_keys.state_value:  # set_keys(state_value=...) reaches the GAE
            estimator.set_keys(value=self.tensor_keys.state_value)
            keys = estimator.tensor_keys
        head_lmbda = self._buffers.get("head_lmbda")
        network = self.network_call(target=use_target, direct_only=True)
        if network is not None:
            # V(s_t) and V(s_{t+1}) in one call of the network on both observations (GAE's own
            # evaluation vmaps the network over the two, one batched matmul per layer: the same
            # values up to float rounding, at about twice the cost), then GAE without a network
            work = estimator._sanitize_next_obs_nan(work, obs_keys)  # NaN next observations, as GAE's call does
            rows = work.shape[0]
            both = network(*(torch.cat([work.get(k), work.get(_next(k))]) for k in obs_keys))[self.tensor_keys.state_value]
            if both.shape != (2 * rows, *reward.shape[1:]):
                raise ValueError(self._heads_message(both))
            work.set(keys.value, both[:rows])
            work.set(_next(keys.value), both[rows:])
            if head_lmbda is None:  # with per-head lambdas the recursion below is the only one
                without_network = copy.copy(estimator)
                without_network.__dict__["value_network"] = None  # GAE reads the values from the batch
                without_network(work)
        else:
            try:
                estimator(work, params=params, target_params=params)
            except RuntimeError:
                value = work.get(keys.value, None)
                if value is not None and value.shape[-1:] != (self.num_heads,):
                    raise ValueError(self._heads_message(value)) from None
                raise
        advantage, value_target = work.get(keys.advantage, None), work.get(keys.value_target, None)
        if head_lmbda is not None:
            names = list(work.names)
            time_dim = names.index("time") if "time" in names else work.ndim - 1
            advantage, value_target = per_head_gae(
                estimator.gamma, head_lmbda, work.get(keys.value), work.get(_next(keys.value)), reward,
                flags["done"], flags["terminated"], time_dim=time_dim,
            )
        tensordict.set(self.tensor_keys.advantage, advantage)
        tensordict.set(self.tensor_keys.value_target, value_target)
        return tensordict

    def _off_policy_advantage(self, tensordict, work, params, reward, flags, log_ratio) -> TensorDictBase:
        """``compute_advantage(log_ratio=...)``: V on both observations, then
        :func:`~dsmop_torchrl.objectives.estimators.truncated_trace_gae`."""
        if log_ratio.shape == reward.shape[:-1] + (1,):
            log_ratio = log_ratio.squeeze(-1)
        if log_ratio.shape != reward.shape[:-1]:
            raise ValueError(f"log_ratio has shape {tuple(log_ratio.shape)}, expected the batch's "
                             f"{tuple(reward.shape[:-1])} [+ 1]")
        names = list(work.names)
        time_dim = (names.index("time") if "time" in names else work.ndim - 1) - work.ndim - 1  # as a [*, T, H] dim
        obs_keys = list(self.value_network.in_keys)
        values = []
        with params.to_module(self.value_network):
            for keys in (obs_keys, [_next(k) for k in obs_keys]):
                td = work.select(*keys)
                if keys is not obs_keys:  # the next observations under the network's own in-keys
                    td = td.get("next")
                value = _get_entry(self, self.value_network(td.copy()), self.tensor_keys.state_value)
                if value.shape != reward.shape:
                    raise ValueError(self._heads_message(value))
                values.append(value)
        lmbda = self._buffers.get("head_lmbda")
        lmbda = self.value_estimator.lmbda if lmbda is None else lmbda
        advantage = truncated_trace_gae(
            float(self.value_estimator.gamma), lmbda, values[0], values[1], reward, flags["done"],
            flags["terminated"], log_ratio, time_dim=time_dim)
        tensordict.set(self.tensor_keys.advantage, advantage)
        tensordict.set(self.tensor_keys.value_target, advantage + values[0])
        return tensordict

    def network_call(self, *, target: bool = False, direct_only: bool = False):
        """The value network as a function of tensors, one per ``value_network.in_keys``, returning
        ``{out_key: tensor}`` (``state_value`` ``[*, H]`` and any other output, e.g. the latent); the
        online network (with its graph), or with ``target=True`` the lagged target (no graph). For a
        loop over minibatches, resolve it once: it stays valid while the parameters are the same tensors.

        Where the network is a plain TensorDict module (as ``make_value_module`` builds it), a module
        is called on the tensors directly: the online network's own (``convert_to_functional`` leaves
        it holding exactly ``value_network_params``), or a copy bound to the target's tensors; the
        same operations as the TensorDict call, without building a TensorDict and swapping the
        parameters in per call. Else the TensorDict call under the parameters (``None`` with
        ``direct_only``).
        """
        net, out_keys = self.value_network, list(self.value_network.out_keys)
        module = self._direct_value_module(target)
        if module is not None:
            def direct(*observations: torch.Tensor) -> dict:
                out = module(*observations)
                return dict(zip(out_keys, out if isinstance(out, tuple) else (out,)))
            return direct
        if direct_only:
            return None
        params = self.target_value_network_params if target else self.value_network_params

        def through_tensordict(*observations: torch.Tensor) -> dict:
            td = TensorDict(dict(zip(net.in_keys, observations)), batch_size=observations[0].shape[:1])
            with params.to_module(net):
                out = net(td)
            return {key: out.get(key) for key in out_keys}
        return through_tensordict

    def _direct_value_module(self, target: bool = False) -> torch.nn.Module | None:
        """The module :meth:`network_call` calls on tensors, else ``None``: for a plain ``TensorDictModule``
        (no other wrapper), its ``module`` where its parameters and buffers are exactly the online
        parameters' tensors; for the target, the module of a copy bound to the target's tensors."""
        net = self.value_network
        if (type(net).forward is not TensorDictModule.forward or type(net)._call_module is not TensorDictModule._call_module
                or getattr(net, "_kwargs", None) is not None or not isinstance(getattr(net, "module", None), torch.nn.Module)):
            return None
        if target:
            return bound_copy(self, "_target_value_copy", net, self.target_value_network_params).module
        leaves = tuple(self.value_network_params.values(True, True))
        own = {id(t) for t in (*net.parameters(), *net.buffers())}
        return net.module if own == {id(t) for t in leaves} and len(own) == len(leaves) else None

    def head_losses(self, value: torch.Tensor, target: torch.Tensor,
                    mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Eq. 2 per head: ``mean_t (V_i(s_t) - R_i)^2`` ``[H]`` over the rows ``mask`` keeps (all for ``None``),
        with those rows of ``value`` and of the detached ``target`` ``[n, H]``. :meth:`forward`'s loss, and
        the loss of :class:`~dsmop_torchrl.train.dsmop.DSMOPAgent`'s minibatch loop, which calls it on tensors."""
        if value.shape[-1:] != (self.num_heads,):
            raise ValueError(self._heads_message(value))
        if value.shape != target.shape:
            raise ValueError(
                f"{self.tensor_keys.state_value!r} {tuple(value.shape)} and {self.tensor_keys.value_target!r} "
                f"{tuple(target.shape)} must both be [*, {self.num_heads}] (heads {self.head_names})"
            )
        target = target.detach()
        if mask is None:
            value_rows, target_rows = value.reshape(-1, self.num_heads), target.reshape(-1, self.num_heads)
        else:
            value_rows, target_rows = value[mask], target[mask]
        count = max(value_rows.shape[0], 1)
        per_head = (value_rows - target_rows).pow(2).sum(0) / count  # Eq. 2, mean over samples per head
        return per_head, value_rows, target_rows

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        target = _get_entry(self, tensordict, self.tensor_keys.value_target, " (call compute_advantage(td) first)")
        self._check_value_key()
        obs_keys = list(self.value_network.in_keys)
        for key in obs_keys:
            _get_entry(self, tensordict, key)
        check_finite(self, {self.tensor_keys.value_target: target, **{k: tensordict.get(k) for k in obs_keys}})
        with self.value_network_params.to_module(self.value_network):
            out = self.value_network(tensordict.select(*obs_keys))
        value = _get_entry(self, out, self.tensor_keys.state_value)
        if value.shape[-1:] != (self.num_heads,):
            raise ValueError(self._heads_message(value))
        mask = _loss_mask(self, tensordict, value.shape[:-1])
        per_head, value_rows, target_rows = self.head_losses(value, target, mask)
        with torch.no_grad():
            # 1 - Var[R̂ - V] / Var[R̂] per head (nan when a head's target is constant)
            explained = 1 - (target_rows - value_rows).var(0, unbiased=False) / target_rows.var(0, unbiased=False)
        result = {"loss_value": per_head.sum()}
        for i, name in enumerate(self.head_names):
            result[f"value_loss_{name}"] = per_head[i].detach()
        for i, name in enumerate(self.head_names):
            result[f"explained_variance_{name}"] = explained[i]
        result = TensorDict(result, batch_size=[])
        for key in self.value_network.out_keys:  # e.g. the shared latent: passed on, not a loss
            if key != self.tensor_keys.state_value:
                result.set(key, out.get(key))
        return result
