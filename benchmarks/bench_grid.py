"""What a grid costs on this machine, before it starts: the wall time of grid specs
(recipes/grids/*.yaml, run by recipes/grid.py) from measured per-epoch times.

For each distinct trial config of the specs (recipe + the method's overrides + the grid's; the same
composed config in two specs is measured once) one of:

- **measured** (the default): the trial's first seed runs as the grid would run it
  (``dsmop_torchrl.grid.run_trial``, in a fresh subprocess with ``trial.num_cpus`` threads) for
  ``--epochs`` epochs, without its final evaluation or video; then its final evaluation is timed on
  that run's checkpoint with ``--eval-episodes`` episodes per level (the trial's levels and eval
  workers). One config at a time, so the runs do not slow each other.
- **--from-metrics DIR**: the per-epoch times of a shipped run under ``DIR`` (its ``metrics.jsonl``):
  of the runs with the same ``algo``, the one with the trial's env id, then with its resolved layout
  (workers, episodes per worker, threads: the first metrics line), then with the fewest other
  settings of its config (``actor.pt``) differing; the differences printed. Its evaluation is timed
  on its ``actor.pt`` as above. Shipped runs of older code say little about today's.

A trial's estimate: ``run_k + (epochs - k) * epoch_s + eval_s`` measured (``run_k``: the wall time of
the k-epoch run, its set-up and its checkpoint included; ``epoch_s``: the mean ``time/collect_s +
time/update_s`` of its epochs after the first, which carries the first-call warm-up; all k with k = 1),
``epochs * epoch_s + eval_s`` from metrics (``epoch_s``: the mean over all the shipped run's epochs;
no set-up known); ``eval_s`` = the timed evaluation x (the trial's episodes / the timed episodes).
Not counted: the Ray worker's start and imports (seconds), the periodic checkpoints, a video.

The schedule is the grid's: every trial a Ray task asking for ``trial.num_cpus`` CPUs on a local
instance with all cores (``--cores``), so ``cores // num_cpus`` trials run at a time, started in plan
order (methods x seeds) as cores free up; trials on different cores are assumed not to slow each
other. Several specs run one after another (one ``recipes/grid.py`` call each).

    OMP_NUM_THREADS=1 python benchmarks/bench_grid.py recipes/grids/v1_tables.yaml
    python benchmarks/bench_grid.py recipes/grids/v1_tables.yaml --from-metrics reference
    python benchmarks/bench_grid.py recipes/grids/smoke.yaml --epochs 2 --eval-episodes 2 --json /tmp/est.json
"""
from __future__ import annotations

import argparse
import heapq
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

from dsmop_torchrl.machine import cpu_model

ROOT = Path(__file__).resolve().parents[1]
RECIPES_DIR = ROOT / "recipes"
#: config keys that do not change what a trial computes per epoch (left out of the distinct-config key
#: and of the --from-metrics comparison)
IGNORED = ("seed", "output_dir", "resume", "overwrite", "progress", "epochs", "logger", "checkpoint", "eval")


# The arithmetic (no training): tests/test_bench_grid.py

def schedule(durations: list[float], slots: int) -> tuple[list[float], float]:
    """Start times and makespan of trials started in order, each on the first slot to free up (Ray's
    FIFO dispatch of equal-sized tasks on ``slots`` CPU slots).

    >>> schedule([3.0, 1.0, 1.0, 1.0], 2)
    ([0.0, 0.0, 1.0, 2.0], 3.0)
    >>> schedule([2.0, 2.0, 2.0], 1)
    ([0.0, 2.0, 4.0], 6.0)
    """
    if slots < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    free = [0.0] * slots
    starts, end = [], 0.0
    for d in durations:
        start = heapq.heappop(free)
        starts.append(start)
        heapq.heappush(free, start + d)
        end = max(end, start + d)
    return starts, end


