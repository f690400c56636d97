"""The grid's tables and pre-registered comparisons (dsmop_torchrl/eval/compare.py,
dsmop_torchrl/grid_tables.py, recipes/grid.py --summary-only) on a fake shipped folder: synthetic
results.json (per-episode records, machines) and trial.json files, nothing trained."""
import importlib.util
import json
import math
import shutil

import numpy as np
import pytest
from recipe_helpers import ROOT

from dsmop_torchrl.eval.compare import (
    binomial_two_sided_p,
    compare_rows,
    decide,
    deviation_verdicts,
    mcnemar_exact,
    paired_cost_bootstrap,
    probability_of_improvement,
)
from dsmop_torchrl.grid import GridError, check_spec, load_spec, method_dir, plan
from dsmop_torchrl.grid_tables import HEADLINE_BEGIN, HEADLINE_END, deviations_markdown

GRID = ROOT / "recipes" / "grid.py"
LEVELS = ("low", "medium", "high")
REPS = 50  # the CIs of a small fake grid; the protocol's 10,000 only in the reproduction test
M = {"recipe": "merge_dsmop", "overrides": []}
SPEC = {
    "name": "fake",
    "methods": {"DSMOP-Drive": M, "PPO": M, "DSMOP-Drive (paper)": M, "SAC-Lag": M,
                "w/o DC-JEPA": {**M, "seeds": [100, 101]}, "NPG": {**M, "seeds": [100]}},
    "seeds": [100, 101, 102],
    "tables": {"Table I": ["PPO", "SAC-Lag", "DSMOP-Drive (paper)", "DSMOP-Drive"],
               "Table II": ["DSMOP-Drive", "w/o DC-JEPA", "NPG"],
               "Deviations": ["DSMOP-Drive", "DSMOP-Drive (paper)", "PPO", "SAC-Lag"]},
    "comparisons": [{"a": "DSMOP-Drive", "b": "PPO"}, {"a": "PPO", "b": "DSMOP-Drive"},
                    {"a": "DSMOP-Drive", "b": "DSMOP-Drive (paper)"}, {"a": "SAC-Lag", "b": "PPO"},
                    {"a": "DSMOP-Drive", "b": "w/o DC-JEPA"}, {"a": "DSMOP-Drive", "b": "NPG"},
                    {"a": "DSMOP-Drive", "b": "SAC-Lag"}],
}
CPU_A, CPU_B = "AMD EPYC 7B13", "Intel(R) Xeon(R) CPU @ 2.20GHz"


def fake_results(success: str, cost, cpu: str | None = CPU_A) -> dict:
    """A results.json whose every level has these episode outcomes (per_episode as evaluate writes it)."""
    cost = [float(c) for c in cost]
    rate = success.count("1") / len(success)
    levels = {lv: {"n_episodes": len(success), "success_rate": rate, "crash_rate": 1 - rate,
                   "avg_cost": float(np.mean(cost)), "avg_step_reward": 0.5} for lv in LEVELS}
    per_episode = {lv: {"first_seed": 1_000_000_000 + 100_000 * i, "success": success,
                        "crashed": "".join("0" if c == "1" else "1" for c in success), "cost": cost,
                        "step_reward": [0.5] * len(success)} for i, lv in enumerate(LEVELS)}
    out = {"protocol": {"deterministic": True}, "levels": levels, "per_episode": per_episode}
    if cpu is not None:
        out["machine"] = {"cpu": cpu, "cores": 2}
    return out


def winner(seed: int) -> str:  # 37-39 of 40 episodes succeed
    k = 38 + (seed - 101)
    return "1" * k + "0" * (40 - k)


def loser(seed: int) -> str:  # 19-21 of 40: the even episodes, less the first (100), plus the second (102)
    ep = list("10" * 20)
    if seed == 100:
        ep[0] = "0"
    if seed == 102:
        ep[1] = "1"
    return "".join(ep)


def write_trial(out, method: str, seed: int, results: dict | None, commit: str = "a" * 40) -> None:
    d = out / method_dir(method) / f"seed{seed}"
    d.mkdir(parents=True, exist_ok=True)
    (d / "trial.json").write_text(json.dumps({"status": "finished", "method": method, "seed": seed,
                                              "code": {"commit": commit, "dirty": False}}))
    (d / "metrics.jsonl").write_text("".join(json.dumps({"epoch": e, "algo": "x", "seed": seed,
                                                         "train/avg_step_reward": 0.5 + 0.01 * e,
                                                         "train/crash_ratio": 0.1, "train/episode_cost": 0.2})
                                             + "\n" for e in range(3)))
    if results is not None:
        (d / "results.json").write_text(json.dumps(results))


