"""The experiment grid: recipe runs (methods x seeds x overrides) as Ray tasks, then one summary.

A grid spec (a YAML file, e.g. ``recipes/grids/v1_tables.yaml``) names its methods, each a recipe and
the Hydra overrides that make it (``recipes/merge_baselines.py`` with ``algo=sac_lag``), the
training seeds and the overrides every trial shares. Each trial is a normal recipe run, called as
a function (``recipes/<recipe>.py::train``, config in, results out) in a Ray task: its own output
directory ``<out>/<method>/seed<seed>/`` with the recipe's checkpoint, actor export, metrics.jsonl,
results.json and logs, plus ``trial.json`` once it finished. The scheduling is Ray's: each task
asks for ``trial.num_cpus`` CPUs, so a 2-core machine runs two 1-CPU trials at a time, a cluster
as many as it has CPUs for. Nothing here is a process pool of its own.

Running the same grid again skips finished trials (``trial.json``), resumes interrupted ones from
their checkpoint (``resume=`` of the recipe) and starts the others; a trial killed with its worker
(a node lost, ``ray.cancel``, the grid interrupted) is retried by Ray, and the retry resumes the
same way. Every trial's config is composed and validated before any trial starts.

Without an address the grid starts a local Ray instance on this machine, its node address on the
loopback interface; with one (``auto``, ``ray://host:10001``, ``host:6379``) it joins that cluster
(docs/distributed.md). Ray is imported only when a trial has to run (``pip install dsmop-torchrl[ray]``).
"""
from __future__ import annotations

import importlib.util
import json
import os
import re
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from dsmop_torchrl import run_lock
from dsmop_torchrl.train.spec.compose import compose_config
from dsmop_torchrl.train.spec.schema import ConfigError

RECIPES = ("merge_dsmop", "merge_baselines")
TRIAL_FILE = "trial.json"
GRID_FILE = "grid.json"
#: the keys of a grid spec, with their defaults (None: required)
SPEC_DEFAULTS: dict[str, Any] = {
    "name": None,
    "table": None,  # 1 or 2: which of the paper's tables to print beside the summary (null: none)
    "methods": None,  # name -> {recipe, overrides, seeds (optional: this method's own seeds)}
    "seeds": [0, 1, 2],  # the training seeds of every method without its own
    "tables": None,  # optional: table title -> the methods it shows, in order (null: one table of every method)
    "comparisons": [],  # optional: the pre-registered pairs [{a: method, b: method}] (docs/protocol.md)
    "overrides": [],  # Hydra overrides of every trial
    "trial": {"num_cpus": 1, "collector_workers": 1, "max_retries": 2},
}
#: settings a trial's overrides may not set: the grid owns them (each trial's own directory and seed)
GRID_OWNED = ("seed", "output_dir", "resume", "overwrite")


class GridError(ConfigError):
    """An invalid grid spec or trial config; the message names the key or the trial."""


@dataclass(frozen=True)
class Trial:
    """One recipe run of the grid."""

    method: str
    recipe: str
    seed: int
    overrides: tuple[str, ...]
    output_dir: str
    collector_workers: int = 1
    grid: str = ""  # the grid's name: the trial's W&B group is <grid>/<method>

    @property
    def name(self) -> str:
        return f"{self.method}/seed{self.seed}"

    def recipe_overrides(self, state: str) -> list[str]:
        """The Hydra overrides of this trial's run: the grid's worker counts first (a method's
        overrides may change them), then the method's and the grid's, then the grid's own keys and,
        for an interrupted trial, ``resume=`` (a new trial overwrites what a run killed before its
        first checkpoint left)."""
        workers = self.collector_workers
        own = [f"seed={self.seed}", f"output_dir={self.output_dir}", "progress=false"]
        if state == "interrupted":
            own.append(f"resume={self.output_dir}")
        elif state == "started":
            own.append("overwrite=true")
        grid, method = method_dir(self.grid or "grid"), method_dir(self.method)
        wandb = [f"logger.group={grid}/{method}", f"logger.tags=[{grid},{method}]"]  # the seeds of a method together
        return [f"collector.workers={workers}", f"eval.workers={workers}", *wandb, *self.overrides, *own]


