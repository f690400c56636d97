"""Everything around a recipe's epoch loop, shared by the recipes: setup (config errors -> exit 2
before anything runs), the collector, per-epoch seeding, SIGINT/SIGTERM, checkpoints and resume, the
progress bar, logging, and the end of the run (video, final evaluation). A recipe's ``train`` reads::

    c, out, ckpt = prepare(cfg, validate)
    torch.manual_seed(c["seed"])
    make_env, obs_shape, action_spec = env_factory(c)
    parts = build(c, obs_shape, action_spec)
    run = TrainingRun(c, out, ckpt, make_env, parts["actor"], parts["actor_kwargs"], stateful(parts))
    with run:
        for epoch, batch in run.epochs():
            metrics = run.epoch_metrics(batch)
            metrics.update(parts["agent"].update(batch))  # any dsmop_torchrl.train.agent.Agent
            run.end_epoch(metrics)
    return run.finish()  # {output_dir, epoch, frames, results}
"""
from __future__ import annotations

import functools
import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch

from dsmop_torchrl import run_lock
from dsmop_torchrl.checkpoint import (
    ACTOR_FORMAT,
    ACTOR_NAME,
    CHECKPOINT_NAME,
    load_checkpoint,
    refresh_actor_export,
    save_run_checkpoint,
    set_rng_state,
)
from dsmop_torchrl.train.checkpoint import check_resume_compatible, run_env_spec
from dsmop_torchrl.train.spec.compose import check_overrides
from dsmop_torchrl.train.spec.resolve import (
    auto_slot_steps,
    resolve_envs_per_worker,
    resolve_threads,
    resolve_workers,
)
from dsmop_torchrl.train.spec.schema import ConfigError
from dsmop_torchrl.train.metrics import episode_metrics
from dsmop_torchrl.train.outputs import check_no_run, lock_run_directory, prepare_output_dir, run_directory
from dsmop_torchrl.train.run_logger import RunLogger

ACTOR_BUILDER = "dsmop_torchrl.modules:make_actor"
SIGNALS = (signal.SIGINT, signal.SIGTERM)


def check_command_line(config_dir: str | os.PathLike, config_name: str, argv: list[str] | None = None) -> None:
    """A recipe's first step: an unknown setting on the command line (``argv``, default ``sys.argv[1:]``)
    exits with status 2 and the key, the closest valid names and the valid keys beside it, before Hydra
    starts (:func:`~dsmop_torchrl.train.spec.compose.check_overrides`). A multirun (``-m``) is left to Hydra."""
    argv = sys.argv[1:] if argv is None else argv
    if "-m" in argv or "--multirun" in argv:
        return
    try:
        check_overrides(config_dir, config_name, argv)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


#: run-directory locks prepare() took and no TrainingRun has taken over yet, by real path
_PREPARED: dict[str, run_lock.DirLock] = {}


