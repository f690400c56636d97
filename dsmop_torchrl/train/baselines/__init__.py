"""The paper's baselines as agents with one ``update(batch)`` per epoch, usable on any env's batches.

* :class:`PPOAgent` -- PPO (TorchRL ``ClipPPOLoss`` on the scalar reward advantage) and, given a
  :class:`~dsmop_torchrl.objectives.lagrangian.LagrangeMultiplier`, PPO-Lagrangian.
* :class:`TrustRegionAgent` -- NPG/TRPO (``NaturalGradientUpdater`` on the reward advantage) and
  CRPO (``CRPOUpdater``: reward step, or the violated cost's descent).
* :class:`SACAgent` -- SAC (TorchRL ``DiscreteSACLoss`` / ``SACLoss``, replay buffer, soft target
  updates) and, given a multiplier and a cost Q-critic, SAC-Lagrangian.
* :class:`NCRSACAgent` -- NCR-SAC: DSR-MOPO's policy step (NCR-PG / rectification) on the multi-head
  soft Q critics of discrete SAC (a deviation from the paper, docs/method_map.md "NCR-SAC"); it reads
  ``("next", "objectives")`` ``[*, K]`` (or its head rewards' key) instead of the scalar reward.

Every agent reads the TorchRL batch keys ``("next", "reward")`` ``[*, 1]`` (the scalar utility),
``("next", "cost")`` ``[*, k]``, ``("next", "done")``, ``("next", "terminated")``, the actor's
observation key, ``"action"`` and ``"action_log_prob"``, and returns a dict of scalar metrics.
"""
from dsmop_torchrl.train.baselines.ncr_sac import NCRSACAgent
from dsmop_torchrl.train.baselines.on_policy import PPOAgent, TrustRegionAgent, ValueCritics, penalized_advantage
from dsmop_torchrl.train.baselines.sac import SACAgent, make_qvalue_module

__all__ = ["NCRSACAgent", "PPOAgent", "SACAgent", "TrustRegionAgent", "ValueCritics", "make_qvalue_module", "penalized_advantage"]
