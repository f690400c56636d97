"""The policy of a checkpoint's actor: ``policy(obs) -> action`` for the evaluation protocol.

The actor is a TensorDict module (TorchRL ``ProbabilisticActor``) reading the env spec's ``obs_key``
-- the raw env observation, as the gymnasium env returns it (as float32) -- and writing ``"action"``
(one-hot for ``DiscreteMetaAction``, converted to the integer index with argmax; a real vector for
``ContinuousAction``, passed as a float32 numpy array).  :class:`ActorPolicy` runs it under
``set_exploration_type(ExplorationType.DETERMINISTIC)`` and ``torch.no_grad()``; with
``sampled=True`` (discrete actors only) it draws the action from the actor's probabilities instead,
by :func:`inverse_cdf_action` at :func:`coupled_uniform` of the observation, so the draw is a
function of the observation and a salt: the same episodes whatever the worker, the batching or the
run.  The checkpoint format is :mod:`dsmop_torchrl.checkpoint`'s.
"""
from __future__ import annotations

import hashlib
import os

import numpy as np

from dsmop_torchrl.checkpoint import build_actor, check_env_spec, checkpoint_path, load_checkpoint


def coupled_uniform(obs: np.ndarray, salt: bytes = b"") -> float:
    """A uniform in [0, 1) that is a function of the observation's bytes (and ``salt``).

    Two policies that see the same observation get the same number, so their inverse-CDF samples
    coincide unless their probabilities straddle it; different observations (positions are
    continuous, so an episode never repeats one) get independent-looking numbers.
    """
    digest = hashlib.blake2b(np.ascontiguousarray(obs, dtype=np.float32).tobytes(), digest_size=8,
                             key=bytes(salt)[:64]).digest()
    return int.from_bytes(digest, "little") / 2.0**64


def inverse_cdf_action(probs: np.ndarray, u: float) -> int:
    """The action ``a`` with ``P(A < a) <= u < P(A <= a)`` (the last action for rounding at u ~ 1)."""
    cdf = np.cumsum(np.asarray(probs, dtype=np.float64))
    return int(min(np.searchsorted(cdf, u * cdf[-1], side="right"), len(cdf) - 1))


def _check_categorical(actor) -> None:
    """Refuses an actor whose distribution is not categorical (a sampled policy needs its probabilities)."""
    from torch.distributions import Categorical, OneHotCategorical

    dist_class = getattr(getattr(actor, "module", [None])[-1], "distribution_class", None)
    if not (isinstance(dist_class, type) and issubclass(dist_class, (Categorical, OneHotCategorical))):
        raise ValueError(f"a sampled policy needs a discrete (categorical) actor, got distribution_class={dist_class!r}")


class ActorPolicy:
    """``policy(obs) -> action`` around a TensorDict actor, without gradients.

    ``sampled=False`` (default): the deterministic action (the mode; the evaluation protocol's).
    ``sampled=True``: a draw from the actor's categorical probabilities, at the uniform
    :func:`coupled_uniform` ``(obs, salt)`` -- the policy that training collects with, reproducible
    per observation. Needs a ``Categorical`` / ``OneHotCategorical`` actor (a ValueError otherwise).
    """

    def __init__(self, actor, discrete: bool, obs_key: str = "observation", *, sampled: bool = False,
                 salt: bytes = b"") -> None:
        self.actor, self.discrete, self.obs_key = actor, bool(discrete), obs_key
        self.sampled, self.salt = bool(sampled), bytes(salt)
        if self.sampled:
            _check_categorical(actor)

    def __call__(self, obs: np.ndarray):
        import torch
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        td = TensorDict({self.obs_key: torch.as_tensor(np.asarray(obs), dtype=torch.float32)}, batch_size=[])
        if self.sampled:
            with torch.no_grad():
                probs = self.actor.get_dist(td).probs.reshape(-1).double().numpy()
            return inverse_cdf_action(probs, coupled_uniform(obs, self.salt))
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            action = self.actor(td).get("action")
        if self.discrete:
            flat = action.reshape(-1)
            if flat.numel() == 1 and not flat.dtype.is_floating_point and flat.dtype != torch.bool:
                return int(flat.item())  # already an index (Categorical)
            return int(torch.argmax(flat.to(torch.float32)).item())
        return action.detach().cpu().numpy().astype(np.float32)


def actor_policy(ckpt, path: str | os.PathLike = "<checkpoint>", *, sampled: bool = False,
                 salt: bytes = b"") -> ActorPolicy:
    """The :class:`ActorPolicy` of a loaded checkpoint or actor export (its env spec says discrete
    and the observation key)."""
    env = check_env_spec(ckpt["env"], f"{path}: checkpoint 'env'")
    if sampled and not env["discrete"]:
        raise ValueError(f"{path}: sampled=True needs a DiscreteMetaAction actor; this one is continuous")
    return ActorPolicy(build_actor(ckpt, path), env["discrete"], env["obs_key"], sampled=sampled, salt=salt)


class CheckpointPolicy:
    """Picklable policy factory: ``CheckpointPolicy(path)()`` loads the checkpoint and returns the
    deterministic :class:`ActorPolicy` (``sampled=True``: the sampled one, at ``salt``).
    ``deterministic`` says which it is (:func:`dsmop_torchrl.eval.evaluate` records it in the protocol)."""

    def __init__(self, path: str | os.PathLike, *, sampled: bool = False, salt: bytes = b"") -> None:
        self.path = str(path)
        self.sampled, self.salt = bool(sampled), bytes(salt)

    @property
    def deterministic(self) -> bool:
        return not self.sampled

    def __call__(self) -> ActorPolicy:
        return actor_policy(load_checkpoint(self.path), self.path, sampled=self.sampled, salt=self.salt)

    def __repr__(self) -> str:
        if self.sampled:
            return f"CheckpointPolicy({self.path!r}, sampled=True, salt={self.salt!r})"
        return f"CheckpointPolicy({self.path!r})"


def policy_from_checkpoint(path: str | os.PathLike) -> CheckpointPolicy:
    """The picklable policy factory of a checkpoint (checks the file exists now; a directory means
    its ``checkpoint.pt``, else its ``actor.pt``)."""
    return CheckpointPolicy(checkpoint_path(path))


__all__ = ["ActorPolicy", "CheckpointPolicy", "actor_policy", "coupled_uniform", "inverse_cdf_action",
           "policy_from_checkpoint"]
