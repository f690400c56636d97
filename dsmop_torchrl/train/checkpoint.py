"""Checkpoints: atomic writes, RNG state, and the compatibility check for ``resume=``.

The format (documented in ``dsmop_torchrl.eval.protocol``) is the contract read by
``dsmop_torchrl.eval.CheckpointPolicy`` and ``recipes/evaluate.py``: ``{"format", "algo", "config", "actor", "actor_builder", "actor_kwargs",
"epoch", "frames", ...}``, every other entry being the recipe's own state.
"""
from __future__ import annotations

import os
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

# The format and its loader live with the code that reads checkpoints back (the evaluation).
from dsmop_torchrl.eval.protocol import CHECKPOINT_FORMAT, load_checkpoint  # noqa: E402,F401

#: config sections whose change makes a checkpoint unusable (shapes, algorithm, environment).
SHAPE_KEYS = ("algo", "model", "env")


def rng_state() -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def save_checkpoint(path: str | os.PathLike, state: Mapping[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (a kill mid-write leaves the previous file intact)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": CHECKPOINT_FORMAT, **state}, tmp)
    os.replace(tmp, path)
    return path


def _flatten(d: Mapping, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_resume_compatible(saved_config: Mapping, config: Mapping) -> None:
    """Refuse to resume when the algorithm, model or environment settings differ."""
    a = {k: v for k, v in _flatten(saved_config).items() if k.split(".")[0] in SHAPE_KEYS}
    b = {k: v for k, v in _flatten(config).items() if k.split(".")[0] in SHAPE_KEYS}
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if diff:
        details = "; ".join(f"{k}: checkpoint {a.get(k)!r} vs now {b.get(k)!r}" for k in diff[:6])
        raise ValueError(f"checkpoint is from an incompatible config ({details})")
