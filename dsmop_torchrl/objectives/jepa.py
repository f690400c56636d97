"""JEPALoss: DC-JEPA action-conditioned latent prediction against an EMA target encoder (Eq. 15-18)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from dsmop_torchrl.keys import check_key_names as _check_key_names
from dsmop_torchrl.keys import next_key as _next
from dsmop_torchrl.objectives.finite import check_finite
from dsmop_torchrl.objectives.value import _get_entry, _loss_mask, bound_copy


def _resolve_encoder(encoder: nn.Module) -> nn.Module:
    """The encoder itself, or the ``.encoder`` of a MultiHeadValue or of the TensorDict module wrapping one."""
    inner = encoder.module if isinstance(encoder, TensorDictModuleBase) and hasattr(encoder, "module") else encoder
    return getattr(inner, "encoder", inner)


class JEPALoss(LossModule):
    r"""DC-JEPA self-supervised loss (paper Eq. 15-17), weighted for the joint objective of Eq. 18.

    * Eq. 15: :math:`\hat z_{t+1} = h([\varphi(s_t), \varphi_a(a_t)])` with the *online* encoder φ.
    * :math:`z^-_{t+1} = \varphi^-(s_{t+1})`, the EMA target encoder, without gradient.
    * Eq. 17: per transition :math:`e_t = \| \hat z/(\|\hat z\|_2+\epsilon) - z^-/(\|z^-\|_2+\epsilon) \|_2^2`,
      :math:`L_{JEPA} = \sum_t (1-d_t) e_t / \sum_t (1-d_t)`: the mean over the **non-terminal** transitions
      (the paper computes the loss "only on non-terminal transitions"; dividing by their count keeps
      the loss scale independent of how many crashes a batch holds; a batch with none gives 0).
    * ``loss_jepa`` :math:`= \lambda_{JEPA} L_{JEPA}`, so summing the ``loss_*`` entries of this loss and
      :class:`~dsmop_torchrl.objectives.value.MultiHeadValueLoss` gives Eq. 18's
      :math:`L = L_V + \lambda_{JEPA} L_{JEPA}`. ``jepa_error`` is the unweighted :math:`L_{JEPA}` (diagnostic).

    :math:`d_t` is ``("next","terminated")``, not ``done``: in a TorchRL collector batch
    ``("next","observation")`` of a truncated step is still the true successor state (the reset
    observation goes to the root of the following step), so a truncation is ordinary dynamics and is
    kept; a termination (crash) carries the non-dynamic effects the paper excludes. If a batch's next
    observation at truncations is a reset observation, use ``set_keys(terminated="done")``.
    TorchRL padding masks (``loss_mask_key``, e.g. ``("collector","mask")``) are excluded as well.

    Keys follow TorchRL: relative, with ``"next"`` implied. ``observation`` is read at the root (s_t)
    and at ``("next", observation)`` (s_{t+1}); ``terminated`` at ``("next", terminated)``; ``action``
    at the root. Rename them with :meth:`set_keys`.

    The online encoder is the value network's shared encoder (the same module and Parameter objects,
    so both losses train one representation). The target encoder φ⁻ is a parameter copy created here;
    move it with TorchRL's updater: ``SoftUpdate(jepa_loss, eps=tau)`` does
    :math:`\varphi^- \leftarrow \tau\varphi^- + (1-\tau)\varphi` (Eq. 16; SoftUpdate's ``eps`` is the paper's τ).

    Args:
        encoder: the online encoder φ, or a ``MultiHeadValue`` / its TensorDict module (its ``.encoder`` is used).
        action_encoder: φ_a, e.g. :class:`~dsmop_torchrl.modules.ActionEncoder`.
        predictor: h, called as ``predictor(z, u)``, e.g. :class:`~dsmop_torchrl.modules.LatentPredictor`.

    Keyword Args:
        jepa_coeff: λ_JEPA of Eq. 18. Defaults to 1.0.
        eps: ε of Eq. 17. Defaults to 1e-6.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from dsmop_torchrl.modules import ActionEncoder, LatentPredictor, make_value_module
        >>> value_module = make_value_module(6, latent_dim=8, encoder_hidden=(16,))
        >>> loss = JEPALoss(value_module, ActionEncoder(5, 4), LatentPredictor(8, 4), jepa_coeff=0.5)
        >>> ema = SoftUpdate(loss, eps=0.99)  # tau = 0.99
        >>> td = TensorDict({"observation": torch.randn(10, 6), "action": torch.eye(5)[torch.randint(5, (10,))],
        ...     "next": {"observation": torch.randn(10, 6), "terminated": torch.zeros(10, 1, dtype=torch.bool)}}, [10])
        >>> out = loss(td)
        >>> out["loss_jepa"].backward()
        >>> ema.step()
        >>> # joint optimiser with a MultiHeadValueLoss: the shared encoder appears in both, deduplicate
        >>> # params = list(dict.fromkeys([*value_loss.parameters(), *loss.parameters()]))
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss (TorchRL's: relative, ``"next"`` implied).

        Attributes:
            observation: s_t at the root, s_{t+1} under ``"next"``. Defaults to ``"observation"``.
            action: a_t, one-hot or continuous vector. Defaults to ``"action"``.
            terminated: d_t of Eq. 17 ``[*, 1]`` bool, read under ``"next"``. Defaults to ``"terminated"``.
            latent: the online latent z_t = φ(s_t) ``[*, latent_dim]``, optional. Where the input holds
                it (with its graph to the encoder, e.g. the value network of
                ``make_value_module(latent_key="latent")`` just computed it in the joint loss of Eq. 18),
                Eq. 15 uses it instead of encoding s_t again. Defaults to ``"latent"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        terminated: NestedKey = "terminated"
        latent: NestedKey = "latent"

    #: the keys read at ``("next", key)`` (``observation`` at both the root and ``"next"``)
    NEXT_KEYS = ("observation", "terminated")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_jepa", "jepa_error"]
    _schedulable_buffers = frozenset({"jepa_coeff"})

    encoder: nn.Module
    encoder_params: TensorDictParams
    target_encoder_params: TensorDictParams

    def __init__(
        self,
        encoder: nn.Module,
        action_encoder: nn.Module,
        predictor: nn.Module,
        *,
        jepa_coeff: float = 1.0,
        eps: float = 1e-6,
    ):
        super().__init__()
        if jepa_coeff < 0 or eps < 0:
            raise ValueError(f"jepa_coeff and eps must be >= 0, got {jepa_coeff} and {eps}")
        self.convert_to_functional(_resolve_encoder(encoder), "encoder", create_target_params=True)
        self.action_encoder = action_encoder
        self.predictor = predictor
        self.register_coeff_buffer("jepa_coeff", float(jepa_coeff))
        self.eps = eps

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.observation, _next(k.observation), k.action, _next(k.terminated)]

    def set_keys(self, **kwargs) -> None:
        """Renames tensordict keys (see ``_AcceptedKeys``); ``None`` restores a default."""
        _check_key_names(self, kwargs, self.NEXT_KEYS)
        super().set_keys(**kwargs)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _normalize(self, z: torch.Tensor) -> torch.Tensor:
        return z / (z.norm(dim=-1, keepdim=True) + self.eps)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        observation = _get_entry(self, tensordict, k.observation)
        next_observation = _get_entry(self, tensordict, _next(k.observation))
        action = _get_entry(self, tensordict, k.action)
        terminated_key = _next(k.terminated)
        terminated = _get_entry(self, tensordict, terminated_key)
        check_finite(self, {k.observation: observation, _next(k.observation): next_observation, k.action: action})
        z = tensordict.get(k.latent, None)
        if z is None:
            z = self.online_latent(observation)
        elif z.shape[:-1] != action.shape[:-1]:
            raise ValueError(f"{k.latent!r} has shape {tuple(z.shape)}, expected {tuple(action.shape[:-1])} + [latent_dim]")
        elif torch.is_grad_enabled() and not z.requires_grad:
            raise ValueError(f"{k.latent!r} holds no graph to the online encoder: Eq. 15's gradient would not reach it "
                             "(leave the key out to encode the observation here)")
        padding = _loss_mask(self, tensordict, action.shape[:-1])
        jepa_error = self.prediction_error(z, next_observation, action, terminated, padding, terminated_key)
        return TensorDict({"loss_jepa": self.jepa_coeff * jepa_error, "jepa_error": jepa_error.detach()}, batch_size=[])

    def online_latent(self, observation: torch.Tensor) -> torch.Tensor:
        """z_t = phi(s_t), the online encoder under ``encoder_params`` (Eq. 15's input where no latent is given)."""
        with self.encoder_params.to_module(self.encoder):
            return self.encoder(observation)

    def prediction_error(self, z: torch.Tensor, next_observation: torch.Tensor, action: torch.Tensor,
                         terminated: torch.Tensor, padding: torch.Tensor | None = None,
                         terminated_key: NestedKey = ("next", "terminated"), *,
                         target_encoder: nn.Module | None = None) -> torch.Tensor:
        """Eq. 15-17 on tensors: :math:`L_{JEPA}` (unweighted) of the online latent ``z`` (with its graph),
        against the target encoder on ``next_observation``; ``padding`` (bools of the batch's shape)
        excludes rows as the terminations do. :meth:`forward`'s loss, and the loss of
        :class:`~dsmop_torchrl.train.dsmop.DSMOPAgent`'s minibatch loop, which calls it on tensors
        (with ``target_encoder``, :meth:`target_encoder` resolved once for the loop)."""
        with torch.no_grad():
            z_next_target = (self.target_encoder() if target_encoder is None else target_encoder)(next_observation)
        z_next_pred = self.predictor(z, self.action_encoder(action))  # Eq. 15
        error = (self._normalize(z_next_pred) - self._normalize(z_next_target)).pow(2).sum(-1)  # Eq. 17 per t
        shape = error.shape
        if terminated.shape == shape + (1,):
            terminated = terminated.squeeze(-1)
        if terminated.shape != shape:
            raise ValueError(f"{terminated_key!r} has shape {tuple(terminated.shape)}, expected {tuple(shape)} + [1]")
        keep = ~terminated.bool()
        if padding is not None:
            keep = keep & padding
        # where, not multiply: a masked transition must not leak nan/inf into the loss or its gradient
        return torch.where(keep, error, torch.zeros_like(error)).sum() / keep.sum().clamp_min(1)

    def target_encoder(self) -> nn.Module:
        """The encoder evaluating the target parameters phi^-: a copy of the online encoder whose tensors
        are ``target_encoder_params``' own (the EMA moves them in place), made again when those tensors
        are replaced (a load, a device move). Swapping the parameters into the online encoder for each
        call (``to_module``) costs more than the call itself on a minibatch."""
        return bound_copy(self, "_target_copy", self.encoder, self.target_encoder_params)
