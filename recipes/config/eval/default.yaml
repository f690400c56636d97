# The evaluation protocol of Table I (docs/evaluation.md): fixed seeds, deterministic policy.
episodes: 400                # [paper] per density level
levels: [low, medium, high]
workers: auto
run: true                    # evaluate the final policy at the end of training
