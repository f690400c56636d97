"""dsmop_torchrl.checkpoint: plain-data checkpoints, actor exports, checksums, clear errors; the
resume rule (config wins or refuses) and the one owner of the constraint settings."""
import numpy as np
import pytest
import torch

from dsmop_torchrl.checkpoint import (
    ACTOR_FORMAT,
    CHECKPOINT_FORMAT,
    LEGACY_ENV_ID,
    CheckpointError,
    CheckpointPolicy,
    env_config_from_checkpoint,
    env_id_from_checkpoint,
    export_actor,
    load_checkpoint,
    payload_sha256,
    plain_actor_kwargs,
    rng_state,
    save_checkpoint,
    save_run_checkpoint,
    set_rng_state,
)
from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
from dsmop_torchrl.train.checkpoint import KEYS_ADDED_LATER, check_resume_compatible, resume_config_diff

CONFIG = {"algo": "dsmop", "seed": 0, "epochs": 3, "output_dir": "x",
          "env": {"id": "dsmop/MergeRamp-v1", "density": "medium", "config": {"vehicles_count": 3}},
          "reward": {"w_steer": 0.5, "lambda_c": 1.0, "xi": [1.0, 1.0, 1.0], "v_max": 30.0, "flow_scale": 10.0,
                     "crash_penalty": 0.0},
          "model": {"actor_hidden": [8]}, "constraint": {"cost_limit": 0.2, "tolerance": 0.05}}
PLAIN = (str, int, float, bool, type(None), torch.Tensor)


def _actor(discrete=True):
    from torchrl.data import Bounded, OneHot

    from dsmop_torchrl.modules import make_actor

    spec = OneHot(5) if discrete else Bounded(-1.0, 1.0, shape=(2,))
    kwargs = {"obs_shape": (5, 5), "action_spec": spec, "hidden": (8,)}
    torch.manual_seed(0)
    return make_actor(**kwargs), kwargs


def _run_checkpoint(tmp_path, discrete=True, config=CONFIG):
    actor, kwargs = _actor(discrete)
    check = ConstraintCheck(cost_limits=0.2, tolerance=0.05)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    path = save_run_checkpoint(tmp_path / "checkpoint.pt", config, 4, 640, actor, "dsmop_torchrl.modules:make_actor",
                               kwargs, {"actor": actor, "check": check, "optimizer": opt}, logger_run_id=None,
                               actor_path=tmp_path / "actor.pt")
    return path, actor


