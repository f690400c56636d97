"""benchmarks/bench_grid.py: the schedule and the estimate on fixed numbers; one measured tiny grid (slow)."""
import doctest
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_grid", ROOT / "benchmarks" / "bench_grid.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_docstring_examples(bench):
    assert doctest.testmod(bench).failed == 0


def test_schedule_starts_each_trial_on_the_first_free_slot(bench):
    starts, makespan = bench.schedule([5.0, 2.0, 2.0, 4.0, 1.0], 2)
    # slot A: 5 [0, 5]; slot B: 2 [0, 2], 2 [2, 4], 4 [4, 8]; slot A frees at 5: 1 [5, 6]
    assert starts == [0.0, 0.0, 2.0, 4.0, 5.0]
    assert makespan == 8.0
    assert bench.schedule([5.0, 2.0, 2.0, 4.0, 1.0], 5) == ([0.0] * 5, 5.0)
    with pytest.raises(ValueError, match="slots"):
        bench.schedule([1.0], 0)


def measurement(epoch_s, run_s=None, run_epochs=None, eval_s=None, eval_episodes=None):
    return {"epoch_s": epoch_s, "run_s": run_s, "run_epochs": run_epochs, "eval_s": eval_s, "eval_episodes": eval_episodes}


def test_trial_estimate_extrapolates_the_measured_run(bench):
    # a 3-epoch run of 50 s, 12 s per later epoch, 6 s for 48 evaluation episodes: 100 epochs, 1200 episodes
    t = bench.trial_seconds(measurement(12.0, run_s=50.0, run_epochs=3, eval_s=6.0, eval_episodes=48), 100, 1200)
    assert t == {"train_s": 50.0 + 97 * 12.0, "eval_s": 150.0, "total_s": 50.0 + 97 * 12.0 + 150.0}
    # from metrics: no run-up known, every epoch at the mean; an evaluation not timed counts 0
    assert bench.trial_seconds(measurement(4.0), 10, 1200) == {"train_s": 40.0, "eval_s": 0.0, "total_s": 40.0}
    # a trial shorter than the measuring run costs the measured run
    assert bench.trial_seconds(measurement(12.0, run_s=50.0, run_epochs=3), 2, 0)["train_s"] == 50.0


def test_estimate_schedules_each_grid_on_its_cpu_slots_and_sums_the_grids(bench):
    m = {"a": measurement(1.0), "b": measurement(3.0)}
    trials = lambda method, key, seeds, epochs: [  # noqa: E731
        {"method": method, "seed": s, "key": key, "epochs": epochs, "eval_episodes": 0} for s in seeds]
    groups = [{"name": "g1", "num_cpus": 1, "trials": trials("A", "a", [0, 1, 2], 100) + trials("B", "b", [0, 1, 2], 100)},
              {"name": "g2", "num_cpus": 2, "trials": trials("C", "b", [0, 1], 10)}]
    est = bench.estimate(groups, m, cores=4)
    g1, g2 = est["grids"]
    # g1 on 4 slots: A A A B start at 0 (100, 100, 100, 300); B B at 100 -> ends 400
    assert g1["slots"] == 4 and g1["makespan_s"] == 400.0
    assert g1["trial_seconds_s"] == 3 * 100.0 + 3 * 300.0
    assert g1["lower_bound_s"] == 300.0  # max(1200 / 4, the longest trial 300)
    assert g1["methods"]["B"]["seeds"] == [0, 1, 2] and g1["methods"]["B"]["sum_s"] == 900.0
    # g2: 2-CPU trials on 4 cores run two at a time
    assert g2["slots"] == 2 and g2["makespan_s"] == 30.0
    assert est["total_s"] == 430.0
    with pytest.raises(ValueError, match="num_cpus=8"):
        bench.estimate([{**groups[1], "num_cpus": 8}], m, cores=4)


def test_config_key_ignores_what_does_not_change_an_epoch(bench):
    base = {"algo": "ppo", "seed": 0, "epochs": 250, "output_dir": "a", "eval": {"episodes": 400}, "model": {"h": 1}}
    assert bench.config_key(base) == bench.config_key({**base, "seed": 3, "epochs": 10, "output_dir": "b",
                                                       "eval": {"episodes": 2}})
    assert bench.config_key(base) != bench.config_key({**base, "model": {"h": 2}})


