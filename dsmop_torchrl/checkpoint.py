"""The checkpoint format: training checkpoints, actor-only exports, their checksums and their loader.

Two kinds of file, both a ``torch.save`` of a dict of plain data (str, int, float, bool, None, lists,
tuples, dicts and tensors: no TensorSpec, numpy array or other Python object), so both load with
``torch.load(weights_only=True)``, which is how :func:`load_checkpoint` reads every file.

Training checkpoint (``checkpoint.pt``, written every ``checkpoint.every`` epochs)::

    {
        "format": "dsmop-torchrl/3",
        "algo": str,                 # e.g. "dsmop", "ppo_lag"
        "config": dict,              # the run spec: the run's composed, resolved config
        "env": dict,                 # the env spec (below): what evaluation builds the env from
        "actor": actor.state_dict(),
        "actor_builder": "module.path:function",   # e.g. "dsmop_torchrl.modules:make_actor"
        "actor_kwargs": dict,        # plain data: actor = builder(**actor_kwargs)
        "epoch": int, "frames": int,
        "rng": {"torch": ByteTensor, "numpy": (str, [int], int, int, float), "python": tuple},
        "logger_run_id": str | None,
        "state": {name: state_dict},  # the run's learned state (critics, optimizers, multipliers, buffer)
        "sha256": str,               # payload_sha256 of every other entry
    }

Actor-only export (``actor.pt``: kilobytes; what ships in ``reference/``)::

    {
        "format": "dsmop-torchrl/actor-2",
        "algo", "epoch", "frames", "config", "env",              # as in the training checkpoint
        "actor", "actor_builder", "actor_kwargs",                # as in the training checkpoint
        "source_sha256": str | None, # the training checkpoint it was exported from
        "sha256": str,
    }

Env spec (``"env"``, :func:`env_spec`): ``{"id": str, "config": dict, "discrete": bool, "obs_key":
str}``: the gymnasium id, the env config the env is made with (``gym.make(id, config=...)``; the
evaluation replaces its ``density_range`` by each level's), whether the actions are discrete meta-actions
(the actor's one-hot output becomes an index) or a continuous vector, and the observation key the
actor reads.  Evaluation reads this and nothing of the run spec.

Checksums.  ``sha256`` is :func:`payload_sha256` of the dict without its ``sha256`` entry: a SHA-256
over a canonical, type-tagged encoding of the data (dict keys in order, tensors as dtype, shape and
raw bytes), so it does not depend on how torch laid the file out.  :func:`load_checkpoint` refuses a
file whose checksum does not match (a damaged or bit-flipped file) or that lacks one, and a file of
another format than :data:`CHECKPOINT_FORMAT` / :data:`ACTOR_FORMAT`, naming both.

The policy wrappers that run an actor (``CheckpointPolicy``) are :mod:`dsmop_torchrl.eval.checkpoint_policy`'s.
torch is imported only when a checkpoint is read or written.
"""
from __future__ import annotations

import errno
import hashlib
import importlib
import os
import pickle
import random
import re
import shutil
import struct
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

CHECKPOINT_FORMAT = "dsmop-torchrl/3"
ACTOR_FORMAT = "dsmop-torchrl/actor-2"
FORMATS = (CHECKPOINT_FORMAT, ACTOR_FORMAT)
REQUIRED_KEYS = ("format", "algo", "config", "env", "actor", "actor_builder", "actor_kwargs", "sha256")
CHECKPOINT_NAME, ACTOR_NAME = "checkpoint.pt", "actor.pt"
#: the command that turns an actor export of an older format into one of :data:`ACTOR_FORMAT`
REEXPORT_COMMAND = "python recipes/studies/reexport_actors.py"


class CheckpointError(ValueError):
    """A file that is not a valid checkpoint of this package (unreadable, damaged, incomplete, another format)."""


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


def env_spec(env_id: str, config: Mapping[str, Any], *, discrete: bool, obs_key: str = "observation") -> dict:
    """The env spec a checkpoint stores (module docstring), checked (:func:`check_env_spec`)."""
    return check_env_spec({"id": env_id, "config": dict(config), "discrete": discrete, "obs_key": obs_key})


