"""``RunLogger``: one place for a run's metrics — ``metrics.jsonl`` (always; plots and resume read
it) plus a TorchRL logger (W&B offline by default, CSV, TensorBoard, or none)."""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

BACKENDS = ("wandb", "csv", "tensorboard", "none")
#: the per-level metrics of the evaluation's W&B table (``eval/table``), Table I's three first
RESULT_COLUMNS = ("success_rate", "avg_cost", "avg_step_reward", "crash_rate", "timeout_rate", "mean_speed",
                  "episode_length", "n_episodes")


def artifact_safe(name: str) -> str:
    """A W&B artifact name (letters, digits, ``-``, ``_``, ``.``) for any string.

    >>> artifact_safe("v1_tables/DSMOP-Drive (paper)-seed100")
    'v1_tables-DSMOP-Drive__paper_-seed100'
    """
    return re.sub(r"[^A-Za-z0-9._-]", "_", name.replace("/", "-"))


class RunLogger:
    """Logs scalars per epoch to ``<run_dir>/metrics.jsonl`` and to the chosen TorchRL logger.

    Args:
        run_dir: the run's output directory.
        backend: one of ``BACKENDS``.  ``wandb`` runs offline unless ``wandb_mode="online"``;
            the offline run directory (``<run_dir>/wandb``) can be uploaded later with ``wandb sync``.
        exp_name, project: W&B names.
        group, tags, job_type: the W&B run's group (the seeds of one method), tags and job type.
        run_id: reuse an id to append to the same W&B run on resume.
        truncate_after_epoch: on resume, drop ``metrics.jsonl`` lines of epochs after this one (they
            were logged after the checkpoint that is being resumed, and will be logged again).
    """

    def __init__(self, run_dir, backend: str = "wandb", exp_name: str = "run", project: str = "dsmop-torchrl",
                 run_id: str | None = None, wandb_mode: str = "offline", config: dict | None = None,
                 truncate_after_epoch: int | None = None, group: str | None = None, tags: list[str] | None = None,
                 job_type: str | None = None) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"logger.backend must be one of {BACKENDS}, got {backend!r}")
        if wandb_mode not in ("offline", "online", "disabled"):
            raise ValueError(f"logger.wandb_mode must be offline, online or disabled, got {wandb_mode!r}")
        self.run_dir = Path(run_dir)
        self.metrics_path = self.run_dir / "metrics.jsonl"
        if truncate_after_epoch is not None and self.metrics_path.exists():
            keep = [line for line in self.metrics_path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("epoch", -1) <= truncate_after_epoch]
            self.metrics_path.write_text("".join(line + "\n" for line in keep))
        self.backend = backend
        self.logger = None
        if backend == "wandb":
            from torchrl.record.loggers.wandb import WandbLogger

            self.logger = WandbLogger(exp_name=exp_name, offline=wandb_mode == "offline", save_dir=str(self.run_dir),
                                      id=run_id, project=project, config=config, resume="allow",
                                      mode=wandb_mode, log_env_packages=False, group=group,
                                      tags=list(tags or []), job_type=job_type)
        elif backend == "csv":
            from torchrl.record.loggers.csv import CSVLogger

            self.logger = CSVLogger(exp_name=exp_name, log_dir=str(self.run_dir / "csv"))
        elif backend == "tensorboard":
            from torchrl.record.loggers.tensorboard import TensorboardLogger

            self.logger = TensorboardLogger(exp_name=exp_name, log_dir=str(self.run_dir / "tensorboard"))

    @property
    def run_id(self) -> str | None:
        if self.backend == "wandb" and self.logger is not None:
            return self.logger.experiment.id
        return None

    def log(self, metrics: dict[str, Any], step: int) -> None:
        record = {k: (v.item() if hasattr(v, "item") else v) for k, v in metrics.items()}
        with self.metrics_path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        if self.logger is not None:
            for name, value in record.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                    self.logger.log_scalar(name, float(value), step=step)

    def log_gif(self, name: str, frames, path: Path, fps: int = 5) -> Path | None:
        """Save ``frames`` ([T, H, W, 3] uint8) as a GIF and attach it to the W&B run (no moviepy needed)."""
        from PIL import Image

        if len(frames) == 0:
            return None
        images = [Image.fromarray(frame) for frame in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        if self.backend == "wandb" and self.logger is not None:
            import wandb

            self.logger.experiment.log({name: wandb.Video(str(path), format="gif")})
        return path

    def log_results(self, results: dict, files: list[Path], artifact_name: str) -> None:
        """The end of a run on W&B: the evaluation's per-level metrics as a ``wandb.Table`` (``eval/table``,
        one row per density level: the Table I columns and more), and ``files`` (results.json,
        metrics.jsonl, actor.pt) as one artifact of type ``run-results``. Nothing for other backends."""
        if self.backend != "wandb" or self.logger is None:
            return
        import wandb

        table = wandb.Table(columns=["level", *RESULT_COLUMNS])
        for level, m in results["levels"].items():
            table.add_data(level, *(m.get(k) for k in RESULT_COLUMNS))
        self.logger.experiment.log({"eval/table": table})
        artifact = wandb.Artifact(artifact_safe(artifact_name), type="run-results",
                                  metadata={"levels": list(results["levels"]), "machine": results.get("machine")})
        for path in files:
            if Path(path).is_file():
                artifact.add_file(str(path))
        self.logger.experiment.log_artifact(artifact)

    def close(self) -> None:
        if self.backend == "wandb" and self.logger is not None:
            self.logger.experiment.finish()
