"""DSMOP-Drive on the merge ramp: train, log, checkpoint, resume, evaluate.

    python recipes/merge_dsmop.py                                   # the paper's setup (250 epochs)
    python recipes/merge_dsmop.py algo=dsmop_no_jepa                # ablation: w/o DC-JEPA
    python recipes/merge_dsmop.py algo=dsmop_no_dsrmopo             # ablation: w/o DSR-MOPO
    python recipes/merge_dsmop.py resume=runs/dsmop/seed0           # continue a killed run
    python recipes/merge_dsmop.py epochs=2 collector.frames_per_epoch=256 eval.episodes=2 logger.backend=none

One epoch follows the paper's three stages (Sec. III-A, Fig. 1):
  collect -> (A) policy evaluation: K_v passes of MultiHeadValueLoss + lambda_JEPA * JEPALoss with the
  lagged target critic -> advantages recomputed with the refined values -> ConstraintCheck ->
  (B) one NCR-PG step if every constraint holds, else (C) a rectification step on the most violated one.
"""
from __future__ import annotations

import functools
import math
import signal
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from dsmop_torchrl.envs import make_merge_env
from dsmop_torchrl.envs.factory import resolve_density
from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.modules import ActionEncoder, LatentPredictor, make_actor, make_value_module
from dsmop_torchrl.objectives import JEPALoss, MultiHeadValueLoss, NaturalGradientUpdater, NCRPGUpdater
from dsmop_torchrl.train import (
    ConfigError, RunLogger, check_output_dir, check_resume_compatible, check_unknown_keys, episode_metrics,
    load_checkpoint, resolve_workers, rng_state, save_checkpoint, set_rng_state,
)
from dsmop_torchrl.train.config import check_env_config
from dsmop_torchrl.transforms import MultiObjectiveReward

ALGOS = ("dsmop", "dsmop_no_jepa", "dsmop_no_dsrmopo")
CONFIG_DIR = Path(__file__).resolve().parent / "config"
MAX_TRAIN_SEED = 1000  # epoch seeds are seed * 1e6 + epoch * 100 < 1e9 (the evaluation seeds' base)


def validate(cfg: DictConfig) -> dict:
    """The resolved config as a dict; raises ConfigError naming the key before anything runs."""
    c = OmegaConf.to_container(cfg, resolve=True)
    c.pop("hydra", None)
    reference = OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / "merge_dsmop.yaml"))
    reference.pop("defaults", None)
    check_unknown_keys(c, reference, open_keys=("env.config",))
    if c["algo"] not in ALGOS:
        raise ConfigError(f"unknown algo {c['algo']!r}; valid: {', '.join(ALGOS)}")
    if not (isinstance(c["seed"], int) and 0 <= c["seed"] < MAX_TRAIN_SEED):
        raise ConfigError(f"seed must be an integer in [0, {MAX_TRAIN_SEED}), got {c['seed']!r}")
    if not (isinstance(c["epochs"], int) and c["epochs"] >= 1):
        raise ConfigError(f"epochs must be an integer >= 1, got {c['epochs']!r}")
    check_env_config(c["env"]["config"])
    try:
        resolve_density(c["env"]["density"])
        MultiObjectiveReward(**c["reward"])
    except (TypeError, ValueError) as err:
        raise ConfigError(f"env.density / reward: {err}") from None
    workers = resolve_workers(c["collector"]["workers"])
    if c["collector"]["frames_per_epoch"] < 2 * workers:
        raise ConfigError(f"collector.frames_per_epoch must be >= 2 per worker ({workers} workers)")
    for key in ("lr", "k_v", "minibatch", "gamma"):
        if not c["critic"][key] > 0:
            raise ConfigError(f"critic.{key} must be positive, got {c['critic'][key]!r}")
    if not 0 <= c["critic"]["target_keep"] < 1 or not 0 <= c["jepa"]["tau"] < 1:
        raise ConfigError("critic.target_keep and jepa.tau must lie in [0, 1)")
    if c["constraint"]["cost_limit"] < 0 or c["constraint"]["tolerance"] < 0:
        raise ConfigError("constraint.cost_limit and constraint.tolerance must be >= 0")
    if c["checkpoint"]["every"] < 1:
        raise ConfigError(f"checkpoint.every must be >= 1, got {c['checkpoint']['every']!r}")
    return c


