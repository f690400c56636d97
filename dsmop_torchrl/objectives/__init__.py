"""DSR-MOPO and DC-JEPA objectives (paper Sec. III) and the baselines' pieces (CRPO, the Lagrange multiplier,
the cost Q-critic of SAC-Lag, NCR-SAC's policy step); the numerical core is ``functional``."""
from dsmop_torchrl.objectives.cost_critic import CostQValueLoss
from dsmop_torchrl.objectives.crpo import CRPOUpdater
from dsmop_torchrl.objectives.jepa import JEPALoss
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
from dsmop_torchrl.objectives.ncr_sac import NCRSACUpdater
from dsmop_torchrl.objectives.ncrpg import NCRPGUpdater
from dsmop_torchrl.objectives.trpo import NaturalGradientUpdater, SkipReason
from dsmop_torchrl.objectives.value import MultiHeadValueLoss

__all__ = [
    "CRPOUpdater", "CostQValueLoss", "JEPALoss", "LagrangeMultiplier", "MultiHeadValueLoss", "NCRPGUpdater",
    "NCRSACUpdater", "NaturalGradientUpdater", "SkipReason",
]
