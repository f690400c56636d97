"""recipes/merge_dsmop.py end to end: outputs, resume, signals, config errors (tiny budgets)."""
import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from recipe_helpers import ROOT, assert_same_metrics, metrics, run_recipe

from dsmop_torchrl.checkpoint import ACTOR_FORMAT, CHECKPOINT_FORMAT
from dsmop_torchrl.train.checkpoint import run_env_spec

RECIPE = ROOT / "recipes" / "merge_dsmop.py"
TINY = ["epochs=2", "collector.frames_per_epoch=128", "collector.workers=1", "logger.backend=none",
        "logger.video=false", "progress=false", "model.critic_hidden=[64]", "model.latent_dim=32",
        "critic.k_v=2", "eval.run=false"]


def run(args, timeout=300, check=True):
    return run_recipe(RECIPE, args, timeout=timeout, check=check)


@pytest.mark.slow
def test_tiny_run_writes_checkpoint_and_metrics(tmp_path):
    out = tmp_path / "run"
    run([*TINY, f"output_dir={out}", "logger.backend=csv", "logger.video=true",
         "eval.run=true", "eval.episodes=2", "eval.workers=1"])
    rows = metrics(out)
    assert [r["epoch"] for r in rows] == [0, 1, 1] and rows[1]["frames"] == 256
    assert "eval/high/success_rate" in rows[2]  # the final evaluation's summary line
    rows = rows[:2]
    for key in ("train/success_rate", "train/crash_ratio", "train/episode_cost", "train/avg_step_reward",
                "critic/loss_value", "critic/loss_jepa", "policy/kl", "policy/branch", "policy/lambda_0",
                "constraint/j_cost_0", "time/frames_per_s", "time/collect_s", "time/update_s",
                # per epoch (issue 11): the branch share, lambda* per head, the entropy, J's standard error
                "policy/ncr_share", "policy/lambda_eff", "policy/lambda_flow", "policy/lambda_comf",
                "policy/entropy", "constraint/j_se_0", "constraint/j_batch_0", "constraint/n_batch_episodes"):
        assert key in rows[-1], key
    assert rows[-1]["policy/kl"] <= 0.01 + 1e-6
    branches = [r["policy/branch"] for r in rows]
    assert rows[-1]["policy/ncr_share"] == pytest.approx(branches.count(0.0) / len(branches))
    assert 0 < rows[-1]["policy/entropy"] <= math.log(5) + 1e-6  # 5 meta-actions
    for r in rows:  # lambda* where solved (on the simplex), NaN on rectification epochs
        lam = [r[f"policy/lambda_{h}"] for h in ("eff", "flow", "comf")]
        assert all(v != v for v in lam) or (r["policy/branch"] == 0 and sum(lam) == pytest.approx(1.0))
    plot = load_recipe("plot")
    curves = plot.main([str(out), "--panels", "ncrpg", "--out", str(tmp_path / "ncrpg.png")])
    assert set(curves) == {"policy/ncr_share", "policy/lambda_eff", "policy/lambda_flow", "policy/lambda_comf",
                           "policy/entropy"}
    assert (tmp_path / "ncrpg.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)  # plain data, checksummed
    assert ckpt["format"] == CHECKPOINT_FORMAT and ckpt["epoch"] == 1 and ckpt["frames"] == 256
    export = torch.load(out / "actor.pt", weights_only=True)
    assert export["format"] == ACTOR_FORMAT and export["env"] == ckpt["env"] == run_env_spec(ckpt["config"])
    assert ckpt["env"]["id"] == "dsmop/MergeRamp-v1" and ckpt["env"]["discrete"] is True
    assert set(ckpt["state"]) == {"actor", "agent"}  # the agent protocol: the actor, and DSMOPAgent.state_dict()
    # "kept": the batches updater.reuse_batches=4 (the default) keeps, epochs 0 and 1's here
    assert set(ckpt["state"]["agent"]) == {"value_loss", "jepa_loss", "optimizer", "updater", "check", "kept"}
    assert len(ckpt["state"]["agent"]["kept"]) == 2
    assert (out / "eval_episode.gif").stat().st_size > 1000
    assert any((out / "csv").rglob("*.csv"))
    results = json.loads((out / "results.json").read_text())
    assert set(results["levels"]) == {"low", "medium", "high"}
    # the run's own evaluation records what recipes/evaluate.py records
    assert (results["algo"], results["epoch"], results["frames"], results["seed"]) == ("dsmop", 1, 256, 0)
    assert results["env_id"] == "dsmop/MergeRamp-v1" and results["episodes"] == 2
    for level in results["levels"].values():
        assert level["n_episodes"] == 2 and 0.0 <= level["success_rate"] <= 1.0
        assert level["avg_cost"] >= 0 and 0.0 <= level["avg_step_reward"] <= 1.0
    assert "|" in (out / "results.md").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["dsmop_paper", "dsmop_no_jepa", "dsmop_no_dsrmopo"])