def fake_grid(out) -> None:
    """The shipped folder of SPEC: DSMOP-Drive wins over PPO; the paper row is a copy of DSMOP-Drive;
    SAC-Lag wins at three times the cost, on two CPU types; w/o DC-JEPA has 1 of 2 seeds; NPG none."""
    for seed in (100, 101, 102):
        write_trial(out, "DSMOP-Drive", seed, fake_results(winner(seed), [0.2] * 40))
        write_trial(out, "DSMOP-Drive (paper)", seed, fake_results(winner(seed), [0.2] * 40))
        write_trial(out, "PPO", seed, fake_results(loser(seed), [0.2] * 40))
        write_trial(out, "SAC-Lag", seed, fake_results(winner(seed), [0.6] * 40, CPU_B if seed == 101 else CPU_A),
                    commit="b" * 40)
    write_trial(out, "w/o DC-JEPA", 100, fake_results(winner(100), [0.2] * 40))


def grid_main(args) -> int:
    spec = importlib.util.spec_from_file_location("grid_cli", GRID)
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    return cli.main([str(a) for a in args])


@pytest.fixture
def shipped(tmp_path):
    """The fake grid folder, its spec file and an expert results.json without a machine record."""
    out = tmp_path / "grid"
    fake_grid(out)
    spec_path = tmp_path / "fake.yaml"
    spec_path.write_text(json.dumps(SPEC))  # JSON is YAML
    expert = tmp_path / "expert" / "results.json"
    expert.parent.mkdir()
    expert.write_text(json.dumps({k: v for k, v in fake_results("1" * 40, [0.1] * 40, cpu=None).items()
                                  if k != "per_episode"}))
    return out, spec_path, expert


# ------------------------------------------------------------------------------------ statistics
def test_mcnemar_p_is_the_exact_binomial():
    # 8 pairs a only, 2 b only: p = 2 * (C(10,0) + C(10,1) + C(10,2)) / 2**10 = 2 * 56 / 1024
    a = [True] * 8 + [False] * 2 + [True] * 5 + [False] * 3
    b = [False] * 8 + [True] * 2 + [True] * 5 + [False] * 3
    assert mcnemar_exact(a, b) == {"a_only": 8, "b_only": 2, "n_pairs": 18, "p": pytest.approx(112 / 1024, rel=1e-12)}
    assert binomial_two_sided_p(0, 10) == pytest.approx(2 / 1024, rel=1e-12)
    assert binomial_two_sided_p(5, 10) == pytest.approx(1.0) and binomial_two_sided_p(0, 0) == 1.0
    # the concordant pairs do not count
    assert mcnemar_exact(a[:10], b[:10])["p"] == mcnemar_exact(a, b)["p"]
    with pytest.raises(ValueError, match="equally long"):
        mcnemar_exact([True], [True, False])


def test_paired_bootstrap_ci_contains_the_true_difference():
    rng = np.random.default_rng(3)
    cost_b = [rng.uniform(0, 2, 400) for _ in range(3)]
    noise = np.tile([0.4, -0.4], 200)  # mean 0 in every seed: the true difference is 0.3
    cost_a = [b + 0.3 + rng.permutation(noise) for b in cost_b]
    est = paired_cost_bootstrap(cost_a, cost_b, reps=2000, seed=0)
    assert est["diff"] == pytest.approx(0.3, abs=1e-12) and est["n_pairs"] == 1200
    lo, hi = est["ci"]
    assert 0.27 < lo < 0.3 < hi < 0.33  # the se of the mean difference is 0.4 / sqrt(1200) = 0.012
    assert paired_cost_bootstrap(cost_a, cost_b, reps=2000, seed=0) == est  # seeded
    # stratified: each seed keeps its pairs, so per-seed constant differences leave nothing to resample
    flat = paired_cost_bootstrap([[0.1] * 50, [0.5] * 50], [[0.0] * 50] * 2, reps=500)
    assert flat["ci"] == pytest.approx([0.3, 0.3], abs=1e-12)
    with pytest.raises(ValueError, match="seed 1 has"):
        paired_cost_bootstrap([[1.0], [1.0, 2.0]], [[1.0], [1.0]])


