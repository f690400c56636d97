backend: wandb               # wandb | csv | tensorboard | none
wandb_mode: offline          # offline: `wandb sync <output_dir>/wandb/offline-run-*` later
project: dsmop-torchrl
video: true                  # a GIF of one evaluation episode at the end
