"""The evaluation protocol, checkpoint loading, tables, and the evaluate / plot recipes."""
import importlib.util
import json
import pickle
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import dsmop_torchrl  # noqa: F401
from dsmop_torchrl.envs import DENSITY_LEVELS, ENV_ID_V0
from dsmop_torchrl.checkpoint import ACTOR_FORMAT, payload_sha256, save_checkpoint
from dsmop_torchrl.eval import (
    EVAL_SEED_BASE,
    aggregate_runs,
    check_training_seed,
    eval_seed,
    eval_seeds,
    evaluate,
    format_markdown_row,
    format_markdown_table,
    format_table_i,
)
from dsmop_torchrl.eval.checkpoint_policy import CheckpointPolicy, policy_from_checkpoint
from dsmop_torchrl.eval.seeds import seed_intervals
from dsmop_torchrl.eval.policies import IDLE, LANE_LEFT, ConstantPolicy, ScriptedMergePolicy, make_linear_actor
from dsmop_torchrl.eval.tables import TABLE_METRICS

ROOT = Path(__file__).resolve().parents[1]
EMPTY = {"vehicles_count": 0}
EMPTY_RAW_OBS = {"vehicles_count": 0, "observation": {"type": "FastKinematics", "normalize": False}}


def _load_recipe(name):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ------------------------------------------------------------------------------------------ seeds
def test_eval_seeds_layout_and_training_seed_check():
    assert eval_seed("low", 0) == EVAL_SEED_BASE == 1_000_000_000
    assert eval_seed("medium", 3) == EVAL_SEED_BASE + 100_000 + 3
    assert eval_seed("high", 399) == EVAL_SEED_BASE + 200_399
    assert eval_seeds("high", 3) == [EVAL_SEED_BASE + 200_000 + i for i in range(3)]
    all_seeds = [s for lv in DENSITY_LEVELS for s in eval_seeds(lv, 400)]
    assert len(set(all_seeds)) == 1200 and min(all_seeds) >= EVAL_SEED_BASE
    assert check_training_seed(0) == 0 and check_training_seed(EVAL_SEED_BASE - 1) == EVAL_SEED_BASE - 1
    for bad in (EVAL_SEED_BASE, EVAL_SEED_BASE + 5, -1, 1.5, "3"):
        with pytest.raises(ValueError, match="training seed"):
            check_training_seed(bad)
    with pytest.raises(ValueError, match="unknown density level 'extreme'"):
        eval_seed("extreme", 0)
    with pytest.raises(ValueError, match="episode index"):
        eval_seed("low", 100_000)


# ---------------------------------------------------------------------------------------- evaluate
def test_idle_drives_into_ramp_end():
    r = evaluate(ConstantPolicy(IDLE), EMPTY, levels=("low",), episodes=2)
    m = r["levels"]["low"]
    assert m["n_episodes"] == 2 and m["seeds"] == {"first": EVAL_SEED_BASE, "last": EVAL_SEED_BASE + 1}
    assert m["success_rate"] == 0.0 and m["crash_rate"] == 1.0 and m["timeout_rate"] == 0.0
    # the crash (1) plus IDLE in the acceleration-lane end zone, prohibited (lambda_c each step)
    assert m["avg_cost"] > 1.0
    assert 0.0 < m["avg_step_reward"] < 1.0
    assert m["mean_speed"] == pytest.approx(25.0, abs=0.5)
    assert DENSITY_LEVELS["low"][0] <= m["mean_density"] <= DENSITY_LEVELS["low"][1]
    assert m["std"]["crash_rate"] == 0.0 and m["se"]["success_rate"] == 0.0
    # the machine that produced the numbers (their last bits depend on the CPU)
    assert set(r["machine"]) == {"cpu", "cores", "python", "numpy", "torch"} and r["machine"]["cpu"]
    assert r["protocol"]["seed_base"] == EVAL_SEED_BASE and r["protocol"]["episodes"] == 2


def test_scripted_merge_succeeds_on_empty_road():
    r = evaluate(ScriptedMergePolicy(), EMPTY_RAW_OBS, levels=("low", "high"), episodes=2)
    for level in ("low", "high"):
        m = r["levels"][level]
        assert m["success_rate"] == 1.0 and m["crash_rate"] == 0.0 and m["avg_cost"] == 0.0
        assert 0.9 < m["avg_step_reward"] <= 1.0
        assert m["density_range"] == list(DENSITY_LEVELS[level])
        assert m["objectives"]["efficiency"] == pytest.approx(25.0, abs=1.0)
    assert r["levels"]["high"]["seeds"]["first"] == EVAL_SEED_BASE + 200_000