def test_probability_of_improvement_is_rliables():
    clear = probability_of_improvement([0.9, 0.95, 0.92], [0.5, 0.55, 0.6], reps=REPS)
    assert clear["poi"] == 1.0 and clear["ci"] == [1.0, 1.0] and (clear["n_a"], clear["n_b"]) == (3, 3)
    same = probability_of_improvement([0.9, 0.8, 0.7], [0.9, 0.8, 0.7], reps=REPS)
    assert same["poi"] == 0.5 and same["ci"][0] < 0.5 < same["ci"][1]  # a and b are resampled independently
    # seeded, whatever numpy's global RNG did before (rliable draws from it), which it leaves as it was
    np.random.seed(1)
    np.random.random(7)
    before = np.random.get_state()[1].copy()
    assert probability_of_improvement([0.9, 0.8, 0.7], [0.9, 0.8, 0.7], reps=REPS) == same
    assert (np.random.get_state()[1] == before).all()
    assert probability_of_improvement([0.9, 0.8, 0.7], [0.9, 0.8, 0.7], reps=REPS, seed=1) != same
    # one tie among 2 x 2 pairs: (1 + 1 + 0.5 + 0) / 4
    assert probability_of_improvement([0.8, 0.9], [0.8, 0.85], reps=REPS)["poi"] == pytest.approx(0.625)


@pytest.mark.parametrize("poi_ci, a_only, b_only, p, cost_ci, outcome", [
    ((0.6, 1.0), 30, 5, 1e-4, (-0.1, 0.2), ("a better", "a")),
    ((0.6, 1.0), 30, 5, 1e-4, (0.05, 0.2), ("trade-off", "a")),  # a succeeds more and costs more
    ((0.0, 0.4), 5, 30, 1e-4, (-0.2, 0.1), ("b better", "b")),
    ((0.0, 0.4), 5, 30, 1e-4, (-0.2, -0.05), ("trade-off", "b")),
    ((0.5, 1.0), 30, 5, 1e-4, (-0.1, 0.2), ("not separated", None)),  # the PoI CI touches 0.5
    ((0.6, 1.0), 30, 5, 0.05, (-0.1, 0.2), ("not separated", None)),  # p not below 0.05
    ((0.6, 1.0), 5, 30, 1e-4, (-0.1, 0.2), ("not separated", None)),  # McNemar has b ahead
])
def test_decision_rule(poi_ci, a_only, b_only, p, cost_ci, outcome):
    assert decide(poi_ci, a_only, b_only, p, cost_ci) == outcome


def test_deviation_verdicts_follow_the_protocol():
    assert deviation_verdicts("a better", {"x": "a better", "y": "not separated", "z": "b better",
                                           "t": "trade-off"}) == {"x": "kept", "y": "kept", "z": "reverted", "t": "kept"}
    for joint in ("not separated", "b better", "trade-off"):
        assert deviation_verdicts(joint, {"x": "a better", "y": "not separated", "t": "trade-off"}) == {
            "x": "kept", "y": "reverted", "t": "reverted"}
    with pytest.raises(ValueError, match="unknown comparison outcome 'better'"):
        deviation_verdicts("better", {})
    decided = [{"a": "D", "b": r, "status": "decided", "outcome": "a better", "ahead": "a"} for r in ("P", "X")]
    assert "| X | a better | **kept** |" in "\n".join(deviations_markdown(["D", "P", "X"], decided))
    waiting = [decided[0], {"a": "D", "b": "X", "status": "pending"}]
    assert "Pending: the comparisons with X wait for seeds." in deviations_markdown(["D", "P", "X"], waiting)
    assert deviations_markdown(["D", "P", "X"], decided[:1]) == []  # the spec does not compare D with X


