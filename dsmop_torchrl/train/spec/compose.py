"""Hydra composition of a recipe's config, the reference config of an algorithm (the keys its run may
have), and the check of command-line keys, which names the closest valid ones.

    python -m dsmop_torchrl.train.spec.compose --key-counts    # every algorithm's composed key count
"""
from __future__ import annotations

import argparse
import difflib
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import HydraException
from omegaconf import OmegaConf

from dsmop_torchrl.train.spec.schema import RUN_SPECS, ConfigError, settings

#: the recipes' config folder in a checkout (recipes/config/)
CONFIG_DIR = Path(__file__).resolve().parents[3] / "recipes" / "config"
#: keys whose content is free-form here (checked by their own code): the MergeRampEnv overrides
OPEN_KEYS = ("env.config",)


def compose_config(config_dir: str | os.PathLike, config_name: str, overrides: Sequence[str] = ()) -> dict:
    """The recipe config ``config_name`` as Hydra composes it from the groups in ``config_dir`` (the
    command line's ``overrides`` applied), resolved, as a plain dict without Hydra's own node.

    Inside a running ``@hydra.main`` app (or a caller's ``initialize_config_dir`` block) Hydra is
    already initialized on the recipes' config folder, and a nested initialization is refused: the
    running one composes. Raises ``ConfigError`` for an override Hydra cannot apply.
    """
    try:
        if GlobalHydra.instance().is_initialized():
            cfg = compose(config_name=config_name, overrides=list(overrides))
        else:
            with initialize_config_dir(config_dir=str(Path(config_dir).resolve()), version_base=None):
                cfg = compose(config_name=config_name, overrides=list(overrides))
    except HydraException as err:
        raise ConfigError(str(err).split("\n")[0]) from None
    c = OmegaConf.to_container(cfg, resolve=True)
    c.pop("hydra", None)
    return c


def recipe_reference(config_dir: str | os.PathLike, config_name: str, algo: str) -> dict:
    """The keys a run of ``algo`` may have: the recipe's composed config for ``algo=<algo>``, the
    reference of :func:`check_unknown_keys`."""
    return compose_config(config_dir, config_name, [f"algo={algo}"])


def check_unknown_keys(cfg: Mapping, reference: Mapping, prefix: str = "", open_keys: tuple = ()) -> None:
    """Raise ``ConfigError`` for any key of ``cfg`` absent from ``reference`` (recursively).

    ``open_keys`` are dotted paths whose content is free-form (checked elsewhere), e.g. ``env.config``.
    """
    for key, value in cfg.items():
        path = f"{prefix}{key}"
        if path in open_keys:
            continue
        if key not in reference:
            raise ConfigError(f"unknown config key {path!r}{_did_you_mean(key, reference, prefix)}; "
                              f"valid keys here: {', '.join(sorted(str(k) for k in reference))}")
        ref = reference[key]
        if isinstance(ref, Mapping) and ref and not isinstance(value, Mapping):
            raise ConfigError(f"{path} is a section of settings ({', '.join(sorted(str(k) for k in ref))}), got "
                              f"{value!r}: set one of them, e.g. {path}.{sorted(str(k) for k in ref)[0]}=...")
        if isinstance(value, Mapping) and isinstance(ref, Mapping):
            check_unknown_keys(value, ref, prefix=f"{path}.", open_keys=open_keys)


def _did_you_mean(key, siblings, prefix: str = "") -> str:
    """`` (did you mean 'x.y'?)`` for the closest sibling key names, or ``""``."""
    close = difflib.get_close_matches(str(key), [str(k) for k in siblings], n=2, cutoff=0.6)
    return f" (did you mean {' or '.join(repr(prefix + k) for k in close)}?)" if close else ""


