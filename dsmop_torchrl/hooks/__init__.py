"""Hooks: the constraint check of DSR-MOPO's constraint rectification."""
from dsmop_torchrl.hooks.constraint import ConstraintCheck, ConstraintReport

__all__ = ["ConstraintCheck", "ConstraintReport"]
