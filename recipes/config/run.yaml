# The run's own settings, shared by merge_dsmop.yaml and merge_baselines.yaml: which seed, how long,
# where it writes, and how often it checkpoints.
seed: 0                      # training seeds must stay below 1000 (evaluation seeds start at 1e9)
output_dir: outputs/${algo}/seed${seed}   # gitignored; a directory holding a run is refused (see overwrite)
resume: null                 # a run directory (or its checkpoint.pt) to continue, in that directory
overwrite: false             # true: replace the run already in output_dir
epochs: 250                  # [paper]
device: cpu
progress: true
checkpoint:
  every: 10                  # epochs
