# A tiny grid (2 methods x 2 seeds, a few hundred frames each): CI runs it (tests/test_grid.py) and
# it shows what a grid writes in about a minute:  python recipes/grid.py recipes/grids/smoke.yaml
name: smoke
table: 1
methods:
  DSMOP-Drive: {recipe: merge_dsmop, overrides: [critic.k_v=1]}
  PPO-Lag: {recipe: merge_baselines, overrides: [algo=ppo_lag, critic.epochs=1, ppo.epochs=1]}
seeds: [0, 1]
overrides: [epochs=2, collector.frames_per_epoch=128, logger.backend=none, logger.video=false,
            "model.critic_hidden=[32]", model.latent_dim=16, eval.episodes=2, checkpoint.every=1]
trial: {num_cpus: 1, collector_workers: 1}
