"""The checkpoint format: training checkpoints, actor-only exports, checksums, and the loaders.

Two kinds of file, both a ``torch.save`` of a dict of plain data (str, int, float, bool, None,
lists, tuples, dicts and tensors: no TensorSpec, numpy array or other Python object), so both load
with ``torch.load(weights_only=True)``:

Training checkpoint (``checkpoint.pt``, written by the recipes every ``checkpoint.every`` epochs)::

    {
        "format": "dsmop-torchrl/2",
        "algo": str,                 # e.g. "dsmop", "ppo_lag"
        "config": dict,              # the full resolved recipe config (config["env"]: {"density",
                                     # "config", "id"}; config["reward"]: the MultiObjectiveReward kwargs)
        "actor": actor.state_dict(),
        "actor_builder": "module.path:function",   # e.g. "dsmop_torchrl.modules:make_actor"
        "actor_kwargs": dict,        # plain data: actor = builder(**actor_kwargs)
        "epoch": int, "frames": int,
        "rng": {"torch": ByteTensor, "numpy": (str, [int], int, int, float), "python": tuple},
        "logger_run_id": str | None,
        "state": {name: state_dict},  # the recipe's learned state (critics, optimizers, multipliers, buffer)
        "sha256": str,               # payload_sha256 of every other entry
    }

Actor-only export (``actor.pt``: kilobytes; what ships in ``reference/``)::

    {
        "format": "dsmop-torchrl/actor-1",
        "algo": str, "epoch": int, "frames": int, "config": dict,   # as in the training checkpoint
        "actor": ..., "actor_builder": ..., "actor_kwargs": ...,   # as in the training checkpoint
        "discrete": bool, "obs_key": str,
        "env_id": str,               # the gymnasium id the actor was trained on
        "env_config": dict,          # the evaluation env config (env_config_from_checkpoint)
        "source_sha256": str | None, # the training checkpoint it was exported from
        "sha256": str,
    }

Checksums.  ``sha256`` is :func:`payload_sha256` of the dict without its ``sha256`` entry: a SHA-256
over a canonical, type-tagged encoding of the data (dict keys in order, tensors as dtype, shape and
raw bytes), so it does not depend on how torch laid the file out.  :func:`load_checkpoint` refuses a
file whose checksum does not match (a damaged or bit-flipped file) or that lacks one.

Files of the earlier format ``dsmop-torchrl/1`` (no checksum; a TensorSpec in ``actor_kwargs`` and a
numpy RNG state, so only a full unpickle reads them) still load with ``trusted=True``, unverified;
``python recipes/export_actor.py`` turns one into a checksummed actor export.  Checkpoints written
before ``env.id`` existed were trained on ``dsmop/MergeRamp-v0`` (:data:`LEGACY_ENV_ID`).

The actor is a TensorDict module (TorchRL ``ProbabilisticActor``) reading ``obs_key`` -- the raw
env observation, as the gymnasium env returns it (as float32) -- and writing ``"action"``
(one-hot for ``DiscreteMetaAction``, converted to the integer index with argmax; a real vector for
``ContinuousAction``, passed as a float32 numpy array).  :class:`ActorPolicy` runs it under
``set_exploration_type(ExplorationType.DETERMINISTIC)`` and ``torch.no_grad()``; with
``sampled=True`` (discrete actors only) it draws the action from the actor's probabilities instead,
by :func:`inverse_cdf_action` at :func:`coupled_uniform` of the observation, so the draw is a
function of the observation and a salt: the same episodes whatever the worker, the batching or the
run.

torch is imported only when a checkpoint is read or written.
"""
from __future__ import annotations

import hashlib
import importlib
import os
import pickle
import random
import struct
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

CHECKPOINT_FORMAT = "dsmop-torchrl/2"
ACTOR_FORMAT = "dsmop-torchrl/actor-1"
LEGACY_FORMAT = "dsmop-torchrl/1"
FORMATS = (CHECKPOINT_FORMAT, ACTOR_FORMAT, LEGACY_FORMAT)
REQUIRED_CHECKPOINT_KEYS = ("format", "algo", "config", "actor", "actor_builder", "actor_kwargs")
#: the gymnasium id of every checkpoint whose config has no ``env.id`` (they predate it)
LEGACY_ENV_ID = "dsmop/MergeRamp-v0"
#: ``config["reward"]`` keys that are also MergeRampEnv config keys (the env's own utility / cost)
REWARD_ENV_KEYS = ("w_steer", "lambda_c", "xi", "v_max", "flow_scale")
CHECKPOINT_NAME, ACTOR_NAME = "checkpoint.pt", "actor.pt"