def check_env_spec(spec: Any, where: str = "env spec") -> dict:
    """``spec`` as a dict if it is an env spec (module docstring); ValueError naming the entry otherwise."""
    from dsmop_torchrl.envs import check_env_id

    if not isinstance(spec, Mapping):
        raise ValueError(f"{where} must be a dict {{id, config, discrete, obs_key}}, got {type(spec).__name__}")
    missing = [k for k in ("id", "config", "discrete", "obs_key") if k not in spec]
    if missing:
        raise ValueError(f"{where} lacks {missing}")
    if not isinstance(spec["id"], str):
        raise ValueError(f"{where}.id must be a gymnasium id string, got {spec['id']!r}")
    check_env_id(spec["id"])
    if not isinstance(spec["config"], Mapping):
        raise ValueError(f"{where}.config must be a dict, got {type(spec['config']).__name__}")
    if not isinstance(spec["discrete"], bool):
        raise ValueError(f"{where}.discrete must be a bool, got {spec['discrete']!r}")
    if not isinstance(spec["obs_key"], str) or not spec["obs_key"]:
        raise ValueError(f"{where}.obs_key must be a non-empty string, got {spec['obs_key']!r}")
    return {"id": spec["id"], "config": dict(spec["config"]), "discrete": spec["discrete"], "obs_key": spec["obs_key"]}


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

    if fmt not in FORMATS:
        raise ValueError(f"fmt must be {CHECKPOINT_FORMAT!r} or {ACTOR_FORMAT!r}, got {fmt!r}")
    payload = {"format": fmt, **{k: v for k, v in state.items() if k not in ("format", "sha256")}}
    payload["sha256"] = payload_sha256(payload)
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(payload, tmp)
    except (OSError, RuntimeError) as err:
        tmp.unlink(missing_ok=True)  # a partial write
        # torch's zip writer reports a short write (a full disk, a quota) as "unexpected pos N vs M"
        if (isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT)) or "unexpected pos" in str(err):
            try:
                free = f"{shutil.disk_usage(path.parent).free} bytes free"
            except OSError:
                free = "free space unknown"
            raise OSError(errno.ENOSPC, f"no space left on the device of {path.parent} ({free}) while writing "
                                        f"{path.name}; the previous {path.name}, if any, is intact") from err
        raise
    os.replace(tmp, path)
    return payload


def save_run_checkpoint(path: str | os.PathLike, *, algo: str, config: Mapping[str, Any], env: Mapping[str, Any],
                        epoch: int, frames: int, actor, actor_builder: str, actor_kwargs: Mapping[str, Any],
                        stateful: Mapping[str, Any], logger_run_id: str | None = None,
                        actor_path: str | os.PathLike | None = None) -> Path:
    """A training checkpoint: the run spec ``config``, the env spec ``env`` (:func:`env_spec`), the
    actor, the ``stateful`` objects' state dicts and the RNGs; with ``actor_path``, also its actor-only
    export there.  Returns ``path``."""
    path = Path(path)
    payload = _save(path, {
        "algo": str(algo), "config": dict(config), "env": check_env_spec(env), "epoch": int(epoch),
        "frames": int(frames), "actor": actor.state_dict(), "actor_builder": actor_builder,
        "actor_kwargs": plain_actor_kwargs(actor_kwargs), "rng": rng_state(), "logger_run_id": logger_run_id,
        "state": {name: obj.state_dict() for name, obj in stateful.items()},
    }, CHECKPOINT_FORMAT)
    if actor_path is not None:
        _save(Path(actor_path), actor_export(payload), ACTOR_FORMAT)
    return path


def actor_export(ckpt: Mapping[str, Any]) -> dict[str, Any]:
    """The actor-only export (without ``format`` / ``sha256``) of a loaded checkpoint or export."""
    return {
        "algo": str(ckpt["algo"]), "epoch": ckpt.get("epoch"), "frames": ckpt.get("frames"),
        "config": dict(ckpt["config"]), "env": check_env_spec(ckpt["env"]),
        "actor": dict(ckpt["actor"]), "actor_builder": ckpt["actor_builder"],
        "actor_kwargs": plain_actor_kwargs(ckpt["actor_kwargs"]),
        "source_sha256": ckpt.get("sha256") if ckpt.get("format") != ACTOR_FORMAT else ckpt.get("source_sha256"),
    }


def export_actor(checkpoint: str | os.PathLike | Mapping[str, Any], out: str | os.PathLike) -> Path:
    """Write the actor-only export of ``checkpoint`` (a path, a run directory or a loaded dict) to
    ``out`` (a file, or a directory: ``<out>/actor.pt``); returns its path.  The export rebuilds
    before it is written, so a checkpoint whose actor does not load is refused here."""
    ckpt = checkpoint if isinstance(checkpoint, Mapping) else load_checkpoint(checkpoint)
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
        if current["format"] == ACTOR_FORMAT and current.get("source_sha256") == ckpt.get("sha256"):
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


