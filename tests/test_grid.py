"""The experiment grid on Ray (dsmop_torchrl/grid.py, recipes/grid.py): spec checks before anything
runs, a tiny grid on a local Ray instance, and a trial killed mid-run that the re-run resumes."""
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import yaml
from recipe_helpers import ROOT, lock_holder, metrics

from dsmop_torchrl.grid import GridError, check_spec, check_trials, load_spec, method_dir, plan, trial_state

GRID = ROOT / "recipes" / "grid.py"
SMOKE = ROOT / "recipes" / "grids" / "smoke.yaml"
SPEC = {"name": "t", "methods": {"DSMOP-Drive": {"recipe": "merge_dsmop", "overrides": []},
                                 "w/o DSR-MOPO": {"recipe": "merge_dsmop", "overrides": ["algo=dsmop_no_dsrmopo"]}},
        "seeds": [0, 1]}


def _default_sigint():
    # A suite started in the background of a non-interactive shell inherits SIGINT ignored, and Python
    # then keeps it ignored: the grid could not be interrupted. The tests that send SIGINT want Ctrl-C.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def grid(args, timeout=600, **kwargs):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_SILENT": "true", "RAY_USAGE_STATS_ENABLED": "0"}
    return subprocess.Popen([sys.executable, str(GRID), *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT, preexec_fn=_default_sigint,
                            **kwargs)


def run_grid_command(args, timeout=600):
    proc = grid(args)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


@pytest.mark.parametrize("change, message", [
    ({"bogus": 1}, "unknown grid key"),
    ({"methods": {}}, "methods must be a non-empty mapping"),
    ({"methods": {"X": {"recipe": "merge_sac"}}}, r"methods.X.recipe must be one of"),
    ({"methods": {"X": {"recipe": "merge_dsmop", "overrides": "epochs=2"}}}, "must be a list of Hydra overrides"),
    ({"methods": {"X": {"recipe": "merge_dsmop", "overrides": ["seed=3"]}}}, "seed= is set by the grid"),
    ({"overrides": ["output_dir=/tmp/x"]}, "output_dir= is set by the grid"),
    ({"overrides": ["epochs"]}, "is not a Hydra override"),
    ({"seeds": [0, 0]}, "seeds must be a non-empty list of distinct integers"),
    ({"seeds": []}, "seeds must be a non-empty list"),
    ({"trial": {"num_cpus": 0}}, r"trial.num_cpus must be an integer >= 1"),
    ({"trial": {"gpus": 1}}, "unknown trial key"),
    ({"table": 3}, "table must be 1, 2 or null"),
    ({"methods": {"a/b": {"recipe": "merge_dsmop"}, "a-b": {"recipe": "merge_dsmop"}}}, "the same directory name"),
    # a name is a name, not a path: nothing can leave the grid folder
    ({"name": "../../x"}, "name must be a plain name, not a path"),
    ({"name": "a/b"}, "name must be a plain name, not a path"),
    ({"name": "/tmp"}, "name must be a plain name, not a path"),
    ({"name": "a\\b"}, "name must be a plain name, not a path"),
    ({"name": ".."}, "name must be a plain name, not a path"),
    ({"name": "."}, "name must be a plain name, not a path"),
    ({"name": "x\0"}, "name must be a plain name, not a path"),
    ({"name": ""}, "name must be a non-empty string"),
    ({"name": "  "}, "name must be a non-empty string"),
    ({"name": 3}, "name must be a non-empty string"),
    ({"methods": {"..": {"recipe": "merge_dsmop"}}}, r"methods: '\.\.' is not a usable method name"),
])
def test_bad_spec_names_the_key(change, message):
    with pytest.raises(GridError, match=message):
        check_spec({**SPEC, **change})


def test_a_spec_file_naming_a_path_is_refused(tmp_path):
    path = tmp_path / "escape.yaml"
    path.write_text(yaml.safe_dump({**SPEC, "name": "../../x"}))
    with pytest.raises(GridError, match=r"name must be a plain name, not a path .* got '\.\./\.\./x'"):
        load_spec(path)
    spec = check_spec({**SPEC, "name": "x..y"})  # dots inside a name are fine
    assert all(str(tmp_path) in t.output_dir for t in plan(spec, tmp_path / "grid" / spec["name"]))


@pytest.mark.slow
def test_every_trial_config_is_checked_before_anything_runs(tmp_path):
    spec = check_spec({**SPEC, "overrides": ["critic.lr=-1"]})
    with pytest.raises(GridError, match=r"trial DSMOP-Drive/seed0: critic.lr must be a finite number in \(0, 1\]"):
        check_trials(plan(spec, tmp_path), ROOT / "recipes")
    spec = check_spec({**SPEC, "methods": {"PPO": {"recipe": "merge_baselines", "overrides": ["algo=ppo", "sac.lr=1"]}}})
    with pytest.raises(GridError, match=r"trial PPO/seed0: Could not override 'sac.lr'"):
        check_trials(plan(spec, tmp_path), ROOT / "recipes")
    code, _, err = run_grid_command([SMOKE, "--out", tmp_path / "g", "--override", "eval.levels=[low,extreme]"])
    assert code == 2 and "trial DSMOP-Drive/seed0: eval.levels: unknown density level" in err
    assert not (tmp_path / "g").exists()  # nothing ran, nothing was written


@pytest.mark.slow
def test_two_grids_started_at_once_on_one_out_one_runs(tmp_path):
    """Two grid processes on one --out, started together: one runs the grid, the other is refused at
    once (exit 2, the winner's PID named, before it starts Ray); each epoch is logged once."""
    spec = yaml.safe_load(SMOKE.read_text())
    spec.update(name="pair", seeds=[0], methods={"PPO-Lag": spec["methods"]["PPO-Lag"]}, table=None)
    spec["overrides"] = [o for o in spec["overrides"] if not o.startswith("epochs=")] + ["epochs=1", "eval.run=false"]
    path = tmp_path / "pair.yaml"
    path.write_text(yaml.safe_dump(spec))
    out = tmp_path / "pair"
    args = [path, "--out", out, "--num-cpus", 1, "--reps", 200]
    procs = [grid(args), grid(args)]
    results = [p.communicate(timeout=600) for p in procs]
    codes = [p.returncode for p in procs]
    assert sorted(codes) == [0, 2], [r[1][-2000:] for r in results]
    winner, loser = (0, 1) if codes[0] == 0 else (1, 0)
    err = results[loser][1]
    assert f"the grid directory {str(out)!r} is in use by another process: PID {procs[winner].pid}" in err, err[-2000:]
    assert "Ray" not in err  # refused before the loser started anything
    run_dir = out / "PPO-Lag" / "seed0"
    assert [r["epoch"] for r in metrics(run_dir) if "train/success_rate" in r] == [0]
    trials = json.loads((out / "grid.json").read_text())["trials"]
    assert [t["status"] for t in trials] == ["finished"] and not (out / ".lock").exists()


@pytest.mark.parametrize("reps", ["0", "-3", "1000001"])
def test_bad_bootstrap_reps_are_refused_before_any_trial(tmp_path, reps, capsys):
    spec = importlib.util.spec_from_file_location("grid_cli", GRID)
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    assert cli.main([str(SMOKE), "--out", str(tmp_path / "g"), "--reps", reps]) == 2
    assert f"--reps must be in [1, 1000000] (bootstrap replications), got {reps}" in capsys.readouterr().err
    assert not (tmp_path / "g").exists()


@pytest.mark.slow
def test_a_grid_directory_in_use_is_refused(tmp_path):
    """While another process holds the grid directory (a grid running there), a grid on the same
    --out, even --summary-only, is refused at once, naming the holder's PID, and writes nothing."""
    out = tmp_path / "g"
    holder = lock_holder(out)
    try:
        for extra in ([], ["--summary-only"]):
            code, _, err = run_grid_command([SMOKE, "--out", out, *extra], timeout=120)
            assert code == 2 and f"the grid directory {str(out)!r} is in use by another process: PID {holder.pid}" \
                in err, err[-2000:]
            assert sorted(p.name for p in out.iterdir()) == [".lock"]
    finally:
        holder.kill()
        holder.wait()


def test_plan_and_trial_states(tmp_path):
    trials = plan(check_spec(SPEC), tmp_path)
    assert [t.name for t in trials] == ["DSMOP-Drive/seed0", "DSMOP-Drive/seed1", "w/o DSR-MOPO/seed0",
                                        "w/o DSR-MOPO/seed1"]
    assert trials[2].output_dir == str(tmp_path / "w-o_DSR-MOPO" / "seed0") and method_dir("w/o DSR-MOPO") == "w-o_DSR-MOPO"
    t = trials[0]
    assert trial_state(t) == "new"
    out = tmp_path / "DSMOP-Drive" / "seed0"
    out.mkdir(parents=True)
    (out / "metrics.jsonl").write_text("{}\n")
    assert trial_state(t) == "started" and "overwrite=true" in t.recipe_overrides("started")
    (out / "checkpoint.pt").write_bytes(b"x")
    assert trial_state(t) == "interrupted" and f"resume={out}" in t.recipe_overrides("interrupted")
    (out / "trial.json").write_text(json.dumps({"status": "finished"}))
    assert trial_state(t) == "finished"
    # the grid's keys come last, so a method's overrides cannot redirect a trial
    assert t.recipe_overrides("new")[-3:] == ["seed=0", f"output_dir={out}", "progress=false"]


@pytest.mark.slow
def test_tiny_grid_on_local_ray_then_rerun_skips(tmp_path):
    """2 methods x 2 seeds on a local Ray instance (2 CPUs, 1 per trial): every trial finishes, the
    combined table and the summary have all four, and the same command again runs nothing."""
    out = tmp_path / "smoke"
    code, stdout, err = run_grid_command([SMOKE, "--out", out, "--num-cpus", 2, "--reps", 500])
    assert code == 0, err[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert {m: s["seeds"] for m, s in summary["methods"].items()} == {"DSMOP-Drive": [0, 1], "PPO-Lag": [0, 1]}
    assert not summary["unfinished"] and not summary["not_evaluated"]
    for method in ("DSMOP-Drive", "PPO-Lag"):
        agg, ci = summary["methods"][method]["aggregate"], summary["methods"][method]["intervals"]
        assert agg["n_runs"] == 2 and set(agg["levels"]) == {"low", "medium", "high"}
        for level in ("low", "medium", "high"):
            e = ci[level]["success_rate"]
            assert e["n_runs"] == 2 and e["mean_ci"][0] <= e["mean"] <= e["mean_ci"][1]
    table = (out / "table.md").read_text()
    assert "| DSMOP-Drive | PPO-Lag |" in table and "(96.25%)" in table  # the paper's value in brackets
    assert "DSMOP-Drive [0, 1], PPO-Lag [0, 1]" in table and (out / "fig2.png").stat().st_size > 0
    grid_file = json.loads((out / "grid.json").read_text())
    trials = grid_file["trials"]
    assert [t["status"] for t in trials] == ["finished"] * 4
    # the local instance this grid started lives on the loopback interface only
    assert grid_file["ray"]["started_here"] and grid_file["ray"]["nodes"] == ["127.0.0.1"]
    assert grid_file["ray"]["gcs_address"].startswith("127.0.0.1:")
    for t in trials:
        d = out / method_dir(t["method"]) / f"seed{t['seed']}"
        assert (d / "results.json").is_file() and (d / "actor.pt").is_file()
        assert [r["epoch"] for r in metrics(d) if "train/success_rate" in r] == [0, 1]
        assert json.loads((d / "results.json").read_text())["seed"] == t["seed"]
    code, _, err = run_grid_command([SMOKE, "--out", out, "--num-cpus", 2, "--reps", 500])
    assert code == 0 and "4 trials, 4 finished before, 0 to resume, 0 to start" in err, err[-2000:]
    assert [t["status"] for t in json.loads((out / "grid.json").read_text())["trials"]] == ["skipped"] * 4


@pytest.mark.slow
def test_killed_trial_is_resumed_not_restarted(tmp_path):
    """The grid is interrupted while its one trial trains (its Ray instance, and the trial's worker,
    go down with it); the same command again resumes the trial from its checkpoint: it ends with each
    epoch logged once, and trial.json records the epoch it resumed from."""
    spec = yaml.safe_load(SMOKE.read_text())
    spec.update(name="kill", seeds=[0], methods={"PPO-Lag": spec["methods"]["PPO-Lag"]}, table=None)
    spec["overrides"] = [o for o in spec["overrides"] if not o.startswith("epochs=")] + ["epochs=16", "eval.run=false"]
    path = tmp_path / "kill.yaml"
    path.write_text(yaml.safe_dump(spec))
    out, run_dir = tmp_path / "kill", tmp_path / "kill" / "PPO-Lag" / "seed0"
    proc = grid([path, "--out", out, "--num-cpus", 1, "--reps", 200])
    deadline = time.time() + 600
    while not ((run_dir / "checkpoint.pt").is_file() and len(metrics(run_dir)) >= 3):
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        if time.time() > deadline:  # interrupting now would test nothing: say so instead
            proc.kill()
            pytest.fail("the trial did not log 3 epochs within 600 s (a loaded machine?)")
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "run the same command again to resume" in err, err[-3000:]
    assert not (run_dir / "trial.json").exists()
    import torch

    killed_at = torch.load(run_dir / "checkpoint.pt", weights_only=True)["epoch"]
    assert 1 <= killed_at < 15
    code, _, err = run_grid_command([path, "--out", out, "--num-cpus", 1, "--reps", 200])
    assert code == 0 and "1 to resume, 0 to start" in err, err[-3000:]
    record = json.loads((run_dir / "trial.json").read_text())
    assert record["status"] == "finished" and record["resumed_from_epoch"] == killed_at and record["epoch"] == 15
    epochs = [r["epoch"] for r in metrics(run_dir) if "train/success_rate" in r]
    assert epochs == list(range(16))  # nothing repeated, nothing lost
    assert json.loads((out / "summary.json").read_text())["not_evaluated"] == {"PPO-Lag": [0]}
