workers: auto                # one worker process per core
envs_per_worker: 1           # episodes stepped together in each worker (the native MergeRampBatchEnv, one
                             # policy call per step); 1 collects what the GymEnv path collects, bit for bit
frames_per_epoch: 2048       # ~30 episodes per epoch; 250 epochs = 512k frames, fits a 2-core machine
backend: local               # local: worker processes on this machine; ray: TorchRL's RayCollector (docs/distributed.md)
ray_address: null            # backend=ray: null starts a private local Ray instance; else a cluster address (auto, host:port)
