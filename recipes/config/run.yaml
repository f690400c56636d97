# The run's own settings, shared by merge_dsmop.yaml and merge_baselines.yaml: which seed, how long,
# where it writes, and how often it checkpoints.
seed: 0                      # training seeds must stay below 1000 (evaluation seeds start at 1e9)
output_dir: outputs/${algo}/seed${seed}   # gitignored; a directory holding a run is refused (see overwrite)
resume: null                 # a run directory (or its checkpoint.pt) to continue, in that directory
overwrite: false             # true: replace the run already in output_dir
epochs: 250                  # [paper]
threads: auto                # torch threads of the training process, i.e. the update: the collector's workers (1
                             # thread each) wait while it runs. auto: torch's own count (the cores, or
                             # OMP_NUM_THREADS). Beside other work on the same cores use 1: a 2-thread update
                             # then waits for the busy core (docs/performance.md). The episodes do not depend on
                             # it; the update's floats do (a weight gradient's sum over the batch is split by thread)
progress: true
checkpoint:
  every: 10                  # epochs