def _assert_plain(obj, where="ckpt"):
    if isinstance(obj, dict):
        for k, v in obj.items():
            assert isinstance(k, (str, int)), where
            _assert_plain(v, f"{where}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _assert_plain(v, f"{where}[{i}]")
    else:
        assert isinstance(obj, PLAIN), f"{where} is a {type(obj).__name__}"


# -------------------------------------------------------------------------------------- the format
def test_training_checkpoint_and_actor_export_are_plain_data(tmp_path):
    path, actor = _run_checkpoint(tmp_path)
    for name, fmt in (("checkpoint.pt", CHECKPOINT_FORMAT), ("actor.pt", ACTOR_FORMAT)):
        raw = torch.load(tmp_path / name, weights_only=True)  # no allow-list, no full unpickle
        _assert_plain(raw)
        assert raw["format"] == fmt and raw["sha256"] == payload_sha256(raw)
        assert raw["actor_kwargs"] == {"obs_shape": [5, 5], "n_actions": 5, "hidden": [8]}
        assert load_checkpoint(tmp_path / name, trusted=False)["epoch"] == 4
    export = load_checkpoint(tmp_path / "actor.pt", trusted=False)
    # the export records the env it was trained on, its env config and the reward settings
    assert export["env_id"] == "dsmop/MergeRamp-v1" and export["config"]["env"] == CONFIG["env"]
    assert export["env_config"] == {"vehicles_count": 3, "w_steer": 0.5, "lambda_c": 1.0, "xi": [1.0, 1.0, 1.0],
                                    "v_max": 30.0, "flow_scale": 10.0}
    assert export["config"]["reward"] == CONFIG["reward"] and export["discrete"] is True
    assert export["source_sha256"] == load_checkpoint(path)["sha256"]
    assert "state" not in export and "rng" not in export
    assert (tmp_path / "actor.pt").stat().st_size < 100_000
    # the weights-only policy acts as the actor does
    obs = np.random.default_rng(0).normal(size=(5, 5)).astype(np.float32)
    from tensordict import TensorDict

    logits = actor.module[0](TensorDict(observation=torch.as_tensor(obs), batch_size=[]))["logits"]
    assert CheckpointPolicy(tmp_path / "actor.pt", trusted=False)()(obs) == int(torch.argmax(logits))
    assert CheckpointPolicy(tmp_path, trusted=False)()(obs) == int(torch.argmax(logits))  # a dir: its checkpoint.pt


def test_continuous_actor_export(tmp_path):
    _, actor = _run_checkpoint(tmp_path, discrete=False,
                               config={**CONFIG, "env": {"density": "high", "config": {"action": {"type": "ContinuousAction"}}}})
    export = load_checkpoint(tmp_path / "actor.pt", trusted=False)
    assert export["actor_kwargs"]["action_dim"] == 2 and export["discrete"] is False
    assert export["env_id"] == LEGACY_ENV_ID  # a config without env.id: the scenario of that time
    obs = np.ones((5, 5), np.float32)
    action = CheckpointPolicy(tmp_path / "actor.pt", trusted=False)()(obs)
    assert action.shape == (2,) and action.dtype == np.float32


def test_export_of_a_legacy_checkpoint(tmp_path):
    """A dsmop-torchrl/1 file (TensorSpec in actor_kwargs, numpy RNG state) loads only trusted; its
    export loads weights-only, records env v0, and acts identically."""
    actor, kwargs = _actor()
    legacy = tmp_path / "old.pt"
    torch.save({"format": "dsmop-torchrl/1", "algo": "ppo", "config": {"env": {"density": "medium", "config": {}},
                                                                       "reward": {"xi": [1.0, 0.0, 0.0]}, "seed": 0},
                "actor": actor.state_dict(), "actor_builder": "dsmop_torchrl.modules:make_actor",
                "actor_kwargs": kwargs, "epoch": 9, "frames": 99, "rng": {"numpy": np.random.get_state()}}, legacy)
    with pytest.raises(CheckpointError, match="weights-only"):
        load_checkpoint(legacy, trusted=False)
    out = export_actor(legacy, tmp_path / "exported")
    assert out == tmp_path / "exported" / "actor.pt"
    export = load_checkpoint(out, trusted=False)
    assert export["env_id"] == LEGACY_ENV_ID == env_id_from_checkpoint(load_checkpoint(legacy))
    assert export["config"]["env"]["id"] == LEGACY_ENV_ID
    assert export["env_config"] == env_config_from_checkpoint(load_checkpoint(legacy)) == {"xi": [1.0, 0.0, 0.0]}
    obs = np.random.default_rng(1).normal(size=(5, 5)).astype(np.float32)
    assert CheckpointPolicy(out, trusted=False)()(obs) == CheckpointPolicy(legacy)()(obs)


def test_save_refuses_objects_that_are_not_plain_data(tmp_path):
    from torchrl.data import OneHot

    with pytest.raises(TypeError, match="actor_kwargs.action_spec"):
        save_checkpoint(tmp_path / "x.pt", {"algo": "a", "actor_kwargs": {"action_spec": OneHot(5)}})
    assert not (tmp_path / "x.pt").exists()
    assert plain_actor_kwargs({"obs_shape": (5, 5), "action_spec": OneHot(3)}) == {"obs_shape": [5, 5], "n_actions": 3}


def test_rng_state_round_trip():
    state = rng_state()
    a = (torch.rand(3), np.random.rand(3), np.random.normal(), __import__("random").random())
    set_rng_state(state)
    b = (torch.rand(3), np.random.rand(3), np.random.normal(), __import__("random").random())
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2:] == b[2:]


# ---------------------------------------------------------------------------------------- damage
def _flip(data: bytes, pos: int) -> bytes:
    return data[:pos] + bytes([data[pos] ^ 0x01]) + data[pos + 1:]