def trial_seconds(m: dict, epochs: int, eval_episodes: int) -> dict:
    """A trial's estimate from a measurement ``m`` (see the module docstring): ``train_s``, ``eval_s``, ``total_s``.

    ``m``: ``epoch_s`` (seconds per epoch), ``run_s`` and ``run_epochs`` (the measured run's wall time and
    epochs; ``run_s`` None from metrics), ``eval_s`` and ``eval_episodes`` (the timed evaluation; None: not timed).

    >>> trial_seconds({"epoch_s": 10.0, "run_s": 40.0, "run_epochs": 3, "eval_s": 8.0, "eval_episodes": 16}, 250, 400)
    {'train_s': 2510.0, 'eval_s': 200.0, 'total_s': 2710.0}
    """
    if m.get("run_s") is not None:
        train = m["run_s"] + max(0, epochs - m["run_epochs"]) * m["epoch_s"]
    else:
        train = epochs * m["epoch_s"]
    ev = 0.0 if m.get("eval_s") is None else m["eval_s"] * eval_episodes / m["eval_episodes"]
    return {"train_s": train, "eval_s": ev, "total_s": train + ev}


def epoch_seconds(records: list[dict], skip_first: bool) -> tuple[float, float]:
    """Mean ``time/collect_s`` and ``time/update_s`` of a run's epoch lines (the first left out with
    ``skip_first`` when there are more).

    >>> epoch_seconds([{"time/collect_s": 9.0, "time/update_s": 5.0}, {"time/collect_s": 3.0, "time/update_s": 1.0},
    ...                {"time/collect_s": 5.0, "time/update_s": 3.0}, {"eval/high/success_rate": 1.0}], skip_first=True)
    (4.0, 2.0)
    """
    lines = [r for r in records if "time/collect_s" in r]
    if not lines:
        raise ValueError("no epoch line with time/collect_s in the metrics")
    if skip_first and len(lines) > 1:
        lines = lines[1:]
    return (statistics.fmean(r["time/collect_s"] for r in lines), statistics.fmean(r["time/update_s"] for r in lines))


def estimate(groups: list[dict], measurements: dict[str, dict], cores: int) -> dict:
    """Per grid: each method's per-trial estimate, the grid's schedule on ``cores``, and the total.

    ``groups``: per spec ``{"name", "num_cpus", "trials": [{"method", "seed", "key", "epochs",
    "eval_episodes"}]}`` in plan order; ``measurements``: key -> a measurement (:func:`trial_seconds`).
    """
    grids, total = [], 0.0
    for g in groups:
        slots = cores // g["num_cpus"]
        if slots < 1:
            raise ValueError(f"grid {g['name']}: trial.num_cpus={g['num_cpus']} is more than the {cores} cores")
        per_trial = [trial_seconds(measurements[t["key"]], t["epochs"], t["eval_episodes"]) for t in g["trials"]]
        starts, makespan = schedule([p["total_s"] for p in per_trial], slots)
        methods: dict[str, dict] = {}
        for t, p in zip(g["trials"], per_trial):
            row = methods.setdefault(t["method"], {"key": t["key"], "epochs": t["epochs"], "seeds": [], "trial_s": p,
                                                   "sum_s": 0.0})
            row["seeds"].append(t["seed"])
            row["sum_s"] += p["total_s"]
        busy = sum(p["total_s"] for p in per_trial)
        grids.append({"name": g["name"], "slots": slots, "trials": len(per_trial), "methods": methods,
                      "makespan_s": makespan, "trial_seconds_s": busy,
                      "lower_bound_s": max(busy / slots, max(p["total_s"] for p in per_trial))})
        total += makespan
    return {"cores": cores, "grids": grids, "total_s": total}


