"""The tensordict key convention of every loss and hook here: TorchRL's.

Keys are *relative*: what a step produced (reward, objectives, cost, done, terminated, the next
observation) is read at ``("next", key)`` with ``"next"`` implied, everything else at the root.
``set_keys(cost="my_cost")`` therefore reads ``("next", "my_cost")``; a key given with its
``"next"`` prefix is refused with the relative spelling in the message. See the "Keys" section of
docs/architecture.md for the table of every class's keys.

Examples:
    >>> next_key("cost"), next_key(("agent", "cost"))
    (('next', 'cost'), ('next', 'agent', 'cost'))
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

from tensordict.utils import NestedKey


def next_key(key: NestedKey) -> tuple:
    """``("next", *key)``: where a relative key with ``"next"`` implied is read."""
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


def check_key_names(owner, keys: Mapping[str, NestedKey], next_implied: Sequence[str] = (),
                    accepted: Sequence[str] | None = None) -> None:
    """Refuse unknown ``set_keys`` names, and ``"next"``-prefixed keys where ``"next"`` is implied.

    Args:
        owner: the object whose ``set_keys`` is called (named in the messages).
        keys: key name -> new key, as given to ``set_keys``.
        next_implied: the names of the keys read under ``"next"``.
        accepted: the accepted names; defaults to the fields of ``owner._AcceptedKeys``.

    Examples:
        >>> from dsmop_torchrl.hooks import ConstraintCheck
        >>> check_key_names(ConstraintCheck(1.0), {"cost": ("next", "c")}, ["cost"], ["cost", "done"])
        Traceback (most recent call last):
        ...
        ValueError: ConstraintCheck.set_keys(cost=('next', 'c')): keys are relative, "next" is implied (TorchRL's convention); use set_keys(cost='c')
    """
    if accepted is None:
        accepted = list(owner._AcceptedKeys.__dataclass_fields__)
    accepted = list(accepted)
    unknown = sorted(set(keys) - set(accepted))
    if unknown:
        raise ValueError(
            f"{type(owner).__name__}.set_keys: unknown key name(s) {unknown}; accepted names: {accepted}"
        )
    for name in next_implied:
        key = keys.get(name)
        if isinstance(key, tuple) and key and key[0] == "next":
            relative = key[1:] if len(key) > 2 else key[1]
            raise ValueError(
                f"{type(owner).__name__}.set_keys({name}={key!r}): keys are relative, \"next\" is implied "
                f"(TorchRL's convention); use set_keys({name}={relative!r})"
            )
