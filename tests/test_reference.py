"""The shipped reference results (reference/): actor-only exports that load weights-only, carry a
valid checksum and the env they were trained on, agree with their results.json, and act as recorded.

The full check (each actor's 400 x 3 evaluation against its results.json) takes 1-5 min per run:
``python scripts/check_references.py`` (reference/README.md has its latest outcome). Here, each actor replays the first evaluation episode of every density level
and must match tests/data/reference_episodes.json exactly: records of those episodes played by the
runs' training checkpoints, before they left git. A grid trial or a matched pair (reference/v1/table,
reference/v1/peer) has no entry there: its results.json's ``per_episode`` record, written by the
training run's own evaluation, gives that episode's outcome, cost and step utility instead.
"""
import json
from pathlib import Path

import pytest
import torch

from dsmop_torchrl.checkpoint import (
    ACTOR_FORMAT,
    env_config_from_checkpoint,
    env_id_from_checkpoint,
    load_checkpoint,
    payload_sha256,
)
from dsmop_torchrl.eval.checkpoint_policy import CheckpointPolicy
from dsmop_torchrl.eval.protocol import LEVEL_ORDER, eval_seed, make_eval_env, run_episode

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "reference"
EPISODES = json.loads((ROOT / "tests" / "data" / "reference_episodes.json").read_text())
RUNS = sorted(str(p.parent.relative_to(REFERENCE)) for p in REFERENCE.rglob("actor.pt"))
NOT_EVALUATED = {"archive/dsmop_limit0.5_stocksim_seed0"}  # run A: stopped at epoch 102, never evaluated
#: the folders of shipped grid trials and matched pairs, whose results.json records every episode
PER_EPISODE_FOLDERS = ("v1/table/", "v1/peer/")


def _env_id(run: str) -> str:
    """reference/v1/...: runs on the calibrated scenario; the others ran on v0."""
    return "dsmop/MergeRamp-v1" if run.startswith("v1/") else "dsmop/MergeRamp-v0"


def _same_record(record: dict, recorded: dict) -> bool:
    """Discrete outcomes exactly, floats to 1e-9 relative: the property relied on is that the actor
    acts as recorded, not that another CPU rounds the last bit alike (numpy's dot paths differ)."""
    if record.keys() != recorded.keys():
        return False
    for key, value in record.items():
        other = recorded[key]
        if isinstance(value, float) and isinstance(other, float):
            if value != pytest.approx(other, rel=1e-9, abs=1e-12):
                return False
        elif value != other:
            return False
    return True


def test_every_reference_is_listed():
    trials = {run for run in RUNS if run.startswith(PER_EPISODE_FOLDERS)}
    assert len(RUNS) - len(trials) >= 12 and set(RUNS) - trials == set(EPISODES)
    assert not list(REFERENCE.rglob("checkpoint.pt"))  # actors only
    for run in RUNS:
        assert (REFERENCE / run / "metrics.jsonl").is_file(), run
        assert (REFERENCE / run / "results.json").is_file() == (run not in NOT_EVALUATED), run


@pytest.mark.parametrize("run", RUNS)
def test_reference_actor_loads_weights_only_and_matches_its_results(run):
    path = REFERENCE / run / "actor.pt"
    assert path.stat().st_size < 64 * 1024
    raw = torch.load(path, weights_only=True)  # plain data: no allow-list, no full unpickle
    assert raw["format"] == ACTOR_FORMAT and raw["sha256"] == payload_sha256(raw)
    ckpt = load_checkpoint(path)
    assert env_id_from_checkpoint(ckpt) == _env_id(run) == ckpt["config"]["env"]["id"]  # the env spec and the run's
    assert ckpt["env"]["discrete"] is True and ckpt["env"]["obs_key"] == "observation"
    rows = [json.loads(line) for line in (REFERENCE / run / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["epoch"] == 0 and rows[-1]["algo"] == ckpt["algo"]
    if run in NOT_EVALUATED:
        return
    results = json.loads((REFERENCE / run / "results.json").read_text())
    assert results["algo"] == ckpt["algo"] and results["epoch"] == ckpt["epoch"] == ckpt["config"]["epochs"] - 1
    assert results["frames"] == ckpt["frames"] and results["seed"] == ckpt["config"]["seed"]
    # evaluated on the env config it was trained with (utility settings of its reward config included)
    assert env_config_from_checkpoint(ckpt) == results["env_config"]
    assert results["episodes"] == 400 and set(results["levels"]) == set(LEVEL_ORDER)


@pytest.mark.parametrize("run", RUNS)
def test_reference_actor_replays_its_recorded_episodes(run):
    path = REFERENCE / run / "actor.pt"
    ckpt = load_checkpoint(path)
    policy = CheckpointPolicy(path)()
    for level in LEVEL_ORDER:
        env = make_eval_env(env_config_from_checkpoint(ckpt), level, env_id_from_checkpoint(ckpt))
        try:
            record = run_episode(env, policy, eval_seed(level, 0))
        finally:
            env.close()
        if run.startswith(PER_EPISODE_FOLDERS):
            recorded = json.loads((REFERENCE / run / "results.json").read_text())["per_episode"][level]
            assert recorded["first_seed"] == eval_seed(level, 0), (run, level)
            assert record["success"] == (recorded["success"][0] == "1"), (run, level)
            assert record["crashed"] == (recorded["crashed"][0] == "1"), (run, level)
            assert record["cost"] == pytest.approx(recorded["cost"][0], rel=1e-9, abs=1e-12), (run, level)
            assert record["step_reward"] == pytest.approx(recorded["step_reward"][0], rel=1e-9, abs=1e-12), (run, level)
        else:
            assert _same_record(json.loads(json.dumps(record)), EPISODES[run][level]), (run, level)