def method_dir(method: str) -> str:
    """A directory name for a method name: ``w/o DC-JEPA`` -> ``w-o_DC-JEPA``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", method.replace("/", "-")).strip("_") or "method"


def _check_name(name: Any) -> None:
    """A grid's ``name`` names its folder (``outputs/grid/<name>``): one plain path component, never
    a path (no separator, not ``.`` or ``..``), so that no spec can write outside the grid folder."""
    if not isinstance(name, str) or not name.strip():
        raise GridError(f"name must be a non-empty string, got {name!r}")
    if any(sep in name for sep in ("/", "\\", "\0")) or name in (".", "..") or Path(name).name != name:
        raise GridError(f"name must be a plain name, not a path (it names the grid's folder outputs/grid/<name>: "
                        f"no '/' or '\\', not '.' or '..'), got {name!r}")


def _check_overrides(where: str, overrides: Any) -> list[str]:
    if isinstance(overrides, str) or not isinstance(overrides, Sequence):
        raise GridError(f"{where} must be a list of Hydra overrides (key=value), got {overrides!r}")
    for o in overrides:
        if not isinstance(o, str) or "=" not in o:
            raise GridError(f"{where}: {o!r} is not a Hydra override (key=value)")
        key = o.split("=", 1)[0].lstrip("+~")
        if key in GRID_OWNED:
            raise GridError(f"{where}: {key}= is set by the grid for each trial (seeds: the spec's seeds; "
                            f"output: --out); remove {o!r}")
    return list(overrides)


def check_spec(spec: Mapping[str, Any]) -> dict:
    """The spec with its defaults filled in; ``GridError`` naming the key for anything invalid."""
    if not isinstance(spec, Mapping):
        raise GridError(f"a grid spec must be a mapping, got {type(spec).__name__}")
    unknown = [k for k in spec if k not in SPEC_DEFAULTS]
    if unknown:
        raise GridError(f"unknown grid key(s) {unknown}; valid: {list(SPEC_DEFAULTS)}")
    s = {k: spec.get(k, v) for k, v in SPEC_DEFAULTS.items()}
    s["trial"] = {**SPEC_DEFAULTS["trial"], **(spec.get("trial") or {})}
    for k, v in SPEC_DEFAULTS.items():
        if v is None and s[k] is None and k not in ("table", "tables"):
            raise GridError(f"grid key {k!r} is required")
    _check_name(s["name"])
    if s["table"] not in (None, 1, 2):
        raise GridError(f"table must be 1, 2 or null, got {s['table']!r}")
    if not isinstance(s["methods"], Mapping) or not s["methods"]:
        raise GridError("methods must be a non-empty mapping: name -> {recipe, overrides}")
    methods = {}
    for name, m in s["methods"].items():
        if not isinstance(m, Mapping) or set(m) - {"recipe", "overrides", "seeds"} or "recipe" not in m:
            raise GridError(f"methods.{name} must be {{recipe: {'|'.join(RECIPES)}, overrides: [...], seeds: [...] "
                            f"(optional)}}, got {m!r}")
        if m["recipe"] not in RECIPES:
            raise GridError(f"methods.{name}.recipe must be one of {list(RECIPES)}, got {m['recipe']!r}")
        methods[str(name)] = {"recipe": m["recipe"], "overrides": _check_overrides(f"methods.{name}.overrides",
                                                                                 m.get("overrides", []))}
        if m.get("seeds") is not None:
            methods[str(name)]["seeds"] = _check_seeds(f"methods.{name}.seeds", m["seeds"])
    dirs = [method_dir(n) for n in methods]
    for name, d in zip(methods, dirs):
        if d in (".", ".."):
            raise GridError(f"methods: {name!r} is not a usable method name: its directory <out>/{d} would not be a "
                            "folder of its own inside the grid's; rename it")
    if len(set(dirs)) != len(dirs):
        raise GridError(f"methods {list(methods)} map to the same directory name: rename one")
    s["methods"] = methods
    s["seeds"] = _check_seeds("seeds", s["seeds"])
    s["tables"] = _check_tables(s["tables"], methods)
    s["comparisons"] = _check_comparisons(s["comparisons"], methods)
    s["overrides"] = _check_overrides("overrides", s["overrides"])
    t = s["trial"]
    unknown = [k for k in t if k not in SPEC_DEFAULTS["trial"]]
    if unknown:
        raise GridError(f"unknown trial key(s) {unknown}; valid: {list(SPEC_DEFAULTS['trial'])}")
    for key, low in (("num_cpus", 1), ("collector_workers", 1), ("max_retries", 0)):
        v = t[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise GridError(f"trial.{key} must be an integer >= {low}, got {v!r}")
    return s


def _check_seeds(where: str, seeds: Any) -> list[int]:
    if (isinstance(seeds, (str, bytes)) or not isinstance(seeds, Sequence) or not seeds
            or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in seeds)
            or len(set(seeds)) != len(seeds)):
        raise GridError(f"{where} must be a non-empty list of distinct integers >= 0, got {seeds!r}")
    return list(seeds)


def _check_tables(tables: Any, methods: Mapping[str, Any]) -> dict[str, list[str]] | None:
    if tables is None:
        return None
    if not isinstance(tables, Mapping) or not tables:
        raise GridError(f"tables must be a mapping of table title -> [method, ...], got {tables!r}")
    out = {}
    for title, names in tables.items():
        if isinstance(names, (str, bytes)) or not isinstance(names, Sequence) or not names:
            raise GridError(f"tables.{title} must be a non-empty list of method names, got {names!r}")
        unknown = [n for n in names if n not in methods]
        if unknown:
            raise GridError(f"tables.{title}: {unknown} are not methods of the grid; valid: {list(methods)}")
        out[str(title)] = list(names)
    return out


def _check_comparisons(comparisons: Any, methods: Mapping[str, Any]) -> list[dict[str, str]]:
    if isinstance(comparisons, (str, bytes, Mapping)) or not isinstance(comparisons, Sequence):
        raise GridError(f"comparisons must be a list of {{a: method, b: method}}, got {comparisons!r}")
    out = []
    for i, c in enumerate(comparisons):
        if not isinstance(c, Mapping) or set(c) != {"a", "b"}:
            raise GridError(f"comparisons[{i}] must be {{a: method, b: method}}, got {c!r}")
        for key in ("a", "b"):
            if c[key] not in methods:
                raise GridError(f"comparisons[{i}].{key}: {c[key]!r} is not a method of the grid; valid: {list(methods)}")
        if c["a"] == c["b"]:
            raise GridError(f"comparisons[{i}] compares {c['a']!r} with itself")
        out.append({"a": str(c["a"]), "b": str(c["b"])})
    return out


def method_seeds(spec: Mapping[str, Any], method: str) -> list[int]:
    """The training seeds of ``method`` in a checked spec: its own, else the spec's."""
    return list(spec["methods"][method].get("seeds") or spec["seeds"])


