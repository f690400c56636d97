"""``collector.backend=ray`` (TorchRL's RayCollector, dsmop_torchrl/train/loop.py::make_ray_collector):
recipes/merge_dsmop.py trains on a private local Ray instance with 2 remote collectors, leaves no Ray
process behind, and collects bit for bit what the local backend collects (the same per-epoch seeds), so
two runs agree; bad collector settings are config errors naming the key, before any work."""
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from recipe_helpers import CONFIG_DIR, ROOT, assert_same_metrics, metrics

DSMOP = ROOT / "recipes" / "merge_dsmop.py"
FRAMES, EPOCHS = 128, 2
TINY = [f"epochs={EPOCHS}", f"collector.frames_per_epoch={FRAMES}", "collector.workers=2", "logger.backend=none",
        "logger.video=false", "progress=false", "model.critic_hidden=[32]", "model.latent_dim=16", "critic.k_v=1",
        "eval.run=false"]
needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs ray (pip install .[ray])")


@pytest.fixture(scope="module")
def ray_tmpdir():
    """Ray's temp root for this module's runs (short: Ray's socket paths must stay < 108 characters);
    its path in a process's environment marks the processes of the Ray instances started here."""
    path = tempfile.mkdtemp(prefix="dsr", dir="/tmp" if os.path.isdir("/tmp") else None)
    yield path
    shutil.rmtree(path, ignore_errors=True)


def run(args, out, ray_tmpdir):
    """The recipe in a subprocess; a private local Ray instance: no RAY_ADDRESS, no usage stats."""
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env.update(OMP_NUM_THREADS="1", WANDB_SILENT="true", RAY_USAGE_STATS_ENABLED="0", RAY_TMPDIR=ray_tmpdir)
    proc = subprocess.run([sys.executable, str(DSMOP), *TINY, *args, f"output_dir={out}"], capture_output=True,
                          text=True, timeout=300, env=env, cwd=ROOT)
    if proc.returncode != 0:
        raise AssertionError(f"recipe failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def ray_processes(ray_tmpdir) -> list[int]:
    """Live processes whose environment holds this module's RAY_TMPDIR: the Ray instances' own."""
    marker = f"RAY_TMPDIR={ray_tmpdir}".encode()
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if marker in (proc / "environ").read_bytes():
                    pids.append(int(proc.name))
            except OSError:
                pass
    return pids


@pytest.fixture(scope="module")
def ray_run(tmp_path_factory, ray_tmpdir):
    out = tmp_path_factory.mktemp("ray") / "run"
    run(["collector.backend=ray"], out, ray_tmpdir)
    return out


@pytest.mark.slow
@needs_ray
def test_ray_run_trains_and_leaves_no_ray_process(ray_run, ray_tmpdir):
    rows = metrics(ray_run)
    assert [(r["epoch"], r["frames"]) for r in rows] == [(e, FRAMES * (e + 1)) for e in range(EPOCHS)]
    assert all(r["train/step_reward"] == r["train/step_reward"] for r in rows)  # the batches held data
    assert {"checkpoint.pt", "actor.pt", "metrics.jsonl"} <= {p.name for p in ray_run.iterdir()}
    if Path("/proc/self/environ").exists():  # the instance the collector started is shut down with it
        deadline = time.monotonic() + 15
        while ray_processes(ray_tmpdir) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert not ray_processes(ray_tmpdir)


@pytest.mark.slow
@needs_ray
def test_ray_runs_are_reproducible_and_collect_what_local_collects(ray_run, ray_tmpdir, tmp_path):
    """The per-epoch seeds reach the remote collectors' envs and RNGs: a second Ray run, and a run
    with the local backend (as many workers), give the first one's metrics, every one of them."""
    again, local = tmp_path / "again", tmp_path / "local"
    run(["collector.backend=ray"], again, ray_tmpdir)
    first = metrics(ray_run)
    assert_same_metrics(first, metrics(again))
    assert any(k.startswith("train/") for k in first[0])
    run(["collector.backend=local"], local, ray_tmpdir)
    assert_same_metrics(first, metrics(local))


def validate(overrides):
    """recipes/merge_dsmop.py's own validate() on the config the command line would give."""
    from hydra import compose, initialize_config_dir

    spec = importlib.util.spec_from_file_location("recipe_merge_dsmop", DSMOP)
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return recipe.validate(compose(config_name="merge_dsmop", overrides=list(overrides)))


@pytest.mark.parametrize("overrides, message", [
    (["collector.backend=bogus"], r"collector\.backend must be one of \['local', 'ray'\], got 'bogus'"),
    (["collector.backend=ray", "collector.workers=3", "collector.frames_per_epoch=128"],
     r"collector\.frames_per_epoch must be a multiple of collector\.workers \(3\)"),
    (["collector.backend=ray", "collector.ray_address=''"], r"collector\.ray_address must be null"),
], ids=["bogus_backend", "frames_not_a_multiple", "empty_address"])
def test_bad_collector_setting_is_a_config_error_naming_it(overrides, message):
    from dsmop_torchrl.train.spec.schema import ConfigError

    with pytest.raises(ConfigError, match=message):
        validate(overrides)


def test_ray_backend_without_ray_says_how_to_install_it(monkeypatch):
    from dsmop_torchrl.train.spec.schema import ConfigError

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else find_spec(name, *a))
    with pytest.raises(ConfigError, match=r"collector\.backend=ray .*pip install dsmop-torchrl\[ray\]"):
        validate(["collector.backend=ray"])
    validate(["collector.backend=local"])  # the local backend does not need Ray
