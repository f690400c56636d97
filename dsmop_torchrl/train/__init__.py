"""Plumbing shared by the recipes: config checks, episode metrics, logging, checkpoints."""
from dsmop_torchrl.train.checkpoint import (
    CHECKPOINT_FORMAT,
    check_resume_compatible,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from dsmop_torchrl.train.metrics import episode_metrics
from dsmop_torchrl.train.run_logger import RunLogger
from dsmop_torchrl.train.spec.resolve import check_output_dir, resolve_workers
from dsmop_torchrl.train.spec.schema import ConfigError

__all__ = [
    "CHECKPOINT_FORMAT", "ConfigError", "RunLogger", "check_output_dir", "check_resume_compatible",
    "episode_metrics", "load_checkpoint", "resolve_workers", "rng_state",
    "save_checkpoint", "set_rng_state",
]