def flatten(d: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_key(c: dict) -> str:
    """The distinct-config key of a composed trial config: everything but the :data:`IGNORED` sections."""
    return json.dumps({k: v for k, v in c.items() if k not in IGNORED}, sort_keys=True, default=str)


def config_differences(a: dict, b: dict) -> tuple[list[str], int]:
    """``key: a vs b`` for each key outside :data:`IGNORED` that both configs set differently, and the
    count of keys only one of them has (an older run predates them).

    >>> config_differences({"algo": "ppo", "collector": {"workers": 1, "simulator": "auto"}},
    ...                    {"algo": "ppo", "collector": {"workers": 2}, "seed": 3})
    (['collector.workers: 1 vs 2'], 1)
    """
    fa = {k: v for k, v in flatten(a).items() if k.split(".")[0] not in IGNORED}
    fb = {k: v for k, v in flatten(b).items() if k.split(".")[0] not in IGNORED}
    both = sorted(set(fa) & set(fb))
    return [f"{k}: {fa[k]} vs {fb[k]}" for k in both if fa[k] != fb[k]], len(set(fa) ^ set(fb))


# The grid's trials and their configs

def load_groups(spec_paths: list[Path], seeds: list[int] | None, overrides: list[str]) -> tuple[list[dict], dict]:
    """Per spec its trials (plan order) with their distinct-config keys, and per key the config, a
    trial to measure, and the num_cpus / methods it serves. Every trial's config is validated first."""
    from omegaconf import OmegaConf

    from dsmop_torchrl.grid import check_spec, check_trials, load_recipe, load_spec, plan, trial_config

    groups, configs = [], {}
    for path in spec_paths:
        spec = load_spec(path)
        if seeds is not None:
            spec["seeds"] = seeds
        spec["overrides"] = [*spec["overrides"], *overrides]
        spec = check_spec(spec)
        trials = plan(spec, Path(tempfile.gettempdir()) / "bench_grid_plan" / spec["name"])
        check_trials(trials, RECIPES_DIR)
        rows = []
        for t in trials:
            # validated: "auto" settings the recipe resolves itself (reward.crash_penalty) resolved
            c = load_recipe(RECIPES_DIR, t.recipe).validate(OmegaConf.create(trial_config(t, RECIPES_DIR, state="new")))
            key = config_key({**c, "num_cpus": spec["trial"]["num_cpus"], "recipe": t.recipe})
            entry = configs.setdefault(key, {"config": c, "trial": t, "num_cpus": spec["trial"]["num_cpus"],
                                             "used_by": []})
            if f"{spec['name']}/{t.method}" not in entry["used_by"]:
                entry["used_by"].append(f"{spec['name']}/{t.method}")
            rows.append({"method": t.method, "seed": t.seed, "key": key, "epochs": c["epochs"],
                         "eval_episodes": c["eval"]["episodes"] * len(c["eval"]["levels"]) if c["eval"]["run"] else 0,
                         "video": bool(c["logger"]["video"])})
        groups.append({"name": spec["name"], "num_cpus": spec["trial"]["num_cpus"], "trials": rows})
    return groups, configs


# Measuring

def time_evaluation(checkpoint: Path, c: dict, episodes: int) -> dict:
    """The trial's final evaluation (the recipe's ``run_evaluation`` call) on ``checkpoint`` with
    ``episodes`` per level, timed: ``eval_s``, ``eval_episodes`` (all levels) and the mean episode length."""
    from dsmop_torchrl.checkpoint import env_config_from_checkpoint, env_id_from_checkpoint, load_checkpoint
    from dsmop_torchrl.eval import evaluate
    from dsmop_torchrl.eval.checkpoint_policy import CheckpointPolicy
    from dsmop_torchrl.train.spec.resolve import resolve_workers

    ckpt = load_checkpoint(str(checkpoint))
    levels = tuple(c["eval"]["levels"])
    t0 = time.perf_counter()
    results = evaluate(CheckpointPolicy(str(checkpoint)), env_config_from_checkpoint(ckpt), levels=levels,
                       episodes=episodes, workers=resolve_workers(c["eval"]["workers"], key="eval.workers"),
                       env_id=env_id_from_checkpoint(ckpt))
    seconds = time.perf_counter() - t0
    lengths = [results["levels"][lv]["episode_length"] for lv in levels]
    return {"eval_s": seconds, "eval_episodes": episodes * len(levels), "eval_episode_length": statistics.fmean(lengths)}


def worker(job: dict) -> None:
    """One measurement in this (fresh) process: the trial's k-epoch run, then its timed evaluation."""
    from dsmop_torchrl.grid import run_trial

    trial, out = job["trial"], Path(job["trial"]["output_dir"])
    record = run_trial(trial, job["recipes_dir"], num_threads=job["num_cpus"])
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines() if x.strip()]
    k = sum("time/collect_s" in r for r in lines)
    collect, update = epoch_seconds(lines, skip_first=True)
    epochs_s = sum(r["time/collect_s"] + r["time/update_s"] for r in lines if "time/collect_s" in r)
    m = {"run_s": record["wall_s"], "run_epochs": k, "run_up_s": record["wall_s"] - epochs_s, "collect_s": collect,
         "update_s": update,
         "epoch_s": collect + update, "timed_epochs": max(1, k - 1)}
    if job["eval_episodes"] > 0:
        m.update(time_evaluation(out / "checkpoint.pt", job["config"], job["eval_episodes"]))
    Path(job["result"]).write_text(json.dumps(m))


