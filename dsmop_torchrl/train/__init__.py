"""Plumbing shared by the recipes: config checks, episode metrics, logging, the resume rule."""
from dsmop_torchrl.train.checkpoint import check_resume_compatible
from dsmop_torchrl.train.config import ConfigError, check_output_dir, check_unknown_keys, resolve_workers
from dsmop_torchrl.train.metrics import episode_metrics
from dsmop_torchrl.train.run_logger import RunLogger

__all__ = [
    "ConfigError", "RunLogger", "check_output_dir", "check_resume_compatible", "check_unknown_keys",
    "episode_metrics", "resolve_workers",
]
