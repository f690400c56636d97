workers: auto                # one worker process per core
frames_per_epoch: 2048       # ~30 episodes per epoch; 250 epochs = 512k frames, fits a 2-core machine
backend: local               # local: worker processes on this machine; ray: TorchRL's RayCollector (docs/distributed.md)
ray_address: null            # backend=ray: null starts a private local Ray instance; else a cluster address (auto, host:port)
