# MultiObjectiveReward (dsmop_torchrl.transforms): the objectives of Eq. 11-14 and the utility.
w_steer: 0.5                 # Eq. 13 steering weight: steering is rarer than acceleration, half weight
lambda_c: 1.0                # Eq. 14: a prohibited action costs as much as one crash indicator
xi: [1.0, 1.0, 1.0]          # equal weights of (eff, flow, comf) in the utility and in NCR-PG
v_max: 30.0                  # utility: progress at the road's top speed -> 1
flow_scale: 10.0             # utility: a 10 m/s mismatch with the neighbours -> 0
# subtracted from the utility on an ego crash. auto: 1.0 for ppo, sac and npg (which see no cost
# and would otherwise learn nothing from a crash but the lost future utility), 0.0 for the
# constrained methods (ppo_lag, sac_lag, crpo and DSMOP-Drive: they see crashes through the cost).
# Logged train/avg_step_reward is always the penalty-free utility (train/avg_step_reward_penalized:
# what the agent optimised).
crash_penalty: auto
