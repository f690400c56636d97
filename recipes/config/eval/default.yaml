# The evaluation protocol of Table I (dsmop_torchrl/eval/protocol.py, its docstring): fixed seeds, deterministic policy;
# each worker steps 16 episodes together with the batched simulator (the results do not depend on it).
episodes: 400                # [paper] per density level
levels: [low, medium, high]
workers: auto
run: true                    # evaluate the final policy at the end of training