def prepare(cfg, validate: Callable, output_dir_given: bool | None = None) -> tuple[dict, Path, dict | None]:
    """``(config dict, output dir, checkpoint to resume or None)``; a config error exits with status 2.

    Everything is checked before any work: the config (``validate``), the run directory
    (:mod:`dsmop_torchrl.train.outputs`: locked for this process first, so that a second training
    or a resume there is refused while this run lives; an existing run is refused unless ``resume=``
    or ``overwrite=true``; ``resume=`` writes only into the resumed run's directory), the checkpoint
    and its config (:func:`~dsmop_torchrl.train.checkpoint.check_resume_compatible`: the config
    wins or the run refuses). Only then does ``overwrite=true`` delete the previous run's files.
    The lock is :class:`TrainingRun`'s to release (at the end of ``finish``, or when the epoch loop
    raises); one whose run never started (the recipe raised between the two) is held until this
    process exits or prepares that directory again.
    ``output_dir_given``: see :func:`~dsmop_torchrl.train.outputs.resolve_output_dir`."""
    lock = None
    try:
        c = validate(cfg)
        out, resume = run_directory(c, output_dir_given)
        leaked = _PREPARED.pop(os.path.realpath(out), None)
        if leaked is not None:  # an earlier prepare here whose run never started (its recipe raised)
            while leaked.depth > 0:
                run_lock.release(leaked)
        lock = lock_run_directory(out, resuming=resume is not None)
        ckpt = None
        if resume is None:
            check_no_run(out, c.get("overwrite", False))
        else:
            ckpt = load_checkpoint(resume)
            if ckpt["format"] == ACTOR_FORMAT:
                raise ValueError(f"{resume}: an actor-only export holds no training state; resume= needs the "
                                 f"run's {CHECKPOINT_NAME}")
            check_resume_compatible(ckpt["config"], c)
        out = prepare_output_dir(out, overwrite=c.get("overwrite", False))
    except (ConfigError, FileNotFoundError, ValueError) as err:
        if lock is not None:
            run_lock.release(lock)
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except BaseException:
        if lock is not None:
            run_lock.release(lock)
        raise
    _PREPARED[os.path.realpath(out)] = lock  # until a TrainingRun takes it over
    if ckpt is not None:
        print(f"resuming {resume} (epoch {ckpt['epoch']}) in {out}", file=sys.stderr)
        if refresh_actor_export(ckpt, out / ACTOR_NAME):  # killed between the checkpoint's and the actor's write
            print(f"re-exported {out / ACTOR_NAME} from the checkpoint (epoch {ckpt['epoch']})", file=sys.stderr)
    return c, out, ckpt


def env_factory(c: dict):
    """``(make_env, observation shape, action spec)``: a picklable env constructor and the specs of
    one episode. The env is the native ``MergeRampBatchEnv`` with ``collector.envs_per_worker``
    episodes (batch ``[N]``, N as :func:`resolve_envs_per_worker` resolves it; one gives the data of
    ``make_merge_env``'s GymEnv path), simulated as ``collector.simulator`` says (``auto`` resolved here:
    the batched simulator where it runs the env config, the same episodes either way)."""
    from dsmop_torchrl.envs import env_id_of_config, make_merge_env

    make_env = functools.partial(make_merge_env, c["env"]["density"], config=c["env"]["config"], reward=c["reward"],
                                 env_id=env_id_of_config(c), num_envs=resolve_envs_per_worker(c["collector"]),
                                 simulator=c["collector"].get("simulator", "auto"))
    proto = make_env()
    obs_shape, action_spec = proto.observation_spec_unbatched["observation"].shape, proto.action_spec_unbatched
    # collector.simulator=auto resolved once here, so that every worker runs (and the run logs) the same one
    simulator = getattr(proto.base_env, "simulator", None)  # None: not the native batched env
    if simulator is not None:
        make_env = functools.partial(make_env, simulator=simulator)
    proto.close()
    return make_env, obs_shape, action_spec


def make_collector(c: dict, make_env, actor):
    """The collector ``collector.backend`` names. ``local``: a ``Collector`` for one worker, a
    ``MultiSyncCollector`` with an atomic weight sync for more. ``ray``: :func:`make_ray_collector`."""
    if c["collector"].get("backend", "local") == "ray":
        return make_ray_collector(c, make_env, actor)
    from torchrl.collectors import Collector, MultiSyncCollector

    workers = resolve_workers(c["collector"]["workers"])
    common = dict(policy=actor, frames_per_batch=c["collector"]["frames_per_epoch"], total_frames=-1)
    if workers == 1:
        return Collector(make_env, **common)
    from torchrl.weight_update import SharedMemWeightSyncScheme

    # atomic: workers act with a private copy refreshed by update_policy_weights_() only
    return MultiSyncCollector([make_env] * workers, **common,
                              weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})


#: RayCollector counts its frames up to ``total_frames`` and does not read -1 as endless
RAY_ENDLESS = 2**62