def _manual_episode(env, seed, action):
    obs, info = env.reset(seed=seed)
    rewards, costs, speeds = [], [], []
    while True:
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(reward)
        costs.append(info["rewards"]["cost"])
        speeds.append(info["speed"])
        if terminated or truncated:
            return rewards, costs, speeds, info, terminated


def test_metrics_match_a_manual_rollout_per_episode_mean():
    """avg_step_reward is the mean over episodes of each episode's mean utility; mean_speed is
    pooled over all steps; the seeds are the documented ones."""
    cfg = {"time_limit": 6.0}  # with traffic; some episodes time out, so lengths differ
    r = evaluate(ConstantPolicy(IDLE), cfg, levels=("high",), episodes=3, return_episodes=True)
    env = gym.make(ENV_ID_V0, config={**cfg, "density_range": DENSITY_LEVELS["high"]})
    eps = [_manual_episode(env, EVAL_SEED_BASE + 200_000 + i, IDLE) for i in range(3)]
    m = r["levels"]["high"]
    assert m["avg_step_reward"] == pytest.approx(np.mean([np.mean(e[0]) for e in eps]), rel=1e-12)
    assert m["avg_cost"] == pytest.approx(np.mean([np.sum(e[1]) for e in eps]), rel=1e-12)
    assert m["mean_speed"] == pytest.approx(np.mean(np.concatenate([e[2] for e in eps])), rel=1e-12)
    assert m["episode_length"] == pytest.approx(np.mean([len(e[0]) for e in eps]))
    assert m["success_rate"] == np.mean([bool(e[3]["is_success"]) for e in eps])
    assert m["timeout_rate"] == np.mean([not e[4] for e in eps])
    assert m["std"]["avg_cost"] == pytest.approx(np.std([np.sum(e[1]) for e in eps], ddof=1), abs=1e-12)
    assert [rec["seed"] for rec in r["episodes"]["high"]] == eval_seeds("high", 3)
    # max_steps caps episodes (counted as timeouts)
    capped = evaluate(ConstantPolicy(IDLE), cfg, levels=("high",), episodes=2, max_steps=3)["levels"]["high"]
    assert capped["episode_length"] == 3 and capped["timeout_rate"] == 1.0


def test_results_do_not_depend_on_workers_or_history():
    kwargs = dict(env_config={}, levels=("low", "high"), episodes=3)
    one = evaluate(ConstantPolicy(IDLE), workers=1, return_episodes=True, **kwargs)
    two = evaluate(ConstantPolicy(IDLE), workers=2, return_episodes=True, **kwargs)
    assert one == two
    # episode i's record is the same whatever ran before it in the same env
    alone = evaluate(ConstantPolicy(IDLE), {}, levels=("high",), episodes=1, return_episodes=True)
    assert alone["episodes"]["high"][0] == one["episodes"]["high"][0]
    # different levels, different scenes
    assert one["episodes"]["low"][0]["density"] != one["episodes"]["high"][0]["density"]


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(levels=("extreme",)), ValueError, "unknown density level 'extreme'"),
        (dict(levels=()), ValueError, "levels"),
        (dict(levels=("low", "low")), ValueError, "duplicates"),
        (dict(episodes=0), ValueError, "episodes"),
        (dict(episodes=100_001), ValueError, "episodes"),
        (dict(workers=0), ValueError, "workers"),
        (dict(max_steps=0), ValueError, "max_steps"),
        (dict(env_config=[("vehicles_count", 0)]), TypeError, "env_config"),
        (dict(env_config={"time_limit": -1}), ValueError, "time_limit"),
    ],
)
def test_evaluate_rejects_bad_input(kwargs, error, match):
    kwargs = {"env_config": EMPTY, "levels": ("low",), "episodes": 1, **kwargs}
    with pytest.raises(error, match=match):
        evaluate(ConstantPolicy(IDLE), **kwargs)


def test_unpicklable_factory_with_workers_is_refused():
    with pytest.raises(TypeError, match="picklable"):
        evaluate(lambda: (lambda obs: IDLE), EMPTY, levels=("low",), episodes=2, workers=2)