class CheckpointError(ValueError):
    """A file that is not a valid checkpoint of this package (unreadable, damaged, incomplete)."""


# ---------------------------------------------------------------------------------------- checksums
def _update(h, obj: Any, where: str) -> None:
    import torch

    def tag(t: bytes, payload: bytes = b"") -> None:
        h.update(t + struct.pack("<Q", len(payload)) + payload)

    if obj is None:
        tag(b"N")
    elif isinstance(obj, bool):
        tag(b"?", b"1" if obj else b"0")
    elif isinstance(obj, int):
        tag(b"i", str(obj).encode())
    elif isinstance(obj, float):
        tag(b"f", obj.hex().encode())
    elif isinstance(obj, str):
        tag(b"s", obj.encode("utf-8", "surrogatepass"))
    elif isinstance(obj, bytes):
        tag(b"b", obj)
    elif isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        tag(b"T", f"{t.dtype}{tuple(t.shape)}".encode())
        tag(b"D", t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(obj, np.ndarray):  # only in dsmop-torchrl/1 files
        tag(b"A", f"{obj.dtype.str}{obj.shape}".encode())
        tag(b"D", np.ascontiguousarray(obj).tobytes())
    elif isinstance(obj, Mapping):
        tag(b"{", str(len(obj)).encode())
        for key, value in obj.items():
            _update(h, key, where)
            _update(h, value, f"{where}.{key}")
    elif isinstance(obj, (list, tuple)):  # torch.Size is a tuple
        tag(b"[" if isinstance(obj, list) else b"(", str(len(obj)).encode())
        for i, value in enumerate(obj):
            _update(h, value, f"{where}[{i}]")
    elif isinstance(obj, type):  # e.g. an nn activation class in actor_kwargs
        tag(b"c", f"{obj.__module__}.{obj.__qualname__}".encode())
    else:
        raise TypeError(f"checkpoint entry {where} is a {type(obj).__name__}: a checkpoint holds plain data only "
                        "(str, int, float, bool, None, list, tuple, dict, tensor)")


def payload_sha256(payload: Mapping[str, Any]) -> str:
    """The SHA-256 (hex) of ``payload`` without its ``"sha256"`` entry (module docstring)."""
    h = hashlib.sha256(b"dsmop-torchrl checksum 1\n")
    _update(h, {k: v for k, v in payload.items() if k != "sha256"}, "checkpoint")
    return h.hexdigest()


# ----------------------------------------------------------------------------------- plain data
def rng_state() -> dict[str, Any]:
    """The torch, numpy and python RNG states as plain data."""
    import torch

    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"torch": torch.get_rng_state(), "numpy": (str(name), [int(k) for k in keys], int(pos), int(has_gauss),
                                                       float(cached)),
            "python": random.getstate()}


