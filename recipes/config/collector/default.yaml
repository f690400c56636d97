workers: auto                # one worker process per core
frames_per_epoch: 2048       # ~30 episodes per epoch; 250 epochs = 512k frames, fits a 2-core machine
