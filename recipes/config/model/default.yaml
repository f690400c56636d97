# The actor every method shares (same builder, same checkpoint format) and the critics' encoder.
actor_hidden: [64, 64]
critic_hidden: [256, 256]    # V critics: encoder of make_value_module; SAC Q networks: MLP widths
latent_dim: 128
head_hidden: [64]
