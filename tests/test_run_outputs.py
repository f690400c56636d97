"""Where a run writes (dsmop_torchrl.train.outputs) and what resume= may change, through both recipes
at tiny budgets: an existing run is refused unless resume= or overwrite=true, resume= writes only
into the resumed directory, a changed cost limit on resume is refused, and a default run leaves
`git status` clean."""
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from recipe_helpers import ROOT, metrics

from dsmop_torchrl.train.spec.schema import ConfigError
from dsmop_torchrl.train.outputs import resolve_output_dir

DSMOP = ROOT / "recipes" / "merge_dsmop.py"
BASELINES = ROOT / "recipes" / "merge_baselines.py"
TINY = {
    DSMOP: ["epochs=1", "collector.frames_per_epoch=64", "collector.workers=1", "logger.backend=none",
            "logger.video=false", "progress=false", "model.critic_hidden=[32]", "model.latent_dim=16",
            "critic.k_v=1", "eval.run=false"],
    BASELINES: ["algo=ppo_lag", "epochs=1", "collector.frames_per_epoch=64", "collector.workers=1",
                "logger.backend=none", "logger.video=false", "progress=false", "model.critic_hidden=[32]",
                "model.latent_dim=16", "model.head_hidden=[]", "critic.epochs=1", "ppo.epochs=1", "eval.run=false"],
}
NAMES = {DSMOP: "dsmop", BASELINES: "ppo_lag"}


