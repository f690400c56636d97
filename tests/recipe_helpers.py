"""Running a training recipe in a subprocess and reading its metrics (tests of recipes/*.py)."""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = ROOT / "recipes" / "config"


def recipe_config(name: str, algo: str | None = None, overrides=()) -> dict:
    """The config recipes/<name>.py runs with (Hydra-composed from recipes/config, ``algo`` and the
    command-line ``overrides`` applied), as a resolved dict; ``reward.crash_penalty`` stays ``auto``."""
    from dsmop_torchrl.train.spec.compose import compose_config

    return compose_config(CONFIG_DIR, name, ([f"algo={algo}"] if algo else []) + list(overrides))


def run_recipe(recipe: Path, args, timeout=300, check=True) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_SILENT": "true"}
    proc = subprocess.run([sys.executable, str(recipe), *args], capture_output=True, text=True, timeout=timeout,
                          env=env, cwd=ROOT)
    if check and proc.returncode != 0:
        raise AssertionError(f"recipe failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def metrics(run_dir) -> list[dict]:
    return [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def assert_same_metrics(a: list[dict], b: list[dict]) -> None:
    """Row by row, every metric of ``a`` equals ``b``'s (timings and NaNs aside)."""
    assert [r["epoch"] for r in a] == [r["epoch"] for r in b]
    for ra, rb in zip(a, b):
        for key, value in ra.items():
            if key.startswith("time/") or (isinstance(value, float) and value != value):
                continue
            assert rb[key] == value, (ra["epoch"], key)


LOCK_HOLDER = textwrap.dedent("""
    import os, sys, time
    from dsmop_torchrl import run_lock
    run_lock.acquire(sys.argv[1])
    if sys.argv[2] == "fork" and os.fork() == 0:  # a child that keeps the lock file open
        time.sleep(60)
        os._exit(0)
    print("locked", flush=True)
    sys.stdin.read()  # until the test closes stdin or kills us
""")


def lock_holder(directory, mode="plain") -> subprocess.Popen:
    """A process holding dsmop_torchrl.run_lock's lock on ``directory`` until killed (``mode="fork"``:
    and a forked child of it keeping the lock file open for 60 s)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", LOCK_HOLDER, str(directory), mode], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    assert proc.stdout.readline().strip() == "locked"
    return proc
