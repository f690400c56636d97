workers: auto                # one worker process per core
envs_per_worker: auto        # episodes stepped together in each worker (the native MergeRampBatchEnv, one
                             # policy call per step). auto: as many as keep 128 steps per episode slot and
                             # epoch, at most 16 (dsmop_torchrl.train.spec.resolve.resolve_envs_per_worker); 1
                             # collects what the GymEnv path collects, bit for bit. An episode cut at an epoch's
                             # end goes on in the next epoch; all restart, from the epoch's seed, at the epochs a
                             # resume can start from (every checkpoint.every epochs and a run's first epoch)
simulator: auto              # how a worker simulates its episodes: batched (dsmop_torchrl.envs.batched_sim: the
                             # vehicles of all N episodes in one set of numpy arrays), serial (one env.step after
                             # another) or auto (batched where it runs the env config, else serial). The episodes
                             # are the same bit for bit with each (tests/test_batched_sim.py); batched is faster
frames_per_epoch: 2048       # ~30 episodes per epoch; 250 epochs = 512k frames, fits a 2-core machine
backend: local               # local: worker processes on this machine; ray: TorchRL's RayCollector (docs/distributed.md)
ray_address: null            # backend=ray: null starts a private local Ray instance; else a cluster address (auto, host:port)
