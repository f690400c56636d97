"""The paper's baselines on the merge ramp: train, log, checkpoint, resume, evaluate (docs/baselines.md).

    python recipes/merge_baselines.py algo=ppo          # PPO, utility with a crash penalty
    python recipes/merge_baselines.py algo=sac          # SAC (discrete SAC on the meta-actions)
    python recipes/merge_baselines.py algo=ppo_lag      # PPO-Lagrangian
    python recipes/merge_baselines.py algo=sac_lag      # SAC-Lagrangian
    python recipes/merge_baselines.py algo=crpo         # CRPO
    python recipes/merge_baselines.py algo=npg          # NPG (TRPO), Table II's "Baseline (NPG)"
    python recipes/merge_baselines.py algo=ncr_sac      # NCR-SAC: DSMOP-Drive's policy step on SAC's critic (a deviation)
    python recipes/merge_baselines.py algo=ppo_lag resume=outputs/ppo_lag/seed0   # continue a killed run, in its directory

Same env, transform, frames per epoch, epochs, collectors, per-epoch seeding, metric names,
checkpoint format and final evaluation as recipes/merge_dsmop.py. One epoch: collect -> the agent's
``update(batch)`` (dsmop_torchrl.train.baselines): advantages / replay -> ConstraintCheck (and the
multiplier's update, before the policy update) -> the policy and critic updates.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.data import OneHot

from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import make_actor, make_value_module
from dsmop_torchrl.objectives import NaturalGradientUpdater
from dsmop_torchrl.objectives.crpo import CRPOUpdater
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
from dsmop_torchrl.objectives.multihead_sac import make_multihead_qvalue_network
from dsmop_torchrl.train import ConfigError
from dsmop_torchrl.train.baselines import (NCRSACAgent, PPOAgent, SACAgent, TrustRegionAgent, ValueCritics,
                                           make_qvalue_module)
from dsmop_torchrl.train.baselines.common import absorbing_success_utility
from dsmop_torchrl.train.spec.compose import recipe_reference
from dsmop_torchrl.train.spec.resolve import resolve_crash_penalty
from dsmop_torchrl.train.spec.rules import check_run_config
from dsmop_torchrl.train.spec.schema import BaselineRun
from dsmop_torchrl.objectives.shaping import HeadRewards
from dsmop_torchrl.train.dsmop import ALGOS as DSMOP_ALGOS, episode_horizon
from dsmop_torchrl.train.loop import TrainingRun, check_command_line, env_factory, prepare

ALGOS = ("ppo", "sac", "ppo_lag", "sac_lag", "crpo", "npg", "ncr_sac")
UNCONSTRAINED = ("ppo", "sac", "npg")  # crash_penalty=auto -> 1.0 for these, 0.0 for the others
CONFIG_DIR = Path(__file__).resolve().parent / "config"
#: the sections build() reads for each algorithm, beyond the shared ones (run, env, reward, collector,
#: model, constraint, logger, eval)
SECTIONS = {"ppo": ("critic", "ppo"), "ppo_lag": ("critic", "ppo", "lagrangian"), "sac": ("sac",),
            "sac_lag": ("sac", "lagrangian"), "npg": ("critic", "trpo"), "crpo": ("critic", "trpo"),
            "ncr_sac": ("sac", "ncr")}


def validate(cfg: DictConfig) -> dict:
    """The resolved config as a dict; raises ConfigError naming the key before anything runs.

    Each algorithm has only its own sections (recipes/config/algo/<algo>.yaml): a rule applies to the
    sections the config has."""
    c = OmegaConf.to_container(cfg, resolve=True)
    c.pop("hydra", None)
    if c.get("algo") in DSMOP_ALGOS:
        raise ConfigError(f"algo={c['algo']} is DSMOP-Drive: run it with recipes/merge_dsmop.py")
    if c.get("reward", {}).get("crash_penalty") == "auto":
        c["reward"]["crash_penalty"] = resolve_crash_penalty(c["reward"]["crash_penalty"],
                                                             constrained=c.get("algo") not in UNCONSTRAINED)
    check_run_config(c, recipe_reference(CONFIG_DIR, "merge_baselines", c.get("algo")) if c.get("algo") in ALGOS
                     else {}, ALGOS, BaselineRun)
    missing = [s for s in SECTIONS[c["algo"]] if s not in c]
    if missing:
        raise ConfigError(f"algo={c['algo']} needs the config section(s) {missing} (recipes/config/algo/{c['algo']}.yaml)")
    return c


def build(c: dict, obs_shape, action_spec) -> dict:
    """The actor (merge_dsmop's builder and checkpoint format) and the algorithm's agent."""
    m, algo = c["model"], c["algo"]
    obs_shape = tuple(obs_shape)
    actor_kwargs = dict(obs_shape=obs_shape, action_spec=action_spec, hidden=tuple(m["actor_hidden"]))
    actor = make_actor(**actor_kwargs)
    check = ConstraintCheck.from_config(c["constraint"])
    k = check.num_constraints
    lagrange = LagrangeMultiplier(c["constraint"]["cost_limit"], **c["lagrangian"]) if algo.endswith("_lag") else None
    if algo == "ncr_sac":
        if not isinstance(action_spec, OneHot):  # validate() refuses a continuous action config before this
            raise ConfigError(f"algo=ncr_sac needs the discrete meta-actions, got the action spec {action_spec}")
        r, s, n = c["reward"], c["sac"], action_spec.shape[-1]
        heads = HeadRewards(c["ncr"]["head_rewards"], v_max=r["v_max"], flow_scale=r["flow_scale"], w_steer=r["w_steer"],
                            horizon=episode_horizon(c), gamma=s["gamma"])
        qnets = [make_multihead_qvalue_network(obs_shape, n, 3, tuple(m["critic_hidden"]))
                 for _ in range(s["num_qvalue_nets"])]
        agent = NCRSACAgent(actor, qnets, make_qvalue_module(obs_shape, action_spec, tuple(m["critic_hidden"]), cost=True),
                            n, check, heads, xi=r["xi"], psi2=c["ncr"]["psi2"],
                            **{k: v for k, v in s.items() if k != "num_qvalue_nets"})
        return dict(actor=actor, actor_kwargs=actor_kwargs, agent=agent)
    if algo in ("sac", "sac_lag"):
        hidden = tuple(m["critic_hidden"])
        cost_qvalues = [make_qvalue_module(obs_shape, action_spec, hidden, cost=True) for _ in range(k)]
        agent = SACAgent(actor, make_qvalue_module(obs_shape, action_spec, hidden), action_spec, check,
                         lagrange=lagrange, cost_qvalues=cost_qvalues if lagrange else None, **c["sac"])
        return dict(actor=actor, actor_kwargs=actor_kwargs, agent=agent)

    def critic(out_key: str, heads: int):
        return make_value_module(obs_shape, num_heads=heads, latent_dim=m["latent_dim"], out_key=out_key,
                                 encoder_hidden=tuple(m["critic_hidden"]), head_hidden=tuple(m["head_hidden"]))

    critics = ValueCritics(critic("state_value", 1), critic("cost_value", k) if algo in ("ppo_lag", "crpo") else None,
                           **c["critic"])
    if algo in ("ppo", "ppo_lag"):
        agent = PPOAgent(actor, critics, check, lagrange=lagrange, **c["ppo"])
    elif algo == "npg":
        agent = TrustRegionAgent(actor, critics, check, NaturalGradientUpdater(actor, **c["trpo"]))
    else:
        agent = TrustRegionAgent(actor, critics, check, CRPOUpdater(actor, num_constraints=k, **c["trpo"]))
    return dict(actor=actor, actor_kwargs=actor_kwargs, agent=agent)


def stateful(parts: dict) -> dict:
    """The objects whose state a checkpoint holds."""
    return {k: parts[k] for k in ("actor", "agent")}


def train(cfg: DictConfig | Mapping) -> dict:
    """One run, config in, results out (``TrainingRun.finish``): ``cfg`` is the composed config
    (Hydra's, or a dict of ``dsmop_torchrl.train.spec.compose.compose_config``)."""
    cfg = cfg if isinstance(cfg, DictConfig) else OmegaConf.create(dict(cfg))
    c, out, ckpt = prepare(cfg, validate)
    torch.manual_seed(c["seed"])
    make_env, obs_shape, action_spec = env_factory(c)
    parts = build(c, obs_shape, action_spec)
    # success_end=absorbing, at the agent's own discount: SAC's, or the on-policy critics'
    end = (dict(horizon=episode_horizon(c), gamma=c["sac"]["gamma"] if "sac" in c else c["critic"]["gamma"])
           if c["success_end"] == "absorbing" else None)
    run = TrainingRun(c, out, ckpt, make_env, parts["actor"], parts["actor_kwargs"], stateful(parts))
    with run:
        for epoch, batch in run.epochs():  # seeded collection; none after a SIGINT/SIGTERM
            metrics = run.epoch_metrics(batch, crash_penalty=c["reward"]["crash_penalty"])  # epoch, frames, train/*
            if end is not None:
                absorbing_success_utility(batch, **end)  # after the metrics: train/* log the utility itself
            metrics.update(parts["agent"].update(batch))
            run.end_epoch(metrics)  # weights to the workers, time/*, log, periodic checkpoint
    return run.finish()  # exit 128 + signal after a signal; else the video, the final evaluation, the result


@hydra.main(config_path="config", config_name="merge_baselines", version_base=None)
def main(cfg: DictConfig) -> None:
    train(cfg)


if __name__ == "__main__":
    check_command_line(CONFIG_DIR, "merge_baselines")  # an unknown key: the closest names, before Hydra's own message
    main()
