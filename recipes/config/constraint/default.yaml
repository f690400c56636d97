# expected episodic C_total d (ppo_lag, sac_lag, crpo, DSMOP-Drive; logged for all).  An ego crash
# costs 2 (the ego's and the other vehicle's indicator), so d = 0.2 allows at most ~10% crashed
# episodes; a first run with d = 0.5 settled at a ~30% crash ratio on the constraint boundary
# (docs/results.md).
cost_limit: 0.2
tolerance: 0.05              # a constraint counts as violated beyond d + tolerance