def test_the_paper_configuration_and_the_ablations_run(tmp_path, algo):
    out = tmp_path / "run"
    run([*TINY, f"algo={algo}", f"output_dir={out}"])
    rows = metrics(out)
    assert [r["algo"] for r in rows] == [algo, algo]
    if algo == "dsmop_paper":  # the paper's step: this epoch's batch only
        assert "policy/reused_batches" not in rows[-1] and rows[-1]["critic/loss_jepa"] > 0
    elif algo == "dsmop_no_jepa":
        assert rows[-1]["critic/loss_jepa"] == 0.0  # lambda_JEPA = 0: no JEPA term
    else:
        assert "policy/lambda_0" not in rows[-1]  # a plain natural-gradient step, no NCR-PG weights
        assert "policy/ncr_share" not in rows[-1] and 0 < rows[-1]["policy/entropy"] <= math.log(5) + 1e-6


WINDOW_PAPER = ["constraint.window=3", "constraint.z=0.5", "algo=dsmop_paper"]


@pytest.mark.slow
@pytest.mark.parametrize("options", [[], WINDOW_PAPER, ["collector.frames_per_epoch=512"]],
                         ids=["defaults", "window_paper", "auto_two_episode_slots"])
def test_resume_reproduces_uninterrupted_run(tmp_path, options):
    """With a constraint window the check's episode buffer is learned state: resume must restore it.
    512 frames on one worker: envs_per_worker=auto steps 4 episodes together, and resume keeps them.
    checkpoint.every=2: epoch 1 carries epoch 0's episodes on, epoch 2 (where the resume starts) restarts them."""
    full, split = tmp_path / "full", tmp_path / "split"
    every = "checkpoint.every=2"
    run([*TINY, *options, every, "epochs=3", f"output_dir={full}"])
    run([*TINY, *options, every, "epochs=2", f"output_dir={split}"])
    run([*TINY, *options, every, "epochs=3", f"output_dir={split}", f"resume={split}"])
    assert [r["epoch"] for r in metrics(split)] == [0, 1, 2]
    assert [r["collector/episodes_restarted"] for r in metrics(split)] == [1.0, 0.0, 1.0]
    assert_same_metrics(metrics(full), metrics(split))
    if options == WINDOW_PAPER:
        assert metrics(full)[-1]["constraint/n_episodes"] > metrics(full)[-1]["constraint/n_batch_episodes"]
    assert metrics(split)[-1]["collector/envs_per_worker"] == (4 if "collector.frames_per_epoch=512" in options else 1)
    if options == []:  # reuse_batches=4: the resumed epoch's step used the two batches the checkpoint kept
        assert metrics(split)[-1]["policy/reused_batches"] == 2.0
    if options == WINDOW_PAPER:  # the paper's step: this epoch's batch only
        assert "policy/reused_batches" not in metrics(split)[-1]