def set_rng_state(state: Mapping[str, Any]) -> None:
    import torch

    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), int(pos), int(has_gauss), float(cached)))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def plain_actor_kwargs(kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """``actor_kwargs`` as plain data: a TorchRL ``action_spec`` becomes ``n_actions`` (``OneHot``) or
    ``action_dim`` (``Bounded``/``Unbounded``), which :func:`dsmop_torchrl.modules.make_actor` builds the
    same network from; tuples become lists."""
    out: dict[str, Any] = {}
    for key, value in kwargs.items():
        if key == "action_spec" and value is not None and not isinstance(value, (int, float, str, Mapping)):
            from torchrl.data import Bounded, Categorical, OneHot, Unbounded

            if isinstance(value, OneHot):
                out["n_actions"] = int(value.shape[-1])
            elif isinstance(value, (Bounded, Unbounded)) and not isinstance(value, Categorical):
                out["action_dim"] = int(value.shape[-1])
            else:
                raise TypeError(f"actor_kwargs action_spec of type {type(value).__name__} has no plain form")
        elif isinstance(value, tuple):
            out[key] = list(value)
        else:
            out[key] = value
    return out


# ----------------------------------------------------------------------------------------- writing
def save_checkpoint(path: str | os.PathLike, state: Mapping[str, Any], fmt: str = CHECKPOINT_FORMAT) -> Path:
    """Write ``{"format": fmt, **state, "sha256": ...}`` to ``path`` atomically (a kill mid-write
    leaves the previous file intact).  ``state`` must be plain data (``TypeError`` otherwise)."""
    path = Path(path)
    _save(path, state, fmt)
    return path


def _save(path: Path, state: Mapping[str, Any], fmt: str) -> dict[str, Any]:
    """Write atomically; returns the payload written (with its ``sha256``)."""
    import torch

    if fmt not in (CHECKPOINT_FORMAT, ACTOR_FORMAT):
        raise ValueError(f"fmt must be {CHECKPOINT_FORMAT!r} or {ACTOR_FORMAT!r}, got {fmt!r}")
    payload = {"format": fmt, **{k: v for k, v in state.items() if k not in ("format", "sha256")}}
    payload["sha256"] = payload_sha256(payload)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return payload


def save_run_checkpoint(path: str | os.PathLike, c: Mapping[str, Any], epoch: int, frames: int, actor,
                        actor_builder: str, actor_kwargs: Mapping[str, Any], stateful: Mapping[str, Any],
                        logger_run_id: str | None = None, actor_path: str | os.PathLike | None = None) -> Path:
    """A recipe's training checkpoint: the actor, the recipe's ``stateful`` objects' state dicts and
    the RNGs; with ``actor_path``, also its actor-only export there.  Returns ``path``."""
    path = Path(path)
    payload = _save(path, {
        "algo": c["algo"], "config": dict(c), "epoch": int(epoch), "frames": int(frames),
        "actor": actor.state_dict(), "actor_builder": actor_builder,
        "actor_kwargs": plain_actor_kwargs(actor_kwargs), "rng": rng_state(), "logger_run_id": logger_run_id,
        "state": {name: obj.state_dict() for name, obj in stateful.items()},
    }, CHECKPOINT_FORMAT)
    if actor_path is not None:
        _save(Path(actor_path), actor_export(payload), ACTOR_FORMAT)
    return path


def actor_export(ckpt: Mapping[str, Any]) -> dict[str, Any]:
    """The actor-only export (without ``format`` / ``sha256``) of a loaded checkpoint."""
    env_id = env_id_from_checkpoint(ckpt)
    config = dict(ckpt["config"])
    if isinstance(config.get("env"), Mapping) and "id" not in config["env"]:
        config["env"] = {**config["env"], "id": env_id}  # recorded: checkpoints without env.id trained on v0
    return {
        "algo": str(ckpt["algo"]), "epoch": ckpt.get("epoch"), "frames": ckpt.get("frames"), "config": config,
        "actor": dict(ckpt["actor"]), "actor_builder": ckpt["actor_builder"],
        "actor_kwargs": plain_actor_kwargs(ckpt["actor_kwargs"]),
        "discrete": checkpoint_is_discrete(ckpt), "obs_key": str(ckpt.get("obs_key", "observation")),
        "env_id": env_id, "env_config": env_config_from_checkpoint(ckpt),
        "source_sha256": ckpt.get("sha256") if ckpt.get("format") != ACTOR_FORMAT else ckpt.get("source_sha256"),
    }


def export_actor(checkpoint: str | os.PathLike | Mapping[str, Any], out: str | os.PathLike, *,
                 trusted: bool = True) -> Path:
    """Write the actor-only export of ``checkpoint`` (a path, a run directory or a loaded dict) to
    ``out`` (a file, or a directory: ``<out>/actor.pt``); returns its path.  The export rebuilds
    before it is written, so a checkpoint whose actor does not load is refused here."""
    ckpt = checkpoint if isinstance(checkpoint, Mapping) else load_checkpoint(checkpoint, trusted=trusted)
    build_actor(ckpt)
    out = Path(out)
    if out.is_dir() or not out.suffix:
        out.mkdir(parents=True, exist_ok=True)
        out = out / ACTOR_NAME
    out.parent.mkdir(parents=True, exist_ok=True)
    return save_checkpoint(out, actor_export(ckpt), fmt=ACTOR_FORMAT)


def refresh_actor_export(ckpt: Mapping[str, Any], path: str | os.PathLike) -> bool:
    """Re-export ``path`` from the loaded training checkpoint ``ckpt`` unless it already is that
    checkpoint's export (its ``source_sha256`` is ``ckpt``'s ``sha256``). A run writes its checkpoint,
    then its ``actor.pt``: a kill between the two writes leaves the previous epoch's actor beside the
    new checkpoint, and a missing or unreadable ``actor.pt`` is no export at all. Returns whether it
    wrote."""
    path = Path(path)
    try:
        current = load_checkpoint(path)
        if current.get("format") == ACTOR_FORMAT and current.get("source_sha256") == ckpt.get("sha256"):
            return False
    except (FileNotFoundError, ValueError):  # CheckpointError is a ValueError
        pass
    export_actor(ckpt, path)
    return True


# ----------------------------------------------------------------------------------------- reading
def _safe_classes() -> list:
    """Classes a weights-only load may meet in actor_kwargs: the torch.nn activations."""
    import inspect

    import torch.nn.modules.activation as act

    return [c for _, c in inspect.getmembers(act, inspect.isclass) if issubclass(c, act.Module)]


def checkpoint_path(path: str | os.PathLike) -> Path:
    """A file as given; a directory means its ``checkpoint.pt``, else its ``actor.pt``."""
    path = Path(path)
    if path.is_dir():
        for name in (CHECKPOINT_NAME, ACTOR_NAME):
            if (path / name).is_file():
                return path / name
        raise FileNotFoundError(f"checkpoint not found: {path} holds neither {CHECKPOINT_NAME} nor {ACTOR_NAME}")
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    return path


def load_checkpoint(path: str | os.PathLike, *, trusted: bool = True) -> dict:
    """Load, verify and validate a checkpoint (module docstring): a training checkpoint, an actor
    export, or a ``dsmop-torchrl/1`` file.

    A directory means its ``checkpoint.pt`` (else its ``actor.pt``).  The load is weights-only
    (plain data and tensors); only a ``dsmop-torchrl/1`` file, which holds other Python objects, is
    then unpickled in full, and only when ``trusted`` (``recipes/evaluate.py`` without
    ``--weights-only``).  Raises ``FileNotFoundError``, or :class:`CheckpointError` (a ``ValueError``)
    naming the file for anything unreadable, damaged (checksum mismatch) or incomplete.
    """
    import torch

    path = checkpoint_path(path)
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a torch checkpoint: torch.save writes a zip archive and this file is "
                              "none (a text file? a truncated or damaged copy?)")
    try:
        try:
            with torch.serialization.safe_globals(_safe_classes()):
                ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as exc:
            if not trusted:
                raise CheckpointError(
                    f"{path}: the checkpoint holds Python objects a weights-only load refuses ({exc}); "
                    "if you trust it, load it with trusted=True (recipes/evaluate.py without --weights-only), "
                    "or export its actor as plain data with recipes/export_actor.py"
                ) from exc
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except CheckpointError:
        raise
    except Exception as exc:  # a damaged zip, a truncated file, a pickle of something else
        raise CheckpointError(f"{path}: not a readable torch checkpoint (damaged or not a checkpoint): "
                              f"{type(exc).__name__}: {exc}") from exc
    return validate_checkpoint(ckpt, path)