# ------------------------------------------------------------------------------------- checkpoints
def _save_ckpt(path, actor, builder, kwargs, env=None):
    """An actor export of a run whose config's ``env`` section is ``env`` (the recipes' layout)."""
    from dsmop_torchrl.train.checkpoint import run_env_spec

    config = {"env": env or {}, "model": {}, "seed": 3}
    return save_checkpoint(path, {"algo": "test", "config": config, "env": run_env_spec(config),
                                  "actor": actor.state_dict(), "actor_builder": builder, "actor_kwargs": kwargs,
                                  "epoch": 7, "frames": 1234}, fmt=ACTOR_FORMAT)


def _resave(path, ckpt):
    """``ckpt`` written as it is, with a valid checksum (a file of another writer)."""
    torch.save({**ckpt, "sha256": payload_sha256(ckpt)}, path)
    return path


def test_checkpoint_policy_round_trip(tmp_path):
    kwargs = {"obs_shape": [5, 5], "n_actions": 5, "preferred_action": LANE_LEFT}
    actor = make_linear_actor(**kwargs)
    path = _save_ckpt(tmp_path / "ckpt.pt", actor, "dsmop_torchrl.eval.policies:make_linear_actor", kwargs)
    factory = pickle.loads(pickle.dumps(CheckpointPolicy(path)))
    policy = factory()
    obs = np.random.default_rng(0).normal(size=(5, 5)).astype(np.float32)
    assert policy(obs) == LANE_LEFT and isinstance(policy(obs), int)
    # deterministic: the mode, every time (a sampled OneHotCategorical would vary)
    assert {policy(obs) for _ in range(20)} == {LANE_LEFT}
    # a trained-like actor: argmax of its logits
    kwargs2 = {"obs_shape": [5, 5], "n_actions": 5}
    actor2 = make_linear_actor(**kwargs2)
    path2 = _save_ckpt(tmp_path / "ckpt2.pt", actor2, "dsmop_torchrl.eval.policies:make_linear_actor", kwargs2)
    logits = actor2.module[0].module(torch.as_tensor(obs)[None])[0]
    assert CheckpointPolicy(path2)()(obs) == int(torch.argmax(logits))
    # and evaluate() takes it: always LANE_LEFT merges on an empty road, but every LANE_LEFT on the
    # ramp (barriers both sides) is a prohibited action (lambda_c = 1 each)
    m = evaluate(policy_from_checkpoint(path), EMPTY, levels=("low",), episodes=1)["levels"]["low"]
    same = evaluate(ConstantPolicy(LANE_LEFT), EMPTY, levels=("low",), episodes=1)["levels"]["low"]
    assert m == same
    assert m["success_rate"] == 1.0 and m["crash_rate"] == 0.0 and m["avg_cost"] > 10


def test_checkpoint_policy_continuous(tmp_path):
    kwargs = {"obs_shape": [5, 5], "action_dim": 2}
    actor = make_linear_actor(**kwargs)
    env = {"config": {"action": {"type": "ContinuousAction"}}}
    path = _save_ckpt(tmp_path / "c.pt", actor, "dsmop_torchrl.eval.policies:make_linear_actor", kwargs, env=env)
    obs = np.ones((5, 5), np.float32)
    action = CheckpointPolicy(path)()(obs)
    expected = actor.module[0].module.body(torch.as_tensor(obs)[None])[0].detach().numpy()
    assert isinstance(action, np.ndarray) and action.dtype == np.float32
    np.testing.assert_allclose(action, expected, rtol=1e-6)


def test_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        CheckpointPolicy(tmp_path / "missing.pt")()
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        policy_from_checkpoint(tmp_path / "missing.pt")
    kwargs = {"obs_shape": 25, "n_actions": 5}
    actor = make_linear_actor(**kwargs)
    builder = "dsmop_torchrl.eval.policies:make_linear_actor"
    ckpt = torch.load(_save_ckpt(tmp_path / "ok.pt", actor, builder, kwargs))
    bad = _resave(tmp_path / "bad.pt", {**ckpt, "format": "other/0"})
    with pytest.raises(ValueError, match="format 'other/0' is not supported"):
        CheckpointPolicy(bad)()
    no_builder = _resave(tmp_path / "nb.pt", {k: v for k, v in ckpt.items() if k != "actor_builder"})
    with pytest.raises(ValueError, match="actor_builder"):
        CheckpointPolicy(no_builder)()
    no_env = _resave(tmp_path / "ne.pt", {**ckpt, "env": {**ckpt["env"], "discrete": None}})
    with pytest.raises(ValueError, match="ne.pt: checkpoint 'env'.discrete must be a bool"):
        CheckpointPolicy(no_env)()
    for spec, match in (("nocolon", "module.path:function"), ("no_such_mod_xyz:f", "cannot import"),
                        ("dsmop_torchrl.eval.policies:nope", "no attribute")):
        with pytest.raises(ValueError, match=match):
            CheckpointPolicy(_save_ckpt(tmp_path / "s.pt", actor, spec, kwargs))()
    wrong_shape = _save_ckpt(tmp_path / "w.pt", actor, builder, {"obs_shape": 30, "n_actions": 5})
    with pytest.raises(ValueError, match="state dict"):
        CheckpointPolicy(wrong_shape)()
    garbage = tmp_path / "g.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="g.pt"):
        CheckpointPolicy(garbage)()