def start_recipe(args, **popen) -> subprocess.Popen:
    """The recipe in the background (one thread per process), its stderr piped."""
    return subprocess.Popen([sys.executable, str(RECIPE), *args], cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, **popen)


def wait_for_first_epoch(out, timeout: float, poll: float) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and not ((out / "metrics.jsonl").exists() and len(metrics(out)) >= 1):
        time.sleep(poll)


@pytest.mark.slow
def test_sigterm_writes_checkpoint_and_resume_continues(tmp_path):
    out = tmp_path / "run"
    proc = start_recipe([*TINY, "epochs=500", f"output_dir={out}"])
    wait_for_first_epoch(out, timeout=120, poll=0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "resume=" in err
    done = len(metrics(out))
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ckpt["epoch"] == done - 1
    proc = run([*TINY, f"epochs={done + 1}", f"output_dir={out}", f"resume={out}"])
    assert [r["epoch"] for r in metrics(out)] == list(range(done + 1))
    # resumed between the epochs that restart the carried episodes (checkpoint.every=10), it says so
    assert (f"note: resuming at epoch {done}, between the epochs that restart the episodes" in proc.stderr) == bool(done % 10)


@pytest.mark.slow
def test_sigterm_to_the_process_group_checkpoints_without_waiting_for_the_workers(tmp_path):
    """A stop that signals the whole process group (Ctrl-C in a shell, Slurm, Kubernetes) kills the
    collector's workers with the main process. Signalled in its update (a long one: K_v = 150), the
    main process finishes the epoch and checkpoints it at once: it sends no weights to the dead
    workers, whose acknowledgment TorchRL would await 60 s each (WEIGHT_SYNC_TIMEOUT)."""
    out = tmp_path / "run"
    args = ["epochs=500", "collector.workers=2", "collector.frames_per_epoch=512", "critic.k_v=150", "critic.minibatch=64",
            "logger.backend=none", "logger.video=false", "progress=false", "eval.run=false", "threads=1"]
    proc = start_recipe([*args, f"output_dir={out}"], start_new_session=True)
    try:
        wait_for_first_epoch(out, timeout=180, poll=0.1)
        first = metrics(out)[0]
        # into the next epoch's update: past its collection (about as long as epoch 0's), well before its end
        time.sleep(first["time/collect_s"] + 0.25 * first["time/update_s"])
        os.killpg(proc.pid, signal.SIGTERM)
        signalled = time.time()
        _, err = proc.communicate(timeout=300)
    finally:  # a failure above leaves no run behind
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert time.time() - signalled < 30, f"{time.time() - signalled:.0f} s from the signal to the exit"
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    done = len(metrics(out))
    assert done >= 2  # the epoch in its update completed and was logged
    assert torch.load(out / "checkpoint.pt", weights_only=False)["epoch"] == done - 1


@pytest.mark.slow
def test_resume_re_exports_a_stale_actor(tmp_path):
    """A kill between the checkpoint's write and actor.pt's leaves the previous epoch's actor beside the
    new checkpoint: resume re-exports it from the checkpoint (and leaves a current one alone)."""
    from dsmop_torchrl.checkpoint import ACTOR_FORMAT, load_checkpoint, refresh_actor_export, save_checkpoint

    out = tmp_path / "run"
    run([*TINY, "epochs=1", f"output_dir={out}"])
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert not refresh_actor_export(ckpt, out / "actor.pt")  # the run's own export is current
    stale = load_checkpoint(out / "actor.pt")
    stale["source_sha256"], stale["epoch"] = "0" * 64, -1  # what an older checkpoint's export looks like
    save_checkpoint(out / "actor.pt", stale, fmt=ACTOR_FORMAT)
    proc = run([*TINY, "epochs=1", f"output_dir={out}", f"resume={out}"])
    assert "re-exported" in proc.stderr
    # a resume with no epoch left to train collects nothing, so no note on restarted episodes
    assert "note: resuming" not in proc.stderr
    actor = load_checkpoint(out / "actor.pt")
    assert actor["source_sha256"] == ckpt["sha256"] and actor["epoch"] == ckpt["epoch"] == 0
    (out / "actor.pt").unlink()
    assert refresh_actor_export(ckpt, out / "actor.pt") and (out / "actor.pt").is_file()
    proc = run([*TINY, "epochs=1", f"output_dir={out}", f"resume={out}"])
    assert "re-exported" not in proc.stderr


@pytest.mark.slow
@pytest.mark.parametrize("args, message", [
    (["+bogus=1"], "unknown config key 'bogus'"),
    (["+critic.bogus=1"], "unknown config key 'critic.bogus'"),
    (["algo=ppo2"], "Could not find 'algo/ppo2'"),  # Hydra lists the algo files there are
    (["critic.head_rewards=scaled"], "critic.head_rewards"),
    (["updater.policy_steps=2"], "unknown config key 'updater.policy_steps'"),  # a retired lever
    (["+env.config.lanes=3"], "env.config.lanes"),
    (["env.density=extreme"], "density level"),
    (["reward.xi=[1,1]"], "xi"),
    (["collector.workers=0"], "collector.workers"),
    (["threads=0"], "threads must be in [1, 1024], got 0"),
    (["seed=-1"], "seed"),
    (["resume=/nonexistent/ckpt.pt"], "checkpoint not found"),
    (["output_dir=/proc/forbidden"], "not writable"),
])
def test_invalid_config_fails_before_training(tmp_path, args, message):
    args = [*TINY, f"output_dir={tmp_path / 'run'}", *args]
    proc = run(args, timeout=120, check=False)
    assert proc.returncode != 0
    assert message in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "run" / "metrics.jsonl").exists()


