"""Export a checkpoint's actor as plain data: ``actor.pt`` (kilobytes, ``torch.load(weights_only=True)``).

    python recipes/export_actor.py outputs/dsmop/seed0                       # -> outputs/dsmop/seed0/actor.pt
    python recipes/export_actor.py outputs/dsmop/seed0 --out reference/dsmop/seed0 --with-results

The export holds the actor's state dict, its builder and plain builder kwargs, the env spec and the
run spec of its training checkpoint, and a SHA-256 checksum (``dsmop_torchrl.checkpoint``);
``recipes/evaluate.py <dir or actor.pt>`` evaluates it on that env.  The training runs write one
beside every checkpoint; this recipe makes one from any checkpoint of the current format.
``--with-results`` also copies the run's ``results.json`` and ``metrics.jsonl`` next to the export.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from dsmop_torchrl.checkpoint import ACTOR_NAME, checkpoint_path, export_actor, load_checkpoint


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="checkpoint file, or a run directory holding checkpoint.pt")
    parser.add_argument("--out", default=None, help="output directory or file (default: beside the checkpoint)")
    parser.add_argument("--with-results", action="store_true",
                        help="also copy results.json and metrics.jsonl of the checkpoint's directory")
    args = parser.parse_args(argv)
    try:
        src = checkpoint_path(args.checkpoint)
        out = Path(args.out) if args.out else src.parent
        target = out if out.suffix else out / ACTOR_NAME
        if target.resolve() == src.resolve():
            raise ValueError(f"{src} is already the export: give --out another path")
        path = export_actor(src, out)
        export = load_checkpoint(path)  # read back, checksum verified
        if args.with_results:
            for name in ("results.json", "metrics.jsonl"):
                if (src.parent / name).is_file() and (src.parent / name).resolve() != (path.parent / name).resolve():
                    shutil.copyfile(src.parent / name, path.parent / name)
    except (FileNotFoundError, ValueError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB): {export['algo']}, epoch {export['epoch']}, "
          f"env {export['env']['id']}, sha256 {export['sha256'][:16]}...")
    return path


if __name__ == "__main__":
    main()