def load_spec(path: str | os.PathLike) -> dict:
    """A grid spec file (YAML), checked (:func:`check_spec`)."""
    from omegaconf import OmegaConf

    path = Path(path)
    if not path.is_file():
        raise GridError(f"grid spec not found: {path}")
    try:
        spec = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except Exception as err:  # a YAML syntax error
        raise GridError(f"{path}: {err}") from None
    return check_spec(spec)


def plan(spec: Mapping[str, Any], out: str | os.PathLike) -> list[Trial]:
    """The trials of a checked spec: methods x seeds, in that order, under ``out``."""
    out = Path(out)
    trials = []
    for method, m in spec["methods"].items():
        for seed in method_seeds(spec, method):
            trials.append(Trial(method, m["recipe"], seed, tuple(m["overrides"]) + tuple(spec["overrides"]),
                                str(out / method_dir(method) / f"seed{seed}"), spec["trial"]["collector_workers"],
                                spec["name"]))
    return trials


def trial_state(trial: Trial) -> str:
    """``finished`` (its trial.json), ``interrupted`` (a checkpoint to resume), ``started`` (files of
    a run killed before its first checkpoint: started over) or ``new``."""
    from dsmop_torchrl.train.outputs import existing_run

    out = Path(trial.output_dir)
    marker = out / TRIAL_FILE
    if marker.is_file():
        try:
            if json.loads(marker.read_text()).get("status") == "finished":
                return "finished"
        except (OSError, ValueError):
            pass
    if (out / "checkpoint.pt").is_file():
        return "interrupted"
    return "started" if out.is_dir() and existing_run(out) else "new"