def ray_init_config(c: dict) -> dict:
    """``ray.init`` kwargs of ``collector.ray_address``: null, a private local instance bound to this
    machine (no dashboard, one CPU per remote collector at least); else the address as given
    (``auto``: ``RAY_ADDRESS`` or the cluster ``ray start`` started here; ``host:port``: docs/distributed.md)."""
    address = c["collector"].get("ray_address")
    if address is None:
        from dsmop_torchrl.local_ray import loopback_only

        loopback_only()  # ray.init's _node_ip_address="127.0.0.1" is turned back into the network address
        workers = resolve_workers(c["collector"]["workers"])
        return {"address": "local", "num_cpus": max(workers, os.cpu_count() or 1), "include_dashboard": False}
    return {"address": address}


@functools.cache
def _seeded_collector_class():
    """The remote collectors' ``Collector``: its ``set_seed`` seeds the env and, as a
    ``MultiSyncCollector`` worker does, the torch and numpy RNGs of its process (the actions' sampling),
    then resets the env, as ``MultiSyncCollector.set_seed`` does (and :func:`start_episodes` a local
    ``Collector``). So a seed gives a remote collector what it gives the local worker of the same
    index: ``backend=ray`` collects the data of ``backend=local`` with as many workers."""
    import numpy as np
    from torchrl.collectors import Collector

    class SeededCollector(Collector):
        def set_seed(self, seed: int, static_seed: bool = False) -> int:
            out = super().set_seed(seed, static_seed=static_seed)
            torch.manual_seed(seed)
            np.random.seed(seed)
            self.reset()
            return out

        def __repr__(self) -> str:  # Ray prefixes the actor's log lines with it: one short line
            return f"SeededCollector(worker={getattr(self, 'worker_idx', None)})"

    return SeededCollector


def _unstack_single(batch):
    """One remote collector's ``[1, T]`` batch as the ``[T]`` batch a local ``Collector`` gives."""
    return batch[0]


def make_ray_collector(c: dict, make_env, actor):
    """TorchRL's ``RayCollector``: ``collector.workers`` remote collectors (Ray actors, one env and one
    CPU each), each collecting ``frames_per_epoch / workers`` frames per batch; a batch is all of
    theirs (``sync=True``, stacked as ``MultiSyncCollector`` stacks), collected with the weights of the
    last ``update_policy_weights_()``. Seeded as the local workers are (:func:`_seeded_collector_class`).
    A Ray instance the collector starts (:func:`ray_init_config`) is shut down with it
    (:func:`shutdown`); one already initialized in this process is used and left running."""
    from torchrl.collectors.distributed import RayCollector

    workers = resolve_workers(c["collector"]["workers"])
    reaper = None
    if c["collector"].get("ray_address") is None:  # a local instance: none of it outlives this process
        from dsmop_torchrl.process_reaper import start_reaper

        reaper = start_reaper()
    sigterm = signal.getsignal(signal.SIGTERM)
    try:
        collector = RayCollector(
            [make_env] * workers, policy=actor, frames_per_batch=c["collector"]["frames_per_epoch"],
            total_frames=RAY_ENDLESS, sync=True,
            # episodes restart on the seed (start_episodes), as a local Collector's do on its reset
            collector_class=_seeded_collector_class(),
            ray_init_config=ray_init_config(c),
            remote_configs={"num_cpus": 1}, postproc=_unstack_single if workers == 1 else None)
    finally:  # ray.init installs a SIGTERM handler that exits at once: StopSignal's (finish the epoch) again
        if threading.current_thread() is threading.main_thread() and sigterm is not None:
            signal.signal(signal.SIGTERM, sigterm)
    collector._dsmop_reaper = reaper  # stopped by shutdown() once the instance is down
    # the remote copies hold the actor's (restored) weights already; this connects the weight sync now
    collector.update_policy_weights_()
    return collector


def epoch_seed(c: dict, epoch: int) -> int:
    return c["seed"] * 1_000_000 + epoch * 100


def seed_epoch(collector, c: dict, epoch: int) -> None:
    """Seeds the collector's envs and this process's torch RNG with the epoch's seed."""
    seed = epoch_seed(c, epoch)
    collector.set_seed(seed)
    torch.manual_seed(seed)