def validate_checkpoint(ckpt: Any, path: str | os.PathLike = "<checkpoint>") -> dict:
    """The checks of :func:`load_checkpoint` on a loaded dict: format, checksum, required keys."""
    if not isinstance(ckpt, Mapping):
        raise CheckpointError(f"{path}: a checkpoint must be a dict, got {type(ckpt).__name__}")
    fmt = ckpt.get("format")
    if "sha256" in ckpt:  # first: a damaged entry (even the format) is reported as damage
        stored = ckpt["sha256"]
        try:
            actual = payload_sha256(ckpt)
        except TypeError as exc:
            raise CheckpointError(f"{path}: {exc}") from None
        if actual != stored:
            raise CheckpointError(f"{path}: checksum mismatch (stored sha256 {str(stored)[:16]}..., content "
                                  f"{actual[:16]}...): the file is damaged or was modified; refusing to load it")
    if fmt not in FORMATS:
        raise CheckpointError(f"{path}: checkpoint 'format' is {fmt!r}, expected one of {list(FORMATS)}")
    if fmt != LEGACY_FORMAT and not isinstance(ckpt.get("sha256"), str):
        raise CheckpointError(f"{path}: a {fmt} checkpoint must carry its 'sha256' checksum; this one has none")
    missing = [k for k in REQUIRED_CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks the key(s) {missing}")
    if not isinstance(ckpt["config"], Mapping):
        raise CheckpointError(f"{path}: checkpoint 'config' must be a dict, got {type(ckpt['config']).__name__}")
    if not isinstance(ckpt["config"].get("env", {}), Mapping):
        raise CheckpointError(f"{path}: checkpoint 'config.env' must be a dict")
    if not isinstance(ckpt["actor_kwargs"], Mapping):
        raise CheckpointError(f"{path}: checkpoint 'actor_kwargs' must be a dict")
    if not isinstance(ckpt["actor"], Mapping):
        raise CheckpointError(f"{path}: checkpoint 'actor' must be a state dict")
    if fmt == ACTOR_FORMAT and not isinstance(ckpt.get("env_config"), Mapping):
        raise CheckpointError(f"{path}: an actor export must hold its 'env_config' dict")
    return dict(ckpt)


def resolve_callable(spec: str, field: str = "actor_builder") -> Callable:
    """``"package.module:function"`` -> the function (``field`` names the setting in errors)."""
    if not isinstance(spec, str) or spec.count(":") != 1 or not all(spec.split(":")):
        raise ValueError(f"{field} must be 'module.path:function', got {spec!r}")
    module_name, attr = spec.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"{field} {spec!r}: cannot import {module_name!r}: {exc}") from exc
    obj = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ValueError(f"{field} {spec!r}: {module_name!r} has no attribute {attr!r}") from None
    if not callable(obj):
        raise ValueError(f"{field} {spec!r} is not callable")
    return obj