def check_overrides(config_dir: str | os.PathLike, config_name: str, overrides: Sequence[str]) -> None:
    """Refuses a command-line setting the recipe's config does not have, before Hydra does, with the key
    and the closest valid names (Hydra's own message: ``Key 'x' is not in struct``). A recipe calls it
    on ``sys.argv[1:]``; it does nothing when the overrides compose (``+key=`` adds a key on purpose, and
    the run's unknown-key check then decides). Raises ``ConfigError``."""
    settings_given = [o for o in overrides if "=" in o and not o.startswith(("-", "hydra.", "hydra/"))]
    with initialize_config_dir(config_dir=str(Path(config_dir).resolve()), version_base=None):
        try:
            compose(config_name=config_name, overrides=settings_given)
            return
        except (HydraException, ValueError) as err:  # ValueError: e.g. a group set to a number
            found = re.search(r"full_key: (\S+)|Could not override '([^']+)'", f"{err}\n{err.__cause__}")
            if found is None:
                message = str(err).splitlines()[0]
                raise ConfigError(f"{_failing_override(config_name, settings_given, message)}{message}") from None
            bad = found.group(1) or found.group(2)
        keep = [o for o in settings_given if o.split("=", 1)[0].lstrip("+~") != bad]
        try:
            base = OmegaConf.to_container(compose(config_name=config_name, overrides=keep), resolve=False)
        except (HydraException, ValueError):  # another setting fails too: name this one alone
            raise ConfigError(f"unknown config key {bad!r}") from None
    node, prefix = base, ""
    for part in bad.split("."):  # down to the first name the config lacks
        if not isinstance(node, Mapping):
            raise ConfigError(f"unknown config key {bad!r}: {prefix.rstrip('.')!r} is a value, not a section")
        if part not in node:
            valid = ", ".join(sorted(str(k) for k in node if k not in ("hydra", "defaults")))
            raise ConfigError(f"unknown config key {bad!r}{_did_you_mean(part, node, prefix)}; valid keys "
                              f"{'here' if prefix else 'at the top'}: {valid}")
        node, prefix = node[part], f"{prefix}{part}."
    raise ConfigError(f"Hydra cannot apply the setting of {bad!r}")


def _failing_override(config_name: str, settings_given: Sequence[str], message: str) -> str:
    """``"<override>: "`` for the first setting that fails alone with ``message``, else ``""`` (the
    message then names it, or the settings fail only together)."""
    for setting in settings_given:
        try:
            compose(config_name=config_name, overrides=[setting])
        except (HydraException, ValueError) as err:
            if str(err).splitlines()[0] == message:
                return f"{setting}: "
    return ""


# --- the composed configs of all algorithms ----------------------------------------------------------------

def config_keys(c: Mapping, prefix: str = "") -> Iterator[str]:
    """The dotted keys of a composed config, each of :data:`OPEN_KEYS` counted once (its content is free-form)."""
    for key, value in c.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping) and path not in OPEN_KEYS:
            yield from config_keys(value, f"{path}.")
        else:
            yield path


def uncovered_keys(c: Mapping, spec: type) -> list[str]:
    """The keys of the composed config ``c`` that the run class ``spec`` has no entry for."""
    known = settings(spec)
    return [k for k in config_keys(c) if k not in known]


def algorithms(config_dir: str | os.PathLike = CONFIG_DIR) -> dict[str, str]:
    """``algo -> recipe`` for every file of ``config_dir/algo/``: the recipe whose run class covers
    the algorithm's composed config (merge_dsmop for any algo file with DSMOP-Drive's sections)."""
    out = {}
    for path in sorted(Path(config_dir, "algo").glob("*.yaml")):
        algo = path.stem
        misses = {name: len(uncovered_keys(recipe_reference(config_dir, name, algo), spec))
                  for name, spec in RUN_SPECS.items()}
        out[algo] = min(misses, key=misses.get)
    return out


def key_counts(config_dir: str | os.PathLike = CONFIG_DIR) -> dict[str, tuple[str, int]]:
    """``algo -> (recipe, number of keys of its composed config)`` (``env.config`` counts as one)."""
    return {algo: (recipe, len(list(config_keys(recipe_reference(config_dir, recipe, algo)))))
            for algo, recipe in algorithms(config_dir).items()}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m dsmop_torchrl.train.spec.compose", description=__doc__.split("\n")[0])
    parser.add_argument("--key-counts", action="store_true", help="print every algorithm's composed key count")
    parser.add_argument("--keys", metavar="ALGO", help="print each key of ALGO's composed config: type, range, doc")
    parser.add_argument("--config-dir", default=str(CONFIG_DIR), help="the recipes' config folder")
    args = parser.parse_args(argv)
    if args.key_counts:
        print("| algorithm | recipe | keys |\n|---|---|---|")
        for algo, (recipe, count) in key_counts(args.config_dir).items():
            print(f"| `{algo}` | {recipe} | {count} |")
    elif args.keys:
        recipe = algorithms(args.config_dir)[args.keys]
        known = settings(RUN_SPECS[recipe])
        for key in config_keys(recipe_reference(args.config_dir, recipe, args.keys)):
            s = known[key]
            print(f"{key}: {s.type} — {s.range.describe()} — {s.doc}")
    else:
        parser.print_help()


if __name__ == "__main__":
    main()