def restarts_episodes(c: Mapping, epoch: int, start_epoch: int) -> bool:
    """Whether ``epoch`` starts all episodes afresh from its seed (:func:`start_episodes`); between
    such epochs an episode cut at an epoch's end goes on in the next. They are the run's first epoch
    (a resume's included) and every epoch a resume from a periodic checkpoint starts at
    (``epoch % checkpoint.every == 0``). So a run resumed from a periodic checkpoint collects what the
    uninterrupted run collects; one resumed from a checkpoint written between them (a signal, the end
    of a shorter run) restarts its episodes there."""
    return epoch == start_epoch or epoch % c["checkpoint"]["every"] == 0


def start_episodes(collector, c: dict, epoch: int) -> None:
    """All episodes restart from the epoch's seed (:func:`seed_epoch`): ``MultiSyncCollector.set_seed``
    and the remote collectors' (:func:`_seeded_collector_class`) reset, and a local ``Collector`` is
    reset here."""
    from torchrl.collectors import Collector

    seed_epoch(collector, c, epoch)
    if isinstance(collector, Collector):
        collector.reset()


def restore(ckpt: Mapping | None, stateful: Mapping[str, Any]) -> tuple[int, int]:
    """Loads the checkpoint's state into ``stateful`` objects and the RNGs; ``(start epoch, frames)``."""
    if ckpt is None:
        return 0, 0
    state = ckpt["state"]
    missing = [name for name in stateful if name not in state]
    if missing:
        raise ValueError(f"the checkpoint holds no state for {missing} (it holds {sorted(state)})")
    for name, obj in stateful.items():
        obj.load_state_dict(state[name])
    set_rng_state(ckpt["rng"])
    return ckpt["epoch"] + 1, ckpt["frames"]


def make_logger(c: dict, out: Path, ckpt: Mapping | None) -> RunLogger:
    lg = c["logger"]
    return RunLogger(out, backend=lg["backend"], exp_name=f"{c['algo']}-seed{c['seed']}",
                     project=lg["project"], wandb_mode=lg["wandb_mode"], group=lg.get("group") or c["algo"],
                     tags=list(lg.get("tags") or []), job_type=lg.get("job_type") or "train",
                     run_id=ckpt.get("logger_run_id") if ckpt else None, config=c,
                     truncate_after_epoch=ckpt["epoch"] if ckpt else None)


def save_run(out: Path, c: dict, epoch: int, frames: int, actor, actor_kwargs: dict, logger: RunLogger,
             stateful: Mapping[str, Any]) -> Path:
    """The run's training checkpoint (:func:`dsmop_torchrl.checkpoint.save_run_checkpoint`) and, beside
    it, its actor-only export ``actor.pt`` (kilobytes, weights-only loadable); returns the checkpoint."""
    return save_run_checkpoint(out / CHECKPOINT_NAME, algo=c["algo"], config=c, env=run_env_spec(c), epoch=epoch,
                               frames=frames, actor=actor, actor_builder=ACTOR_BUILDER, actor_kwargs=actor_kwargs,
                               stateful=stateful, logger_run_id=logger.run_id, actor_path=out / ACTOR_NAME)