@pytest.mark.slow
def test_incompatible_checkpoint_is_refused(tmp_path):
    out = tmp_path / "run"
    run([*TINY, "epochs=1", f"output_dir={out}"])
    proc = run([*TINY, "epochs=2", f"output_dir={out}", f"resume={out}", "model.actor_hidden=[32]"], check=False)
    assert proc.returncode == 2 and "incompatible config" in proc.stderr and "model.actor_hidden" in proc.stderr
    assert [r["epoch"] for r in metrics(out)] == [0]


SHARED_SECTIONS = ("env", "reward", "collector", "constraint", "logger", "eval", "checkpoint")


def test_every_algorithm_shares_the_setting():
    """Table I compares methods on one problem: every algorithm of both recipes composes the same
    shared groups (run, env, reward, collector, model, constraint, logger, eval), and its own file
    (recipes/config/algo/) adds settings without changing a shared one (DSMOP-Drive's constraint
    window and z, which the baselines' check does not have, stay at the single-batch check)."""
    from recipe_helpers import recipe_config

    reference = recipe_config("merge_baselines", "ppo")
    algos = [("merge_dsmop", a) for a in ("dsmop", "dsmop_no_jepa", "dsmop_no_dsrmopo")]
    algos += [("merge_baselines", a) for a in ("ppo", "sac", "ppo_lag", "sac_lag", "crpo", "npg", "ncr_sac")]
    for name, algo in algos:
        c = recipe_config(name, algo)
        assert c["algo"] == algo and c["output_dir"] == f"outputs/{algo}/seed0"
        for key in ("seed", "epochs", "resume", "overwrite", "progress"):
            assert c[key] == reference[key], (algo, key)
        for section in SHARED_SECTIONS:
            extra = set(c[section]) - set(reference[section])
            assert {k: c[section][k] for k in reference[section]} == reference[section], (algo, section)
            assert extra <= ({"window", "z"} if section == "constraint" else set()), (algo, section, extra)
        if "window" in c["constraint"]:
            assert c["constraint"]["window"] == 1 and c["constraint"]["z"] == 0.0
        assert {k: c["model"][k] for k in reference["model"]} == reference["model"], algo


