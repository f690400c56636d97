"""Fork a training run: its checkpoint in a new directory, with some settings changed, to resume there.

    python recipes/fork_run.py outputs/v1/dsmop_e250_carry/seed0 outputs/v1/fork_f8192/seed0 \
        collector.frames_per_epoch=8192 epochs=275
    python recipes/merge_dsmop.py resume=outputs/v1/fork_f8192/seed0 collector.frames_per_epoch=8192 epochs=275 \
        logger.backend=none logger.video=false

``resume=`` refuses a config that differs from the checkpoint's in anything that shaped the training
(dsmop_torchrl/train/checkpoint.py). A continuation study (what would more training under other
settings do from this state?) needs exactly such a difference, so this writes a copy of the
checkpoint whose recorded config has the new values, beside a copy of the run's metrics.jsonl (the curve goes on from it) and a
``forked_from.json`` naming the source and the settings. The source run is not touched. Only settings
that stay out of the checkpoint's state can work: the resumed run rebuilds every object from the
config and loads the checkpoint's state into it, so a setting the state also holds (a network
width, a learning rate in the optimizer's state, GAE's lambda, the constraint's limit) would be set
back. The fork refuses those, naming the state entries
(:func:`~dsmop_torchrl.train.checkpoint.check_settings_outside_state`). Episodes restart at
the resumed epoch, as after any resume from a checkpoint written at the end of a run. The resume
command repeats the fork's settings and every other non-default setting of the source run (e.g. its
``seed=``): resume compares them all.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from dsmop_torchrl import run_lock
from dsmop_torchrl.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from dsmop_torchrl.train.checkpoint import check_settings_outside_state, parse_settings, run_env_spec, with_settings


def _built_state(c: dict) -> dict:
    """The state a checkpoint holds, of the objects the recipe of ``c["algo"]`` builds from ``c``."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # the recipes, when imported from elsewhere
    import merge_baselines
    import merge_dsmop

    from dsmop_torchrl.train.loop import env_factory

    recipe = merge_baselines if c["algo"] in merge_dsmop.BASELINES else merge_dsmop
    _, obs_shape, action_spec = env_factory(c)
    parts = recipe.build(c, obs_shape, action_spec)
    return {name: obj.state_dict() for name, obj in recipe.stateful(parts).items()}


def _holds_files(target: Path) -> bool:
    """Whether ``target`` holds anything but a run lock's file (a killed run's is left behind)."""
    return target.exists() and any(p.name != run_lock.LOCK_NAME for p in target.iterdir())


def fork(source, target, settings: dict) -> dict:
    """Write the fork of run directory (or checkpoint) ``source`` into the new directory ``target``;
    returns the fork's config."""
    source, target = Path(source), Path(target)
    src_dir = source.parent if source.suffix == ".pt" else source
    ckpt = load_checkpoint(source)
    if "state" not in ckpt:
        raise ValueError(f"{source}: an actor-only export holds no training state to continue from")
    if _holds_files(target):
        raise FileExistsError(f"{target} exists and is not empty: the fork goes into a new directory")
    saved = ckpt["config"]
    config = with_settings(saved, settings)
    check_settings_outside_state(_built_state, saved, config)  # e.g. critic.lr: the optimizer's is loaded back
    try:  # the target is a run directory: locked while the fork writes it (a run there is refused)
        lock = run_lock.acquire(target, what=f"the fork's target {str(target)!r}")
    except run_lock.DirInUse as err:
        raise FileExistsError(str(err)) from None
    try:
        if _holds_files(target):  # a run started there meanwhile
            raise FileExistsError(f"{target} exists and is not empty: the fork goes into a new directory")
        save_checkpoint(target / CHECKPOINT_NAME, {**ckpt, "config": config, "env": run_env_spec(config)})
        if (src_dir / "metrics.jsonl").is_file():
            shutil.copyfile(src_dir / "metrics.jsonl", target / "metrics.jsonl")
        (target / "forked_from.json").write_text(json.dumps(
            {"source": str(source), "epoch": ckpt["epoch"], "settings": settings}, indent=1))
    finally:
        run_lock.release(lock)
    return config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", help="a run directory or its checkpoint.pt")
    parser.add_argument("target", help="the new run directory")
    parser.add_argument("settings", nargs="*", metavar="KEY=VALUE", help="dotted config keys (YAML values)")
    args = parser.parse_args(argv)
    try:
        settings = parse_settings(args.settings)
    except ValueError as err:
        parser.error(str(err))
    try:
        config = fork(args.source, args.target, settings)
    except (KeyError, ValueError, FileExistsError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"forked into {args.target}; continue with: resume={args.target} seed={config.get('seed', 0)} "
          + " ".join(args.settings) + " (and the source run's other non-default settings)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