def run(recipe, args, cwd, check=True, timeout=300):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_SILENT": "true"}
    proc = subprocess.run([sys.executable, str(recipe), *TINY[recipe], *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=cwd)
    if check and proc.returncode != 0:
        raise AssertionError(f"recipe failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def _files(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


@pytest.mark.slow
@pytest.mark.parametrize("recipe", [DSMOP, BASELINES], ids=["merge_dsmop", "merge_baselines"])
def test_existing_run_resume_and_overwrite(tmp_path, recipe):
    """In a scratch working directory: the default output_dir, refusals, resume=, overwrite=true."""
    run_dir = tmp_path / "outputs" / NAMES[recipe] / "seed0"
    run(recipe, [], cwd=tmp_path)  # the default output_dir, relative to the working directory
    assert [r["epoch"] for r in metrics(run_dir)] == [0]
    assert {"checkpoint.pt", "actor.pt", "metrics.jsonl"} <= set(_files(run_dir))

    # the same command again: refused before any work, the run untouched
    before = (run_dir / "metrics.jsonl").read_text()
    proc = run(recipe, ["epochs=2"], cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "already holds a run" in proc.stderr and "resume=" in proc.stderr
    assert "overwrite=true" in proc.stderr and (run_dir / "metrics.jsonl").read_text() == before

    # resume= without output_dir continues in the resumed directory and writes nowhere else
    elsewhere = tmp_path / "elsewhere"
    shutil.move(run_dir, elsewhere)
    run(recipe, ["epochs=2", f"resume={elsewhere}"], cwd=tmp_path)
    assert [r["epoch"] for r in metrics(elsewhere)] == [0, 1]
    assert not run_dir.exists()
    # resume= with an output_dir naming another directory: refused
    proc = run(recipe, ["epochs=3", f"resume={elsewhere}", f"output_dir={tmp_path / 'other'}"], cwd=tmp_path,
               check=False)
    assert proc.returncode == 2 and "resume= continues the run in its own directory" in proc.stderr
    assert not (tmp_path / "other").exists() and len(metrics(elsewhere)) == 2
    # resume= and overwrite=true together: refused
    proc = run(recipe, ["epochs=3", f"resume={elsewhere}", "overwrite=true"], cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "give only one of them" in proc.stderr

    # overwrite=true replaces the run
    run(recipe, [f"output_dir={elsewhere}", "overwrite=true", "seed=1"], cwd=tmp_path)
    rows = metrics(elsewhere)
    assert [r["epoch"] for r in rows] == [0] and rows[0]["seed"] == 1


@pytest.mark.slow
@pytest.mark.parametrize("recipe", [DSMOP, BASELINES], ids=["merge_dsmop", "merge_baselines"])
def test_resume_with_a_changed_cost_limit_is_refused(tmp_path, recipe):
    """The config wins or the run refuses: a resumed run would keep the checkpoint's learned state
    (multiplier, critics) trained against the old limit, so a new limit is refused, naming the key."""
    out = tmp_path / "run"
    run(recipe, [f"output_dir={out}"], cwd=tmp_path)
    before = (out / "checkpoint.pt").read_bytes()
    proc = run(recipe, ["epochs=2", f"resume={out}", "constraint.cost_limit=0.5", "constraint.tolerance=0.2"],
               cwd=tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "constraint.cost_limit: checkpoint 0.2 vs now 0.5" in proc.stderr
    assert "constraint.tolerance: checkpoint 0.0 vs now 0.2" in proc.stderr
    assert (out / "checkpoint.pt").read_bytes() == before and len(metrics(out)) == 1
    # settings that do not shape the learned state may change
    run(recipe, ["epochs=2", f"resume={out}", "checkpoint.every=5", "progress=false"], cwd=tmp_path)
    assert [r["epoch"] for r in metrics(out)] == [0, 1]


def test_resolve_output_dir_rules(tmp_path):
    base = {"output_dir": str(tmp_path / "run"), "resume": None, "overwrite": False}
    assert resolve_output_dir(dict(base), False) == (tmp_path / "run", None)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.jsonl").write_text("{}\n")
    with pytest.raises(ConfigError, match="already holds a run"):
        resolve_output_dir(dict(base), False)
    assert resolve_output_dir({**base, "overwrite": True}, True)[1] is None
    with pytest.raises(ConfigError, match="overwrite must be true or false"):
        resolve_output_dir({**base, "overwrite": "yes"}, False)
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        resolve_output_dir({**base, "resume": str(tmp_path / "run")}, False)  # no checkpoint.pt there
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"")
    c = {**base, "output_dir": "outputs/dsmop/seed0", "resume": str(tmp_path / "run" / "checkpoint.pt")}
    assert resolve_output_dir(c, False) == (tmp_path / "run", tmp_path / "run" / "checkpoint.pt")
    assert c["output_dir"] == str(tmp_path / "run")  # the config (and so the logs) say where it writes
    with pytest.raises(ConfigError, match="names another"):
        resolve_output_dir({**c, "output_dir": str(tmp_path / "x")}, True)


@pytest.mark.slow
def test_a_default_run_leaves_git_status_clean():
    """`bash scripts/train.sh` at a tiny budget (default output_dir, every writer on: csv logger,
    video, final evaluation) from the repository root writes only to ignored paths."""
    if not (ROOT / ".git").exists() or shutil.which("git") is None:
        pytest.skip("not a git checkout")

    def status():
        out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout
        return set(out.splitlines())

    seed = 997  # a seed no real run uses: its default directory is outputs/dsmop/seed997
    run_dir = ROOT / "outputs" / "dsmop" / f"seed{seed}"
    if run_dir.exists():
        pytest.skip(f"{run_dir} exists: not touching it")
    before = status()
    try:
        run(DSMOP, [f"seed={seed}", "logger.backend=csv", "logger.video=true", "eval.run=true", "eval.episodes=1",
                    "eval.levels=[high]", "eval.workers=1"], cwd=ROOT)
        assert (run_dir / "results.json").is_file() and (run_dir / "eval_episode.gif").is_file()
        new = status() - before
        assert not new, f"the run wrote tracked or unignored paths: {sorted(new)}"
        ignored = subprocess.run(["git", "check-ignore", "-q", str(run_dir.relative_to(ROOT))], cwd=ROOT)
        assert ignored.returncode == 0
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def _start(recipe, args, cwd):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_SILENT": "true"}
    return subprocess.Popen([sys.executable, str(recipe), *TINY[recipe], *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=cwd)


def _wait_for(path, procs, timeout=240):
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} did not appear"
        for p in procs:
            assert p.poll() is None, p.communicate()[1][-3000:]
        time.sleep(0.2)


@pytest.mark.slow
def test_two_trainings_and_a_resume_on_one_directory_one_runs(tmp_path):
    """Two trainings started at once on one output_dir: one runs, the other is refused at once (exit 2,
    the winner's PID named). A resume= of the directory while the winner lives is refused too. The
    winner killed (SIGKILL: the kernel drops its lock), a resume takes its lock over with a note and
    completes the run; metrics.jsonl holds each epoch once, in order."""
    # 40 tiny epochs (~0.3 s each idle): the winner must still hold the lock when it is stopped; with 6
    # it could finish while the loser's refusal was awaited, and the resume then found it free
    out, epochs = tmp_path / "run", 40
    args = [f"epochs={epochs}", "checkpoint.every=1", f"output_dir={out}"]
    first, second = _start(DSMOP, args, tmp_path), _start(DSMOP, args, tmp_path)
    procs = {first.pid: first, second.pid: second}
    # the loser leaves at once, the winner trains on
    loser = None
    deadline = time.monotonic() + 240
    while loser is None:
        assert time.monotonic() < deadline, "neither run was refused"
        loser = next((p for p in procs.values() if p.poll() is not None), None)
        time.sleep(0.2)
    err = loser.communicate()[1]
    winner = next(p for p in procs.values() if p is not loser)
    assert loser.returncode == 2, err[-3000:]
    assert f"is in use by another process: PID {winner.pid} on host " in err and str(out) in err
    assert winner.poll() is None
    try:
        _wait_for(out / "checkpoint.pt", [winner])
        winner.send_signal(signal.SIGSTOP)  # alive and holding the lock, for as long as the resume takes to start
        proc = run(DSMOP, args[:-1] + [f"resume={out}"], cwd=tmp_path, check=False)
        assert proc.returncode == 2 and f"the resumed run {str(out)!r} is in use by another process: PID " \
            f"{winner.pid}" in proc.stderr, proc.stderr[-3000:]
    finally:
        winner.kill()
        winner.communicate()
    done = len(metrics(out))
    assert 1 <= done < epochs and [r["epoch"] for r in metrics(out)] == list(range(done))
    proc = run(DSMOP, args[:-1] + [f"resume={out}"], cwd=tmp_path)
    assert f"took over the lock {out / '.lock'} left by PID {winner.pid}" in proc.stderr
    assert [r["epoch"] for r in metrics(out)] == list(range(epochs))
    assert not (out / ".lock").exists()  # released at the end


def test_a_lock_whose_run_never_started_is_replaced_by_the_next_prepare(tmp_path):
    """In one process (a notebook): a recipe that raises between prepare() and its TrainingRun
    leaves prepare's lock held; preparing the same directory again replaces it instead of nesting
    it, so the run that follows releases the directory for good."""
    import importlib.util

    from omegaconf import OmegaConf
    from recipe_helpers import recipe_config

    from dsmop_torchrl import run_lock
    from dsmop_torchrl.train.loop import prepare

    spec = importlib.util.spec_from_file_location("recipe_merge_dsmop_lock", DSMOP)
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    out = tmp_path / "run"
    cfg = OmegaConf.create(recipe_config("merge_dsmop", overrides=[*TINY[DSMOP], f"output_dir={out}"]))
    _, first, _ = prepare(cfg, recipe.validate, output_dir_given=True)
    assert run_lock.held(out).depth == 1 and (out / ".lock").is_file()
    _, again, _ = prepare(cfg, recipe.validate, output_dir_given=True)  # the first one's recipe raised
    lock = run_lock.held(out)
    assert again == first and lock.depth == 1
    run_lock.release(lock)
    assert run_lock.held(out) is None and not (out / ".lock").exists()
