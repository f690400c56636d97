"""Networks of DSMOP-Drive: shared state encoder, multi-head value, actors, DC-JEPA action encoder and predictor.

Observations are highway-env Kinematics features ``[*, V, F]``; every network also accepts the
flattened ``[*, V*F]`` form. The critic-side encoder (:class:`SharedStateEncoder`, Φ in Eq. 1 and
φ in Eq. 15) is shared between :class:`MultiHeadValue` and :class:`~dsmop_torchrl.objectives.jepa.JEPALoss`;
the actors built by :func:`make_actor` have their own trunk (policy and critic are separate networks).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Categorical, OneHot, TensorSpec, Unbounded
from torchrl.modules import IndependentNormal, OneHotCategorical, ProbabilisticActor, ValueOperator
from tensordict.nn.distributions import AddStateIndependentNormalScale


#: the most weights one layer may hold: 2**31 float32 (8 GiB), far above any network of this package,
#: so that a width of 1e12 is refused by name instead of failing inside the allocator
MAX_LAYER_WEIGHTS = 2**31


def check_layer_sizes(in_features: int, hidden: Sequence[int], out_features: int, where: str = "network") -> None:
    """Every width a positive int and every layer ``in x out`` at most :data:`MAX_LAYER_WEIGHTS`
    weights; ``ValueError`` naming ``where``, the widths and the layer otherwise.

    >>> check_layer_sizes(35, [256, 256], 5)
    >>> check_layer_sizes(35, [10**12], 5, where="actor")
    Traceback (most recent call last):
    ...
    ValueError: actor: layer 1 (35 -> 1000000000000) would hold 35,000,000,000,000 weights (130385 GiB of float32), more than 2,147,483,648; widths [35, 1000000000000, 5]
    """
    if isinstance(hidden, (str, bytes)) or not isinstance(hidden, Sequence):
        raise ValueError(f"{where}: hidden widths must be a list of ints, got {hidden!r}")
    widths = [in_features, *hidden, out_features]
    for w in widths:
        if isinstance(w, bool) or not isinstance(w, int) or w < 1:
            raise ValueError(f"{where}: every width must be an int >= 1, got {w!r} in {widths}")
    for i, (a, b) in enumerate(zip(widths, widths[1:]), start=1):
        if a * b > MAX_LAYER_WEIGHTS:
            raise ValueError(f"{where}: layer {i} ({a} -> {b}) would hold {a * b:,} weights "
                             f"({a * b * 4 / 2**30:.0f} GiB of float32), more than {MAX_LAYER_WEIGHTS:,}; widths {widths}")


def _mlp(
    in_features: int,
    out_features: int,
    hidden: Sequence[int],
    activation: type[nn.Module],
    layer_norm: bool = False,
) -> nn.Sequential:
    """Linear -> [LayerNorm] -> activation for each hidden width, then a final Linear (no activation)."""
    check_layer_sizes(in_features, list(hidden), out_features, where=f"MLP {in_features} -> {out_features}")
    layers: list[nn.Module] = []
    width = in_features
    for size in hidden:
        layers.append(nn.Linear(width, size))
        if layer_norm:
            layers.append(nn.LayerNorm(size))
        layers.append(activation())
        width = size
    layers.append(nn.Linear(width, out_features))
    return nn.Sequential(*layers)


class ObservationFlatten(nn.Module):
    """Flattens ``[*, *obs_shape]`` observations to ``[*, prod(obs_shape)]``; flat input passes through.

    Examples:
        >>> flat = ObservationFlatten((7, 5))
        >>> flat(torch.zeros(3, 7, 5)).shape, flat(torch.zeros(3, 35)).shape
        (torch.Size([3, 35]), torch.Size([3, 35]))
    """

    def __init__(self, obs_shape: int | Sequence[int]):
        super().__init__()
        self.obs_shape = torch.Size([obs_shape] if isinstance(obs_shape, int) else obs_shape)
        if len(self.obs_shape) == 0 or any(d <= 0 for d in self.obs_shape):
            raise ValueError(f"obs_shape must be a non-empty shape of positive sizes, got {tuple(self.obs_shape)}")
        self.in_features = math.prod(self.obs_shape)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        n = len(self.obs_shape)
        if observation.ndim >= n and observation.shape[observation.ndim - n :] == self.obs_shape:
            return observation.flatten(-n) if n > 1 else observation
        if observation.ndim >= 1 and observation.shape[-1] == self.in_features:
            return observation
        raise ValueError(
            f"observation of shape {tuple(observation.shape)} matches neither "
            f"[*, {', '.join(map(str, self.obs_shape))}] "
            f"nor the flat [*, {self.in_features}] this network was built for"
        )


class SharedStateEncoder(nn.Module):
    """State encoder Φ (Eq. 1), also the online DC-JEPA encoder φ (Eq. 15): flattened observation -> latent z.

    Args:
        obs_shape: per-sample observation shape, e.g. ``(7, 5)`` (``[V, F]``) or ``35``.
        latent_dim: size of z.
        hidden: widths of the hidden layers.
        activation: activation class; ELU by default (non-saturating, smooth).
        layer_norm: LayerNorm after every hidden Linear (keeps the scale of the shared features stable
            while two losses pull on them).

    Examples:
        >>> enc = SharedStateEncoder((7, 5), latent_dim=16, hidden=(32,))
        >>> enc(torch.randn(4, 7, 5)).shape
        torch.Size([4, 16])
    """

    def __init__(
        self,
        obs_shape: int | Sequence[int],
        latent_dim: int = 128,
        hidden: Sequence[int] = (256, 256),
        activation: type[nn.Module] = nn.ELU,
        layer_norm: bool = True,
    ):
        super().__init__()
        self.flatten = ObservationFlatten(obs_shape)
        self.latent_dim = latent_dim
        self.net = _mlp(self.flatten.in_features, latent_dim, hidden, activation, layer_norm)

    @property
    def obs_shape(self) -> torch.Size:
        return self.flatten.obs_shape

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.net(self.flatten(observation))


class MultiHeadValue(nn.Module):
    """Multi-head value network V(s; φ) = [V_1(s), ..., V_H(s)] on a shared encoder Φ (Eq. 1).

    Each head is an independent small MLP on z = Φ(s), so a head's gradient reaches only its own
    parameters and the shared encoder.

    Args:
        encoder: the shared encoder; must expose ``latent_dim`` unless ``latent_dim`` is given.
        num_heads: H, e.g. 4 = (eff, flow, comf, cost).
        head_hidden: hidden widths of each head.
        activation: activation class of the heads.
        latent_dim: input size of the heads, defaults to ``encoder.latent_dim``.
        return_latent: return ``(values, z)``, the latent beside the values, e.g. for
            :class:`~dsmop_torchrl.objectives.jepa.JEPALoss` to reuse (``make_value_module(latent_key=...)``).

    Examples:
        >>> value = MultiHeadValue(SharedStateEncoder((7, 5), latent_dim=16, hidden=(32,)), num_heads=4)
        >>> value(torch.randn(3, 7, 5)).shape
        torch.Size([3, 4])
    """

    def __init__(
        self,
        encoder: nn.Module,
        num_heads: int = 4,
        head_hidden: Sequence[int] = (64,),
        activation: type[nn.Module] = nn.ELU,
        latent_dim: int | None = None,
        return_latent: bool = False,
    ):
        super().__init__()
        self.return_latent = bool(return_latent)
        latent_dim = latent_dim if latent_dim is not None else getattr(encoder, "latent_dim", None)
        if latent_dim is None:
            raise ValueError("latent_dim is required when the encoder has no `latent_dim` attribute")
        if isinstance(num_heads, bool) or not isinstance(num_heads, int) or not 1 <= num_heads <= 1024:
            raise ValueError(f"num_heads must be an int in [1, 1024], got {num_heads!r}")
        self.encoder = encoder
        self.heads = nn.ModuleList(_mlp(latent_dim, 1, head_hidden, activation) for _ in range(num_heads))

    @property
    def num_heads(self) -> int:
        return len(self.heads)

    def forward(self, observation: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        z = self.encoder(observation)
        values = torch.cat([head(z) for head in self.heads], dim=-1)
        return (values, z) if self.return_latent else values


def make_value_module(
    obs_shape: int | Sequence[int],
    *,
    num_heads: int = 4,
    latent_dim: int = 128,
    encoder_hidden: Sequence[int] = (256, 256),
    head_hidden: Sequence[int] = (64,),
    activation: type[nn.Module] = nn.ELU,
    layer_norm: bool = True,
    in_key: str = "observation",
    out_key: str = "state_value",
    latent_key: str | None = None,
) -> ValueOperator:
    """A :class:`MultiHeadValue` wrapped as a TensorDict module reading ``in_key``, writing ``out_key`` ``[*, H]``.

    The shared encoder is ``value_module.module.encoder`` (pass it, or the module, to ``JEPALoss``).
    ``latent_key``: also write the encoder's latent z there (TorchRL's ``ActorValueOperator`` writes
    its shared ``"hidden"`` alike), so that ``JEPALoss`` reads z instead of encoding the observation
    a second time (DSMOP-Drive's joint loss of Eq. 18: one encoder pass per minibatch step less).

    Examples:
        >>> from tensordict import TensorDict
        >>> value_module = make_value_module((7, 5), latent_dim=16, encoder_hidden=(32,))
        >>> value_module(TensorDict(observation=torch.randn(2, 7, 5), batch_size=[2]))["state_value"].shape
        torch.Size([2, 4])
    """
    encoder = SharedStateEncoder(obs_shape, latent_dim, encoder_hidden, activation, layer_norm)
    value = MultiHeadValue(encoder, num_heads, head_hidden, activation, return_latent=latent_key is not None)
    return ValueOperator(value, in_keys=[in_key], out_keys=[out_key] if latent_key is None else [out_key, latent_key])


def make_actor(
    obs_shape: int | Sequence[int],
    *,
    action_spec: TensorSpec | None = None,
    n_actions: int | None = None,
    action_dim: int | None = None,
    hidden: Sequence[int] = (64, 64),
    activation: type[nn.Module] = nn.Tanh,
    init_scale: float = 0.5,
    obs_key: str = "observation",
) -> ProbabilisticActor:
    """Policy π_w(a|s) with its own MLP trunk, as a ``ProbabilisticActor`` writing ``"action"`` and its log-prob.

    Give exactly one of ``action_spec`` (a ``OneHot`` spec -> discrete; ``Bounded``/``Unbounded`` ->
    continuous), ``n_actions`` (discrete) or ``action_dim`` (continuous).

    * Discrete (DiscreteMetaAction): ``OneHotCategorical`` over logits; actions are one-hot.
    * Continuous (acceleration, steering): ``IndependentNormal`` with a state-independent learned std
      (initialised to ``init_scale``), no squashing. Why not TanhNormal: NPG/TRPO/NCR-PG need exact
      log-probs of the stored actions and the closed-form KL; TanhNormal recovers the pre-tanh sample
      through atanh of a clamped action (inexact near ±1) and has no closed-form KL. The Gaussian
      sample is stored unclipped (its log-prob stays exact); the environment clips it to [-1, 1]
      (highway-env's ContinuousAction does, ``clip=True``), so do not wrap this actor with ``safe=True``.

    The last layer is initialised 100x smaller so the initial policy is near uniform / zero-mean.
    As for any TorchRL ``ProbabilisticActor``, the default interaction is deterministic (mode / mean);
    collectors sample (``ExplorationType.RANDOM``). Recompute log-probs of stored actions with
    ``actor.get_dist(td).log_prob(td["action"])``; the sample's log-prob is written to ``"action_log_prob"``.

    Examples:
        >>> from tensordict import TensorDict
        >>> actor = make_actor((7, 5), n_actions=5)
        >>> out = actor(TensorDict(observation=torch.randn(2, 7, 5), batch_size=[2]))
        >>> out["action"].shape, out["action_log_prob"].shape
        (torch.Size([2, 5]), torch.Size([2]))
    """
    given = [x is not None for x in (action_spec, n_actions, action_dim)]
    if sum(given) != 1:
        raise ValueError("give exactly one of action_spec, n_actions (discrete) or action_dim (continuous)")
    if action_spec is not None:
        if isinstance(action_spec, OneHot):
            n_actions = action_spec.shape[-1]
        elif isinstance(action_spec, (Bounded, Unbounded)) and not isinstance(action_spec, Categorical):
            action_dim = action_spec.shape[-1]
        else:
            raise ValueError(
                f"action_spec of type {type(action_spec).__name__} is not supported: use a OneHot spec "
                "(discrete actions are one-hot in this package) or a Bounded/Unbounded continuous spec"
            )
    continuous = action_dim is not None
    out_features = action_dim if continuous else n_actions
    if out_features < 1:
        raise ValueError(f"the number of actions / action dimensions must be >= 1, got {out_features}")
    flatten = ObservationFlatten(obs_shape)
    net = _mlp(flatten.in_features, out_features, hidden, activation)
    with torch.no_grad():
        net[-1].weight.mul_(0.01)
        net[-1].bias.zero_()
    if continuous:
        scale = AddStateIndependentNormalScale(action_dim, init_value=math.log(init_scale))
        module = TensorDictModule(nn.Sequential(flatten, net, scale), in_keys=[obs_key], out_keys=["loc", "scale"])
        dist_keys, dist_class = ["loc", "scale"], IndependentNormal
    else:
        module = TensorDictModule(nn.Sequential(flatten, net), in_keys=[obs_key], out_keys=["logits"])
        dist_keys, dist_class = ["logits"], OneHotCategorical
    return ProbabilisticActor(
        module,
        in_keys=dist_keys,
        out_keys=["action"],
        spec=action_spec,
        distribution_class=dist_class,
        return_log_prob=True,
    )


class ActionEncoder(nn.Module):
    """DC-JEPA action encoder φ_a (Eq. 15): action vector (one-hot or continuous) -> embedding u.

    Examples:
        >>> ActionEncoder(5, out_dim=8)(torch.eye(5)[[0, 3]]).shape
        torch.Size([2, 8])
    """

    def __init__(
        self,
        action_dim: int,
        out_dim: int = 32,
        hidden: Sequence[int] = (64,),
        activation: type[nn.Module] = nn.ELU,
    ):
        super().__init__()
        self.action_dim = action_dim
        self.out_dim = out_dim
        self.net = _mlp(action_dim, out_dim, hidden, activation)

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        if action.ndim < 1 or action.shape[-1] != self.action_dim:
            raise ValueError(
                f"action of shape {tuple(action.shape)} must end with {self.action_dim} "
                "(one-hot discrete or continuous action vector)"
            )
        # one-hot actions arrive as int64/bool from OneHotCategorical and TorchRL specs
        return self.net(action.to(self.net[0].weight.dtype))


class LatentPredictor(nn.Module):
    """DC-JEPA predictor h (Eq. 15): ẑ_{t+1} = h([z_t, u_t]).

    Examples:
        >>> LatentPredictor(16, 8)(torch.randn(3, 16), torch.randn(3, 8)).shape
        torch.Size([3, 16])
    """

    def __init__(
        self,
        latent_dim: int,
        action_embed_dim: int,
        hidden: Sequence[int] = (256,),
        activation: type[nn.Module] = nn.ELU,
    ):
        super().__init__()
        self.latent_dim = latent_dim
        self.action_embed_dim = action_embed_dim
        self.net = _mlp(latent_dim + action_embed_dim, latent_dim, hidden, activation)

    def forward(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if z.shape[-1] != self.latent_dim or u.shape[-1] != self.action_embed_dim:
            raise ValueError(
                f"expected z [*, {self.latent_dim}] and u [*, {self.action_embed_dim}], "
                f"got {tuple(z.shape)} and {tuple(u.shape)}"
            )
        return self.net(torch.cat([z, u], dim=-1))


#: parameter-free elementwise layers a :class:`StackedMLP` member may have between its Linear layers
_ELEMENTWISE = (nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.GELU, nn.SiLU, nn.Sigmoid, nn.Identity)


def _leaf_layers(module: nn.Module) -> list[nn.Module]:
    """The layers of an MLP in call order (``nn.Sequential`` / ``TensorDictModule`` wrappers opened)."""
    if isinstance(module, TensorDictModule):
        return _leaf_layers(module.module)
    if isinstance(module, nn.Sequential):
        return [leaf for child in module for leaf in _leaf_layers(child)]
    return [module]


class StackedMLP(nn.Module):
    """``E`` MLPs of one architecture as one module: each Linear layer's weights stacked ``[E, out, in]``
    and applied to all members by one batched matmul, so an ensemble (SAC's twin critics) costs one
    forward and one backward of ``E``-fold width instead of ``E`` of each.

    Built from the members themselves (their current weights, so a seeded initialisation is kept):
    each an optional :class:`ObservationFlatten`, then ``nn.Linear`` layers with parameter-free
    elementwise activations between them (``nn.ReLU``, ``nn.Tanh``, ...), then an optional
    ``nn.Unflatten`` of the last dimension, wrapped in any ``nn.Sequential`` / ``TensorDictModule``.
    ``forward(x)`` feeds the same input ``[*, in]`` (or ``[*, *obs_shape]``) to every member and returns
    ``[E, *, out]`` (``[E, *, *unflattened]``). Parameters ``weight{i}`` ``[E, out, in]`` and ``bias{i}``
    ``[E, out]`` (``None`` for a bias-free layer), in layer order.

    Examples:
        >>> nets = [nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2)) for _ in range(2)]
        >>> stacked = StackedMLP(nets)
        >>> x = torch.randn(5, 3)
        >>> out = stacked(x)
        >>> out.shape, torch.allclose(out[1], nets[1](x), atol=1e-6)
        (torch.Size([2, 5, 2]), True)
    """

    def __init__(self, members: Sequence[nn.Module]) -> None:
        super().__init__()
        if len(members) < 1:
            raise ValueError("StackedMLP needs at least one member network")
        plans = [self._plan(m) for m in members]
        first = plans[0]
        for i, plan in enumerate(plans[1:], 1):
            if self._signature(plan) != self._signature(first):
                raise ValueError(f"StackedMLP: member {i} ({self._signature(plan)}) differs from member 0 "
                                 f"({self._signature(first)})")
        self.num_members = len(members)
        self.flatten = first["flatten"]
        self.unflatten = first["unflatten"]
        self.activations = nn.ModuleList(nn.Sequential(*acts) for acts in first["activations"])
        for i in range(len(first["linears"])):
            layers = [p["linears"][i] for p in plans]
            self.register_parameter(f"weight{i}", nn.Parameter(torch.stack([lin.weight.detach() for lin in layers])))
            bias = None if layers[0].bias is None else nn.Parameter(torch.stack([lin.bias.detach() for lin in layers]))
            self.register_parameter(f"bias{i}", bias)

    @staticmethod
    def _plan(member: nn.Module) -> dict:
        layers = _leaf_layers(member)
        plan = {"flatten": None, "unflatten": None, "linears": [], "activations": []}
        if layers and isinstance(layers[0], ObservationFlatten):
            plan["flatten"] = layers.pop(0)
        if layers and isinstance(layers[-1], nn.Unflatten):
            if layers[-1].dim != -1:
                raise ValueError(f"StackedMLP: the final nn.Unflatten must unflatten dim -1, got dim {layers[-1].dim}")
            plan["unflatten"] = layers.pop()
        for layer in layers:
            if isinstance(layer, nn.Linear):
                plan["linears"].append(layer)
                plan["activations"].append([])
            elif isinstance(layer, _ELEMENTWISE) and plan["linears"]:
                plan["activations"][-1].append(layer)
            else:
                raise ValueError(f"StackedMLP: unsupported layer {type(layer).__name__} (supported: an "
                                 "ObservationFlatten first, Linear layers and elementwise activations, an "
                                 "nn.Unflatten last)")
        if not plan["linears"]:
            raise ValueError("StackedMLP: a member has no Linear layer")
        return plan

    @staticmethod
    def _signature(plan: dict) -> tuple:
        return (None if plan["flatten"] is None else tuple(plan["flatten"].obs_shape),
                None if plan["unflatten"] is None else tuple(plan["unflatten"].unflattened_size),
                tuple((tuple(lin.weight.shape), lin.bias is not None) for lin in plan["linears"]),
                tuple(tuple(type(a).__name__ for a in acts) for acts in plan["activations"]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.flatten is not None:
            x = self.flatten(x)
        lead = x.shape[:-1]
        h = x.reshape(1, -1, x.shape[-1]).expand(self.num_members, -1, -1)
        for i, act in enumerate(self.activations):
            weight, bias = getattr(self, f"weight{i}"), getattr(self, f"bias{i}")
            h = act(torch.bmm(h, weight.transpose(1, 2)) if bias is None
                    else torch.baddbmm(bias.unsqueeze(1), h, weight.transpose(1, 2)))
        out = h.reshape(self.num_members, *lead, h.shape[-1])
        return out if self.unflatten is None else out.unflatten(-1, self.unflatten.unflattened_size)