# ------------------------------------------------------------------------------------------ tables
def _fake_results(sr, cost, rew):
    return {"levels": {lv: {"n_episodes": 400, "success_rate": sr, "crash_rate": 1 - sr, "avg_cost": cost,
                            "avg_step_reward": rew, "mean_speed": 22.5, "episode_length": 70.0,
                            "objectives": {"efficiency": 20.0, "flow": -1.0, "comfort": -0.1}}
                       for lv in DENSITY_LEVELS}}


def test_markdown_tables_and_aggregation():
    a, b = _fake_results(0.9675, 0.232, 0.689), _fake_results(0.9525, 0.300, 0.665)
    row = format_markdown_row("DSMOP", a)
    assert row.startswith("| DSMOP | 96.75% | 0.232 | 0.689 | 3.25% | 22.50 | 70.0 |")
    assert row.count("|") == 2 + 3 * 6
    table = format_markdown_table([("DSMOP", a), format_markdown_row("NPG", b)])
    lines = table.strip().splitlines()
    assert len(lines) == 4 and "Low (0.5–0.7) Success Rate" in lines[0] and "High (0.8–1.0)" in lines[0]
    assert all(line.count("|") == lines[0].count("|") for line in lines)
    only_high = format_markdown_row("x", a, levels=("high",))
    assert only_high.count("|") == 2 + 6
    with pytest.raises(ValueError, match="columns"):
        format_markdown_table([only_high])
    t1 = format_table_i({"DSMOP": a, "NPG": b})
    assert "| Low (0.5–0.7) | Success Rate ↑ | 96.75% | 95.25% |" in t1
    assert "|  | Average Step Reward ↑ | 0.689 | 0.665 |" in t1
    paper = {"levels": {"low": {"success_rate": 0.945, "avg_cost": 0.251}}}
    beside = format_table_i({"DSMOP": a, "NPG": b}, references={"NPG": paper})
    assert "| Low (0.5–0.7) | Success Rate ↑ | 96.75% | 95.25% (94.50%) |" in beside
    assert "|  | Average Cost ↓ | 0.232 | 0.300 (0.251) |" in beside
    assert "|  | Average Step Reward ↑ | 0.689 | 0.665 |" in beside  # no reference value
    with pytest.raises(ValueError, match="unknown method"):
        format_table_i({"DSMOP": a}, references={"PPO": paper})
    # a method with no results yet: its cells are pending, with the reference beside them
    pending = format_table_i([("NPG", None), ("DSMOP", a)], references={"NPG": paper})
    assert "| Low (0.5–0.7) | Success Rate ↑ | pending (94.50%) | 96.75% |" in pending
    assert "|  | Average Step Reward ↑ | pending | 0.689 |" in pending and "| High (0.8–1.0) |" in pending

    agg = aggregate_runs([a, b])
    sr = agg["levels"]["medium"]["success_rate"]
    assert sr["mean"] == pytest.approx(0.96) and sr["n"] == 2
    assert sr["std"] == pytest.approx(np.std([0.9675, 0.9525], ddof=1))
    assert agg["levels"]["low"]["objectives"]["flow"]["mean"] == -1.0
    assert format_markdown_row("mean", agg).startswith("| mean | 96.00 ± 1.06% | 0.266 ± 0.048 |")
    b["levels"]["low"]["n_episodes"] = 100
    with pytest.raises(ValueError, match="n_episodes"):
        aggregate_runs([a, b])
    with pytest.raises(ValueError, match="unknown density level"):
        format_markdown_row("x", {"levels": {"extreme": {}}})


