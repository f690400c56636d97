"""Re-export actor-only exports of the format ``dsmop-torchrl/actor-1`` into today's ``ACTOR_FORMAT``.

    python recipes/studies/reexport_actors.py                      # every reference/**/actor.pt
    python recipes/studies/reexport_actors.py outputs/dsmop/seed0/actor.pt

An actor-1 export kept its env as three loose entries (``env_id``, ``env_config``, ``discrete``) and an
``obs_key``; the current format holds them as one env spec (``dsmop_torchrl.checkpoint``). The weights,
the builder, the run's config and the source checksum are copied as they are, so the actor acts as
before. The old file's checksum is verified first, and the new file is read back through
``load_checkpoint``. A file already in the current format is left alone. Training checkpoints of an
older format are not converted: their runs cannot be resumed (export their actor before the upgrade).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from dsmop_torchrl.checkpoint import (
    ACTOR_FORMAT,
    CheckpointError,
    build_actor,
    env_spec,
    load_checkpoint,
    read_payload,
    save_checkpoint,
    verify_checksum,
)

OLD_FORMAT = "dsmop-torchrl/actor-1"
ROOT = Path(__file__).resolve().parents[2]


def reexport(path: str | Path) -> bool:
    """Rewrite the export at ``path`` in :data:`ACTOR_FORMAT`; False if it already is one."""
    path = Path(path)
    old = read_payload(path)
    if old.get("format") == ACTOR_FORMAT:
        load_checkpoint(path)  # verified, as any current file
        return False
    if old.get("format") != OLD_FORMAT:
        raise CheckpointError(f"{path}: format {old.get('format')!r}: only {OLD_FORMAT!r} actor exports convert")
    verify_checksum(old, path)
    new = {
        "algo": old["algo"], "epoch": old["epoch"], "frames": old["frames"], "config": old["config"],
        "env": env_spec(old["env_id"], old["env_config"], discrete=bool(old["discrete"]), obs_key=old["obs_key"]),
        "actor": old["actor"], "actor_builder": old["actor_builder"], "actor_kwargs": old["actor_kwargs"],
        "source_sha256": old["source_sha256"],
    }
    save_checkpoint(path, new, fmt=ACTOR_FORMAT)
    back = load_checkpoint(path)
    actor = build_actor(back, path)
    for name, tensor in old["actor"].items():  # the same weights, bit for bit
        if not torch.equal(actor.state_dict()[name], tensor):
            raise CheckpointError(f"{path}: weight {name} changed in the re-export")
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="*", type=Path, help="actor.pt files (default: every reference/**/actor.pt)")
    args = parser.parse_args(argv)
    paths = args.paths or sorted((ROOT / "reference").rglob("actor.pt"))
    try:
        for path in paths:
            print(f"{path}: {'re-exported' if reexport(path) else 'already ' + ACTOR_FORMAT}")
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
