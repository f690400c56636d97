"""dsmop_torchrl.checkpoint: plain-data checkpoints, actor exports, checksums, clear errors; the
resume rule (config wins or refuses) and the one owner of the constraint settings."""
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from dsmop_torchrl.checkpoint import (
    ACTOR_FORMAT,
    CHECKPOINT_FORMAT,
    CheckpointError,
    env_config_from_checkpoint,
    env_id_from_checkpoint,
    env_spec,
    export_actor,
    load_checkpoint,
    payload_sha256,
    plain_actor_kwargs,
    rng_state,
    save_checkpoint,
    save_run_checkpoint,
    set_rng_state,
)
from dsmop_torchrl.eval.checkpoint_policy import CheckpointPolicy
from dsmop_torchrl.hooks import ConstraintCheck
from dsmop_torchrl.objectives.lagrangian import LagrangeMultiplier
from dsmop_torchrl.train.checkpoint import check_resume_compatible, resume_config_diff, run_env_spec

CONFIG = {"algo": "dsmop", "seed": 0, "epochs": 3, "output_dir": "x",
          "env": {"id": "dsmop/MergeRamp-v1", "density": "medium", "config": {"vehicles_count": 3}},
          "reward": {"w_steer": 0.5, "lambda_c": 1.0, "xi": [1.0, 1.0, 1.0], "v_max": 30.0, "flow_scale": 10.0,
                     "crash_penalty": 0.0},
          "model": {"actor_hidden": [8]}, "constraint": {"cost_limit": 0.2, "tolerance": 0.05}}