@pytest.mark.slow
def test_measures_the_smoke_grid(tmp_path):
    out = tmp_path / "estimate.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_grid.py"), "recipes/grids/smoke.yaml",
                           "--epochs", "2", "--eval-episodes", "2", "--json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "measured: 2 epochs" in proc.stdout
    data = json.loads(out.read_text())
    (grid,) = data["estimate"]["grids"]
    assert grid["name"] == "smoke" and grid["trials"] == 4 and set(grid["methods"]) == {"DSMOP-Drive", "PPO-Lag"}
    assert len(data["measurements"]) == 2
    for m in data["measurements"].values():
        assert m["run_epochs"] == 2 and m["epoch_s"] > 0 and m["run_s"] > m["epoch_s"]
        assert m["eval_episodes"] == 2 * 3 and m["eval_s"] > 0
    # 2 seeds per method, each trial 2 epochs (the measured run itself) + its 2 x 3 evaluation episodes
    for method, row in grid["methods"].items():
        m = data["measurements"][row["key"]]
        assert row["trial_s"]["total_s"] == pytest.approx(m["run_s"] + m["eval_s"])
    assert grid["makespan_s"] <= grid["trial_seconds_s"]


def test_from_metrics_takes_the_closest_run_of_the_same_algo(bench, tmp_path):
    import torch

    def shipped(name, config, epochs, layout=None):
        run = tmp_path / name
        run.mkdir(parents=True)
        torch.save({"config": config}, run / "actor.pt")
        lines = [{"epoch": i, "time/collect_s": c, "time/update_s": u} for i, (c, u) in enumerate(epochs)]
        lines[0].update(layout or {})  # what "auto" resolved to, on the first line (runs since issue 12)
        (run / "metrics.jsonl").write_text("\n".join(json.dumps(x) for x in [*lines, {"eval/high/success_rate": 1.0}]))

    trial = {"algo": "ppo", "env": {"id": "v1"}, "collector": {"workers": 1, "frames_per_epoch": 2048,
                                                                "envs_per_worker": 4}, "model": {"h": 64}}
    shipped("ppo_far", {**trial, "model": {"h": 32}, "env": {"id": "v0"}}, [(1.0, 1.0)])
    shipped("ppo_near", {**trial, "model": {"h": 32}, "seed": 5}, [(3.0, 1.0), (5.0, 3.0)],
            layout={"collector/workers": 1, "collector/envs_per_worker": 4, "run/threads": 1})
    shipped("ppo_old", trial, [(7.0, 1.0)])  # no layout line: one episode per worker then
    shipped("sac", {**trial, "algo": "sac"}, [(9.0, 9.0)])  # the same settings, another algo
    entry = {"config": trial, "num_cpus": 1, "used_by": ["g/PPO"]}
    m = bench.from_metrics(entry, tmp_path, eval_episodes=0)
    # the same env id first, then the fewest differing settings; every epoch's mean (no warm-up left out)
    assert m["source"] == "ppo_near" and m["collect_s"] == 4.0 and m["update_s"] == 2.0 and m["epoch_s"] == 6.0
    assert m["differences"] == ["model.h: 64 vs 32"] and m["run_s"] is None and "eval_s" not in m
    # ppo_near won on the resolved layout (ranked before the settings: ppo_old has the trial's settings
    # but ran one episode per worker); without it ppo_old, with that difference named, before v0's ppo_far
    (tmp_path / "ppo_near" / "metrics.jsonl").unlink()
    m = bench.from_metrics(entry, tmp_path, eval_episodes=0)
    assert m["source"] == "ppo_old" and m["differences"] == ["collector/envs_per_worker 4 vs 1"]
    with pytest.raises(ValueError, match="g/CRPO: no run with algo=crpo"):
        bench.from_metrics({**entry, "config": {**trial, "algo": "crpo"}, "used_by": ["g/CRPO"]}, tmp_path, 0)