@pytest.mark.parametrize("name", ["checkpoint.pt", "actor.pt"])
def test_damaged_files_are_refused(tmp_path, name):
    _run_checkpoint(tmp_path)
    path = tmp_path / name
    data = path.read_bytes()
    raw = torch.load(path, weights_only=True)
    weight = raw["actor"]["module.0.module.1.0.weight"].numpy().tobytes()
    positions = {
        "a weight": data.index(weight[:32]) + 17,
        "the stored checksum": data.index(raw["sha256"].encode()) + 5,
        "a config string": data.index(b"medium") + 2,
        "the algo": data.index(b"dsmop") + 1,
    }
    for what, pos in positions.items():
        bad = tmp_path / f"bad_{name}"
        bad.write_bytes(_flip(data, pos))
        with pytest.raises(CheckpointError, match="bad_") as err:
            load_checkpoint(bad, trusted=False)
        assert "checksum mismatch" in str(err.value) or "not a readable" in str(err.value), what
        with pytest.raises(CheckpointError):
            load_checkpoint(bad, trusted=True)  # trusting a file does not skip its checksum
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated.pt"):
        load_checkpoint(truncated)
    # a checksummed format without its checksum
    del raw["sha256"]
    torch.save(raw, tmp_path / "nosum.pt")
    with pytest.raises(CheckpointError, match="checksum"):
        load_checkpoint(tmp_path / "nosum.pt")


