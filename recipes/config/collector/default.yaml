workers: auto                # one worker process per core
envs_per_worker: auto        # episodes stepped together in each worker (the native MergeRampBatchEnv, one
                             # policy call per step). auto: as many as keep 256 steps per episode slot and
                             # epoch (2048 frames: 8 on 1 worker, 4 on 2; dsmop_torchrl.train.config.
                             # resolve_envs_per_worker); 1 collects what the GymEnv path collects, bit for
                             # bit (the default until 2026-12-17: every earlier run in docs/ used it)
simulator: auto              # how a worker simulates its episodes: batched (dsmop_torchrl.envs.batched_sim: the
                             # vehicles of all N episodes in one set of numpy arrays), serial (one env.step after
                             # another) or auto (batched where it runs the env config, else serial). The episodes
                             # are the same bit for bit with each (tests/test_batched_sim.py); batched is faster
frames_per_epoch: 2048       # ~30 episodes per epoch; 250 epochs = 512k frames, fits a 2-core machine
backend: local               # local: worker processes on this machine; ray: TorchRL's RayCollector (docs/distributed.md)
ray_address: null            # backend=ray: null starts a private local Ray instance; else a cluster address (auto, host:port)
