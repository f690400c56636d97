"""The run config check every training recipe makes before any work: the algorithm, the keys (against
the composed config of that algorithm), each key's range (the schema), and the rules between settings,
each written once here (a rule applies when the config has its section).
"""
from __future__ import annotations

from collections.abc import Mapping

from dsmop_torchrl.train.spec.compose import check_unknown_keys
from dsmop_torchrl.train.spec.resolve import (
    check_batched_simulator,
    check_env_config,
    check_ray_installed,
    check_ray_reachable,
    resolve_envs_per_worker,
    resolve_workers,
)
from dsmop_torchrl.train.spec.schema import ConfigError, check_settings, sections


def check_collector(c: Mapping) -> None:
    """The collector's frames split over its workers and their episode slots; Ray and the batched
    simulator where chosen."""
    collector = c["collector"]
    frames = collector["frames_per_epoch"]
    workers = resolve_workers(collector["workers"])
    if frames < 2 * workers:
        raise ConfigError(f"collector.frames_per_epoch must be >= 2 per worker ({workers} workers)")
    envs = resolve_envs_per_worker(collector)
    if envs > 1 and frames % (2 * workers * envs):
        raise ConfigError(f"collector.frames_per_epoch must be a multiple of 2 x collector.workers x "
                          f"collector.envs_per_worker ({2 * workers * envs}: at least 2 steps of every episode slot), "
                          f"got {frames}")
    if collector.get("backend", "local") == "ray":
        check_ray_installed()
        check_ray_reachable(collector.get("ray_address"))
        if frames % workers:  # the RayCollector splits a batch evenly
            raise ConfigError(f"collector.frames_per_epoch must be a multiple of collector.workers ({workers}) with "
                              f"collector.backend=ray, got {frames}")
    if collector.get("simulator", "auto") == "batched":
        check_batched_simulator(c)


def check_sections(c: Mapping) -> None:
    """The rules between the settings of a section, or of two (each where the config has the section)."""
    if sum(c["reward"]["xi"]) <= 0:
        raise ConfigError(f"reward.xi must have a positive sum (the utility's weights), got {c['reward']['xi']!r}")
    if "sac" in c and c["sac"]["buffer_size"] < c["sac"]["batch_size"]:
        raise ConfigError(f"sac.buffer_size must be >= sac.batch_size ({c['sac']['batch_size']}), "
                          f"got {c['sac']['buffer_size']}")
    if "ncr" in c:  # NCR-SAC: NCR-PG's weights, and Q critics over a finite action set
        if not all(x > 0 for x in c["reward"]["xi"]):
            raise ConfigError(f"reward.xi must be positive for algo={c['algo']} (NCR-PG's weights), got {c['reward']['xi']!r}")
        action = (c["env"]["config"].get("action") or {}).get("type", "DiscreteMetaAction")
        if action != "DiscreteMetaAction":
            raise ConfigError(f"algo={c['algo']} needs the discrete meta-actions: env.config.action.type is {action!r}, "
                              "expected 'DiscreteMetaAction' (its Q critics are over a finite action set)")


def check_run_config(c: Mapping, reference: Mapping, algos: tuple[str, ...], spec: type) -> None:
    """The checks every training recipe shares, all before any work: ``algo`` (one of ``algos``),
    unknown keys (against ``reference``, the recipe's composed config for that algo:
    :func:`~dsmop_torchrl.train.spec.compose.recipe_reference`), every key's range in the run class
    ``spec`` (:data:`~dsmop_torchrl.train.spec.schema.RUN_SPECS`), the env config, and the rules between
    settings. Raises ``ConfigError`` naming the key."""
    if c.get("algo") not in algos:
        raise ConfigError(f"unknown algo {c.get('algo')!r}; valid: {', '.join(algos)}")
    reference = {k: v for k, v in reference.items() if k != "defaults"}
    check_unknown_keys(c, reference, open_keys=("env.config",))
    for name, (_, optional, _) in sections(spec).items():
        if not optional and name not in c:
            raise ConfigError(f"the config has no {name} section (recipes/config/)")
    check_settings(c, spec)
    check_env_config(c["env"]["config"])
    check_sections(c)
    check_collector(c)