def test_compare_rows_on_constructed_rows():
    win = {s: fake_results(winner(s), [0.2] * 40) for s in (100, 101, 102)}
    lose = {s: fake_results(loser(s), [0.2] * 40) for s in (100, 101, 102)}
    costly = {s: fake_results(winner(s), [0.6] * 40) for s in (100, 101, 102)}
    c = compare_rows(win, lose, reps=REPS)
    assert c["outcome"] == "a better" and c["paired_seeds"] == [100, 101, 102]
    # a only: 19 + 19 + 18 of the seeds 100-102, b only: 1 + 1 + 0
    assert c["mcnemar"]["a_only"] == 56 and c["mcnemar"]["b_only"] == 2 and c["mcnemar"]["p"] < 1e-10
    assert c["cost_diff"]["diff"] == 0.0 and c["cost_diff"]["ci"] == [0.0, 0.0]
    assert compare_rows(lose, win, reps=REPS)["outcome"] == "b better"
    same = compare_rows(win, win, reps=REPS)
    assert same["outcome"] == "not separated" and same["mcnemar"]["p"] == 1.0 and same["poi"]["poi"] == 0.5
    trade = compare_rows(costly, lose, reps=REPS)
    assert (trade["outcome"], trade["ahead"]) == ("trade-off", "a")
    assert trade["cost_diff"]["diff"] == pytest.approx(0.4) and trade["cost_diff"]["ci"][0] > 0
    # only the seeds both rows have are paired
    assert compare_rows(win, {100: lose[100]}, reps=REPS)["mcnemar"]["n_pairs"] == 40
    old = {s: {k: v for k, v in r.items() if k != "per_episode"} for s, r in win.items()}
    with pytest.raises(ValueError, match="DSMOP-Drive seed 100: results.json has no per_episode.high record"):
        compare_rows(old, lose, names=("DSMOP-Drive", "PPO"))
    shifted = {s: {**r, "per_episode": {"high": {**r["per_episode"]["high"], "first_seed": 5}}} for s, r in lose.items()}
    with pytest.raises(ValueError, match="seed 100: a and b ran different high episodes"):
        compare_rows(win, shifted)