def build_actor(ckpt: Mapping[str, Any], path: str | os.PathLike = "<checkpoint>"):
    """Rebuild the checkpoint's actor: ``actor_builder(**actor_kwargs)``, then its state dict."""
    builder = resolve_callable(ckpt["actor_builder"], "actor_builder")
    try:
        actor = builder(**dict(ckpt["actor_kwargs"]))
    except TypeError as exc:
        raise ValueError(f"{path}: actor_builder {ckpt['actor_builder']!r} rejected actor_kwargs: {exc}") from exc
    try:
        actor.load_state_dict(ckpt["actor"])
    except RuntimeError as exc:
        raise ValueError(f"{path}: the 'actor' state dict does not fit the rebuilt actor: {exc}") from exc
    actor.eval()
    return actor


def _config_of(ckpt_or_config: Mapping[str, Any]) -> Mapping[str, Any]:
    config = ckpt_or_config.get("config", ckpt_or_config) if "format" in ckpt_or_config else ckpt_or_config
    if not isinstance(config, Mapping):
        raise ValueError(f"checkpoint 'config' must be a dict, got {type(config).__name__}")
    return config


def env_config_from_checkpoint(ckpt_or_config: Mapping[str, Any]) -> dict:
    """The evaluation env config of a checkpoint (or of its ``config``).

    An actor export's ``env_config``; else ``config["env"]["config"]`` (recipes' layout) or
    ``config["env"]``, plus the ``REWARD_ENV_KEYS`` of ``config["reward"]`` that it does not set, so
    that the evaluation's step utility is the one the run was trained and logged with.
    ``density_range`` is kept here; ``evaluate`` replaces it."""
    if ckpt_or_config.get("format") == ACTOR_FORMAT:
        return dict(ckpt_or_config["env_config"])
    config = _config_of(ckpt_or_config)
    env = config.get("env", {})
    if env is None:
        env = {}
    if not isinstance(env, Mapping):
        raise ValueError(f"checkpoint 'config.env' must be a dict, got {type(env).__name__}")
    if isinstance(env.get("config"), Mapping) or (env.get("config") is None and "config" in env):
        env_config = dict(env.get("config") or {})
    else:
        env_config = {k: v for k, v in env.items() if k != "id"}
    reward = config.get("reward") or {}
    if not isinstance(reward, Mapping):
        raise ValueError(f"checkpoint 'config.reward' must be a dict, got {type(reward).__name__}")
    for key in REWARD_ENV_KEYS:
        if key in reward and key not in env_config:
            env_config[key] = reward[key]
    return env_config


