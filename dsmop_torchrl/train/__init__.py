"""Plumbing shared by the recipes: config checks, episode metrics, logging, the resume rule."""
from dsmop_torchrl.train.checkpoint import check_resume_compatible
from dsmop_torchrl.train.metrics import episode_metrics
from dsmop_torchrl.train.run_logger import RunLogger
from dsmop_torchrl.train.spec.resolve import check_output_dir, resolve_workers
from dsmop_torchrl.train.spec.schema import ConfigError

__all__ = [
    "ConfigError", "RunLogger", "check_output_dir", "check_resume_compatible", "episode_metrics",
    "resolve_workers",
]
