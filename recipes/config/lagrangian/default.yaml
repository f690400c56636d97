# LagrangeMultiplier of ppo_lag and sac_lag, updated once per epoch before the policy update.
method: gradient             # gradient (dual ascent with its own optimizer) | pid (PID Lagrangian, Stooke et al. 2020)
init: 0.0
optimizer: adam              # adam (OmniSafe: ~lr per update, with momentum) | sgd (lambda += lr (J - d))
lr: 0.035                    # OmniSafe's lambda_lr
betas: [0.9, 0.999]
parameterization: projection # projection (max(0, .)) | softplus
upper_bound: null
kp: 0.1
ki: 0.01
kd: 0.01
pid_ema: 0.95
d_delay: 10
