"""DSR-MOPO and DC-JEPA objectives (paper Sec. III); the numerical core is ``functional``."""
from dsmop_torchrl.objectives.jepa import JEPALoss
from dsmop_torchrl.objectives.ncrpg import NCRPGUpdater
from dsmop_torchrl.objectives.trpo import NaturalGradientUpdater, SkipReason
from dsmop_torchrl.objectives.value import MultiHeadValueLoss

__all__ = ["JEPALoss", "MultiHeadValueLoss", "NCRPGUpdater", "NaturalGradientUpdater", "SkipReason"]