# ----------------------------------------------------------------------------------------- recipes
def test_evaluate_recipe_writes_results(tmp_path, capsys):
    kwargs = {"obs_shape": [5, 5], "n_actions": 5, "preferred_action": IDLE}
    run = tmp_path / "run"
    run.mkdir()
    path = _save_ckpt(run / "checkpoint.pt", make_linear_actor(**kwargs),
                      "dsmop_torchrl.eval.policies:make_linear_actor", kwargs,
                      env={"density": "high", "config": {"vehicles_count": 0}})
    recipe = _load_recipe("evaluate")
    recipe.main([str(run), "--episodes", "2", "--levels", "low", "--workers", "1", "--name", "idle"])
    data = json.loads((run / "results.json").read_text())
    assert data["name"] == "idle" and data["algo"] == "test" and data["epoch"] == 7 and data["frames"] == 1234
    assert data["checkpoint"] == str(path.resolve()) and data["episodes"] == 2
    assert data["seeds"] == {"low": {"first": EVAL_SEED_BASE, "last": EVAL_SEED_BASE + 1}}
    assert data["levels"]["low"]["crash_rate"] == 1.0 and data["env_config"] == {"vehicles_count": 0}
    md = (run / "results.md").read_text().splitlines()  # Table I: a row per (density, metric)
    assert md[0] == "| Density | Metric | idle |" and len(md) == 2 + len(TABLE_METRICS)
    assert md[2].startswith("| Low (") and md[2].endswith(" | Success Rate ↑ | 0.00% |")
    assert md[5] == "|  | Crash Rate ↓ | 100.00% |"
    # the default --out must not overwrite an existing results.json (a shipped reference/ run)
    with pytest.raises(SystemExit):
        recipe.main([str(run), "--episodes", "2", "--levels", "low", "--workers", "1"])
    assert "results.json exists; pass --out" in capsys.readouterr().err
    # the privileged expert needs no checkpoint and records the scenario
    recipe.main(["--expert", "--episodes", "1", "--levels", "high", "--workers", "1", "--out", str(tmp_path / "ex")])
    expert = json.loads((tmp_path / "ex" / "results.json").read_text())
    assert expert["name"] == "Expert (privileged)" and expert["env_id"] == "dsmop/MergeRamp-v1"
    assert expert["levels"]["high"]["success_rate"] == 1.0
    # aggregation over "seeds"
    out = tmp_path / "agg"
    recipe.main(["--aggregate", str(run / "results.json"), str(run / "results.json"), "--out", str(out)])
    agg = json.loads((out / "results.json").read_text())
    assert agg["n_runs"] == 2 and agg["levels"]["low"]["crash_rate"] == {"mean": 1.0, "std": 0.0, "n": 2}
    assert "|  | Crash Rate ↓ | 100.00 ± 0.00% |" in (out / "results.md").read_text()
    with pytest.raises(SystemExit):
        recipe.main([str(tmp_path / "nothing.pt"), "--workers", "1"])
    assert "checkpoint not found" in capsys.readouterr().err


def test_tables_recipe_puts_the_papers_numbers_beside_ours(tmp_path, capsys):
    path = tmp_path / "ppo.json"
    path.write_text(json.dumps(_fake_results(0.9, 0.5, 0.8)))
    tables = _load_recipe("tables")
    tables.main([f"PPO={path}", f"mine={path}", "--paper", "brackets"])
    text = capsys.readouterr().out
    assert "| Density | Metric | PPO | mine |" in text
    assert "| Low (0.5–0.7) | Success Rate ↑ | 90.00% (88.75%) | 90.00% |" in text  # paper's PPO: 88.75%
    tables.main([f"PPO={path}", "--out", str(tmp_path / "t.md")])
    assert "| Density | Metric | PPO (ours) | PPO (paper) |" in (tmp_path / "t.md").read_text()
    with pytest.raises(SystemExit):
        tables.main([f"PPO={tmp_path / 'missing.json'}"])
    assert "results file not found" in capsys.readouterr().err


def _without_low_success(results):
    results = json.loads(json.dumps(results))
    del results["levels"]["low"]["success_rate"]
    return results


def _low_success_as_text(results):
    results = json.loads(json.dumps(results))
    results["levels"]["low"]["success_rate"] = "high"
    return results


