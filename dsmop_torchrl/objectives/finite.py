"""The losses' input guard: a nan or inf in an entry a loss reads is refused by name, instead of
coming out as a nan loss (and nan weights after the optimizer step)."""
from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict.utils import NestedKey


def check_finite(owner: object, entries: Mapping[NestedKey, torch.Tensor]) -> None:
    """Raise ``ValueError`` naming ``owner``'s class and the first entry of ``entries`` (key ->
    tensor) that holds a non-finite value, with how many it holds; integer and bool tensors pass."""
    for key, value in entries.items():
        if not (value.is_floating_point() or value.is_complex()):
            continue
        finite = torch.isfinite(value)
        if not bool(finite.all()):
            bad = int((~finite).sum())
            raise ValueError(f"{type(owner).__name__}: the input entry {key!r} holds {bad} non-finite value(s) "
                             f"(nan or inf) of {value.numel()}; check the batch (the env, the reward, the "
                             "advantages) before this loss")
