"""DSMOP-Drive on the merge ramp: train, log, checkpoint, resume, evaluate.

    python recipes/merge_dsmop.py                                   # the paper's setup (250 epochs)
    python recipes/merge_dsmop.py algo=dsmop_no_jepa                # ablation: w/o DC-JEPA
    python recipes/merge_dsmop.py algo=dsmop_no_dsrmopo             # ablation: w/o DSR-MOPO
    python recipes/merge_dsmop.py resume=outputs/dsmop/seed0        # continue a killed run, in its directory
    python recipes/merge_dsmop.py epochs=2 collector.frames_per_epoch=256 eval.episodes=2 logger.backend=none

One epoch follows the paper's three stages (Sec. III-A, Fig. 1):
  collect -> (A) policy evaluation: K_v passes of MultiHeadValueLoss + lambda_JEPA * JEPALoss with the
  lagged target critic -> advantages recomputed with the refined values -> ConstraintCheck ->
  (B) one NCR-PG step if every constraint holds, else (C) a rectification step on the most violated one.
"""
from __future__ import annotations

from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from dsmop_torchrl import rewards
from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import ActionEncoder, LatentPredictor, make_actor, make_value_module
from dsmop_torchrl.objectives import JEPALoss, MultiHeadValueLoss, NaturalGradientUpdater, NCRPGUpdater
from dsmop_torchrl.objectives.value import absorbing_terminal_rewards
from dsmop_torchrl.train import ConfigError
from dsmop_torchrl.train.config import check_run_config
from dsmop_torchrl.train.loop import TrainingRun, env_factory, prepare
from dsmop_torchrl.train.metrics import diagnostics_metrics, ncrpg_metrics, policy_entropy

ALGOS = ("dsmop", "dsmop_no_jepa", "dsmop_no_dsrmopo")
NORMALIZED_OBJECTIVES = ("next", "objectives_normalized")
ABSORBING_OBJECTIVES = ("next", "objectives_absorbing")
#: per-step bounds of the normalized objectives (rewards.normalized_objectives clips to [0, 1])
NORMALIZED_BOUNDS = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
CONFIG_DIR = Path(__file__).resolve().parent / "config"


def validate(cfg: DictConfig) -> dict:
    """The resolved config as a dict; raises ConfigError naming the key before anything runs."""
    c = OmegaConf.to_container(cfg, resolve=True)
    c.pop("hydra", None)
    check_run_config(c, OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / "merge_dsmop.yaml")), ALGOS)
    for key in ("lr", "k_v", "minibatch", "gamma"):
        if not c["critic"][key] > 0:
            raise ConfigError(f"critic.{key} must be positive, got {c['critic'][key]!r}")
    if not 0 <= c["critic"]["target_keep"] < 1 or not 0 <= c["jepa"]["tau"] < 1:
        raise ConfigError("critic.target_keep and jepa.tau must lie in [0, 1)")
    if c["algo"] == "dsmop_no_dsrmopo" and c["updater"]["entropy_coef"]:
        raise ConfigError("updater.entropy_coef applies to NCR-PG only: algo=dsmop_no_dsrmopo takes a plain "
                          "natural-gradient step (NaturalGradientUpdater) without an entropy term; set it to 0")
    return c


def episode_horizon(c: dict) -> int:
    """The most decisions an episode of the run's env can have: time_limit x policy_frequency."""
    from dsmop_torchrl.envs import ENV_ID_V1, MergeRampEnv, MergeRampV1Env, env_id_of_config

    cls = MergeRampV1Env if env_id_of_config(c) == ENV_ID_V1 else MergeRampEnv
    env_config = {**cls.default_config(), **c["env"]["config"]}
    return max(1, round(env_config["time_limit"] * env_config["policy_frequency"]))


