"""The evaluation protocol of Table I / II and result tables.

``evaluate`` runs a deterministic policy for a fixed set of seeded episodes per density level and
returns the Table I metrics; :class:`dsmop_torchrl.eval.checkpoint_policy.CheckpointPolicy` turns a
checkpoint into the policy factory it needs; ``format_markdown_table`` / ``format_table_i`` / ``aggregate_runs`` make tables.
See :mod:`dsmop_torchrl.eval.protocol` for the seeds and the metric definitions, and
:mod:`dsmop_torchrl.checkpoint` for the checkpoint format.
"""
from dsmop_torchrl.eval.protocol import (
    DEFAULT_ENVS_PER_WORKER,
    DEFAULT_EPISODES,
    EVAL_SEED_BASE,
    LEVEL_ORDER,
    LEVEL_SEED_STRIDE,
    PROTOCOL_VERSION,
    check_training_seed,
    eval_seed,
    eval_seeds,
    evaluate,
    make_eval_env,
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
    "DEFAULT_ENVS_PER_WORKER",
    "DEFAULT_EPISODES",
    "EVAL_SEED_BASE",
    "LEVEL_ORDER",
    "LEVEL_SEED_STRIDE",
    "PROTOCOL_VERSION",
    "aggregate_runs",
    "check_training_seed",
    "eval_seed",
    "eval_seeds",
    "evaluate",
    "format_markdown_row",
    "format_markdown_table",
    "format_table_i",
    "make_eval_env",
    "run_episode",
    "run_episodes_batched",
    "summarize",
    "write_results",
]