def test_text_and_other_files_give_a_clear_error(tmp_path):
    text = tmp_path / "notes.pt"
    text.write_text("epoch 1: loss 0.5\n")
    with pytest.raises(CheckpointError, match="notes.pt: not a torch checkpoint"):
        load_checkpoint(text)
    with pytest.raises(CheckpointError, match="not a torch checkpoint"):
        CheckpointPolicy(text)()
    torch.save([1, 2, 3], tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match="must be a dict"):
        load_checkpoint(tmp_path / "list.pt")
    torch.save({"a": 1}, tmp_path / "dict.pt")
    with pytest.raises(CheckpointError, match="format"):
        load_checkpoint(tmp_path / "dict.pt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="neither checkpoint.pt nor actor.pt"):
        load_checkpoint(tmp_path / "empty")


def test_evaluate_recipe_weights_only_reads_an_export_and_refuses_damage(tmp_path, capsys):
    import importlib.util
    import json
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("recipe_evaluate", Path(__file__).parents[1] / "recipes" / "evaluate.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    run = tmp_path / "run"
    run.mkdir()
    _run_checkpoint(run, config={**CONFIG, "env": {"density": "medium", "config": {"vehicles_count": 0}}})
    (run / "checkpoint.pt").unlink()
    recipe.main([str(run), "--weights-only", "--episodes", "1", "--levels", "low", "--workers", "1",
                 "--out", str(tmp_path / "eval")])
    data = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert data["checkpoint"].endswith("actor.pt") and data["levels"]["low"]["n_episodes"] == 1
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(SystemExit):
        recipe.main([str(tmp_path / "text.pt"), "--weights-only", "--workers", "1"])
    assert "not a torch checkpoint" in capsys.readouterr().err


# -------------------------------------------------------------------------- one owner per setting
def test_constraint_check_state_restores_statistics_not_limits():
    old = ConstraintCheck(cost_limits=0.5, tolerance=0.1)
    old._finished_steps, old._finished_count = 700.0, 7
    new = ConstraintCheck(cost_limits=0.2, tolerance=0.05)
    new.load_state_dict(old.state_dict())
    assert new.limits.tolist() == [0.2] and new.tolerance.tolist() == [0.05]
    assert new.horizon == old.horizon == 100.0
    with pytest.raises(ValueError, match="constraints"):
        ConstraintCheck(cost_limits=[0.2, 0.3]).load_state_dict(old.state_dict())


def test_lagrange_multiplier_state_restores_lambda_not_its_settings():
    old = LagrangeMultiplier(0.5, lr=0.1, betas=(0.0, 0.999))
    for _ in range(3):
        old.update(3.0)
    new = LagrangeMultiplier(0.2, lr=0.01, betas=(0.5, 0.9))
    new.load_state_dict(old.state_dict())
    assert torch.equal(new.value, old.value) and new.num_updates == 3
    assert new.cost_limit.tolist() == [0.2]
    group = new.optimizer.param_groups[0]
    assert group["lr"] == 0.01 and tuple(group["betas"]) == (0.5, 0.9)
    assert new.optimizer.state_dict()["state"][0]["step"] == old.optimizer.state_dict()["state"][0]["step"]


def test_resume_refuses_changed_settings_and_names_them():
    changed = {**CONFIG, "constraint": {"cost_limit": 0.5, "tolerance": 0.05}, "model": {"actor_hidden": [16]},
               "epochs": 10, "output_dir": "elsewhere", "logger": {"backend": "csv"}, "overwrite": False}
    assert set(resume_config_diff(CONFIG, changed)) == {"constraint.cost_limit", "model.actor_hidden"}
    with pytest.raises(ValueError, match="incompatible config") as err:
        check_resume_compatible(CONFIG, changed)
    assert "constraint.cost_limit: checkpoint 0.2 vs now 0.5" in str(err.value)
    assert "model.actor_hidden" in str(err.value) and "epochs" not in str(err.value)
    check_resume_compatible(CONFIG, {**CONFIG, "epochs": 10, "eval": {"episodes": 1}, "progress": False})
    # a key the checkpoint's config lacks counts as a difference
    assert resume_config_diff({k: v for k, v in CONFIG.items() if k != "seed"}, CONFIG) == {"seed": ("<absent>", 0)}


def test_resume_of_a_checkpoint_from_before_a_key_existed():
    """Keys added later (env.id, constraint.window, ...) mean what their absence meant: a v0-era
    checkpoint resumes with env.id=dsmop/MergeRamp-v0 and the single-batch check, and is refused,
    naming env.id, with the v1 default."""
    old = {**CONFIG, "env": {"density": "medium", "config": {"vehicles_count": 3}}}
    now_v0 = {**CONFIG, "env": {**CONFIG["env"], "id": "dsmop/MergeRamp-v0"},
              "constraint": {**CONFIG["constraint"], "window": 1, "z": 0.0},
              "updater": {"entropy_coef": 0.0, "policy_steps": 1, "max_total_kl": None, "reuse_batches": 1}}
    check_resume_compatible(old, now_v0)
    # a checkpoint from before policy_steps / reuse_batches: one step on this epoch's batch
    for key, value in (("policy_steps", 3), ("max_total_kl", 0.01), ("reuse_batches", 4)):
        assert resume_config_diff(old, {**now_v0, "updater": {**now_v0["updater"], key: value}}) == {
            f"updater.{key}": (KEYS_ADDED_LATER[f"updater.{key}"], value)}
    assert resume_config_diff(old, CONFIG) == {"env.id": ("dsmop/MergeRamp-v0", "dsmop/MergeRamp-v1")}
    changed = {**now_v0, "constraint": {**now_v0["constraint"], "window": 5}}
    assert resume_config_diff(old, changed) == {"constraint.window": (1, 5)}

    # a baseline checkpoint from before success_end: its success ended the return
    baseline = {**CONFIG, "algo": "sac_lag"}
    check_resume_compatible(baseline, {**baseline, "success_end": "terminal"})
    assert resume_config_diff(baseline, {**baseline, "success_end": "absorbing"}) == {
        "success_end": ("terminal", "absorbing")}


def test_resume_of_a_checkpoint_from_before_the_per_algorithm_configs():
    """Before the config groups every baseline config carried every algorithm's sections and
    env.config {fast_simulation: true}: a PPO checkpoint of that time resumes under algo/ppo.yaml's
    config (no sac / trpo / lagrangian section, env.config {}), and a real difference is still named."""
    now = {**CONFIG, "algo": "ppo", "env": {**CONFIG["env"], "config": {}}, "ppo": {"lr": 3e-4}}
    old = {**now, "env": {**now["env"], "config": {"fast_simulation": True}}, "sac": {"lr": 1e-3},
           "trpo": {"max_kl": 0.01}, "lagrangian": {"lr": 0.035}}
    check_resume_compatible(old, now)
    assert resume_config_diff(old, {**now, "ppo": {"lr": 1e-3}}) == {"ppo.lr": (3e-4, 1e-3)}
    # an env.config entry differs only where it is not the env's default
    assert resume_config_diff(old, {**now, "env": {**now["env"], "config": {"fast_simulation": False}}}) == {
        "env.config.fast_simulation": ("<absent>", False)}
    # a section the current config has is compared in full: a key only the checkpoint has counts
    assert resume_config_diff({**old, "ppo": {"lr": 3e-4, "epochs": 10}}, now) == {"ppo.epochs": (10, "<absent>")}
