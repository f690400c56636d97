# The first scenario, dsmop/MergeRamp-v0 (docs/environment.md, "v0 -> v1"), for the v0 runs of docs/notebook/v0.md.
defaults:
  - merge_ramp
  - _self_
id: dsmop/MergeRamp-v0