def read_payload(path: str | os.PathLike) -> dict:
    """The dict a checkpoint file holds, read weights-only (plain data and tensors), unchecked.
    Raises ``FileNotFoundError``, or :class:`CheckpointError` naming the file for anything unreadable."""
    import torch

    path = checkpoint_path(path)
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a torch checkpoint: torch.save writes a zip archive and this file is "
                              "none (a text file? a truncated or damaged copy?)")
    try:
        with torch.serialization.safe_globals(_safe_classes()):
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        what = found.group(1) if found else str(exc).splitlines()[0]
        raise CheckpointError(
            f"{path}: the file holds a Python object a weights-only load refuses ({what}): not a checkpoint of a "
            f"supported format ({CHECKPOINT_FORMAT!r} or {ACTOR_FORMAT!r}; the dsmop-torchrl/1 files of the "
            "first releases held such objects)") from exc
    except Exception as exc:  # a damaged zip, a truncated file, a pickle of something else
        raise CheckpointError(f"{path}: not a readable torch checkpoint (damaged or not a checkpoint): "
                              f"{type(exc).__name__}: {exc}") from exc
    if not isinstance(ckpt, Mapping):
        raise CheckpointError(f"{path}: a checkpoint must be a dict, got {type(ckpt).__name__}")
    return dict(ckpt)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Load, verify and validate a training checkpoint or an actor export (module docstring).

    A directory means its ``checkpoint.pt`` (else its ``actor.pt``).  The load is weights-only.
    Raises ``FileNotFoundError``, or :class:`CheckpointError` (a ``ValueError``) naming the file for
    anything unreadable, damaged (checksum mismatch), incomplete or of another format.
    """
    path = checkpoint_path(path)
    return validate_checkpoint(read_payload(path), path)


def verify_checksum(ckpt: Mapping[str, Any], path: str | os.PathLike = "<checkpoint>") -> None:
    """Refuse (:class:`CheckpointError`) a payload without a ``sha256`` or whose content does not match it."""
    stored = ckpt.get("sha256")
    if not isinstance(stored, str):
        raise CheckpointError(f"{path}: a checkpoint must carry its 'sha256' checksum; this one has none")
    try:
        actual = payload_sha256(ckpt)
    except TypeError as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    if actual != stored:
        raise CheckpointError(f"{path}: checksum mismatch (stored sha256 {stored[:16]}..., content "
                              f"{actual[:16]}...): the file is damaged or was modified; refusing to load it")


def validate_checkpoint(ckpt: Any, path: str | os.PathLike = "<checkpoint>") -> dict:
    """The checks of :func:`load_checkpoint` on a loaded dict: checksum, format, required keys, env spec."""
    if not isinstance(ckpt, Mapping):
        raise CheckpointError(f"{path}: a checkpoint must be a dict, got {type(ckpt).__name__}")
    if "sha256" in ckpt:  # first: a damaged entry (even the format) is reported as damage
        verify_checksum(ckpt, path)
    fmt = ckpt.get("format")
    if fmt not in FORMATS:
        raise CheckpointError(
            f"{path}: checkpoint format {fmt!r} is not supported: this version reads {CHECKPOINT_FORMAT!r} (training "
            f"checkpoints) and {ACTOR_FORMAT!r} (actor exports); an actor export of an older format converts with "
            f"{REEXPORT_COMMAND} (a training checkpoint of an older format cannot be resumed)")
    if "sha256" not in ckpt:
        raise CheckpointError(f"{path}: a checkpoint must carry its 'sha256' checksum; this one has none")
    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks the key(s) {missing}")
    for key in ("config", "actor_kwargs", "actor"):
        if not isinstance(ckpt[key], Mapping):
            raise CheckpointError(f"{path}: checkpoint {key!r} must be a dict, got {type(ckpt[key]).__name__}")
    try:
        check_env_spec(ckpt["env"], "checkpoint 'env'")
    except ValueError as exc:
        raise CheckpointError(f"{path}: {exc}") from None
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


def env_config_from_checkpoint(ckpt: Mapping[str, Any]) -> dict:
    """The env config of a loaded checkpoint's env spec (a copy; evaluation replaces its ``density_range``)."""
    return dict(check_env_spec(ckpt["env"], "checkpoint 'env'")["config"])


def env_id_from_checkpoint(ckpt: Mapping[str, Any]) -> str:
    """The gymnasium id of a loaded checkpoint's env spec."""
    return check_env_spec(ckpt["env"], "checkpoint 'env'")["id"]


def checkpoint_is_discrete(ckpt: Mapping[str, Any]) -> bool:
    """Whether a loaded checkpoint's actor picks discrete meta-actions (its env spec's ``discrete``)."""
    return check_env_spec(ckpt["env"], "checkpoint 'env'")["discrete"]


__all__ = [
    "ACTOR_FORMAT", "ACTOR_NAME", "CHECKPOINT_FORMAT", "CHECKPOINT_NAME", "FORMATS", "REEXPORT_COMMAND",
    "REQUIRED_KEYS", "CheckpointError", "actor_export", "build_actor", "check_env_spec", "checkpoint_is_discrete",
    "checkpoint_path", "env_config_from_checkpoint", "env_id_from_checkpoint", "env_spec", "export_actor",
    "load_checkpoint", "payload_sha256", "plain_actor_kwargs", "read_payload", "refresh_actor_export",
    "resolve_callable", "rng_state", "save_checkpoint", "save_run_checkpoint", "set_rng_state",
    "validate_checkpoint", "verify_checksum",
]