def load_recipe(recipes_dir: str | os.PathLike, recipe: str):
    """``recipes/<recipe>.py`` as a module (its ``validate``, ``train``)."""
    if recipe not in RECIPES:
        raise GridError(f"unknown recipe {recipe!r}; valid: {list(RECIPES)}")
    path = Path(recipes_dir) / f"{recipe}.py"
    name = f"dsmop_recipe_{recipe}"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def trial_config(trial: Trial, recipes_dir: str | os.PathLike, state: str | None = None) -> dict:
    """The composed recipe config of a trial (``GridError`` naming the trial if Hydra refuses it)."""
    try:
        return compose_config(Path(recipes_dir) / "config", trial.recipe,
                              trial.recipe_overrides(trial_state(trial) if state is None else state))
    except ConfigError as err:
        raise GridError(f"trial {trial.name}: {err}") from None


def check_trials(trials: Sequence[Trial], recipes_dir: str | os.PathLike) -> None:
    """Every trial's config composed and validated by its recipe, before any trial runs."""
    from omegaconf import OmegaConf

    for trial in trials:
        recipe = load_recipe(recipes_dir, trial.recipe)
        try:
            recipe.validate(OmegaConf.create(trial_config(trial, recipes_dir, state="new")))
        except ConfigError as err:
            raise GridError(f"trial {trial.name}: {err}") from None


