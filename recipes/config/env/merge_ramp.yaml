# The merge ramp every method trains on (docs/environment.md).
id: dsmop/MergeRamp-v1       # the calibrated scenario; env=merge_ramp_v0 (or env.id=dsmop/MergeRamp-v0): the first one
density: medium              # training density level (low | medium | high); medium spans 0.5-0.9
config: {}                   # MergeRampEnv overrides (validated against MergeRampEnv.default_config);
                             # its default fast_simulation=true gives stock-identical trajectories