def head_objectives(batch, c: dict, horizon: int) -> None:
    """Writes the objective heads' rewards that ``critic.head_rewards`` asks for into ``batch``.

    ``raw``: nothing (the heads read ``("next", "objectives")``, Eq. 11-13). ``normalized``: the [0, 1]
    normalized objectives of the utility. ``absorbing``: those, plus the value of an absorbing end at
    terminal steps (``absorbing_terminal_rewards``): a success continues at the best per-step reward
    (1) to the horizon, a crash or off-road end at the worst (0), so no head prefers a crash to a
    success, nor dawdling to succeeding (docs/method_map.md, "Episode ends").
    """
    mode = c["critic"]["head_rewards"]
    if mode == "raw":
        return
    r = c["reward"]
    raw = batch["next", "objectives"]
    normalized = torch.stack(rewards.normalized_objectives(
        raw[..., 0], raw[..., 1], raw[..., 2], r["v_max"], r["flow_scale"], r["w_steer"]), -1)
    if mode == "normalized":
        batch[NORMALIZED_OBJECTIVES] = normalized
        return
    nxt = batch["next"]
    batch[ABSORBING_OBJECTIVES] = absorbing_terminal_rewards(
        normalized, nxt["terminated"], nxt["is_success"], nxt["step_count"], low=NORMALIZED_BOUNDS[0],
        high=NORMALIZED_BOUNDS[1], horizon=horizon, gamma=c["critic"]["gamma"])


def build(c: dict, obs_shape, action_spec):
    """Networks, losses, optimizer, target updaters, policy updater and constraint check."""
    from torchrl.objectives import SoftUpdate

    m = c["model"]
    actor_kwargs = dict(obs_shape=tuple(obs_shape), action_spec=action_spec, hidden=tuple(m["actor_hidden"]))
    actor = make_actor(**actor_kwargs)
    value_module = make_value_module(tuple(obs_shape), num_heads=4, latent_dim=m["latent_dim"],
                                     encoder_hidden=tuple(m["critic_hidden"]), head_hidden=tuple(m["head_hidden"]))
    value_loss = MultiHeadValueLoss(value_module, reward_scale=c["critic"]["reward_scale"])
    if c["critic"]["head_rewards"] != "raw":  # relative keys: "next" implied
        value_loss.set_keys(objectives={"normalized": NORMALIZED_OBJECTIVES, "absorbing": ABSORBING_OBJECTIVES}[
            c["critic"]["head_rewards"]][1])
    value_loss.make_value_estimator(gamma=c["critic"]["gamma"], lmbda=c["critic"]["lmbda"])
    action_dim = action_spec.shape[-1]
    jepa_coef = 0.0 if c["algo"] == "dsmop_no_jepa" else c["jepa"]["coef"]
    jepa_loss = JEPALoss(value_module, ActionEncoder(action_dim, m["action_embed"]),
                         LatentPredictor(m["latent_dim"], m["action_embed"], hidden=tuple(m["predictor_hidden"])),
                         jepa_coeff=jepa_coef)
    # the encoder is shared by both losses: one optimizer over the deduplicated parameters (Eq. 18)
    params = list(dict.fromkeys([*value_loss.parameters(), *jepa_loss.parameters()]))
    optimizer = torch.optim.Adam(params, lr=c["critic"]["lr"])
    value_target = SoftUpdate(value_loss, eps=c["critic"]["target_keep"])
    jepa_target = SoftUpdate(jepa_loss, eps=c["jepa"]["tau"])
    u = c["updater"]
    common = dict(max_kl=u["max_kl"], cg_iters=u["cg_iters"], cg_damping=u["cg_damping"], fisher=u["fisher"],
                  line_search_steps=u["line_search_steps"])
    if c["algo"] == "dsmop_no_dsrmopo":
        updater = NaturalGradientUpdater(actor, **common)
        updater.set_keys(advantage="advantage_scalarized")
    else:
        updater = NCRPGUpdater(actor, xi=c["reward"]["xi"], psi1=u["psi1"], psi2=u["psi2"],
                               entropy_coef=u["entropy_coef"], **common)
    k = c["constraint"]
    check = ConstraintCheck(cost_limits=k["cost_limit"], tolerance=k["tolerance"], window=k["window"], z=k["z"])
    return dict(actor=actor, actor_kwargs=actor_kwargs, value_loss=value_loss, jepa_loss=jepa_loss,
                optimizer=optimizer, params=params, value_target=value_target, jepa_target=jepa_target,
                updater=updater, check=check, horizon=episode_horizon(c))


def stateful(parts: dict) -> dict:
    """The objects whose state a checkpoint holds (targets live inside the losses' state dicts)."""
    return {k: parts[k] for k in ("actor", "value_loss", "jepa_loss", "optimizer", "updater", "check")}