def run_trial(trial: Mapping[str, Any], recipes_dir: str, num_threads: int = 1) -> dict:
    """One trial, in this process (a Ray task calls this): skip it if finished, else run the recipe's
    ``train`` on the trial's config (resuming from its checkpoint when there is one) and write
    ``trial.json``. Returns the trial's record."""
    import torch

    from dsmop_torchrl.checkpoint import load_checkpoint

    os.environ["OMP_NUM_THREADS"] = str(num_threads)
    torch.set_num_threads(num_threads)
    t = Trial(**{**trial, "overrides": tuple(trial["overrides"])})
    out = Path(t.output_dir)
    state = trial_state(t)
    record: dict[str, Any] = {"method": t.method, "recipe": t.recipe, "seed": t.seed, "overrides": list(t.overrides),
                              "output_dir": t.output_dir}
    if state == "finished":
        return {**json.loads((out / TRIAL_FILE).read_text()), "status": "skipped"}
    resumed_from = load_checkpoint(out / "checkpoint.pt")["epoch"] if state == "interrupted" else None
    cfg = trial_config(t, recipes_dir, state)
    recipe = load_recipe(recipes_dir, t.recipe)
    t0 = time.perf_counter()
    try:
        result = recipe.train(cfg)
    except SystemExit as exc:  # the recipe's exits (a config error, a signal) must not end a Ray worker
        raise RuntimeError(f"trial {t.name}: the recipe exited with status {exc.code}") from None
    record.update(status="finished", resumed_from_epoch=resumed_from, epoch=result["epoch"], frames=result["frames"],
                  wall_s=round(time.perf_counter() - t0, 2), host=os.uname().nodename, code=code_version(recipes_dir),
                  results="results.json" if result["results"] is not None else None)
    tmp = out / (TRIAL_FILE + ".tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    tmp.replace(out / TRIAL_FILE)
    return record


def code_version(path: str | os.PathLike) -> dict[str, Any] | None:
    """The git commit of the checkout holding ``path`` and whether its tracked files differed from it
    (``dirty``) when the trial finished; None outside a git checkout."""
    import subprocess

    try:
        run = lambda *a: subprocess.run(["git", *a], cwd=path, capture_output=True, text=True,  # noqa: E731
                                        timeout=30, check=True).stdout.strip()
        return {"commit": run("rev-parse", "HEAD"), "dirty": bool(run("status", "--porcelain", "--untracked-files=no"))}
    except (OSError, subprocess.SubprocessError):
        return None


def _init_ray(address: str | None, num_cpus: int | None):
    """``(ray, started, reaper)``: join ``address`` (``GridError`` naming it if it does not answer
    within seconds), or start a local instance whose node address is the loopback interface (Ray
    otherwise advertises the first network interface's address), watched by a
    :mod:`~dsmop_torchrl.process_reaper` so that none of its processes outlives this driver, even
    after a SIGKILL."""
    try:
        import ray
    except ImportError:
        raise GridError("the grid runs on Ray: pip install 'dsmop-torchrl[ray]'") from None
    if ray.is_initialized():
        return ray, False, None
    kwargs = dict(include_dashboard=False, log_to_driver=False)
    if address is None:
        from dsmop_torchrl.local_ray import loopback_only
        from dsmop_torchrl.process_reaper import start_reaper

        loopback_only()
        reaper = start_reaper()
        ray.init(num_cpus=num_cpus, **kwargs)
        return ray, True, reaper
    from dsmop_torchrl.local_ray import check_reachable

    try:
        check_reachable(address)
    except (ConnectionError, ValueError) as err:
        raise GridError(f"--address: {err}") from None
    ray.init(address=address, **kwargs)
    return ray, True, None


@dataclass
class GridRun:
    """What :func:`run_grid` did: each trial's record, in plan order."""

    out: Path
    records: dict[str, dict] = field(default_factory=dict)
    ray: dict[str, Any] = field(default_factory=dict)  # the instance the trials ran on

    @property
    def failed(self) -> list[str]:
        return [name for name, r in self.records.items() if r.get("status") == "failed"]


def write_grid_file(out: Path, spec: Mapping[str, Any], trials: Sequence[Trial], records: Mapping[str, dict],
                    ray_info: Mapping[str, Any] | None = None) -> None:
    data = {"spec": dict(spec), "ray": dict(ray_info or {}),
            "trials": [{**asdict(t), "name": t.name, **records.get(t.name, {})} for t in trials]}
    tmp = out / (GRID_FILE + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    tmp.replace(out / GRID_FILE)


def run_grid(spec: Mapping[str, Any], out: str | os.PathLike, recipes_dir: str | os.PathLike,
             address: str | None = None, num_cpus: int | None = None,
             log: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True)) -> GridRun:
    """Run every unfinished trial of ``spec`` on Ray (see the module docstring); write
    ``<out>/grid.json``. ``num_cpus``: the CPUs of a local Ray instance (default: all cores).
    ``out`` is locked first, for the whole grid (:func:`lock_grid_dir`): a second grid there is
    refused before anything is checked or written."""
    spec = check_spec(spec)
    out, recipes_dir = Path(out), Path(recipes_dir).resolve()
    lock = lock_grid_dir(out)
    try:
        return _run_grid(spec, out, recipes_dir, address, num_cpus, log)
    finally:
        run_lock.release(lock)


def lock_grid_dir(out: Path) -> run_lock.DirLock:
    """This process's lock on the grid directory ``out`` (:mod:`dsmop_torchrl.run_lock`; reentrant,
    so ``recipes/grid.py`` holds it around run_grid and the summary): ``GridError`` naming the
    holder's PID and host while another grid runs there, or if ``out`` is not writable."""
    try:
        return run_lock.acquire(out, what=f"the grid directory {str(out)!r}",
                                advice="wait for that grid to end (its trials go on there), or choose another --out")
    except run_lock.DirInUse as err:
        raise GridError(str(err)) from None
    except OSError as err:
        raise GridError(f"the grid directory {str(out)!r} is not writable: {err}") from None


def _run_grid(spec: Mapping[str, Any], out: Path, recipes_dir: Path, address: str | None, num_cpus: int | None,
              log: Callable[[str], None]) -> GridRun:
    trials = plan(spec, out)
    check_trials(trials, recipes_dir)
    out.mkdir(parents=True, exist_ok=True)
    states = {t.name: trial_state(t) for t in trials}
    run = GridRun(out)
    for t in trials:
        if states[t.name] == "finished":
            run.records[t.name] = {**json.loads((Path(t.output_dir) / TRIAL_FILE).read_text()), "status": "skipped"}
        else:
            run.records[t.name] = {"status": "pending", "state": states[t.name]}
    write_grid_file(out, spec, trials, run.records)
    pending = [t for t in trials if states[t.name] != "finished"]
    log(f"grid {spec['name']}: {len(trials)} trials, {len(trials) - len(pending)} finished before, "
        f"{sum(states[t.name] == 'interrupted' for t in pending)} to resume, "
        f"{sum(states[t.name] in ('new', 'started') for t in pending)} to start")
    if not pending:
        return run
    ray, started, reaper = _init_ray(address, num_cpus)
    run.ray = {"started_here": started, "gcs_address": ray.get_runtime_context().gcs_address,
               "nodes": sorted({n["NodeManagerAddress"] for n in ray.nodes() if n.get("Alive")})}
    log(f"Ray: {'a local instance' if address is None else f'joined {address!r}'} at {run.ray['gcs_address']}, nodes {run.ray['nodes']}")
    try:
        cpus = spec["trial"]["num_cpus"]
        task = ray.remote(run_trial).options(num_cpus=cpus, max_retries=spec["trial"]["max_retries"],
                                             retry_exceptions=False)
        refs = {task.remote(asdict(t), str(recipes_dir), cpus): t for t in pending}
        while refs:
            # a bounded wait, so that Ctrl-C reaches this loop within a second
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
            if not ready:
                continue
            t = refs.pop(ready[0])
            try:
                record = ray.get(ready[0])
            except Exception as err:  # the trial's own error (or its worker lost beyond max_retries)
                record = {"status": "failed", "error": str(err)[-3000:]}
            run.records[t.name] = record
            write_grid_file(out, spec, trials, run.records, run.ray)
            extra = f" (resumed from epoch {record['resumed_from_epoch']})" if record.get("resumed_from_epoch") is not None else ""
            log(f"trial {t.name}: {record['status']}{extra}" + (f": {record.get('error', '')[:500]}"
                                                               if record["status"] == "failed" else ""))
    finally:
        if started:
            ray.shutdown()
        if reaper is not None:  # the instance is down: nothing left to watch
            reaper.terminate()
            reaper.wait()
    return run


def load_fixed_row(option: str) -> tuple[str, dict]:
    """``NAME=PATH`` of ``--fixed-row``: a row that is one evaluation, not a grid method (e.g. the
    expert's results.json). Returns ``(name, {"path", "cpu", "levels"})`` with the Table I metrics;
    ``GridError`` naming the option or the file."""
    from dsmop_torchrl.eval.seeds import TABLE_I_METRICS
    from dsmop_torchrl.eval.tables import _levels_of
    from dsmop_torchrl.grid_tables import NO_CPU

    name, sep, path = option.partition("=")
    if not sep or not name.strip() or not path:
        raise GridError(f"--fixed-row must be NAME=PATH (a results.json), got {option!r}")
    results = _read_json(Path(path), f"--fixed-row {name}")
    try:
        levels = _levels_of(results)
        row = {level: {k: float(levels[level][k]) for k in TABLE_I_METRICS} for level in levels}
    except (KeyError, TypeError, ValueError) as err:
        raise GridError(f"--fixed-row {name}: {path} is not an evaluation's results.json (levels with "
                        f"{list(TABLE_I_METRICS)}): {err}") from None
    return name.strip(), {"path": path, "cpu": (results.get("machine") or {}).get("cpu") or NO_CPU, "levels": row}


def load_fixed_rows(spec: Mapping[str, Any], options: Sequence[str]) -> dict[str, dict]:
    """The ``--fixed-row`` options (:func:`load_fixed_row`) of a checked spec, by name; ``GridError``
    for a name given twice or one that is a method of the grid."""
    rows = dict(load_fixed_row(option) for option in options)
    if len(rows) != len(options):
        raise GridError(f"--fixed-row names a row twice: {list(options)}")
    check_fixed_rows(spec, rows)
    return rows


def check_fixed_rows(spec: Mapping[str, Any], rows: Mapping[str, Any]) -> None:
    clash = [n for n in rows if n in spec["methods"]]
    if clash:
        raise GridError(f"--fixed-row {clash} name(s) a method of the grid: give the fixed row another name")


def _read_json(path: Path, where: str) -> dict:
    try:
        data = json.loads(path.read_text())
    except OSError as err:
        raise GridError(f"{where}: cannot read {path}: {err.strerror}") from None
    except ValueError as err:
        raise GridError(f"{where}: {path} is not valid JSON: {err}") from None
    if not isinstance(data, dict):
        raise GridError(f"{where}: {path} must hold a JSON object")
    return data


def summarize(spec: Mapping[str, Any], out: str | os.PathLike, reps: int = 10_000,
              fixed_rows: Mapping[str, Mapping[str, Any]] | None = None) -> dict:
    """Per method over its finished seeds: mean ± sample std (``aggregate_runs``), rliable's 95%
    stratified-bootstrap CIs of the mean and the IQM (``seed_intervals``) of each Table I metric,
    and the CPU models and commits of its seeds; the spec's ``comparisons``
    (:func:`dsmop_torchrl.eval.compare.compare_rows`, pending until both rows have every seed);
    writes ``<out>/summary.json`` and ``<out>/table.md``. With ``tables``, one table per entry
    (:mod:`dsmop_torchrl.grid_tables`), ``fixed_rows`` (:func:`load_fixed_row`) in the first; else
    one table of every method (the paper's value in brackets where ``table`` names it). Trials not
    finished, or finished without an evaluation, are listed (``unfinished``, ``not_evaluated``) and
    left out of the statistics."""
    from dsmop_torchrl.eval.seeds import TABLE_I_METRICS, seed_intervals
    from dsmop_torchrl.eval.tables import aggregate_runs
    from dsmop_torchrl.grid_tables import NO_CPU, group_seeds, tables_markdown

    spec = check_spec(spec)
    out = Path(out)
    fixed_rows = dict(fixed_rows or {})
    check_fixed_rows(spec, fixed_rows)
    summary: dict[str, Any] = {"name": spec["name"], "reps": reps, "methods": {}, "unfinished": {},
                               "not_evaluated": {}, "planned_seeds": {m: method_seeds(spec, m) for m in spec["methods"]},
                               "fixed_rows": fixed_rows}
    results: dict[str, dict[int, dict]] = {}
    trials = plan(spec, out)
    for method in spec["methods"]:
        runs, cpus, commits = {}, {}, {}
        for t in (t for t in trials if t.method == method):
            path = Path(t.output_dir) / "results.json"
            if trial_state(t) != "finished":
                summary["unfinished"].setdefault(method, []).append(t.seed)
            elif not path.is_file():  # trained with eval.run=false: evaluate it with recipes/evaluate.py
                summary["not_evaluated"].setdefault(method, []).append(t.seed)
            else:
                runs[t.seed] = _read_json(path, f"trial {t.name}")
                cpus[t.seed] = (runs[t.seed].get("machine") or {}).get("cpu") or NO_CPU
                code = _read_json(Path(t.output_dir) / TRIAL_FILE, f"trial {t.name}").get("code") or {}
                commits[t.seed] = str(code.get("commit") or "unknown") + (" (dirty)" if code.get("dirty") else "")
        if runs:
            results[method] = runs
            summary["methods"][method] = {"seeds": list(runs), "aggregate": aggregate_runs(list(runs.values())),
                                          "intervals": seed_intervals(list(runs.values()), TABLE_I_METRICS, reps=reps),
                                          "cpus": group_seeds(cpus), "commits": group_seeds(commits)}
    summary["comparisons"] = [_comparison(summary, results, c, i, out, reps)
                              for i, c in enumerate(spec["comparisons"])]
    lines = tables_markdown(spec, summary) if spec["tables"] is not None else _single_table_markdown(spec, summary)
    for key, text in (("unfinished", "Not finished"), ("not_evaluated", "Finished without an evaluation (eval.run=false)")):
        if summary[key]:
            lines += [f"{text}: " + ", ".join(f"{m} seeds {s}" for m, s in summary[key].items()), ""]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "table.md").write_text("\n".join(lines))
    return summary