def measure(entry: dict, epochs: int, eval_episodes: int, tmp: Path, timeout: float) -> dict:
    """The measurement of one distinct config in a fresh subprocess of this script (``--worker``)."""
    t = entry["trial"]
    tag = str(len(list(tmp.iterdir())))
    trial = replace(t, overrides=(*t.overrides, f"epochs={epochs}", "eval.run=false", "logger.video=false"),
                    output_dir=str(tmp / tag / "run"))
    job = {"trial": {**asdict(trial), "overrides": list(trial.overrides)}, "recipes_dir": str(RECIPES_DIR),
           "num_cpus": entry["num_cpus"], "eval_episodes": eval_episodes, "config": entry["config"],
           "result": str(tmp / tag / "result.json")}
    (tmp / tag).mkdir(parents=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(entry["num_cpus"]),
           "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    log = tmp / tag / "log.txt"
    with log.open("w") as f:
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(job)],
                              stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"measuring {entry['used_by'][0]} failed (exit {proc.returncode}): "
                           f"{log.read_text()[-2000:]}")
    return {**json.loads(Path(job["result"]).read_text()), "source": f"measured, {epochs} epochs"}


def from_metrics(entry: dict, directory: Path, eval_episodes: int) -> dict:
    """The measurement of one distinct config from the shipped run under ``directory`` with the same
    algo whose config differs least (``ValueError`` naming the method when none has its algo)."""
    import torch

    from dsmop_torchrl.train.spec.resolve import resolve_envs_per_worker

    c, best = entry["config"], None
    # what the trial's collector and update resolve to, the run's layout (the first metrics line has
    # the shipped run's; a run from before those fields: one episode per worker, its threads unknown)
    layout = {"collector/workers": c["collector"]["workers"],
              "collector/envs_per_worker": resolve_envs_per_worker(c["collector"]), "run/threads": entry["num_cpus"]}
    for metrics in sorted(directory.rglob("metrics.jsonl")):
        actor = metrics.parent / "actor.pt"
        if not actor.is_file():
            continue
        ref = torch.load(actor, weights_only=True).get("config") or {}
        if ref.get("algo") != c["algo"]:
            continue
        first = json.loads(metrics.read_text().splitlines()[0])
        ref_layout = {"collector/workers": first.get("collector/workers", ref.get("collector", {}).get("workers")),
                      "collector/envs_per_worker": first.get("collector/envs_per_worker", 1),
                      "run/threads": first.get("run/threads")}
        diffs, missing = config_differences(c, ref)
        other = [f"{k} {layout[k]} vs {v}" for k, v in ref_layout.items() if v is not None and v != layout[k]]
        rank = (ref.get("env", {}).get("id") != c["env"]["id"], len(other), len(diffs), missing)
        if best is None or rank < best[3]:
            best = (metrics, actor, diffs + other, rank)
    if best is None:
        raise ValueError(f"{entry['used_by'][0]}: no run with algo={c['algo']} under {directory} "
                         f"(a metrics.jsonl beside an actor.pt); measure it instead (no --from-metrics)")
    metrics, actor, diffs, (*_, missing) = best
    lines = [json.loads(x) for x in metrics.read_text().splitlines() if x.strip()]
    if missing:
        diffs.append(f"{missing} keys only one side has")
    collect, update = epoch_seconds(lines, skip_first=False)
    m = {"run_s": None, "collect_s": collect, "update_s": update, "epoch_s": collect + update,
         "timed_epochs": sum("time/collect_s" in r for r in lines),
         "source": str(metrics.parent.relative_to(directory)),
         "differences": diffs}
    if eval_episodes > 0:
        m.update(time_evaluation(actor, c, eval_episodes))
    return m


# Output

def hours(s: float) -> str:
    """Seconds as hours, 3 significant digits (a smoke grid's minutes show)."""
    return f"{s / 3600:.3g}"