def build(c: dict, obs_shape, action_spec):
    """Networks, losses, optimizer, target updaters, policy updater and constraint check."""
    from torchrl.objectives import SoftUpdate

    m = c["model"]
    actor_kwargs = dict(obs_shape=tuple(obs_shape), action_spec=action_spec, hidden=tuple(m["actor_hidden"]))
    actor = make_actor(**actor_kwargs)
    value_module = make_value_module(tuple(obs_shape), num_heads=4, latent_dim=m["latent_dim"],
                                     encoder_hidden=tuple(m["critic_hidden"]), head_hidden=tuple(m["head_hidden"]))
    value_loss = MultiHeadValueLoss(value_module, reward_scale=c["critic"]["reward_scale"])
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
        updater = NCRPGUpdater(actor, xi=c["reward"]["xi"], psi1=u["psi1"], psi2=u["psi2"], **common)
    check = ConstraintCheck(cost_limits=c["constraint"]["cost_limit"], tolerance=c["constraint"]["tolerance"])
    return dict(actor=actor, actor_kwargs=actor_kwargs, value_loss=value_loss, jepa_loss=jepa_loss,
                optimizer=optimizer, params=params, value_target=value_target, jepa_target=jepa_target,
                updater=updater, check=check)


def stateful(parts: dict) -> dict:
    """The objects whose state a checkpoint holds (targets live inside the losses' state dicts)."""
    return {k: parts[k] for k in ("actor", "value_loss", "jepa_loss", "optimizer", "updater", "check")}


def standardize(x: torch.Tensor) -> torch.Tensor:
    flat = x.reshape(-1, x.shape[-1])
    return (x - flat.mean(0)) / (flat.std(0) + 1e-8)


def policy_evaluation(batch, parts: dict, c: dict) -> dict:
    """Stage A: K_v passes of L = L_V + lambda_JEPA L_JEPA over minibatches (Eq. 2, 17, 18)."""
    value_loss, jepa_loss, optimizer = parts["value_loss"], parts["jepa_loss"], parts["optimizer"]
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
    """Advantages from the refined critic, ConstraintCheck, then NCR-PG or rectification (Eq. 3-10)."""
    parts["value_loss"].compute_advantage(batch, use_target=False)
    report = parts["check"](batch)
    metrics = report.to_dict()
    if c["algo"] == "dsmop_no_dsrmopo":
        adv = standardize(batch["advantage"])
        xi = torch.tensor(c["reward"]["xi"], dtype=adv.dtype)
        batch["advantage_scalarized"] = (adv[..., :3] * xi).sum(-1) - c["updater"]["scalarized_cost_weight"] * adv[..., 3]
        diag = parts["updater"].update(batch)
    else:
        diag = parts["updater"].update(batch, rectify=report.most_violated)
    for key, value in diag.items():
        value = value.reshape(-1)
        if value.numel() == 1:
            metrics[f"policy/{key}"] = float(value)
        else:
            metrics.update({f"policy/{key}_{i}": float(v) for i, v in enumerate(value)})
    return metrics


def make_collector(c: dict, make_env, actor):
    from torchrl.collectors import Collector, MultiSyncCollector

    workers = resolve_workers(c["collector"]["workers"])
    common = dict(policy=actor, frames_per_batch=c["collector"]["frames_per_epoch"], total_frames=-1,
                  reset_at_each_iter=True)
    if workers == 1:
        return Collector(make_env, **common)
    from torchrl.weight_update import SharedMemWeightSyncScheme

    # atomic: workers act with a private copy refreshed by update_policy_weights_() only
    return MultiSyncCollector([make_env] * workers, **common,
                              weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})