@pytest.mark.parametrize("content, message", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "no 'levels' mapping"),
    (json.dumps({"levels": [1]}), "no 'levels' mapping"),
    (json.dumps({"levels": {"low": 0.9}}), "no 'levels' mapping"),
    (json.dumps(_without_low_success(_fake_results(0.9, 0.5, 0.8))), "lack 'low'/'success_rate'"),
    (json.dumps(_low_success_as_text(_fake_results(0.9, 0.5, 0.8))), "cannot fill the table"),
])
def test_tables_recipe_names_a_malformed_results_file_without_a_traceback(tmp_path, capsys, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(SystemExit) as exit_info:
        _load_recipe("tables").main([f"PPO={path}"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err and str(path) in err and "Traceback" not in err


def test_failure_modes_recipe_tells_the_dead_end_from_a_merge(tmp_path, capsys):
    modes = _load_recipe("failure_modes")
    empty = {"density": "medium", "config": {"vehicles_count": 0}}
    paths = {}
    for name, action in (("idle", IDLE), ("left", LANE_LEFT)):
        kwargs = {"obs_shape": [5, 5], "n_actions": 5, "preferred_action": action}
        (tmp_path / name).mkdir()
        paths[name] = _save_ckpt(tmp_path / name / "checkpoint.pt", make_linear_actor(**kwargs),
                                 "dsmop_torchrl.eval.policies:make_linear_actor", kwargs, env=empty)
    rows = dict(modes.main([str(tmp_path / "idle"), str(paths["left"]), "--episodes", "2", "--level", "low"]))
    idle, left = rows[str(tmp_path / "idle")], rows[str(paths["left"])]
    # IDLE never leaves the ramp lane: it ends in the obstacle that closes the acceleration lane
    assert idle["rates"]["dead_end"] == 1.0 and idle["crash_cost"] == pytest.approx(1.0)
    # LANE_LEFT merges onto the empty main road; on the ramp it is a prohibited action (Eq. 14)
    assert left["rates"]["success"] == 1.0 and left["crash_cost"] == 0.0 and left["action_cost"] > 0
    assert "| 0% | 100% | 0% | 0% | 0% | 1.000 |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        modes.main([str(tmp_path / "nothing")])


def test_failure_modes_splits_the_prohibited_steps_by_rule(tmp_path, capsys):
    """v1 judges prohibited maneuvers by behaviour: always SLOWER crawls on the ramp ("slow"), and
    always LANE_LEFT, which on the ramp moves nowhere and on the acceleration lane is the merge,
    does nothing prohibited; v0 judges the action's label, so LANE_LEFT on the ramp is prohibited."""
    from dsmop_torchrl.eval.policies import LANE_LEFT, SLOWER

    modes = _load_recipe("failure_modes")
    runs = {}
    for name, action, env_id in (("slower", SLOWER, "dsmop/MergeRamp-v1"), ("left", LANE_LEFT, "dsmop/MergeRamp-v1"),
                                 ("left_v0", LANE_LEFT, "dsmop/MergeRamp-v0")):
        shape = [9, 5] if env_id.endswith("v1") else [5, 5]
        kwargs = {"obs_shape": shape, "n_actions": 5, "preferred_action": action}
        (tmp_path / name).mkdir()
        env = {"density": "medium", "config": {"vehicles_count": 0}, "id": env_id}
        runs[name] = str(_save_ckpt(tmp_path / name / "checkpoint.pt", make_linear_actor(**kwargs),
                                    "dsmop_torchrl.eval.policies:make_linear_actor", kwargs, env=env))
    rows = dict(modes.main([*runs.values(), "--episodes", "1", "--level", "low", "--prohibited"]))
    slower, left, left_v0 = (rows[runs[k]] for k in ("slower", "left", "left_v0"))
    assert slower["prohibited"]["ramp: slow"] + slower["prohibited"]["accel lane: slow"] > 0
    assert slower["prohibited"]["ramp: drift"] == 0 == slower["prohibited"]["action label"]
    assert left["rates"]["success"] == 1.0 and sum(left["prohibited"].values()) == 0 == left["action_cost"]
    assert left["episodes_with_prohibited"] == 0
    assert left_v0["prohibited"]["action label"] > 0 and left_v0["rates"]["success"] == 1.0
    assert set(left_v0["prohibited"]) == set(modes.PROHIBITED_KINDS)
    for r in (slower, left_v0):  # every prohibited step costs lambda_c = 1 (the default)
        assert sum(r["prohibited"].values()) == pytest.approx(r["action_cost"]) and r["episodes_with_prohibited"] == 1.0
    assert "The prohibited steps" in capsys.readouterr().out


def test_failure_modes_reads_a_reference_directory_of_an_actor_export():
    """reference/ ships actor.pt only: the README's failure_modes command must run on it."""
    modes = _load_recipe("failure_modes")
    (name, row), = modes.main([str(ROOT / "reference" / "v1" / "dsmop" / "seed0"), "--episodes", "1", "--level", "low"])
    assert row["episodes"] == 1 and sum(row["rates"].values()) == pytest.approx(1.0)


def _write_run(directory, algo, seed, rewards, crashes=None, extra_lines=()):
    directory.mkdir(parents=True)
    with (directory / "metrics.jsonl").open("w") as f:
        for epoch, r in enumerate(rewards):
            rec = {"epoch": epoch, "frames": 100 * (epoch + 1), "algo": algo, "seed": seed,
                   "train/avg_step_reward": r, "train/crash_ratio": (crashes or rewards)[epoch] / 2,
                   "train/episode_cost": 1.0 - r, "train/success_rate": r}
            f.write(json.dumps(rec) + "\n")
        for line in extra_lines:
            f.write(json.dumps(line) + "\n")


def test_plot_curves_grouping_and_png(tmp_path):
    plot = _load_recipe("plot")
    _write_run(tmp_path / "a0", "dsmop", 0, [0.1, 0.2, 0.3],
               extra_lines=[{"epoch": 2, "frames": 300, "eval/low/success_rate": 1.0}])  # merged, not replacing
    _write_run(tmp_path / "a1", "dsmop", 1, [0.3, 0.4, float("nan")])  # NaN: no finished episode
    _write_run(tmp_path / "b0", "ppo_lag", 0, [0.5, 0.5])
    runs = [plot.load_run(tmp_path / d) for d in ("a0", "a1", "b0")]
    groups = plot.group_runs(runs)
    assert list(groups) == ["dsmop", "ppo_lag"] and len(groups["dsmop"]) == 2
    curve = plot.compute_curve(groups["dsmop"], "train/avg_step_reward")
    np.testing.assert_allclose(curve["x"], [0, 1, 2])
    np.testing.assert_allclose(curve["mean"], [0.2, 0.3, 0.3])
    np.testing.assert_allclose(curve["std"], [np.std([0.1, 0.3], ddof=1), np.std([0.2, 0.4], ddof=1), 0.0])
    np.testing.assert_array_equal(curve["n"], [2, 2, 1])
    frames = plot.compute_curve(groups["dsmop"], "train/avg_step_reward", x="frames")
    np.testing.assert_allclose(frames["x"], [100, 200, 300])
    np.testing.assert_allclose(plot.smooth_curve(curve, 2)["mean"], [0.2, 0.25, 0.3])
    by_seed = plot.group_runs(runs, "seed")
    assert sorted(by_seed) == ["0", "1"] and len(by_seed["0"]) == 2

    out = tmp_path / "fig" / "fig2.png"
    curves = plot.main([str(tmp_path / d) for d in ("a0", "a1", "b0")] + ["--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert set(curves) == {"train/avg_step_reward", "train/crash_ratio", "train/episode_cost"}
    np.testing.assert_allclose(curves["train/episode_cost"]["ppo_lag"]["mean"], [0.5, 0.5])
    log_out = tmp_path / "fig" / "log.png"
    plot.main([str(tmp_path / "a0"), "--out", str(log_out), "--log-y", "train/episode_cost"])
    assert log_out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="not panels"):
        plot.plot_fig2(curves, log_out, log_y=["train/nothing"])

    with pytest.raises(FileNotFoundError, match="metrics.jsonl"):
        plot.load_run(tmp_path / "nowhere")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "metrics.jsonl").write_text('{"epoch": 0}\n{oops\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl:2"):
        plot.load_run(tmp_path / "bad")
    (tmp_path / "bad" / "metrics.jsonl").write_text('{"epoch": 0, "train/crash_ratio": 0.5}\n')
    with pytest.raises(ValueError, match="'algo'"):
        plot.group_runs([plot.load_run(tmp_path / "bad" / "metrics.jsonl")])
    (tmp_path / "bad" / "metrics.jsonl").write_text('{"epoch": 0, "algo": "a"}\n{"epoch": 1, "algo": "b"}\n')
    with pytest.raises(ValueError, match="changes within the run"):
        plot.load_run(tmp_path / "bad")
    with pytest.raises(SystemExit):
        plot.main([str(tmp_path / "a0"), "--out", str(out), "--metrics", "train/nothing"])


class _ErraticPolicy:
    """A deterministic function of the observation that changes lanes, brakes and crashes often."""

    def __call__(self):
        return lambda obs: int(np.abs(np.asarray(obs)).sum() * 1000) % 5


@pytest.mark.slow  # 10-18 s each
@pytest.mark.parametrize("env_id", ["dsmop/MergeRamp-v0", "dsmop/MergeRamp-v1"])
def test_batched_evaluation_gives_the_one_at_a_time_records(env_id):
    """envs_per_worker > 1 steps the episodes together with the batched simulator; every record (and so
    every metric) is the one of the one-at-a-time path, with crashes, successes and episodes that take
    a slot's next seed; the expert (bind_env) runs one at a time."""
    kwargs = dict(env_config={}, levels=("low", "high"), episodes=5, return_episodes=True, env_id=env_id)
    for factory in (_ErraticPolicy(), ScriptedMergePolicy()):
        cfg = {} if isinstance(factory, _ErraticPolicy) else {"observation": EMPTY_RAW_OBS["observation"]}
        one = evaluate(factory, **{**kwargs, "env_config": cfg}, envs_per_worker=1)
        for k in (2, 4):
            assert evaluate(factory, **{**kwargs, "env_config": cfg}, envs_per_worker=k) == one, (factory, k)
        outcomes = [(r["success"], r["crashed"]) for level in one["episodes"].values() for r in level]
        if isinstance(factory, _ErraticPolicy):
            assert (False, True) in outcomes  # crashes end episodes early, the slot takes the next seed
        else:
            assert (True, False) in outcomes
    with pytest.raises(ValueError, match="envs_per_worker"):
        evaluate(ConstantPolicy(IDLE), EMPTY, levels=("low",), episodes=1, envs_per_worker=0)


def test_batched_evaluation_refuses_a_privileged_policy():
    from dsmop_torchrl.eval.expert import GapAcceptanceExpert
    from dsmop_torchrl.eval.protocol import make_eval_env, run_episodes_batched

    env = make_eval_env({}, "low", "dsmop/MergeRamp-v1")
    with pytest.raises(ValueError, match="bind_env"):
        run_episodes_batched([env], GapAcceptanceExpert()(), [eval_seed("low", 0)])
    env.close()


def test_failure_modes_crash_details_of_a_policy_that_never_changes_speed(capsys):
    """LANE_LEFT at every decision on v0, high density: it merges at the start of the acceleration lane
    and keeps its initial target speed (25 m/s), so every crash is with a slower main-road vehicle, and
    the detail says where that vehicle was relative to the ego."""
    modes = _load_recipe("failure_modes")
    kwargs = {"obs_shape": [5, 5], "n_actions": 5, "preferred_action": LANE_LEFT}
    with tempfile.TemporaryDirectory() as tmp:
        path = _save_ckpt(Path(tmp) / "checkpoint.pt", make_linear_actor(**kwargs),
                          "dsmop_torchrl.eval.policies:make_linear_actor", kwargs)
        (name, row), = modes.main([str(path), "--episodes", "4", "--level", "high", "--crashes"])
    crashes = row["crashes"]
    assert row["rates"]["vehicle_main_road"] * 4 == len(crashes) > 0
    for c in crashes:
        assert c["ego_target_speed"] == 25.0 and c["other_speed"] < c["ego_speed"]
        assert c["where"] == ("alongside" if abs(c["dx"]) < 5.0 else "ahead" if c["dx"] > 0 else "behind")
        assert c["decisions_since_lane_change"] >= 0
    assert "The crashes with a vehicle (high density)" in capsys.readouterr().out


def test_lateral_lane_counts_lane_changes_not_edges():
    modes = _load_recipe("failure_modes")
    assert modes.lateral_lane(("a", "b", 1)) == modes.lateral_lane(("b", "c", 1)) == modes.lateral_lane(("c", "d", 1))
    assert modes.lateral_lane(("k", "b", 0)) == modes.lateral_lane(("b", "c", 2)) == "ramp"
    assert modes.lateral_lane(("b", "c", 2)) != modes.lateral_lane(("b", "c", 1)) != modes.lateral_lane(("b", "c", 0))


def test_seed_intervals_are_seeded_whatever_the_global_rng_did():
    runs = [{"high": {"success_rate": s}} for s in (0.81, 0.9, 0.74, 0.95, 0.88)]
    estimates = []
    for global_seed in (1, 2):
        np.random.seed(global_seed)
        estimates.append(seed_intervals(runs, metrics=("success_rate",), reps=200))
    assert estimates[0] == estimates[1]
    assert seed_intervals(runs, metrics=("success_rate",), reps=200, seed=1) != estimates[0]