def format_report(est: dict, measurements: dict, configs: dict) -> str:
    rows = ["| grid | method | seeds | epochs | from | collect s/epoch | update s/epoch | run-up s | eval s | "
            "h per trial | h all seeds |", "|---|---|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    for g in est["grids"]:
        for method, r in g["methods"].items():
            m = measurements[r["key"]]
            run_up = f"{m['run_up_s']:.0f}" if "run_up_s" in m else "–"
            rows.append(f"| {g['name']} | {method} | {len(r['seeds'])} | {r['epochs']} | {m['source']} | "
                        f"{m['collect_s']:.2f} | {m['update_s']:.2f} | {run_up} | {r['trial_s']['eval_s']:.0f} | "
                        f"{hours(r['trial_s']['total_s'])} | {hours(r['sum_s'])} |")
    lines = ["\n".join(rows), ""]
    for g in est["grids"]:
        lines.append(f"grid {g['name']}: {g['trials']} trials, {g['slots']} at a time: {hours(g['makespan_s'])} h "
                     f"in plan order (lower bound {hours(g['lower_bound_s'])} h; {hours(g['trial_seconds_s'])} "
                     f"trial-hours)")
    lines.append(f"total on {est['cores']} cores, the grids one after another: {hours(est['total_s'])} h")
    notes = [f"{', '.join(e['used_by'])}: {'; '.join(measurements[k]['differences']) or 'the same config'}"
             for k, e in configs.items() if "differences" in measurements[k]]
    if notes:
        lines += ["", "shipped runs used, and how their configs differ from the trial's (trial vs shipped):", *notes]
    shared = [", ".join(e["used_by"]) for e in configs.values() if len(e["used_by"]) > 1]
    if shared:
        lines += ["", "one config, measured once: " + "; ".join(shared)]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("specs", nargs="*", type=Path, help="grid specs (YAML), run one after another")
    parser.add_argument("--epochs", type=int, default=3, help="epochs of each measuring run (default 3; the "
                        "first is left out of the per-epoch time)")
    parser.add_argument("--eval-episodes", type=int, default=16, help="episodes per level of the timed evaluation "
                        "(0: the evaluation is not counted)")
    parser.add_argument("--from-metrics", type=Path, default=None, metavar="DIR",
                        help="per-epoch times from the shipped runs under DIR instead of measuring")
    parser.add_argument("--cores", type=int, default=os.cpu_count(), help="CPUs of the grid's Ray instance")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="replace the specs' seeds (as recipes/grid.py)")
    parser.add_argument("--override", nargs="+", default=[], metavar="KEY=VALUE", help="as recipes/grid.py's")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per measuring run")
    parser.add_argument("--json", type=Path, default=None, help="also write the estimate here")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(json.loads(args.worker))
        return 0
    if not args.specs:
        parser.error("give at least one grid spec")
    if args.epochs < 1 or args.eval_episodes < 0 or args.cores < 1:
        parser.error("--epochs and --cores must be >= 1, --eval-episodes >= 0")
    from dsmop_torchrl.grid import GridError

    try:
        groups, configs = load_groups(args.specs, args.seeds, args.override)
    except GridError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cpu = cpu_model()
    how = (f"from the shipped metrics under {args.from_metrics}" if args.from_metrics else
           f"measured: {args.epochs} epochs of each config's first seed, the epochs after the first timed")
    print(f"{len(configs)} distinct trial configs of {', '.join(str(p) for p in args.specs)}; {how}; evaluation "
          f"timed with {args.eval_episodes} episodes per level; {cpu}, {args.cores} cores, load average "
          f"{os.getloadavg()[0]:.1f} at the start", flush=True)
    measurements = {}
    with tempfile.TemporaryDirectory(prefix="bench_grid_") as tmp:
        for key, entry in configs.items():
            t0, load = time.perf_counter(), os.getloadavg()[0]
            m = (from_metrics(entry, args.from_metrics.resolve(), args.eval_episodes) if args.from_metrics
                 else measure(entry, args.epochs, args.eval_episodes, Path(tmp), args.timeout))
            m["load_average"] = load  # at its start: other work on the cores slows what is measured
            measurements[key] = m
            print(f"  {', '.join(entry['used_by'])}: {m['epoch_s']:.2f} s/epoch ({m['source']})"
                  + (f", evaluation {m['eval_s']:.1f} s for {m['eval_episodes']} episodes of mean length "
                     f"{m['eval_episode_length']:.0f}" if "eval_s" in m else "")
                  + f" [{time.perf_counter() - t0:.0f} s, load average {load:.1f} at its start]", flush=True)
    est = estimate(groups, measurements, args.cores)
    if any(t["video"] for g in groups for t in g["trials"]):
        print("note: a trial records a video (logger.video=true): not counted", file=sys.stderr)
    print()
    print(format_report(est, measurements, configs))
    if args.json:
        args.json.write_text(json.dumps({"estimate": est, "measurements": measurements, "cpu": cpu,
                                         "configs": {k: e["used_by"] for k, e in configs.items()}},
                                        indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
