"""The evaluation protocol of Table I / II and result tables.

``evaluate`` runs a deterministic policy for a fixed set of seeded episodes per density level and
returns the Table I metrics; ``CheckpointPolicy`` turns a training checkpoint into the policy
factory it needs; ``format_markdown_table`` / ``format_table_i`` / ``aggregate_runs`` make tables.
See :mod:`dsmop_torchrl.eval.protocol` for the seeds and the metric definitions, and
:mod:`dsmop_torchrl.checkpoint` for the checkpoint format.  (torch is imported only when a checkpoint is loaded.)
"""
from dsmop_torchrl.eval.protocol import (
    CHECKPOINT_FORMAT,
    DEFAULT_ENVS_PER_WORKER,
    DEFAULT_EPISODES,
    EVAL_SEED_BASE,
    LEVEL_ORDER,
    LEVEL_SEED_STRIDE,
    PROTOCOL_VERSION,
    ActorPolicy,
    CheckpointPolicy,
    build_actor,
    check_training_seed,
    env_config_from_checkpoint,
    env_id_from_checkpoint,
    eval_seed,
    eval_seeds,
    evaluate,
    load_checkpoint,
    make_eval_env,
    policy_from_checkpoint,
    run_episode,
    run_episodes_batched,
    summarize,
)
from dsmop_torchrl.eval.tables import (
    aggregate_runs,
    format_markdown_row,
    format_markdown_table,
    format_table_i,
    write_results,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "DEFAULT_ENVS_PER_WORKER",
    "DEFAULT_EPISODES",
    "EVAL_SEED_BASE",
    "LEVEL_ORDER",
    "LEVEL_SEED_STRIDE",
    "PROTOCOL_VERSION",
    "ActorPolicy",
    "CheckpointPolicy",
    "aggregate_runs",
    "build_actor",
    "check_training_seed",
    "env_config_from_checkpoint",
    "env_id_from_checkpoint",
    "eval_seed",
    "eval_seeds",
    "evaluate",
    "format_markdown_row",
    "format_markdown_table",
    "format_table_i",
    "load_checkpoint",
    "make_eval_env",
    "policy_from_checkpoint",
    "run_episode",
    "run_episodes_batched",
    "summarize",
    "write_results",
]