# -------------------------------------------------------------------------------- the grid's tables
def test_tables_comparisons_pending_and_cpus(shipped):
    out, spec_path, expert = shipped
    assert grid_main([spec_path, "--out", out, "--summary-only", "--reps", REPS,
                      "--fixed-row", f"Expert={expert}"]) == 0
    table = (out / "table.md").read_text()
    summary = json.loads((out / "summary.json").read_text())
    sections = table.split("\n## ")
    assert [s.splitlines()[0] for s in sections[1:]] == ["Table I", "Table II", "Deviations", "Comparisons",
                                                         "Deviations: kept or reverted"]
    t1, t2, _, comparisons, verdicts = sections[1:]
    # the headline (README's copy): the first table's rows at high density, then the fixed rows
    headline = sections[0].split(HEADLINE_BEGIN + "\n")[1].split(HEADLINE_END)[0].splitlines()
    assert [line.split(" | ")[0] for line in headline[2:]] == [
        "| PPO", "| SAC-Lag", "| DSMOP-Drive (paper)", "| DSMOP-Drive", "| Expert"]
    assert headline[2].startswith("| PPO | 50.00 ± 2.50% | ") and headline[2].endswith(" | 3/3 | 56.25% / 1.637 |")
    assert headline[-1].startswith("| Expert | 100.00% | ") and headline[-1].endswith(" | 1 evaluation | – |")
    # Table I: the spec's method order, then the expert; the paper's values in brackets
    assert "| Density | Metric | PPO | SAC-Lag | DSMOP-Drive (paper) | DSMOP-Drive | Expert |" in t1
    high = next(line for line in t1.splitlines() if line.startswith("| High"))
    assert high.split(" | ")[2:] == ["50.00 ± 2.50% (56.25%)", "95.00 ± 2.50% (76.25%)", "95.00 ± 2.50% (96.25%)",
                                     "95.00 ± 2.50% (96.25%)", "100.00% |"]
    assert "| | Seeds | 3/3 | 3/3 | 3/3 | 3/3 | 1 evaluation |" in t1
    # the CPU of each row; SAC-Lag's seeds ran on two CPU types, and the expert recorded none
    assert "| | CPU | [1] | mixed: [1] 100, 102; [2] 101 | [1] | [1] | [3] |" in t1
    assert f"CPUs: [1] {CPU_A}, [2] {CPU_B}, [3] not recorded. This table mixes 2 CPU types." in t1
    assert "| | Code | aaaaaaa | bbbbbbb | aaaaaaa | aaaaaaa | – |" in t1
    # Table II: DSMOP-Drive is the paper's Full; a row with one of two seeds; a row with none pending
    assert "| Density | Metric | DSMOP-Drive | w/o DC-JEPA | NPG |" in t2 and "Expert" not in t2
    high = next(line for line in t2.splitlines() if line.startswith("| High"))
    assert high.split(" | ")[2:] == ["95.00 ± 2.50% (96.25%)", "92.50% (95.25%)", "pending (83.00%) |"]
    assert "| | Seeds | 3/3 | 1/2 | pending (0/1) |" in t2 and "| | CPU | [1] | [1] | – |" in t2
    assert f"CPUs: [1] {CPU_A}\n" in t2 and "mixes" not in t2
    # the comparisons: each its outcome and numbers, or what it waits for
    rows = {tuple(line.split(" | ")[:2]): line for line in comparisons.splitlines() if line.startswith("| ")}
    assert "**a better** | 1.00 [1.00, 1.00] (3 vs 3 seeds) | 56 a only / 2 b only of 120" in rows["| DSMOP-Drive", "PPO"]
    assert "**b better**" in rows["| PPO", "DSMOP-Drive"]
    same = rows["| DSMOP-Drive", "DSMOP-Drive (paper)"]
    assert "**not separated** | 0.50 [" in same and "| 0 a only / 0 b only of 120, p = 1 | +0.000 [+0.000, +0.000] |" in same
    assert "**trade-off (a succeeds more, costs more)**" in rows["| SAC-Lag", "PPO"]
    assert "+0.400 [+0.400, +0.400]" in rows["| SAC-Lag", "PPO"]
    assert "pending (seeds finished: DSMOP-Drive 3/3, w/o DC-JEPA 1/2)" in rows["| DSMOP-Drive", "w/o DC-JEPA"]
    assert "pending (seeds finished: DSMOP-Drive 3/3, NPG 0/1)" in rows["| DSMOP-Drive", "NPG"]
    assert [c.get("outcome", c["status"]) for c in summary["comparisons"]] == [
        "a better", "b better", "not separated", "trade-off", "pending", "pending", "not separated"]
    # the deviations' verdict: jointly not separated from the paper row, so only the row the default
    # beats (PPO standing in for "a deviation off") keeps its deviation
    assert "DSMOP-Drive against DSMOP-Drive (paper): **not separated**." in verdicts
    assert "| PPO | a better | **kept** |" in verdicts and "| SAC-Lag | not separated | **reverted** |" in verdicts
    assert summary["comparisons"][0]["mcnemar"]["p"] == pytest.approx(
        2 * sum(math.comb(58, k) for k in range(3)) / 2 ** 58, rel=1e-9)
    assert summary["methods"]["SAC-Lag"]["cpus"] == {CPU_A: [100, 102], CPU_B: [101]}
    assert summary["unfinished"] == {"w/o DC-JEPA": [101], "NPG": [100]}
    assert summary["fixed_rows"]["Expert"]["path"] == str(expert)
    assert "Not finished: w/o DC-JEPA seeds [101], NPG seeds [100]" in table
    assert (out / "fig2.png").stat().st_size > 0  # Fig. 2 from the shipped metrics.jsonl alone


def test_summary_only_twice_is_byte_identical(shipped, tmp_path):
    out, spec_path, expert = shipped
    args = [spec_path, "--out", out, "--summary-only", "--reps", REPS, "--fixed-row", f"Expert={expert}"]
    assert grid_main(args) == 0
    first = {f: (out / f).read_bytes() for f in ("table.md", "summary.json")}
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    assert grid_main(args) == 0 and grid_main([*args[:2], copy, *args[3:]]) == 0
    for f, data in first.items():
        assert (out / f).read_bytes() == data and (copy / f).read_bytes() == data


def test_fixed_row_errors_name_the_option(shipped, capsys):
    out, spec_path, expert = shipped
    for option, message in [
        ("Expert", "--fixed-row must be NAME=PATH (a results.json), got 'Expert'"),
        (f"={expert}", "--fixed-row must be NAME=PATH"),
        ("Expert=/nonexistent/results.json", "--fixed-row Expert: cannot read /nonexistent/results.json"),
        (f"PPO={expert}", "--fixed-row ['PPO'] name(s) a method of the grid"),
        (f"Expert={spec_path.parent / 'fake.yaml'}", "--fixed-row Expert: "),
    ]:
        assert grid_main([spec_path, "--out", out, "--summary-only", "--reps", REPS, "--fixed-row", option]) == 2
        assert message in capsys.readouterr().err
    assert grid_main([spec_path, "--out", out, "--summary-only", "--fixed-row", f"E={expert}",
                      "--fixed-row", f"E={expert}"]) == 2
    assert "--fixed-row names a row twice" in capsys.readouterr().err


