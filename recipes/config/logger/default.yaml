backend: wandb               # wandb | csv | tensorboard | none
wandb_mode: offline          # offline: `wandb sync <output_dir>/wandb/offline-run-*` later
project: dsmop-torchrl
group: null                  # W&B group (null: the algo); a grid trial's is <grid>/<method> (dsmop_torchrl/grid.py)
tags: []                     # W&B tags (a grid trial adds its grid's and method's names)
job_type: train
video: true                  # a GIF of one evaluation episode at the end