class StopSignal:
    """Within ``with StopSignal() as stop:``, SIGINT/SIGTERM only set ``stop.signum``: the epoch loop
    finishes its epoch, checkpoints and leaves; the previous handlers come back on exit."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict = {}

    def _handler(self, signum, _frame) -> None:
        self.signum = signum

    def __enter__(self) -> "StopSignal":
        self._old = {s: signal.signal(s, self._handler) for s in SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def exit_if_interrupted(self, epoch: int, ckpt_path: Path, out: Path, logger: RunLogger) -> None:
        """After a signal: say where the checkpoint is and exit with 128 + the signal number."""
        if self.signum is None:
            return
        print(f"interrupted by signal {self.signum}: checkpoint of epoch {epoch} in {ckpt_path}; "
              f"continue with resume={out}", file=sys.stderr)
        logger.close()
        sys.exit(128 + int(self.signum))


def next_batch(iterator, stop: StopSignal):
    """The collector's next batch, or ``None`` when a signal interrupted the collection (a Ctrl-C also
    reaches the workers, whose failure then surfaces here)."""
    try:
        return next(iterator)
    except Exception:
        if stop.requested:
            return None
        raise


def shutdown(collector) -> None:
    """Stops the workers; a ``RayCollector`` also releases its Ray instance (shut down if it started it)."""
    ray_collectors = sys.modules.get("torchrl.collectors.distributed.ray")
    if ray_collectors is not None and isinstance(collector, ray_collectors.RayCollector):
        collector.shutdown()  # no raise_on_error argument there
        reaper = getattr(collector, "_dsmop_reaper", None)
        if reaper is not None:
            reaper.terminate()
            reaper.wait()
    elif hasattr(collector, "shutdown"):
        collector.shutdown(raise_on_error=False)


class Progress:
    """A tqdm bar over epochs (``progress: true``) showing success, cost, utility and frames/s; else silent."""

    def __init__(self, c: dict, start_epoch: int) -> None:
        self.bar = None
        if c["progress"]:
            from tqdm import tqdm

            self.bar = tqdm(total=c["epochs"], initial=start_epoch, desc=c["algo"], unit="epoch", dynamic_ncols=True)

    def update(self, metrics: Mapping[str, Any]) -> None:
        if self.bar is None:
            return
        self.bar.update(1)
        self.bar.set_postfix(succ=f"{metrics['train/success_rate']:.2f}", cost=f"{metrics['train/episode_cost']:.2f}",
                             util=f"{metrics['train/avg_step_reward']:.3f}", fps=f"{metrics['time/frames_per_s']:.0f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def record_video(actor, c: dict, logger: RunLogger, out: Path) -> None:
    """One deterministic episode at high density rendered offscreen (render_mode="rgb_array")."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from dsmop_torchrl.envs import env_id_of_config, make_merge_env
    from dsmop_torchrl.envs.offscreen import quiet_offscreen_rendering

    quiet_offscreen_rendering()  # SDL: no "XDG_RUNTIME_DIR is invalid" line
    env = make_merge_env("high", config=c["env"]["config"], reward=c["reward"], seed=123_456, render_mode="rgb_array",
                         env_id=env_id_of_config(c))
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


def run_evaluation(c: dict, ckpt_path: Path, out: Path, epoch: int | None = None, frames: int | None = None) -> dict:
    """The Table I protocol on the saved checkpoint (deterministic policy, fixed evaluation seeds);
    results.json carries the same metadata as ``recipes/evaluate.py`` writes (algo, epoch, frames,
    seed, episodes, seeds, workers), so a run's own evaluation and a later one read alike."""
    from dsmop_torchrl.checkpoint import env_config_from_checkpoint, env_id_from_checkpoint
    from dsmop_torchrl.eval import evaluate, write_results
    from dsmop_torchrl.eval.checkpoint_policy import CheckpointPolicy

    e = c["eval"]
    ckpt = load_checkpoint(ckpt_path)  # the env spec it stores
    env_id = env_id_from_checkpoint(ckpt)
    results = evaluate(CheckpointPolicy(str(ckpt_path)), env_config_from_checkpoint(ckpt), levels=tuple(e["levels"]),
                       episodes=e["episodes"], workers=resolve_workers(e["workers"], key="eval.workers"),
                       env_id=env_id)
    write_results(results, out, name=c["algo"], checkpoint=str(ckpt_path), algo=c["algo"], epoch=epoch, frames=frames,
                  seed=c["seed"], env_id=env_id, episodes=e["episodes"],
                  seeds={level: m["seeds"] for level, m in results["levels"].items()},
                  workers=resolve_workers(e["workers"], key="eval.workers"))
    return results