def test_a_comparison_of_results_without_episodes_names_the_files(shipped, capsys):
    out, spec_path, _ = shipped
    path = out / "PPO" / "seed101" / "results.json"
    path.write_text(json.dumps({k: v for k, v in json.loads(path.read_text()).items() if k != "per_episode"}))
    assert grid_main([spec_path, "--out", out, "--summary-only", "--reps", REPS]) == 2
    err = capsys.readouterr().err
    assert "comparisons[0] (DSMOP-Drive against PPO): PPO seed 101: results.json has no per_episode.high" in err
    assert f"{out}/<method>/seed<seed>/results.json" in err


def test_a_spec_without_tables_keeps_its_single_table(shipped, tmp_path):
    out, _, expert = shipped
    spec = {k: v for k, v in SPEC.items() if k not in ("tables", "comparisons")}
    spec["table"] = 1
    path = tmp_path / "single.yaml"
    path.write_text(json.dumps(spec))
    assert grid_main([path, "--out", out, "--summary-only", "--reps", REPS, "--fixed-row", f"Expert={expert}"]) == 0
    table = (out / "table.md").read_text()
    assert table.startswith("# Grid fake: 5 methods, seeds [100, 101, 102]")
    assert "| Density | Metric | DSMOP-Drive | PPO | DSMOP-Drive (paper) | SAC-Lag | w/o DC-JEPA | Expert |" in table
    assert "95.00 ± 2.50% (96.25%)" in table and "## " not in table and "Comparisons" not in table
    assert "Seeds per method: DSMOP-Drive [100, 101, 102], PPO [100, 101, 102]" in table


def test_the_v1_spec_tables_and_comparisons_name_its_methods():
    spec = load_spec(ROOT / "recipes" / "grids" / "v1_tables.yaml")
    assert list(spec["tables"]) == ["Table I", "Table II", "Deviations"] and len(spec["comparisons"]) == 15
    assert len(plan(spec, "x")) == 5 * 7 + 3 * 7
    with pytest.raises(GridError, match=r"comparisons\[0\]\.b: 'Nope' is not a method"):
        check_spec({**SPEC, "comparisons": [{"a": "PPO", "b": "Nope"}]})


SHIPPED = ROOT / "reference" / "v1" / "table"
SHIPPED_FILES = ("trial.json", "results.json", "metrics.jsonl")  # what the summary reads (actor.pt ships too)


@pytest.mark.slow
@pytest.mark.skipif(not (SHIPPED / "table.md").is_file(), reason="no reference/v1/table/table.md committed yet")
def test_the_committed_v1_tables_regenerate_from_the_shipped_files(tmp_path, monkeypatch):
    """recipes/grid.py --summary-only on a copy of the shipped trials of reference/v1/table (their
    trial.json, results.json and metrics.jsonl, nothing else) writes the committed table.md byte for
    byte, with the fixed rows and replications the committed summary.json records."""
    committed = json.loads((SHIPPED / "summary.json").read_text())
    out = tmp_path / "table"
    copied = 0
    for trial in SHIPPED.glob("*/seed*/trial.json"):
        if json.loads(trial.read_text()).get("status") != "finished":
            continue
        dest = out / trial.parent.relative_to(SHIPPED)
        dest.mkdir(parents=True)
        for name in SHIPPED_FILES:
            if (trial.parent / name).is_file():
                shutil.copy2(trial.parent / name, dest / name)
        copied += 1
    assert copied, "table.md is committed but no finished trial ships beside it"
    fixed = [f"--fixed-row={name}={row['path']}" for name, row in committed.get("fixed_rows", {}).items()]
    monkeypatch.chdir(ROOT)  # the fixed rows' paths are relative to the repository root
    assert grid_main([ROOT / "recipes" / "grids" / "v1_tables.yaml", "--out", out, "--summary-only",
                      "--reps", committed["reps"], *fixed]) == 0
    assert (out / "table.md").read_text() == (SHIPPED / "table.md").read_text()
    assert (out / "fig2.png").stat().st_size > 0