def load_recipe(name="merge_dsmop"):
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def default_config():
    from recipe_helpers import recipe_config

    return recipe_config("merge_dsmop")


@pytest.mark.slow
def test_absorbing_head_rewards_in_the_recipe(tmp_path):
    """critic.head_rewards=absorbing: normalized objectives plus the absorbing end, over the env's horizon."""
    from tensordict import TensorDict

    from dsmop_torchrl import rewards
    from dsmop_torchrl.objectives.shaping import HeadRewards, absorbing_terminal_rewards
    from dsmop_torchrl.train.dsmop import episode_horizon

    c = default_config()
    assert c["critic"]["head_rewards"] == "absorbing" and c["critic"]["reward_scale"] == [1.0] * 4  # the default
    assert episode_horizon(c) == 150  # 30 s at 5 decisions per second
    objectives = torch.tensor([[[20.0, -2.0, -0.1], [25.0, -1.0, 0.0], [10.0, -8.0, -1.0]]])
    flags = {"terminated": [[[False], [True], [True]]], "is_success": [[[False], [True], [False]]]}
    batch = TensorDict({"next": {"objectives": objectives, "step_count": torch.tensor([[[1], [2], [3]]]),
                                 **{k: torch.tensor(v) for k, v in flags.items()}}}, [1, 3])
    HeadRewards("absorbing", v_max=30.0, flow_scale=10.0, w_steer=0.5, horizon=150, gamma=c["critic"]["gamma"])(batch)
    normalized = torch.stack(rewards.normalized_objectives(*objectives.unbind(-1), 30.0, 10.0, 0.5), -1)
    expected = absorbing_terminal_rewards(normalized, batch["next", "terminated"], batch["next", "is_success"],
                                          batch["next", "step_count"], low=[0.0] * 3, high=[1.0] * 3, horizon=150,
                                          gamma=c["critic"]["gamma"])
    torch.testing.assert_close(batch["next", "objectives_absorbing"], expected)
    assert batch["next", "objectives_absorbing"][0, 1, 0] > 50  # the success: 1 per step for 148 steps, discounted
    out = tmp_path / "run"
    run([*TINY, f"output_dir={out}"])
    assert all(r["critic/loss_value"] == r["critic/loss_value"] for r in metrics(out))  # finite, not nan


def test_ncrpg_metrics_share_of_decisions_and_lambda_only_on_ncr_epochs():
    from tensordict import TensorDict

    from dsmop_torchrl.hooks import ConstraintCheck
    from dsmop_torchrl.train.metrics import ncrpg_metrics

    check = ConstraintCheck(cost_limits=1.0, history=4)
    for cost in (0.0, 2.0, 0.0, 0.0, 3.0, 0.0):  # violated in the 2nd and 5th: the last 4 hold 1 violation
        check(TensorDict({"next": {"cost": torch.tensor([[cost]]), "done": torch.tensor([[True]])}}, [1]))
    ncr = TensorDict({"branch": torch.tensor(0), "lambda": torch.tensor([0.2, 0.3, 0.5])}, [])
    out = ncrpg_metrics(ncr, check.history)
    assert out == {"policy/ncr_share": 0.75, "policy/lambda_eff": pytest.approx(0.2),
                   "policy/lambda_flow": pytest.approx(0.3), "policy/lambda_comf": pytest.approx(0.5)}
    rect = TensorDict({"branch": torch.tensor(1), "lambda": torch.zeros(3)}, [])
    assert all(math.isnan(v) for k, v in ncrpg_metrics(rect, []).items())  # no lambda* solved; no history
    skipped = TensorDict({"branch": torch.tensor(0), "lambda": torch.zeros(3)}, [])  # skipped before the QP
    assert all(math.isnan(v) for k, v in ncrpg_metrics(skipped, []).items())
