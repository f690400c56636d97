# V critics of ppo, ppo_lag, npg and crpo: GAE + MSE regression after the policy step.
lr: 1.0e-3                   # [paper]
gamma: 0.99
lmbda: 0.95
epochs: 10                   # passes over the batch (DSMOP-Drive's K_v)
minibatch: 256
max_grad_norm: 1.0