def record_video(actor, c: dict, logger: RunLogger, out: Path) -> None:
    """One deterministic episode at high density rendered offscreen (render_mode="rgb_array")."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env = make_merge_env("high", config=c["env"]["config"], reward=c["reward"], seed=123_456, render_mode="rgb_array")
    frames = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for _ in range(200):
            frames.append(env.render())
            td = env.step(actor(td))
            if td["next", "done"].item():
                break
            td = env.step_mdp(td)
    env.close()
    logger.log_gif("eval/video", frames, out / "eval_episode.gif")


def run_evaluation(c: dict, ckpt_path: Path, out: Path) -> dict:
    from dsmop_torchrl.eval import CheckpointPolicy, env_config_from_checkpoint, evaluate, write_results

    e = c["eval"]
    results = evaluate(CheckpointPolicy(str(ckpt_path)), env_config_from_checkpoint(c), levels=tuple(e["levels"]),
                       episodes=e["episodes"], workers=resolve_workers(e["workers"]))
    write_results(results, out, name=c["algo"], checkpoint=str(ckpt_path))
    return results


@hydra.main(config_path="config", config_name="merge_dsmop", version_base=None)
def main(cfg: DictConfig) -> None:
    try:
        c = validate(cfg)
        out = check_output_dir(c["output_dir"])
        ckpt = load_checkpoint(c["resume"]) if c["resume"] else None
        if ckpt is not None:
            check_resume_compatible(ckpt["config"], c)
    except (ConfigError, FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)

    torch.manual_seed(c["seed"])
    make_env = functools.partial(make_merge_env, c["env"]["density"], config=c["env"]["config"], reward=c["reward"])
    proto = make_env()
    obs_shape, action_spec = proto.observation_spec["observation"].shape, proto.action_spec
    proto.close()
    parts = build(c, obs_shape, action_spec)
    start_epoch, frames = 0, 0
    if ckpt is not None:
        for name, obj in stateful(parts).items():
            obj.load_state_dict(ckpt["state"][name])
        set_rng_state(ckpt["rng"])
        start_epoch, frames = ckpt["epoch"] + 1, ckpt["frames"]
    logger = RunLogger(out, backend=c["logger"]["backend"], exp_name=f"{c['algo']}-seed{c['seed']}",
                       project=c["logger"]["project"], wandb_mode=c["logger"]["wandb_mode"],
                       run_id=ckpt.get("logger_run_id") if ckpt else None, config=c,
                       truncate_after_epoch=ckpt["epoch"] if ckpt else None)
    ckpt_path = out / "checkpoint.pt"

    def checkpoint(epoch: int) -> None:
        save_checkpoint(ckpt_path, {
            "algo": c["algo"], "config": c, "epoch": epoch, "frames": frames,
            "actor": parts["actor"].state_dict(), "actor_builder": "dsmop_torchrl.modules:make_actor",
            "actor_kwargs": parts["actor_kwargs"], "rng": rng_state(), "logger_run_id": logger.run_id,
            "state": {name: obj.state_dict() for name, obj in stateful(parts).items()},
        })

    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    collector = make_collector(c, make_env, parts["actor"])
    iterator = iter(collector)
    progress = None
    if c["progress"]:
        from tqdm import tqdm

        progress = tqdm(total=c["epochs"], initial=start_epoch, desc=c["algo"], unit="epoch", dynamic_ncols=True)
    epoch = start_epoch - 1
    try:
        for epoch in range(start_epoch, c["epochs"]):
            # every epoch starts fresh episodes from its own seed: a resumed run collects the same data
            epoch_seed = c["seed"] * 1_000_000 + epoch * 100
            collector.set_seed(epoch_seed)
            torch.manual_seed(epoch_seed)
            t0 = time.perf_counter()
            try:
                batch = next(iterator)
            except Exception:
                if stop["signal"] is not None:  # a Ctrl-C also reaches the workers
                    epoch -= 1
                    break
                raise
            t1 = time.perf_counter()
            frames += batch.numel()
            metrics = {"epoch": epoch, "frames": frames, "algo": c["algo"], "seed": c["seed"]}
            metrics.update(episode_metrics(batch))
            metrics.update(policy_evaluation(batch, parts, c))
            metrics.update(policy_improvement(batch, parts, c))
            collector.update_policy_weights_()
            t2 = time.perf_counter()
            metrics.update({"time/collect_s": t1 - t0, "time/update_s": t2 - t1,
                            "time/frames_per_s": batch.numel() / (t2 - t0)})
            logger.log(metrics, step=frames)
            if (epoch + 1) % c["checkpoint"]["every"] == 0:
                checkpoint(epoch)
            if progress is not None:
                progress.update(1)
                progress.set_postfix(succ=f"{metrics['train/success_rate']:.2f}", cost=f"{metrics['train/episode_cost']:.2f}",
                                     util=f"{metrics['train/avg_step_reward']:.3f}", fps=f"{metrics['time/frames_per_s']:.0f}")
            if stop["signal"] is not None:
                break
    finally:
        if progress is not None:
            progress.close()
        collector.shutdown(raise_on_error=False) if hasattr(collector, "shutdown") else None
        if epoch >= start_epoch:  # this run completed an epoch since the last checkpoint
            checkpoint(epoch)
        for s, h in old_handlers.items():
            signal.signal(s, h)
    if stop["signal"] is not None:
        print(f"interrupted by signal {stop['signal']}: checkpoint of epoch {epoch} in {ckpt_path}; "
              f"continue with resume={out}", file=sys.stderr)
        logger.close()
        sys.exit(128 + int(stop["signal"]))

    if c["logger"]["video"]:
        record_video(parts["actor"], c, logger, out)
    if c["eval"]["run"]:
        results = run_evaluation(c, ckpt_path, out)
        summary = {f"eval/{level}/{k}": v for level, r in results["levels"].items() for k, v in r.items()
                   if isinstance(v, (int, float)) and math.isfinite(v)}
        logger.log({"epoch": epoch, "frames": frames, "algo": c["algo"], "seed": c["seed"], **summary}, step=frames)
    logger.close()


if __name__ == "__main__":
    main()