def _comparison(summary: Mapping[str, Any], results: Mapping[str, Mapping[int, dict]], c: Mapping[str, str], i: int,
                out: Path, reps: int) -> dict:
    """Comparison ``i`` of the spec, decided, or pending while a row has seeds to finish."""
    from dsmop_torchrl.eval.compare import compare_rows

    planned = summary["planned_seeds"]
    done = {row: list(results.get(c[row], {})) for row in ("a", "b")}
    if any(len(done[row]) < len(planned[c[row]]) for row in ("a", "b")):
        return {**c, "status": "pending",
                "waiting_for": {c[row]: f"{len(done[row])}/{len(planned[c[row]])}" for row in ("a", "b")}}
    try:
        return {**c, "status": "decided", **compare_rows(results[c["a"]], results[c["b"]], reps=reps,
                                                         names=(c["a"], c["b"]))}
    except ValueError as err:
        raise GridError(f"comparisons[{i}] ({c['a']} against {c['b']}): {err} "
                        f"(the files: {out}/<method>/seed<seed>/results.json)") from None


def _single_table_markdown(spec: Mapping[str, Any], summary: Mapping[str, Any]) -> list[str]:
    """The lines of ``table.md`` for a spec without ``tables``: every method in one table."""
    from dsmop_torchrl.eval.paper import PAPER_TABLE_I, PAPER_TABLE_II, paper_results
    from dsmop_torchrl.eval.tables import TABLE_METRICS, format_table_i
    from dsmop_torchrl.grid_tables import format_comparisons, format_intervals

    lines = [f"# Grid {spec['name']}: {len(summary['methods'])} methods, seeds {spec['seeds']}", ""]
    if summary["methods"]:
        paper = {1: PAPER_TABLE_I, 2: PAPER_TABLE_II}.get(spec["table"], {})
        refs = {m: paper_results(paper[m]) for m in summary["methods"] if m in paper}
        agg = [(m, s["aggregate"]) for m, s in summary["methods"].items()]
        agg += [(n, {"levels": f["levels"]}) for n, f in summary["fixed_rows"].items()]
        lines += ["Mean ± std over seeds" + (" (the paper's value in brackets)" if refs else "") + ":", "",
                  format_table_i(agg, metrics=TABLE_METRICS[:3], references=refs), "",
                  "95% stratified bootstrap CIs over seeds (rliable): mean [CI] / IQM [CI]:", "",
                  format_intervals(summary["methods"]), ""]
        lines += ["Seeds per method: " + ", ".join(f"{m} {s['seeds']}" for m, s in summary["methods"].items()), ""]
    if summary["comparisons"]:
        lines += ["Comparisons (docs/protocol.md's rule, high-density success):", "",
                  format_comparisons(summary["comparisons"])]
    return lines
