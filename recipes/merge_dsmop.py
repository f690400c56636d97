"""DSMOP-Drive on the merge ramp: train, log, checkpoint, resume, evaluate.

    python recipes/merge_dsmop.py                                   # DSMOP-Drive (250 epochs)
    python recipes/merge_dsmop.py algo=dsmop_paper                  # in the paper's own configuration
    python recipes/merge_dsmop.py algo=dsmop_no_jepa                # ablation: w/o DC-JEPA
    python recipes/merge_dsmop.py algo=dsmop_no_dsrmopo             # ablation: w/o DSR-MOPO
    python recipes/merge_dsmop.py resume=outputs/dsmop/seed0        # continue a killed run, in its directory
    python recipes/merge_dsmop.py epochs=2 collector.frames_per_epoch=256 eval.episodes=2 logger.backend=none

Same env, transform, collectors, per-epoch seeding, checkpoint format and final evaluation as
recipes/merge_baselines.py. One epoch: collect -> the agent's ``update(batch)``
(:class:`dsmop_torchrl.train.dsmop.DSMOPAgent`), the paper's three stages (Sec. III-A, Fig. 1):
(A) policy evaluation: K_v passes of MultiHeadValueLoss + lambda_JEPA * JEPALoss with the lagged
target critic -> advantages recomputed with the refined values -> ConstraintCheck -> (B) one NCR-PG
step if every constraint holds, else (C) a rectification step on the most violated one.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from dsmop_torchrl.modules import make_actor
from dsmop_torchrl.train import ConfigError
from dsmop_torchrl.train.dsmop import ALGOS, DSMOPAgent
from dsmop_torchrl.train.loop import TrainingRun, check_command_line, env_factory, prepare
from dsmop_torchrl.train.spec.compose import recipe_reference
from dsmop_torchrl.train.spec.resolve import resolve_crash_penalty
from dsmop_torchrl.train.spec.rules import check_run_config
from dsmop_torchrl.train.spec.schema import DSMOPRun

CONFIG_DIR = Path(__file__).resolve().parent / "config"
BASELINES = ("ppo", "sac", "ppo_lag", "sac_lag", "crpo", "npg", "ncr_sac")  # recipes/merge_baselines.py's


def validate(cfg: DictConfig) -> dict:
    """The resolved config as a dict; raises ConfigError naming the key before anything runs."""
    c = OmegaConf.to_container(cfg, resolve=True)
    c.pop("hydra", None)
    if c.get("algo") in BASELINES:
        raise ConfigError(f"algo={c['algo']} is a baseline: run it with recipes/merge_baselines.py")
    if c.get("reward", {}).get("crash_penalty") == "auto":  # DSMOP-Drive sees crashes through the cost only
        c["reward"]["crash_penalty"] = resolve_crash_penalty(c["reward"]["crash_penalty"], constrained=True)
    check_run_config(c, recipe_reference(CONFIG_DIR, "merge_dsmop", c.get("algo")) if c.get("algo") in ALGOS else {},
                     ALGOS, DSMOPRun)
    if c["algo"] == "dsmop_no_jepa" and c["jepa"]["coef"] != 0:
        raise ConfigError(f"jepa.coef must be 0 for algo=dsmop_no_jepa (w/o DC-JEPA is lambda_JEPA = 0), "
                          f"got {c['jepa']['coef']!r}")
    return c


def build(c: dict, obs_shape, action_spec) -> dict:
    """The actor (the checkpoint's actor builder) and the DSMOP-Drive agent around it."""
    actor_kwargs = dict(obs_shape=tuple(obs_shape), action_spec=action_spec, hidden=tuple(c["model"]["actor_hidden"]))
    actor = make_actor(**actor_kwargs)
    return dict(actor=actor, actor_kwargs=actor_kwargs, agent=DSMOPAgent.from_config(c, actor, obs_shape, action_spec))


def stateful(parts: dict) -> dict:
    """The objects whose state a checkpoint holds (the targets live inside the agent's losses)."""
    return {k: parts[k] for k in ("actor", "agent")}


def train(cfg: DictConfig | Mapping) -> dict:
    """One run, config in, results out (``TrainingRun.finish``): ``cfg`` is the composed config
    (Hydra's, or a dict of ``dsmop_torchrl.train.spec.compose.compose_config``)."""
    cfg = cfg if isinstance(cfg, DictConfig) else OmegaConf.create(dict(cfg))
    c, out, ckpt = prepare(cfg, validate)
    torch.manual_seed(c["seed"])
    make_env, obs_shape, action_spec = env_factory(c)
    parts = build(c, obs_shape, action_spec)
    run = TrainingRun(c, out, ckpt, make_env, parts["actor"], parts["actor_kwargs"], stateful(parts))
    with run:
        for epoch, batch in run.epochs():  # seeded collection; none after a SIGINT/SIGTERM
            metrics = run.epoch_metrics(batch)  # epoch, frames, algo, seed, train/*
            metrics.update(parts["agent"].update(batch))  # stages A, B/C: critic/*, constraint/*, policy/*
            run.end_epoch(metrics)  # weights to the workers, time/*, log, periodic checkpoint
    return run.finish()  # exit 128 + signal after a signal; else the video, the final evaluation, the result


@hydra.main(config_path="config", config_name="merge_dsmop", version_base=None)
def main(cfg: DictConfig) -> None:
    train(cfg)


if __name__ == "__main__":
    check_command_line(CONFIG_DIR, "merge_dsmop")  # an unknown key: the closest names, before Hydra's own message
    main()