def finish(c: dict, actor, logger: RunLogger, out: Path, ckpt_path: Path, epoch: int, frames: int) -> None:
    """End of a completed run: the video, the final evaluation (its summary as a last metrics line), close."""
    if c["logger"]["video"]:
        record_video(actor, c, logger, out)
    if c["eval"]["run"]:
        results = run_evaluation(c, ckpt_path, out, epoch=epoch, frames=frames)
        summary = {f"eval/{level}/{k}": v for level, r in results["levels"].items() for k, v in r.items()
                   if isinstance(v, (int, float)) and math.isfinite(v)}
        logger.log({"epoch": epoch, "frames": frames, "algo": c["algo"], "seed": c["seed"], **summary}, step=frames)
        group = c["logger"].get("group") or c["algo"]
        logger.log_results(results, [out / "results.json", out / "metrics.jsonl", out / "actor.pt"],
                           artifact_name=f"{group}-seed{c['seed']}")
    logger.close()


class TrainingRun:
    """A training run around the recipe's epoch loop (see the module docstring).

    ``TrainingRun(...)`` restores a checkpoint's state into ``stateful`` (and the RNGs) and opens the
    logger; ``with run:`` installs the signal handlers and starts the collector. ``run.epochs()``
    yields ``(epoch, batch)``: episodes restarted where :func:`restarts_episodes` says, none after the epoch in which
    SIGINT/SIGTERM arrived (or when it arrived during the collection). ``run.end_epoch(metrics)``
    sends the new weights to the workers (none after a signal), adds ``time/*``, logs, checkpoints every
    ``checkpoint.every`` epochs and moves the progress bar. Leaving the ``with`` block normally
    checkpoints the last completed epoch; an exception leaves the last checkpoint as it was (the
    state may be half updated). ``run.finish()`` exits with ``128 + signal`` after a signal, else
    records the video and runs the final evaluation. The run directory's lock (:func:`prepare`'s)
    is released at the end of ``finish()``, or when the ``with`` block raises.
    """

    def __init__(self, c: dict, out: Path, ckpt: Mapping | None, make_env, actor, actor_kwargs: dict,
                 stateful: Mapping[str, Any]) -> None:
        self.c, self.out, self.make_env, self.actor, self.actor_kwargs = c, out, make_env, actor, actor_kwargs
        self.stateful = stateful
        _PREPARED.pop(os.path.realpath(out), None)
        self.lock = run_lock.held(out)  # prepare's lock on the run directory: released at the run's end
        try:
            self.start_epoch, self.frames = restore(ckpt, stateful)
            self.logger = make_logger(c, out, ckpt)
        except BaseException:
            self._release()
            raise
        self.epoch = self.start_epoch - 1  # the last completed epoch
        self.ckpt_path = out / CHECKPOINT_NAME
        self.stop = StopSignal()
        self._times = (0.0, 0.0)
        # resolved before the collector starts: TorchRL's MultiSyncCollector lowers this process's
        # threads to (threads - workers), which would leave the update one thread on 2 cores
        self.threads = resolve_threads(c.get("threads", "auto"))
        # what "auto" resolved to on this machine (all may differ after a resume elsewhere)
        self._layout = {"collector/workers": resolve_workers(c["collector"]["workers"]),
                        "collector/envs_per_worker": resolve_envs_per_worker(c["collector"]),
                        "collector/batched_simulator": float(
                            getattr(make_env, "keywords", {}).get("simulator") == "batched"),
                        "run/threads": self.threads}
        slot = c["collector"]["frames_per_epoch"] // (self._layout["collector/workers"]
                                                    * self._layout["collector/envs_per_worker"])
        shortest = auto_slot_steps(c["collector"])
        if slot < shortest:  # e.g. 2048 frames on 16 workers: no N can keep the slots long
            print(f"note: {slot} steps per episode slot and epoch (collector.frames_per_epoch / (workers x "
                  f"envs_per_worker)), under {shortest}: the finished episodes of the epochs that restart them, "
                  f"and so J, lean towards short ones (docs/performance.md)", file=sys.stderr)
        every = c["checkpoint"]["every"]
        if ckpt is not None and self.start_epoch % every and self.start_epoch < c["epochs"]:
            print(f"note: resuming at epoch {self.start_epoch}, between the epochs that restart the episodes "
                  f"(multiples of checkpoint.every={every}): its episodes restart here, so from this epoch on "
                  f"the run collects other data than an uninterrupted one would", file=sys.stderr)

    def __enter__(self) -> "TrainingRun":
        self.stop.__enter__()
        self._threads_before = torch.get_num_threads()
        self.collector = make_collector(self.c, self.make_env, self.actor)
        torch.set_num_threads(self.threads)  # the workers wait during the update (on-policy, synchronous)
        self.progress = Progress(self.c, self.start_epoch)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.progress.close()
            shutdown(self.collector)
            if exc_type is None and self.epoch >= self.start_epoch:  # an epoch completed since the last checkpoint
                self.save()
        finally:
            torch.set_num_threads(self._threads_before)  # the collector's change and ours end with the run
            self.stop.__exit__(exc_type, exc, tb)
            if exc_type is not None:  # no finish() follows
                self._release()

    def _release(self) -> None:
        if self.lock is not None:
            lock, self.lock = self.lock, None
            run_lock.release(lock)

    def epochs(self):
        iterator = iter(self.collector)
        for epoch in range(self.start_epoch, self.c["epochs"]):
            if self.stop.requested:
                return
            restart = restarts_episodes(self.c, epoch, self.start_epoch)
            if restart:
                start_episodes(self.collector, self.c, epoch)
            t0 = time.perf_counter()
            batch = next_batch(iterator, self.stop)
            if batch is None:  # interrupted while collecting: this epoch did not happen
                return
            self._times = (t0, time.perf_counter())
            self.frames += batch.numel()
            self._current, self._batch_frames, self._restarted = epoch, batch.numel(), restart
            yield epoch, batch

    def epoch_metrics(self, batch, crash_penalty: float = 0.0) -> dict[str, Any]:
        """``epoch``, ``frames``, ``algo``, ``seed``, the resolved ``collector/workers`` and
        ``collector/envs_per_worker``, and the batch's ``train/*`` episode metrics."""
        c = self.c
        return {"epoch": self._current, "frames": self.frames, "algo": c["algo"], "seed": c["seed"], **self._layout,
                "collector/episodes_restarted": float(self._restarted),
                **episode_metrics(batch, crash_penalty=crash_penalty)}

    def end_epoch(self, metrics: dict[str, Any]) -> None:
        # after a signal no batch follows, so the workers need no weights; and a stop that signals the
        # process group (Ctrl-C, Slurm, Kubernetes) has killed them: TorchRL would wait for each dead
        # worker's acknowledgment for WEIGHT_SYNC_TIMEOUT (60 s) before this epoch's checkpoint
        if not self.stop.requested:
            self.collector.update_policy_weights_()
        t0, t1 = self._times
        t2 = time.perf_counter()
        metrics.update({"time/collect_s": t1 - t0, "time/update_s": t2 - t1,
                        "time/frames_per_s": self._batch_frames / (t2 - t0)})
        self.logger.log(metrics, step=self.frames)
        self.epoch = self._current
        if (self.epoch + 1) % self.c["checkpoint"]["every"] == 0:
            self.save()
        self.progress.update(metrics)

    def save(self) -> None:
        save_run(self.out, self.c, self.epoch, self.frames, self.actor, self.actor_kwargs, self.logger, self.stateful)

    def finish(self) -> dict[str, Any]:
        """Exit with 128 + signal after a signal; else the video and the final evaluation. Returns
        the run's result: ``output_dir``, the last ``epoch`` and ``frames``, and the evaluation's
        ``results`` (the results.json written; ``None`` with ``eval.run=false``)."""
        try:
            self.stop.exit_if_interrupted(self.epoch, self.ckpt_path, self.out, self.logger)
            finish(self.c, self.actor, self.logger, self.out, self.ckpt_path, self.epoch, self.frames)
            path = self.out / "results.json"
            results = json.loads(path.read_text()) if self.c["eval"]["run"] and path.is_file() else None
        finally:  # the run directory is free for a resume or another run
            self._release()
        return {"output_dir": str(self.out), "epoch": self.epoch, "frames": self.frames, "results": results}