PLAIN = (str, int, float, bool, type(None), torch.Tensor)
CONTINUOUS = {"id": "dsmop/MergeRamp-v1", "density": "high", "config": {"action": {"type": "ContinuousAction"}}}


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
    path = save_run_checkpoint(tmp_path / "checkpoint.pt", algo=config["algo"], config=config,
                               env=run_env_spec(config), epoch=4, frames=640, actor=actor,
                               actor_builder="dsmop_torchrl.modules:make_actor", actor_kwargs=kwargs,
                               stateful={"actor": actor, "check": check, "optimizer": opt},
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
        assert load_checkpoint(tmp_path / name)["epoch"] == 4
        # the env spec: the id, the env config with the reward's env settings, the action kind, the observation
        assert raw["env"] == {"id": "dsmop/MergeRamp-v1", "discrete": True, "obs_key": "observation",
                              "config": {"vehicles_count": 3, "w_steer": 0.5, "lambda_c": 1.0, "xi": [1.0, 1.0, 1.0],
                                         "v_max": 30.0, "flow_scale": 10.0}}
        assert raw["config"] == CONFIG  # the run spec, as composed
    export = load_checkpoint(tmp_path / "actor.pt")
    assert env_id_from_checkpoint(export) == "dsmop/MergeRamp-v1"
    assert env_config_from_checkpoint(export) == export["env"]["config"]
    assert export["source_sha256"] == load_checkpoint(path)["sha256"]
    assert "state" not in export and "rng" not in export
    assert (tmp_path / "actor.pt").stat().st_size < 100_000
    # the policy acts as the actor does
    obs = np.random.default_rng(0).normal(size=(5, 5)).astype(np.float32)
    from tensordict import TensorDict

    logits = actor.module[0](TensorDict(observation=torch.as_tensor(obs), batch_size=[]))["logits"]
    assert CheckpointPolicy(tmp_path / "actor.pt")()(obs) == int(torch.argmax(logits))
    assert CheckpointPolicy(tmp_path)()(obs) == int(torch.argmax(logits))  # a dir: its checkpoint.pt
    # an export of the export is the same export
    again = load_checkpoint(export_actor(tmp_path / "actor.pt", tmp_path / "again"))
    assert {k: v for k, v in again.items() if k != "sha256"}.keys() == {k for k in export if k != "sha256"}
    assert again["sha256"] == export["sha256"]


def test_continuous_actor_export(tmp_path):
    _run_checkpoint(tmp_path, discrete=False, config={**CONFIG, "env": CONTINUOUS})
    export = load_checkpoint(tmp_path / "actor.pt")
    assert export["actor_kwargs"]["action_dim"] == 2 and export["env"]["discrete"] is False
    obs = np.ones((5, 5), np.float32)
    action = CheckpointPolicy(tmp_path / "actor.pt")()(obs)
    assert action.shape == (2,) and action.dtype == np.float32
    with pytest.raises(ValueError, match="continuous"):
        CheckpointPolicy(tmp_path / "actor.pt", sampled=True)()


def test_run_env_spec_reads_the_recipe_layout():
    spec = run_env_spec({**CONFIG, "env": {**CONFIG["env"], "config": {"xi": [1.0, 0.0, 0.0]}}})
    assert spec["config"]["xi"] == [1.0, 0.0, 0.0]  # the env config's own value wins over the reward's
    assert spec["config"]["lambda_c"] == 1.0 and "crash_penalty" not in spec["config"]  # not an env key
    assert spec["discrete"] is True  # the env's default action type
    assert run_env_spec({**CONFIG, "env": CONTINUOUS})["discrete"] is False
    with pytest.raises(ValueError, match="action.type"):
        run_env_spec({**CONFIG, "env": {**CONFIG["env"], "config": {"action": {"type": "Teleport"}}}})
    with pytest.raises(ValueError, match="env id must be one of"):
        env_spec("highway-v0", {}, discrete=True)
    with pytest.raises(ValueError, match="discrete must be a bool"):
        env_spec("dsmop/MergeRamp-v1", {}, discrete="yes")


def _old_payload(fmt, actor, kwargs):
    """A file of an older format, as those versions wrote it (loose env entries, the config's layout)."""
    from dsmop_torchrl.checkpoint import plain_actor_kwargs

    payload = {"format": fmt, "algo": "ppo", "epoch": 9, "frames": 99, "config": {"env": {"density": "medium"}},
               "actor": actor.state_dict(), "actor_builder": "dsmop_torchrl.modules:make_actor",
               "actor_kwargs": plain_actor_kwargs(kwargs), "discrete": True, "obs_key": "observation",
               "env_id": "dsmop/MergeRamp-v0", "env_config": {"xi": [1.0, 0.0, 0.0]}, "source_sha256": None}
    payload["sha256"] = payload_sha256(payload)
    return payload


def test_older_formats_are_refused_naming_the_file_its_format_and_the_supported_ones(tmp_path):
    actor, kwargs = _actor()
    for fmt in ("dsmop-torchrl/2", "dsmop-torchrl/actor-1"):
        path = tmp_path / f"{fmt.replace('/', '_')}.pt"
        torch.save(_old_payload(fmt, actor, kwargs), path)
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(path)
        message = str(err.value)
        assert str(path) in message and repr(fmt) in message
        assert repr(CHECKPOINT_FORMAT) in message and repr(ACTOR_FORMAT) in message
        assert "reexport_actors.py" in message
    # the first format held Python objects (a TensorSpec, a numpy RNG state): not even read
    legacy = tmp_path / "old.pt"
    torch.save({"format": "dsmop-torchrl/1", "algo": "ppo", "config": {}, "actor": actor.state_dict(),
                "actor_builder": "dsmop_torchrl.modules:make_actor", "actor_kwargs": kwargs,
                "rng": {"numpy": np.random.get_state()}}, legacy)
    with pytest.raises(CheckpointError, match=r"old.pt: .*weights-only.*not a checkpoint of a supported format"):
        load_checkpoint(legacy)


def test_reexport_turns_an_actor_1_export_into_the_current_format(tmp_path):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "reexport_actors", Path(__file__).parents[1] / "recipes" / "studies" / "reexport_actors.py")
    reexport = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(reexport)
    actor, kwargs = _actor()
    path = tmp_path / "actor.pt"
    old = _old_payload("dsmop-torchrl/actor-1", actor, kwargs)
    torch.save(old, path)
    assert reexport.main([str(path)]) == 0
    new = load_checkpoint(path)
    assert new["format"] == ACTOR_FORMAT
    assert new["env"] == {"id": "dsmop/MergeRamp-v0", "config": {"xi": [1.0, 0.0, 0.0]}, "discrete": True,
                          "obs_key": "observation"}
    assert new["config"] == old["config"] and new["epoch"] == 9 and new["algo"] == "ppo"
    assert all(torch.equal(new["actor"][k], v) for k, v in old["actor"].items())
    obs = np.random.default_rng(1).normal(size=(5, 5)).astype(np.float32)
    from tensordict import TensorDict

    logits = actor.module[0](TensorDict(observation=torch.as_tensor(obs), batch_size=[]))["logits"]
    assert CheckpointPolicy(path)()(obs) == int(torch.argmax(logits))
    assert not reexport.reexport(path)  # already current: left alone
    # a damaged old file is refused, not converted
    damaged = {**old, "epoch": 10}
    torch.save(damaged, tmp_path / "damaged.pt")
    assert reexport.main([str(tmp_path / "damaged.pt")]) == 2
    torch.save(_old_payload("dsmop-torchrl/2", actor, kwargs), tmp_path / "ckpt2.pt")
    assert reexport.main([str(tmp_path / "ckpt2.pt")]) == 2  # a training checkpoint does not convert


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
            load_checkpoint(bad)
        assert "checksum mismatch" in str(err.value) or "not a readable" in str(err.value), what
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


