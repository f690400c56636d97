# expected episodic C_total d (ppo_lag, sac_lag, crpo, DSMOP-Drive; logged for all).  An ego crash
# costs 2 (the ego's and the other vehicle's indicator), so d = 0.2 allows at most ~10% crashed
# episodes; a first run with d = 0.5 settled at a ~30% crash ratio on the constraint boundary
# (docs/notebook/v0.md).
cost_limit: 0.2
tolerance: 0.0               # violated beyond d + tolerance. 0: every constrained method reacts to d itself (the Lagrangians ascend on J - d; docs/protocol.md)
# J over the episodes of the last `window` epochs, with its standard error SE; violated iff
# J - z * SE > cost_limit + tolerance (docs/environment.md, "The constraint check").  Every
# constrained method reads it (DSMOP-Drive's branch, CRPO's rectification, the Lagrangians' J; logged
# for all).  1 and 0: the single-batch point estimate of every shipped run; one batch's SE is ~0.18,
# the size of the limit.  window=5 z=1 was issue 11's candidate for DSMOP-Drive (docs/notebook/v1.md).
window: 1
z: 0.0
