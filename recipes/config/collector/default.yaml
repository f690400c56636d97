workers: auto                # one worker process per core
envs_per_worker: auto        # episodes stepped together in each worker (the native MergeRampBatchEnv, one
                             # policy call per step). auto: as many as keep 128 steps per episode slot and
                             # epoch, at most 16 (256 steps without carry_episodes; dsmop_torchrl.train.spec.resolve.
                             # resolve_envs_per_worker); 1 collects what the GymEnv path collects, bit for
                             # bit (the default until 2026-12-17)
simulator: auto              # how a worker simulates its episodes: batched (dsmop_torchrl.envs.batched_sim: the
                             # vehicles of all N episodes in one set of numpy arrays), serial (one env.step after
                             # another) or auto (batched where it runs the env config, else serial). The episodes
                             # are the same bit for bit with each (tests/test_batched_sim.py); batched is faster
carry_episodes: true         # an episode cut at an epoch's end goes on in the next epoch (SB3's and CleanRL's
                             # rollouts), so N episodes per worker need no long slots: auto steps 16 on 1 worker,
                             # 8 on 2.  All episodes restart, from the epoch's seed, at the epochs a resume can start
                             # from: every checkpoint.every epochs and a run's first epoch, so a resumed run collects
                             # what the uninterrupted one does.  false: every epoch starts fresh episodes (the
                             # default until the evening of 2026-12-17: docs/ says which runs used it)
frames_per_epoch: 2048       # ~30 episodes per epoch; 250 epochs = 512k frames, fits a 2-core machine
backend: local               # local: worker processes on this machine; ray: TorchRL's RayCollector (docs/distributed.md)
ray_address: null            # backend=ray: null starts a private local Ray instance; else a cluster address (auto, host:port)
