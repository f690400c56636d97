"""Where a training run writes: ``output_dir``, ``resume=`` and ``overwrite=``, checked before any work.

* A new run writes into ``output_dir`` (default ``outputs/<algo>/seed<seed>``, a gitignored folder).
  A directory that already holds a run (a ``checkpoint.pt`` or a ``metrics.jsonl``) is refused,
  unless ``overwrite=true``, which first deletes the files a run writes there (:data:`RUN_OUTPUTS`).
* ``resume=<run dir or checkpoint file>`` continues that run in its own directory and writes nowhere
  else: ``output_dir`` becomes that directory; an ``output_dir=`` given on the command line that
  names another directory is refused.  ``resume=`` and ``overwrite=true`` exclude each other.
* The run directory is locked for the whole run (:func:`lock_run_directory`, ``<dir>/.lock``):
  a second training, or a resume, in a directory a live run holds is refused at once, naming the
  holder's PID and host, before it writes anything there.
"""
from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, MutableMapping
from pathlib import Path

from dsmop_torchrl import run_lock
from dsmop_torchrl.checkpoint import ACTOR_NAME, CHECKPOINT_NAME
from dsmop_torchrl.run_lock import DirLock
from dsmop_torchrl.train.spec.resolve import check_output_dir
from dsmop_torchrl.train.spec.schema import ConfigError

#: files whose presence marks a directory as holding a run
RUN_MARKERS = (CHECKPOINT_NAME, "metrics.jsonl")
#: what a run writes into its directory (deleted by ``overwrite=true``)
RUN_OUTPUTS = (CHECKPOINT_NAME, CHECKPOINT_NAME + ".tmp", ACTOR_NAME, ACTOR_NAME + ".tmp", "metrics.jsonl",
               "results.json", "results.md", "eval_episode.gif", "csv", "tensorboard", "wandb")


def overridden_keys() -> set[str] | None:
    """The config keys given on the command line of the running Hydra app (``None`` outside one)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        if not HydraConfig.initialized():
            return None
        overrides = HydraConfig.get().overrides.task
    except Exception:  # no hydra, or an app without overrides
        return None
    return {str(o).split("=", 1)[0].lstrip("+~") for o in overrides}


def resume_path(resume: str | os.PathLike) -> tuple[Path, Path]:
    """``(checkpoint file, run directory)`` of a ``resume=`` value (a run directory or a checkpoint file)."""
    path = Path(resume)
    ckpt = path / CHECKPOINT_NAME if path.is_dir() else path
    if not ckpt.is_file():
        raise FileNotFoundError(f"checkpoint not found: {ckpt} (resume= takes a run directory holding "
                                f"{CHECKPOINT_NAME}, or a training checkpoint file)")
    return ckpt, ckpt.parent


def existing_run(out: Path) -> list[str]:
    """The :data:`RUN_MARKERS` present in ``out``."""
    return [name for name in RUN_MARKERS if (out / name).exists()]


def run_directory(c: MutableMapping, output_dir_given: bool | None = None) -> tuple[Path, Path | None]:
    """``(run directory, checkpoint to resume or None)`` of the run config ``c``, from its
    ``output_dir`` / ``resume`` / ``overwrite``; sets ``c["output_dir"]`` to the run directory.
    Whether a new run's directory already holds one is :func:`check_no_run`'s question (asked once
    the directory is locked: :func:`lock_run_directory`).

    ``output_dir_given``: whether ``output_dir`` was set explicitly (``None``: ask Hydra; outside a
    Hydra app it counts as not given). Raises ``ConfigError`` / ``FileNotFoundError``; writes nothing."""
    overwrite = c.get("overwrite", False)
    if not isinstance(overwrite, bool):
        raise ConfigError(f"overwrite must be true or false, got {overwrite!r}")
    out_value = c.get("output_dir")
    if not isinstance(out_value, (str, os.PathLike)) or not str(out_value):
        raise ConfigError(f"output_dir must be a directory path, got {out_value!r}")
    if output_dir_given is None:
        keys = overridden_keys()
        output_dir_given = keys is not None and "output_dir" in keys
    if c.get("resume"):
        if overwrite:
            raise ConfigError("resume= continues a run and overwrite=true deletes one: give only one of them")
        ckpt, run_dir = resume_path(c["resume"])
        if output_dir_given and Path(out_value).resolve() != run_dir.resolve():
            raise ConfigError(f"resume= continues the run in its own directory {str(run_dir)!r}, but "
                              f"output_dir={str(out_value)!r} names another: drop output_dir= (or give the same "
                              "directory); to start a new run from elsewhere, leave out resume=")
        c["output_dir"] = str(run_dir)
        return run_dir, ckpt
    return Path(out_value), None


def check_no_run(out: Path, overwrite: bool) -> None:
    """A new run's directory must not hold a run (:data:`RUN_MARKERS`) unless ``overwrite``."""
    found = existing_run(out)
    if found and not overwrite:
        raise ConfigError(f"output_dir {str(out)!r} already holds a run ({', '.join(found)}): continue it with "
                          f"resume={out}, replace it with overwrite=true, or choose another output_dir=")


def resolve_output_dir(c: MutableMapping, output_dir_given: bool | None = None) -> tuple[Path, Path | None]:
    """:func:`run_directory`, and for a new run :func:`check_no_run`; writes nothing
    (:func:`prepare_output_dir` does)."""
    out, ckpt = run_directory(c, output_dir_given)
    if ckpt is None:
        check_no_run(out, c.get("overwrite", False))
    return out, ckpt


def lock_run_directory(out: Path, resuming: bool) -> DirLock:
    """This process's lock on the run directory ``out`` (created if needed), held for the whole run
    (:mod:`dsmop_torchrl.run_lock`): ``ConfigError`` naming the holder's PID and host while another
    run (a training, a resume) writes there, or if ``out`` is not writable."""
    what = f"{'the resumed run' if resuming else 'output_dir'} {str(out)!r}"
    try:
        return run_lock.acquire(out, what=what, advice="wait for that run to end, or choose another output_dir=")
    except run_lock.DirInUse as err:
        raise ConfigError(str(err)) from None
    except OSError as err:
        raise ConfigError(f"output_dir {str(out)!r} is not writable: {err}") from None


def prepare_output_dir(out: Path, overwrite: bool, outputs: Iterable[str] = RUN_OUTPUTS) -> Path:
    """Create ``out`` and prove it writable (``ConfigError`` if not); with ``overwrite`` delete the
    previous run's ``outputs`` there first (only if it holds a run: :data:`RUN_MARKERS`)."""
    out = check_output_dir(out)
    if overwrite and existing_run(out):
        for name in outputs:
            target = out / name
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            elif target.exists() or target.is_symlink():
                target.unlink()
    return out
