"""End-to-end training throughput (collection + update): SB3 PPO vs our PPO and DSMOP-Drive recipes.

Methods, all on the recipes' default scenario (``env.id`` = dsmop/MergeRamp-v1, ``env.density`` =
medium, ``env.config`` as the recipes compose them), the same frames and the same cores:

- **raw simulator**: the gymnasium env with uniformly random actions (seeded), no learning: the
  limit a training loop could reach. 1 core: one process; 2 cores: two processes stepping in
  parallel (started together after their set-up), their steps/s summed.
- **SB3 PPO**: stable-baselines3 ``PPO("MlpPolicy")`` on the raw gymnasium env (``Monitor``-wrapped,
  ``make_vec_env``): 1 core = ``DummyVecEnv`` with 1 env, 2 cores = ``SubprocVecEnv`` with 2 envs
  (spawn). ``n_steps = 2048 / envs`` so that every update sees 2048 frames, like ours; 10 epochs,
  minibatch ``--sb3-batch`` (default 256, our PPO's ``ppo.minibatch``; SB3's own default is 64);
  lr 3e-4, gamma 0.99, GAE 0.95, clip 0.2, entropy 0.01, max grad norm 0.5 (our PPO's values) and
  SB3's default networks (pi and vf 64-64 tanh; our actor is 64-64, our critic 256-256 + heads).
  Timed: ``model.learn(total_timesteps=frames)`` only.
- **our PPO**: ``recipes/merge_baselines.py::train`` with ``algo=ppo``.
- **our DSMOP-Drive**: ``recipes/merge_dsmop.py::train`` (algo=dsmop).
  Both with ``epochs = frames / 2048``, ``collector.frames_per_epoch=2048``,
  ``collector.workers=<cores>`` (1: a ``Collector`` in the training process; 2: a
  ``MultiSyncCollector`` with two worker processes), no evaluation, no logger backend, no video, no
  progress bar. Timed: the sum of the epochs' ``time/collect_s + time/update_s`` in the run's
  ``metrics.jsonl`` (the epoch loop: collection, update, weight sync; not the checkpoint or the log).
  The recipes' default ``collector.envs_per_worker=auto`` with carried episodes steps 128-step episode
  slots of the native ``MergeRampBatchEnv`` together in each worker, one policy call per step (2048
  frames: 16 episodes on 1 worker, 8 on each of 2), and their default ``collector.simulator=auto``
  simulates them with the batched simulator (``dsmop_torchrl.envs.batched_sim``: the same episodes
  bit for bit).
- **our PPO / DSMOP-Drive, --compare**: the same runs with the Hydra overrides ``--compare`` added
  (default ``collector.simulator=serial``: the episodes stepped one after another, the default until
  2026-12-17's batched simulator; e.g. ``--compare collector.envs_per_worker=1
  collector.simulator=serial`` for one episode per worker; ``--compare none`` skips these rows).

Every measured run is a fresh subprocess of this script (no warm caches or threads shared between
methods; a crash costs one row, not the benchmark) with ``OMP_NUM_THREADS=1`` and
``torch.set_num_threads(1)``. ``--threads N`` gives each method's training process N torch threads
instead, at most the core setting's cores: SB3's model process and our recipes' (``threads=N``:
the update; the collector's workers wait while it runs, as SB3's ``SubprocVecEnv`` workers do);
``--sb3-threads M`` gives SB3 another count than ours (each at its fastest: SB3 runs slower with 2
threads on 2 cores, docs/performance.md). The env processes and the raw simulator keep 1. Process start-up, imports and env/worker construction are not timed,
on either side. The methods are interleaved: for each repetition, for each core setting, each
method once (the order rotated by one each repetition), so the ratios compare numbers measured side
by side. With ``--repeats`` > 1 the table gives median frames/s, and each ratio is the median of the
per-repetition ratios.

    OMP_NUM_THREADS=1 python benchmarks/bench_train.py                        # 8192 frames, cores 1 2
    OMP_NUM_THREADS=1 python benchmarks/bench_train.py --repeats 3 --json bench_train.json
    OMP_NUM_THREADS=1 python benchmarks/bench_train.py --quick                # 2048 frames, 1 core: a smoke run

SB3 is optional (``pip install dsmop-torchrl[bench]``); without it its rows are skipped.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dsmop_torchrl.machine import cpu_model

ROOT = Path(__file__).resolve().parents[1]
FRAMES_PER_EPOCH = 2048  # our recipes' collector.frames_per_epoch, SB3's rollout (n_steps * envs)
SIM, SB3, OURS_PPO, OURS_DSMOP = "raw simulator", "SB3 PPO", "our PPO", "our DSMOP-Drive"
#: our recipes with the ``--compare`` overrides added (the other rows: the recipes' defaults)
OURS_PPO_VEC, OURS_DSMOP_VEC = "our PPO, --compare", "our DSMOP-Drive, --compare"
METHODS = (SIM, SB3, OURS_PPO, OURS_DSMOP, OURS_PPO_VEC, OURS_DSMOP_VEC)
RECIPES = {OURS_PPO: ("merge_baselines", ["algo=ppo"]), OURS_DSMOP: ("merge_dsmop", []),
           OURS_PPO_VEC: ("merge_baselines", ["algo=ppo"]), OURS_DSMOP_VEC: ("merge_dsmop", [])}
BATCHED = (OURS_PPO_VEC, OURS_DSMOP_VEC)
SB3_MISSING = "stable-baselines3 is not installed: pip install dsmop-torchrl[bench]  (its rows are skipped)"
THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "WANDB_SILENT": "true"}  # every process's start


# ---------------------------------------------------------------------------------------------
# The table (pure functions of the measured numbers)
# ---------------------------------------------------------------------------------------------

def summarize(runs: list[dict], cores: list[int]) -> dict:
    """Median frames/s per method and core setting, and the ratios (median of the per-repetition
    ratios of two methods measured in the same repetition and core setting).

    ``runs``: ``{"method", "cores", "repeat", "fps"}`` records (``fps`` None for a failed run).
    Returns ``{"fps": {method: {cores: median or None}}, "ratios": {name: {cores: median or None}},
    "ratio_ranges": {name: {cores: (min, max) or None}}}``, the ratios named ``"<a> / <b>"``; the
    range is that of the per-repetition ratios (the spread a single repetition could have shown).

    >>> runs = [{"method": m, "cores": 1, "repeat": 0, "fps": f}
    ...         for m, f in ((SIM, 400.0), (SB3, 200.0), (OURS_PPO, 100.0), (OURS_DSMOP, 50.0))]
    >>> s = summarize(runs, [1])
    >>> s["fps"][OURS_PPO][1], s["ratios"]["our PPO / SB3 PPO"][1], s["ratios"]["SB3 PPO / raw simulator"][1]
    (100.0, 0.5, 0.5)
    """
    def fps_of(method, n, repeat):
        for r in runs:
            if r["method"] == method and r["cores"] == n and r["repeat"] == repeat:
                return r["fps"]
        return None

    repeats = sorted({r["repeat"] for r in runs})
    fps = {m: {} for m in METHODS}
    for m in METHODS:
        for n in cores:
            values = [fps_of(m, n, k) for k in repeats]
            values = [v for v in values if v is not None]
            fps[m][n] = statistics.median(values) if values else None
    pairs = [(OURS_PPO, SB3), (OURS_DSMOP, SB3), (OURS_DSMOP, OURS_PPO), (OURS_PPO_VEC, SB3), (OURS_DSMOP_VEC, SB3),
             (OURS_PPO, OURS_PPO_VEC), (OURS_DSMOP, OURS_DSMOP_VEC)]  # the default against --compare
    pairs += [(m, SIM) for m in (SB3, OURS_PPO, OURS_DSMOP, OURS_PPO_VEC, OURS_DSMOP_VEC)]
    ratios, ranges = {}, {}
    for a, b in pairs:
        ratios[f"{a} / {b}"], ranges[f"{a} / {b}"] = {}, {}
        for n in cores:
            values = []
            for k in repeats:
                x, y = fps_of(a, n, k), fps_of(b, n, k)
                if x is not None and y:
                    values.append(x / y)
            ratios[f"{a} / {b}"][n] = statistics.median(values) if values else None
            ranges[f"{a} / {b}"][n] = (min(values), max(values)) if values else None
    return {"fps": fps, "ratios": ratios, "ratio_ranges": ranges}


def format_table(summary: dict, cores: list[int], notes: dict | None = None) -> str:
    """The printed table: method x cores -> frames/s, with each method's ratio to SB3 PPO and to the
    raw simulator in the same core setting, and (with 1 and 2 cores) the 2-core speedup; then the
    ratio lines. ``notes``: ``{method: text}`` shown instead of the numbers of a method that did not
    run (e.g. SB3 missing).

    >>> runs = [{"method": m, "cores": n, "repeat": 0, "fps": f * n}
    ...         for m, f in ((SIM, 400.0), (SB3, 200.0), (OURS_PPO, 100.0), (OURS_DSMOP, 50.0)) for n in (1, 2)]
    >>> print(format_table(summarize(runs, [1, 2]), [1, 2]).splitlines()[4])
    | our PPO | 100.0 | 0.50 | 0.25 | 200.0 | 0.50 | 0.25 | 2.00 |
    """
    notes = notes or {}
    fps, ratios = summary["fps"], summary["ratios"]
    speedup = 1 in cores and 2 in cores

    def num(value, digits):
        return "-" if value is None else f"{value:.{digits}f}"

    header = "| method |"
    rule = "|---|"
    for n in cores:
        label = f"{n} core" + ("s" if n > 1 else "")
        header += f" {label}: frames/s | x SB3 PPO | x raw sim |"
        rule += "---:|---:|---:|"
    if speedup:
        header += " 2 cores / 1 core |"
        rule += "---:|"
    lines = [header, rule]
    for m in METHODS:
        if m in notes:
            lines.append(f"| {m} | {notes[m]} |")
            continue
        row = f"| {m} |"
        for n in cores:
            value = fps[m][n]
            to_sb3 = None if fps[SB3][n] in (None, 0) or value is None else value / fps[SB3][n]
            to_sim = None if fps[SIM][n] in (None, 0) or value is None else value / fps[SIM][n]
            if m != SB3 and m != SIM:  # median of per-repetition ratios where they exist
                to_sb3 = ratios[f"{m} / {SB3}"][n] if ratios[f"{m} / {SB3}"][n] is not None else to_sb3
            if m != SIM:
                to_sim = ratios[f"{m} / {SIM}"][n] if ratios[f"{m} / {SIM}"][n] is not None else to_sim
            row += f" {num(value, 1) if value is not None else 'failed'} | {num(to_sb3, 2)} | {num(to_sim, 2)} |"
        if speedup:
            one, two = fps[m][1], fps[m][2]
            row += f" {num(two / one if one and two else None, 2)} |"
        lines.append(row)
    lines.append("")
    width = max(len(name) for name in ratios)
    ranges = summary.get("ratio_ranges", {})

    def spread(name, n):  # the per-repetition range, where there was more than one repetition
        lo_hi = ranges.get(name, {}).get(n)
        return f" [{lo_hi[0]:.2f}-{lo_hi[1]:.2f}]" if lo_hi and lo_hi[0] != lo_hi[1] else ""

    for name, by_cores in ratios.items():
        cells = "   ".join(f"{n} core{'s' if n > 1 else ''}: {num(by_cores[n], 2):>5}{spread(name, n)}" for n in cores)
        lines.append(f"{name:<{width}}  {cells}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# The measured runs (each in a fresh subprocess: python bench_train.py --worker SPEC_JSON)
# ---------------------------------------------------------------------------------------------

def make_raw_env(env_id: str, config: dict):
    """The raw gymnasium merge-ramp env (what ``make_merge_env`` wraps for our recipes)."""
    import gymnasium

    import dsmop_torchrl  # noqa: F401  (registers the ids, also inside spawned SubprocVecEnv workers)

    if "density_range" in config:  # a JSON list here, the tuple make_merge_env passes
        config = {**config, "density_range": tuple(config["density_range"])}
    return gymnasium.make(env_id, config=config)


def _limit_threads(threads: int = 1) -> None:
    os.environ.update(THREAD_ENV)  # inherited by the processes this one starts (env workers): 1 thread
    import torch

    torch.set_num_threads(threads)


def worker_sim(spec: dict) -> dict:
    """Random-action stepping of the raw env; waits for the parent's go (``spec["go"]``) after its
    set-up so that parallel processes step at the same time."""
    _limit_threads()
    env = make_raw_env(spec["env_id"], spec["env_config"])
    seed = 1000 * spec["index"]
    env.action_space.seed(seed)
    episode = seed
    env.reset(seed=episode)
    for _ in range(20):  # warm-up (first calls, caches)
        if any(env.step(env.action_space.sample())[2:4]):
            episode += 1
            env.reset(seed=episode)
    Path(spec["ready"]).touch()
    while not Path(spec["go"]).exists():
        time.sleep(0.005)
    steps, resets = spec["frames"], 0
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            episode += 1
            resets += 1
            env.reset(seed=episode)
    seconds = time.perf_counter() - start
    env.close()
    return {"frames": steps, "seconds": seconds, "episodes": resets}


def worker_sb3(spec: dict) -> dict:
    _limit_threads(spec["threads"])
    import stable_baselines3
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    n = spec["cores"]
    env = make_vec_env(make_raw_env, n_envs=n, seed=spec["seed"],
                       env_kwargs={"env_id": spec["env_id"], "config": spec["env_config"]},
                       vec_env_cls=DummyVecEnv if n == 1 else SubprocVecEnv,
                       vec_env_kwargs=None if n == 1 else {"start_method": "spawn"})
    model = PPO("MlpPolicy", env, n_steps=FRAMES_PER_EPOCH // n, batch_size=spec["sb3_batch"], n_epochs=10,
                learning_rate=3e-4, gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.01, max_grad_norm=0.5,
                seed=spec["seed"], device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=spec["frames"])
    seconds = time.perf_counter() - start
    frames = int(model.num_timesteps)
    env.close()
    return {"frames": frames, "seconds": seconds, "sb3_version": stable_baselines3.__version__,
            "net_arch": str(model.policy.net_arch)}


def recipe_overrides(method: str, frames: int, cores: int, output_dir: str, compare=("collector.simulator=serial",),
                     threads: int = 1) -> list[str]:
    """The Hydra overrides of a measured run of one of our recipes (``compare`` added for the
    ``--compare`` rows; the others run the recipes' defaults; ``threads``: the update's)."""
    extra = list(compare) if method in BATCHED else []
    return [*RECIPES[method][1], f"epochs={frames // FRAMES_PER_EPOCH}",
            f"collector.frames_per_epoch={FRAMES_PER_EPOCH}", f"collector.workers={cores}", f"threads={threads}",
            *extra, "eval.run=false",
            "logger.backend=none", "logger.video=false", "progress=false", f"output_dir={output_dir}"]


def worker_recipe(spec: dict) -> dict:
    _limit_threads()
    from dsmop_torchrl.grid import load_recipe
    from dsmop_torchrl.train.spec.compose import compose_config

    name = RECIPES[spec["method"]][0]
    cfg = compose_config(ROOT / "recipes" / "config", name,
                         recipe_overrides(spec["method"], spec["frames"], spec["cores"], spec["output_dir"],
                                          spec["compare"], spec["threads"]))
    try:
        load_recipe(ROOT / "recipes", name).train(cfg)
    except SystemExit as exc:
        raise RuntimeError(f"{name}: the recipe exited with status {exc.code}") from None
    rows = [json.loads(line) for line in (Path(spec["output_dir"]) / "metrics.jsonl").read_text().splitlines()]
    collect = sum(r["time/collect_s"] for r in rows)
    update = sum(r["time/update_s"] for r in rows)
    return {"frames": int(rows[-1]["frames"]), "seconds": collect + update, "collect_s": collect, "update_s": update,
            "epochs": len(rows), "epoch_s": [round(r["time/collect_s"] + r["time/update_s"], 4) for r in rows]}


WORKERS = {"sim": worker_sim, "sb3": worker_sb3, "recipe": worker_recipe}


def worker_main(spec_json: str) -> None:
    spec = json.loads(spec_json)
    result = WORKERS[spec["kind"]](spec)
    Path(spec["result"]).write_text(json.dumps(result))


# ---------------------------------------------------------------------------------------------
# The parent: runs the subprocesses interleaved and prints the table
# ---------------------------------------------------------------------------------------------

def _start(spec: dict, tmp: Path, tag: str) -> tuple[subprocess.Popen, dict]:
    spec = {**spec, "result": str(tmp / f"{tag}.result.json")}
    log = open(tmp / f"{tag}.log", "w")
    proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)],
                            stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **THREAD_ENV}, cwd=ROOT)
    log.close()
    return proc, spec


def _finish(proc: subprocess.Popen, spec: dict, tmp: Path, tag: str, timeout: float) -> dict | None:
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    path = Path(spec["result"])
    if proc.returncode == 0 and path.is_file():
        return json.loads(path.read_text())
    tail = (tmp / f"{tag}.log").read_text()[-2000:]
    print(f"  !! {tag} failed (exit {proc.returncode}); last output:\n{tail}", file=sys.stderr)
    return None


def run_method(method: str, cores: int, repeat: int, args, env_spec: dict, tmp: Path) -> dict:
    tag = f"r{repeat}-c{cores}-{re.sub(r'[^A-Za-z0-9]+', '_', method)}"  # a path and a Hydra value
    base = {**env_spec, "frames": args.frames, "cores": cores, "seed": 0, "threads": min(args.threads, cores)}
    start = time.perf_counter()
    if method == SIM:  # one process per core, stepping together after their set-up
        go = tmp / f"{tag}.go"
        started = [_start({**base, "kind": "sim", "index": i, "frames": args.sim_steps,
                           "ready": str(tmp / f"{tag}.{i}.ready"), "go": str(go)}, tmp, f"{tag}.{i}")
                   for i in range(cores)]
        deadline = time.monotonic() + args.timeout
        while not all(Path(s["ready"]).exists() for _, s in started):
            if any(p.poll() is not None for p, _ in started) or time.monotonic() > deadline:
                break
            time.sleep(0.01)
        go.touch()
        results = [_finish(p, s, tmp, f"{tag}.{i}", args.timeout) for i, (p, s) in enumerate(started)]
        if any(r is None for r in results):
            result = None
        else:
            result = {"frames": sum(r["frames"] for r in results),
                      "fps_per_process": [r["frames"] / r["seconds"] for r in results],
                      "episodes": sum(r["episodes"] for r in results)}
            result["fps"] = sum(result["fps_per_process"])
    else:
        if method == SB3:
            spec = {**base, "kind": "sb3", "sb3_batch": args.sb3_batch, "threads": min(args.sb3_threads, cores)}
        else:
            spec = {**base, "kind": "recipe", "method": method, "output_dir": str(tmp / f"{tag}.run"),
                    "compare": args.compare}
        proc, spec = _start(spec, tmp, tag)
        result = _finish(proc, spec, tmp, tag, args.timeout)
        if result is not None:
            result["fps"] = result["frames"] / result["seconds"]
    wall = time.perf_counter() - start
    fps = None if result is None else result["fps"]
    print(f"  repeat {repeat}, {cores} core{'s' if cores > 1 else ''}, {method:<16} "
          f"{'failed' if fps is None else f'{fps:8.1f} frames/s'}   ({wall:.0f} s with start-up)", flush=True)
    return {"method": method, "cores": cores, "repeat": repeat, "fps": fps, "wall_s": round(wall, 2),
            **({} if result is None else {k: v for k, v in result.items() if k != "fps"})}


def env_spec_of_recipes() -> dict:
    """The env both recipes train on by default (their composed ``env`` section), as the raw
    gymnasium id and config that ``make_merge_env`` gives the gymnasium env."""
    from dsmop_torchrl.envs import env_id_of_config
    from dsmop_torchrl.envs.registry import resolve_density
    from dsmop_torchrl.train.spec.compose import compose_config

    config_dir = ROOT / "recipes" / "config"
    envs = [compose_config(config_dir, name, overrides)["env"] for name, overrides in RECIPES.values()]
    if envs[0] != envs[1]:
        raise SystemExit(f"the recipes' default envs differ: {envs}")
    env = envs[0]
    # make_merge_env: {"density_range": resolve_density(density), **config}
    return {"env_id": env_id_of_config({"env": env}), "density": env["density"],
            "env_config": {"density_range": list(resolve_density(env["density"])), **env["config"]}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=8192,
                        help=f"frames per method and core setting (a multiple of {FRAMES_PER_EPOCH})")
    parser.add_argument("--cores", type=int, nargs="+", default=[1, 2], choices=[1, 2])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--sim-steps", type=int, default=None,
                        help="raw simulator steps per process (default: --frames)")
    parser.add_argument("--sb3-batch", type=int, default=256, help="SB3 PPO minibatch (SB3's default is 64)")
    parser.add_argument("--compare", nargs="+", default=["collector.simulator=serial"], metavar="OVERRIDE",
                        help="Hydra overrides of the '--compare' rows (default: collector.simulator=serial, the "
                             "episodes stepped one after another; 'none': skip those rows)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads of each method's training process (SB3's, ours: threads=N), at most "
                             "the core setting's cores; env processes keep 1 (default 1)")
    parser.add_argument("--sb3-threads", type=int, default=None,
                        help="torch threads of SB3's training process (default: --threads), at most the cores")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds per measured run")
    parser.add_argument("--quick", action="store_true", help=f"smoke run: {FRAMES_PER_EPOCH} frames, 1 core")
    parser.add_argument("--json", type=Path, default=None, help="write the runs and the summary here")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        worker_main(args.worker)
        return
    if args.quick:
        args.frames, args.cores = FRAMES_PER_EPOCH, [1]
    if args.frames < FRAMES_PER_EPOCH or args.frames % FRAMES_PER_EPOCH:
        parser.error(f"--frames must be a positive multiple of {FRAMES_PER_EPOCH}, got {args.frames}")
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    args.sb3_threads = args.threads if args.sb3_threads is None else args.sb3_threads
    if min(args.threads, args.sb3_threads) < 1:
        parser.error(f"--threads and --sb3-threads must be >= 1, got {args.threads} and {args.sb3_threads}")
    if args.compare == ["none"]:
        args.compare = []
    bad = [o for o in args.compare if "=" not in o]
    if bad:
        parser.error(f"--compare takes Hydra overrides key=value (or 'none'), got {bad}")
    args.sim_steps = args.sim_steps or args.frames
    cores = sorted(set(args.cores))

    env_spec = env_spec_of_recipes()
    have_sb3 = importlib.util.find_spec("stable_baselines3") is not None
    import torch

    print(f"torch {torch.__version__}, {cpu_model()}, {os.cpu_count()} cpus, "
          f"load average {os.getloadavg()[0]:.1f}; OMP_NUM_THREADS=1 in every process; torch threads of the "
          f"training processes (ours / SB3's): "
          f"{', '.join(f'{min(args.threads, n)} / {min(args.sb3_threads, n)} on {n} core(s)' for n in cores)}")
    print(f"env {env_spec['env_id']}, density {env_spec['density']} {env_spec['env_config']['density_range']}; "
          f"{args.frames} frames per method and core setting ({FRAMES_PER_EPOCH} per update), raw simulator "
          f"{args.sim_steps} random-action steps per process; cores {cores}; {args.repeats} repetition(s); "
          f"SB3 minibatch {args.sb3_batch}; default rows: the recipes' defaults, "
          f"'--compare' rows: {' '.join(args.compare) or 'skipped'}")
    if not have_sb3:
        print(SB3_MISSING)
    methods = [m for m in METHODS if (have_sb3 or m != SB3) and (args.compare or m not in BATCHED)]
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        for repeat in range(args.repeats):
            order = methods[repeat % len(methods):] + methods[:repeat % len(methods)]
            for n in cores:
                for method in order:
                    runs.append(run_method(method, n, repeat, args, env_spec, Path(tmp)))
    summary = summarize(runs, cores)
    notes = {} if have_sb3 else {SB3: "skipped (pip install dsmop-torchrl[bench])"}
    if not args.compare:
        notes.update({m: "skipped (--compare none)" for m in BATCHED})
    sb3_version = next((r["sb3_version"] for r in runs if r.get("sb3_version")), None)
    print(f"\nframes/s (median of {args.repeats}); ratios from the same repetition and core setting"
          + (f"; stable-baselines3 {sb3_version}" if sb3_version else "") + "\n")
    print(format_table(summary, cores, notes))
    if args.json is not None:
        payload = {"frames": args.frames, "frames_per_update": FRAMES_PER_EPOCH, "sim_steps": args.sim_steps,
                   "cores": cores, "repeats": args.repeats, "threads": args.threads, "sb3_threads": args.sb3_threads,
                   "cpu": cpu_model(), "sb3_batch": args.sb3_batch,
                   "sb3_version": sb3_version,
                   "compare": args.compare,
                   "torch": torch.__version__, "cpus": os.cpu_count(), "env": env_spec, "runs": runs,
                   "fps": {m: {str(n): v for n, v in by.items()} for m, by in summary["fps"].items()},
                   "ratios": {k: {str(n): v for n, v in by.items()} for k, by in summary["ratios"].items()},
                   "ratio_ranges": {k: {str(n): v for n, v in by.items()} for k, by in summary["ratio_ranges"].items()}}
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