def env_id_from_checkpoint(ckpt_or_config: Mapping[str, Any]) -> str:
    """The gymnasium id the checkpoint was trained on: an actor export's ``env_id``, else
    ``config["env"]["id"]`` (:func:`dsmop_torchrl.envs.env_id_of_config`: none recorded means
    :data:`LEGACY_ENV_ID`, checkpoints from before ``env.id``); an unknown id is a ValueError."""
    from dsmop_torchrl.envs import check_env_id, env_id_of_config

    if ckpt_or_config.get("env_id") is not None:
        env_id = ckpt_or_config["env_id"]
        if not isinstance(env_id, str):
            raise ValueError(f"checkpoint 'env_id' must be a string, got {env_id!r}")
        return check_env_id(env_id)
    config = _config_of(ckpt_or_config)
    env = config.get("env") or {}
    if isinstance(env, Mapping) and env.get("id") is not None and not isinstance(env["id"], str):
        raise ValueError(f"checkpoint 'config.env.id' must be a string, got {env['id']!r}")
    return env_id_of_config(config)


def checkpoint_is_discrete(ckpt: Mapping[str, Any]) -> bool:
    """``ckpt["discrete"]`` if given, else whether the env config's ``action.type`` is
    DiscreteMetaAction (the env default when absent)."""
    if "discrete" in ckpt:
        return bool(ckpt["discrete"])
    action = env_config_from_checkpoint(ckpt).get("action", {}) or {}
    action_type = action.get("type", "DiscreteMetaAction")
    if action_type not in ("DiscreteMetaAction", "ContinuousAction"):
        raise ValueError(f"config.env.action.type must be DiscreteMetaAction or ContinuousAction, got {action_type!r}")
    return action_type == "DiscreteMetaAction"


# ------------------------------------------------------------------------------------------ policy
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


class CheckpointPolicy:
    """Picklable policy factory: ``CheckpointPolicy(path)()`` loads the checkpoint and returns the
    deterministic :class:`ActorPolicy` (``sampled=True``: the sampled one, at ``salt``).
    ``discrete`` overrides :func:`checkpoint_is_discrete`. ``deterministic`` says which it is
    (:func:`dsmop_torchrl.eval.evaluate` records it in the protocol)."""

    def __init__(self, path: str | os.PathLike, *, trusted: bool = True, discrete: bool | None = None,
                 sampled: bool = False, salt: bytes = b"") -> None:
        self.path = str(path)
        self.trusted = bool(trusted)
        self.discrete = discrete
        self.sampled, self.salt = bool(sampled), bytes(salt)

    @property
    def deterministic(self) -> bool:
        return not self.sampled

    def __call__(self) -> ActorPolicy:
        ckpt = load_checkpoint(self.path, trusted=self.trusted)
        actor = build_actor(ckpt, self.path)
        discrete = checkpoint_is_discrete(ckpt) if self.discrete is None else bool(self.discrete)
        if self.sampled and not discrete:
            raise ValueError(f"{self.path}: sampled=True needs a DiscreteMetaAction actor; this one is continuous")
        return ActorPolicy(actor, discrete, str(ckpt.get("obs_key", "observation")), sampled=self.sampled,
                           salt=self.salt)

    def __repr__(self) -> str:
        if self.sampled:
            return f"CheckpointPolicy({self.path!r}, sampled=True, salt={self.salt!r})"
        return f"CheckpointPolicy({self.path!r})"


def policy_from_checkpoint(path: str | os.PathLike, *, trusted: bool = True) -> CheckpointPolicy:
    """The picklable policy factory of a checkpoint (checks the file exists now; a directory means
    its ``checkpoint.pt``, else its ``actor.pt``)."""
    return CheckpointPolicy(checkpoint_path(path), trusted=trusted)


__all__ = [
    "ACTOR_FORMAT", "ACTOR_NAME", "CHECKPOINT_FORMAT", "CHECKPOINT_NAME", "FORMATS", "LEGACY_ENV_ID", "LEGACY_FORMAT",
    "REQUIRED_CHECKPOINT_KEYS", "REWARD_ENV_KEYS", "ActorPolicy", "CheckpointError", "CheckpointPolicy",
    "actor_export", "build_actor", "checkpoint_is_discrete", "checkpoint_path", "coupled_uniform",
    "env_config_from_checkpoint", "env_id_from_checkpoint", "export_actor", "inverse_cdf_action", "load_checkpoint",
    "payload_sha256", "plain_actor_kwargs",
    "policy_from_checkpoint", "resolve_callable", "rng_state", "save_checkpoint", "save_run_checkpoint",
    "set_rng_state", "validate_checkpoint",
]
