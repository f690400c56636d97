"""benchmarks/bench_train.py: the table and its ratios on fixed numbers (nothing is trained here)."""
import doctest
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_train", ROOT / "benchmarks" / "bench_train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def runs_of(bench, table):
    """``{(method, cores): [fps per repeat]}`` -> the benchmark's run records."""
    return [{"method": m, "cores": n, "repeat": k, "fps": f} for (m, n), values in table.items()
            for k, f in enumerate(values)]


def test_docstring_examples(bench):
    assert doctest.testmod(bench).failed == 0


def test_ratios_are_medians_of_per_repeat_ratios(bench):
    runs = runs_of(bench, {(bench.SIM, 1): [400.0, 200.0, 300.0], (bench.SB3, 1): [200.0, 100.0, 100.0],
                           (bench.OURS_PPO, 1): [100.0, 100.0, 30.0], (bench.OURS_DSMOP, 1): [50.0, 10.0, 20.0]})
    s = bench.summarize(runs, [1])
    assert s["fps"][bench.OURS_PPO][1] == 100.0  # median of 100, 100, 30
    assert s["ratios"]["our PPO / SB3 PPO"][1] == pytest.approx(0.5)  # median of 0.5, 1.0, 0.3
    assert s["ratios"]["our DSMOP-Drive / SB3 PPO"][1] == pytest.approx(0.2)  # 0.25, 0.1, 0.2
    assert s["ratios"]["SB3 PPO / raw simulator"][1] == pytest.approx(0.5)  # 0.5, 0.5, 1/3
    assert s["ratio_ranges"]["our PPO / SB3 PPO"][1] == pytest.approx((0.3, 1.0))
    line = next(x for x in bench.format_table(s, [1]).splitlines() if x.startswith("our PPO / SB3 PPO"))
    assert line.endswith("1 core:  0.50 [0.30-1.00]")


def test_missing_sb3_and_failed_runs(bench):
    runs = runs_of(bench, {(bench.SIM, 1): [400.0], (bench.SIM, 2): [800.0],
                           (bench.OURS_PPO, 1): [100.0], (bench.OURS_PPO, 2): [None],
                           (bench.OURS_DSMOP, 1): [50.0], (bench.OURS_DSMOP, 2): [90.0]})
    s = bench.summarize(runs, [1, 2])
    assert s["fps"][bench.SB3] == {1: None, 2: None}
    assert s["ratios"]["our PPO / SB3 PPO"] == {1: None, 2: None}
    lines = bench.format_table(s, [1, 2], {bench.SB3: "skipped"}).splitlines()
    assert lines[3] == "| SB3 PPO | skipped |"
    assert lines[4] == "| our PPO | 100.0 | - | 0.25 | failed | - | - | - |"
    assert lines[5] == "| our DSMOP-Drive | 50.0 | - | 0.12 | 90.0 | - | 0.11 | 1.80 |"


def test_recipe_overrides(bench):
    assert bench.recipe_overrides(bench.OURS_PPO, 8192, 2, "/tmp/x") == [
        "algo=ppo", "epochs=4", "collector.frames_per_epoch=2048", "collector.workers=2", "threads=1",
        "eval.run=false", "logger.backend=none", "logger.video=false", "progress=false", "output_dir=/tmp/x"]
    assert "threads=2" in bench.recipe_overrides(bench.OURS_DSMOP, 2048, 2, "d", threads=2)
    assert bench.recipe_overrides(bench.OURS_DSMOP, 2048, 1, "d")[:2] == ["epochs=1", "collector.frames_per_epoch=2048"]
    assert "collector.simulator=serial" in bench.recipe_overrides(bench.OURS_DSMOP_VEC, 2048, 2, "d")
    assert "collector.envs_per_worker=4" in bench.recipe_overrides(bench.OURS_DSMOP_VEC, 2048, 2, "d",
                                                                   ["collector.envs_per_worker=4"])
    assert "collector.envs_per_worker=4" not in bench.recipe_overrides(bench.OURS_PPO, 2048, 2, "d",
                                                                       ["collector.envs_per_worker=4"])