def standardize(x: torch.Tensor) -> torch.Tensor:
    flat = x.reshape(-1, x.shape[-1])
    return (x - flat.mean(0)) / (flat.std(0) + 1e-8)


def policy_evaluation(batch, parts: dict, c: dict) -> dict:
    """Stage A: K_v passes of L = L_V + lambda_JEPA L_JEPA over minibatches (Eq. 2, 17, 18)."""
    value_loss, jepa_loss, optimizer = parts["value_loss"], parts["jepa_loss"], parts["optimizer"]
    head_objectives(batch, c, parts["horizon"])
    value_loss.compute_advantage(batch)  # targets R = A + V(s; phi_targ), the lagged critic
    flat = batch.reshape(-1)
    n, mb = flat.numel(), min(c["critic"]["minibatch"], flat.numel())
    use_jepa = float(jepa_loss.jepa_coeff) > 0
    sums = {"loss_value": 0.0, "loss_jepa": 0.0}
    steps = 0
    for _ in range(c["critic"]["k_v"]):
        for idx in torch.randperm(n).split(mb):
            sub = flat[idx]
            out = value_loss(sub)
            loss = out["loss_value"]
            if use_jepa:
                out_j = jepa_loss(sub)
                loss = loss + out_j["loss_jepa"]
                sums["loss_jepa"] += out_j["loss_jepa"].item()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(parts["params"], c["critic"]["max_grad_norm"])
            optimizer.step()
            if use_jepa:
                parts["jepa_target"].step()  # Eq. 16
            sums["loss_value"] += out["loss_value"].item()
            steps += 1
        parts["value_target"].step()  # the lagged target follows the online critic
    with torch.no_grad():
        diag = value_loss(flat)
    out = {f"critic/{k}": v / steps for k, v in sums.items()}
    out.update({f"critic/{k}": float(v) for k, v in diag.items() if k.startswith("explained_variance")})
    return out


def policy_improvement(batch, parts: dict, c: dict) -> dict:
    """Advantages from the refined critic, ConstraintCheck, then NCR-PG or rectification (Eq. 3-10).

    Logs ``constraint/*`` (the report), ``policy/*`` (the updater's diagnostics) and, per epoch,
    ``policy/entropy`` (the policy's mean entropy on the batch, before the step) and for DSR-MOPO
    ``policy/ncr_share`` and ``policy/lambda_<head>`` (``ncrpg_metrics``).
    """
    parts["value_loss"].compute_advantage(batch, use_target=False)
    report = parts["check"](batch)
    metrics = report.to_dict()
    if c["algo"] == "dsmop_no_dsrmopo":
        adv = standardize(batch["advantage"])
        xi = torch.tensor(c["reward"]["xi"], dtype=adv.dtype)
        batch["advantage_scalarized"] = (adv[..., :3] * xi).sum(-1) - c["updater"]["scalarized_cost_weight"] * adv[..., 3]
        metrics["policy/entropy"] = policy_entropy(parts["actor"], batch)
        diag = parts["updater"].update(batch)
        metrics.update(diagnostics_metrics(diag, "policy/"))
    else:
        diag = parts["updater"].update(batch, rectify=report.most_violated)
        metrics.update(diagnostics_metrics(diag, "policy/"))  # policy/entropy: the updater's, before the step
        metrics.update(ncrpg_metrics(diag, parts["check"].history))
    return metrics


@hydra.main(config_path="config", config_name="merge_dsmop", version_base=None)
def main(cfg: DictConfig) -> None:
    c, out, ckpt = prepare(cfg, validate)
    torch.manual_seed(c["seed"])
    make_env, obs_shape, action_spec = env_factory(c)
    parts = build(c, obs_shape, action_spec)
    run = TrainingRun(c, out, ckpt, make_env, parts["actor"], parts["actor_kwargs"], stateful(parts))
    with run:
        for epoch, batch in run.epochs():  # seeded collection; none after a SIGINT/SIGTERM
            metrics = run.epoch_metrics(batch)  # epoch, frames, algo, seed, train/*
            metrics.update(policy_evaluation(batch, parts, c))
            metrics.update(policy_improvement(batch, parts, c))
            run.end_epoch(metrics)  # weights to the workers, time/*, log, periodic checkpoint
    run.finish()  # exit 128 + signal after a signal; else the video and the final evaluation


if __name__ == "__main__":
    main()