def test_evaluate_recipe_reads_an_export_and_refuses_damage(tmp_path, capsys):
    import importlib.util
    import json
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("recipe_evaluate", Path(__file__).parents[1] / "recipes" / "evaluate.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    run = tmp_path / "run"
    run.mkdir()
    _run_checkpoint(run, config={**CONFIG, "env": {"id": "dsmop/MergeRamp-v0", "density": "medium", "config": {"vehicles_count": 0}}})
    (run / "checkpoint.pt").unlink()
    recipe.main([str(run), "--episodes", "1", "--levels", "low", "--workers", "1",
                 "--out", str(tmp_path / "eval")])
    data = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert data["checkpoint"].endswith("actor.pt") and data["levels"]["low"]["n_episodes"] == 1
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(SystemExit):
        recipe.main([str(tmp_path / "text.pt"), "--workers", "1"])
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


def test_resume_ignores_env_config_entries_equal_to_the_env_default():
    """{} and {fast_simulation: true} build the same env: no difference; anything else is named."""
    now = {**CONFIG, "env": {**CONFIG["env"], "config": {}}}
    check_resume_compatible({**now, "env": {**now["env"], "config": {"fast_simulation": True}}}, now)
    assert resume_config_diff(now, {**now, "env": {**now["env"], "config": {"fast_simulation": False}}}) == {
        "env.config.fast_simulation": ("<absent>", False)}
    # a section is compared in full: a key only the checkpoint has counts, as one only the run has
    assert resume_config_diff({**now, "ppo": {"lr": 3e-4, "epochs": 10}}, {**now, "ppo": {"lr": 3e-4}}) == {
        "ppo.epochs": (10, "<absent>")}
    assert resume_config_diff(now, {**now, "sac": {"lr": 1e-3}}) == {"sac.lr": ("<absent>", 1e-3)}


@pytest.mark.parametrize("mode", ["expert", "aggregate"])
def test_evaluate_recipe_refuses_an_unusable_out_before_evaluating(tmp_path, capsys, mode):
    """--out naming a file, or a directory that cannot be written: exit 2 at once, before any episode
    (it used to fail after the whole evaluation)."""
    import importlib.util
    import time
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("recipe_evaluate", Path(__file__).parents[1] / "recipes" / "evaluate.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    results = Path(__file__).parents[1] / "reference" / "ppo" / "seed0" / "results.json"
    what = ["--expert", "--episodes", "400"] if mode == "expert" else ["--aggregate", str(results)]
    a_file = tmp_path / "results.txt"
    a_file.write_text("x")
    for out, message in ((a_file, "is a file, not a directory"), ("/proc/forbidden", "is not writable")):
        t0 = time.perf_counter()
        with pytest.raises(SystemExit) as exit_info:
            recipe.main([*what, "--workers", "1", "--out", str(out)])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
        assert time.perf_counter() - t0 < 5  # 1200 expert episodes would take minutes


@pytest.mark.parametrize("failure", [
    RuntimeError("[enforce fail at inline_container.cc:603] . unexpected pos 576 vs 470"),  # torch's short write
    OSError(28, "No space left on device"),
])
def test_a_full_disk_says_so_and_leaves_the_previous_checkpoint(tmp_path, monkeypatch, failure):
    from dsmop_torchrl.checkpoint import save_checkpoint

    path = save_checkpoint(tmp_path / "c.pt", {"epoch": 1})
    before = path.read_bytes()

    def full_disk(obj, f, *args, **kwargs):
        Path(f).write_bytes(b"PK partial")
        raise failure

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(OSError, match=rf"no space left on the device of {re.escape(str(tmp_path))} \(\d+ bytes free\) "
                                      r"while writing c.pt; the previous c.pt, if any, is intact") as info:
        save_checkpoint(path, {"epoch": 2})
    assert info.value.errno == 28
    assert path.read_bytes() == before and not (tmp_path / "c.pt.tmp").exists()
    monkeypatch.setattr(torch, "save", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("something else")))
    with pytest.raises(RuntimeError, match="something else"):  # other errors pass as they are
        save_checkpoint(path, {"epoch": 2})
