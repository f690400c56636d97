"""The native batched env (``MergeRampBatchEnv``, ``make_merge_env(num_envs=N)``) against the GymEnv
path: the same episodes bit for bit, partial resets, the training loop's data, and its bad inputs."""
import importlib.util
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from torchrl._utils import seed_generator

import dsmop_torchrl.envs as envs
from dsmop_torchrl.envs import make_merge_env
from dsmop_torchrl.envs.batched import MergeRampBatchEnv
from dsmop_torchrl.train.checkpoint import check_resume_compatible
from dsmop_torchrl.train.spec.resolve import resolve_envs_per_worker
from dsmop_torchrl.train.spec.schema import ConfigError
from recipe_helpers import assert_same_metrics, metrics, recipe_config

ROOT = Path(__file__).resolve().parents[1]
V1 = "dsmop/MergeRamp-v1"
_W = torch.randn(45, 5, generator=torch.Generator().manual_seed(0))


def deterministic_policy(td):
    """A fixed function of each episode's own observation, so that an episode's actions do not
    depend on the other episodes of the batch (a sampling policy's would, through the shared RNG)."""
    scores = td["observation"].flatten(-2) @ _W
    td["action"] = torch.nn.functional.one_hot(scores.argmax(-1), 5)
    return td


def continuous_policy(td):
    o = td["observation"]
    td["action"] = torch.stack([torch.tanh(3 * o[..., 0, 3]), torch.tanh(o[..., 1, 2])], -1)
    return td


def assert_same_rollout(a, b):
    """``a`` (one GymEnv episode stream, batch [T]) equals ``b`` (one row of the batched env): the
    same keys, dtypes and values."""
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert a[key].dtype == b[key].dtype, key
        assert torch.equal(a[key], b[key]), key


def test_one_episode_slot_is_the_gym_path():
    old = make_merge_env("high", env_id=V1, seed=3)
    new = make_merge_env("high", env_id=V1, seed=3, num_envs=1)
    assert new.batch_size == torch.Size([1])
    for spec in ("observation_spec", "reward_spec", "done_spec", "action_spec"):
        assert getattr(old, spec) == getattr(new, f"{spec}_unbatched"), spec
    a = old.rollout(250, deterministic_policy, break_when_any_done=False)
    b = new.rollout(250, deterministic_policy, break_when_any_done=False)
    assert int(a["next", "done"].sum()) >= 1  # the episodes ended and were reset inside the rollout
    assert_same_rollout(a, b[0])


def test_each_episode_slot_is_the_gym_env_of_its_seed():
    """Slot i is seeded with the i-th seed of the chain (SerialEnv's rule) and then runs alone."""
    n = 3
    b = make_merge_env("medium", env_id=V1, seed=11, num_envs=n).rollout(160, deterministic_policy,
                                                                           break_when_any_done=False)
    seed = 11
    for i in range(n):
        a = make_merge_env("medium", env_id=V1, seed=seed).rollout(160, deterministic_policy,
                                                                  break_when_any_done=False)
        seed = seed_generator(seed)
        assert_same_rollout(a, b[i])
    assert not torch.equal(b[0]["observation"], b[1]["observation"])  # different seeds, different traffic


def test_continuous_actions_are_the_gym_path():
    config = {"action": {"type": "ContinuousAction"}}
    a = make_merge_env("medium", config=config, env_id=V1, seed=5).rollout(80, continuous_policy,
                                                                           break_when_any_done=False)
    b = make_merge_env("medium", config=config, env_id=V1, seed=5, num_envs=1).rollout(
        80, continuous_policy, break_when_any_done=False)
    assert_same_rollout(a, b[0])


def test_partial_reset_resets_only_the_marked_episodes():
    env = make_merge_env("medium", env_id=V1, seed=0, num_envs=3)
    td = env.reset()
    for _ in range(5):
        td = env.step(deterministic_policy(td))
        td = td["next"].exclude("reward", "objectives", "cost")
    before = td.clone()
    td.set("_reset", torch.tensor([[True], [False], [True]]))
    out = env.reset(td)
    assert out["step_count"].reshape(-1).tolist() == [0, 5, 0]
    assert torch.equal(out["observation"][1], before["observation"][1])
    assert torch.equal(out["episode_reward"][1], before["episode_reward"][1])
    assert float(out["episode_reward"][0].abs().sum()) == 0.0
    # a reset slot starts the next episode of its own stream (its seeded RNG), not a copy of another
    assert not torch.equal(out["observation"][0], before["observation"][0])


def _load_recipe(name):
    spec = importlib.util.spec_from_file_location(f"batched_env_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
@pytest.mark.parametrize("recipe,algo", [("merge_dsmop", "dsmop"), ("merge_baselines", "sac_lag")])
def test_training_on_one_slot_is_training_on_the_gym_path(recipe, algo, tmp_path, monkeypatch):
    """``collector.envs_per_worker=1`` trains on the same data as the GymEnv path:
    every logged metric of 2 epochs is equal (the SAC case covers the replay buffer's flattening). The
    native env runs the batched simulator (``collector.simulator=auto``), the GymEnv path the env's own."""
    module = _load_recipe(recipe)
    runs = []
    for path in ("native", "gym"):
        if path == "gym":
            gym_path = envs.make_merge_env
            monkeypatch.setattr(envs, "make_merge_env", lambda *a, num_envs=None, **k: gym_path(*a, **k))
        cfg = recipe_config(recipe, algo, ["epochs=2", "collector.frames_per_epoch=256", "collector.workers=1",
                                           "collector.envs_per_worker=1", "eval.run=false", "logger.backend=none", "logger.video=false",
                                           "progress=false", f"output_dir={tmp_path / path}"])
        module.train(OmegaConf.create(cfg))
        runs.append(metrics(tmp_path / path))
    assert [[row.pop("collector/batched_simulator") for row in run] for run in runs] == [[1.0, 1.0], [0.0, 0.0]]
    assert_same_metrics(runs[0], runs[1])
    assert_same_metrics(runs[1], runs[0])


def test_a_collector_steps_several_episodes_per_worker():
    from torchrl.collectors import Collector

    collector = Collector(lambda: make_merge_env("high", env_id=V1, num_envs=4), policy=deterministic_policy,
                          frames_per_batch=64, total_frames=-1, reset_at_each_iter=True)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == torch.Size([4, 16])
    assert torch.equal(batch["next", "step_count"][:, :, 0], torch.arange(1, 17).expand(4, 16))  # no episode ended
    assert batch["next", "objectives"].shape == (4, 16, 3)


@pytest.mark.parametrize("bad", [0, -2, "2", 1.5, True])
def test_bad_num_envs(bad):
    with pytest.raises(ValueError, match="num_envs must be a positive integer"):
        MergeRampBatchEnv(bad)


def test_render_mode_needs_the_gym_path():
    with pytest.raises(ValueError, match="render_mode"):
        make_merge_env(num_envs=2, render_mode="rgb_array")


def test_bad_reward_settings_are_refused_by_the_batched_env():
    with pytest.raises(ValueError, match="w_steer"):
        MergeRampBatchEnv(2, reward={"w_steer": float("nan")})


def test_envs_per_worker_config_checks():
    validate = _load_recipe("merge_dsmop").validate

    def check(overrides):
        validate(OmegaConf.create(recipe_config("merge_dsmop", "dsmop", overrides)))

    with pytest.raises(ConfigError, match="collector.envs_per_worker"):
        check(["collector.envs_per_worker=0"])
    with pytest.raises(ConfigError, match=r"collector.frames_per_epoch must be a multiple of .* \(12"):
        check(["collector.envs_per_worker=3", "collector.workers=2", "collector.frames_per_epoch=2048"])
    check(["collector.envs_per_worker=8", "collector.workers=2"])


def test_auto_envs_per_worker_keeps_128_steps_per_slot():
    """The slots keep 128 steps (at most 16 episodes per worker)."""
    for frames in (128, 512, 2048, 3000, 8192, 65536):
        for workers in (1, 2, 3, 8, 16):
            n = resolve_envs_per_worker({"workers": workers, "envs_per_worker": "auto", "frames_per_epoch": frames})
            fits = [m for m in range(1, 17) if frames >= workers * m * 128 and frames % (2 * workers * m) == 0]
            assert n == max(fits, default=1), (frames, workers)
    def resolve(w):
        return resolve_envs_per_worker({"workers": w, "envs_per_worker": "auto", "frames_per_epoch": 2048})
    assert [resolve(w) for w in (1, 2, 4, 8, 16)] == [16, 8, 4, 2, 1]
    assert resolve_envs_per_worker({"workers": 2, "envs_per_worker": 3, "frames_per_epoch": 2048}) == 3


def test_carried_episodes_go_on_across_epochs_and_restart_from_the_seed():
    """Two epochs of T steps are one rollout of 2T steps (the same policy); start_episodes restarts
    every slot from the epoch's seed, as the first epoch started."""
    from recipe_helpers import recipe_config

    from dsmop_torchrl.modules import make_actor
    from dsmop_torchrl.train.loop import env_factory, make_collector, restarts_episodes, start_episodes

    def collect(frames, epochs_to_restart):
        c = recipe_config("merge_dsmop", overrides=["collector.workers=1", "collector.envs_per_worker=2",
                                                     f"collector.frames_per_epoch={frames}"])
        c["reward"]["crash_penalty"] = 0.0
        torch.manual_seed(0)
        make_env, obs_shape, action_spec = env_factory(c)
        actor = make_actor(tuple(obs_shape), action_spec=action_spec, hidden=(16,))
        collector = make_collector(c, make_env, actor)
        batches = []
        try:
            iterator = iter(collector)
            for epoch, restart in enumerate(epochs_to_restart):
                if restart:
                    start_episodes(collector, c, 0)  # seed 0's episodes each time
                batches.append(next(iterator))
        finally:
            collector.shutdown()
        return batches

    long_batch, = collect(256, [True])
    first, carried, restarted = collect(128, [True, False, True])
    keys = ["observation", "action", ("next", "observation"), ("next", "step_count"), ("next", "cost")]
    joined = torch.cat([first.select(*keys), carried.select(*keys)], dim=1)
    for key in keys:
        assert torch.equal(joined[key], long_batch.select(*keys)[key]), key
    assert (carried["step_count"][:, 0] > 1).any()  # an episode went on from the previous epoch
    assert (restarted["step_count"][:, 0] == 0).all()  # every slot starts afresh (StepCounter: 0 at reset)
    for key in keys:
        assert torch.equal(restarted[key], first[key]), key

    c = {"collector": {}, "checkpoint": {"every": 10}}
    assert [e for e in range(25) if restarts_episodes(c, e, 0)] == [0, 10, 20]
    assert [e for e in range(25) if restarts_episodes(c, e, 13)] == [0, 10, 13, 20]  # 0, 10: before the resume


@pytest.mark.parametrize("bad", ["two", 0, -1, 1.5, True, None])
def test_bad_envs_per_worker_names_the_key(bad):
    with pytest.raises(ConfigError, match="collector.envs_per_worker must be"):
        resolve_envs_per_worker({"workers": 1, "envs_per_worker": bad, "frames_per_epoch": 2048})


def test_a_run_logs_what_auto_resolved_to(tmp_path, capsys):
    """512 frames on one worker: auto is 4 slots of 128 steps (the default carries episodes on), the
    batch is [4, 128], and the epoch's metrics say so; slots that long get no note about short slots."""
    module = _load_recipe("merge_dsmop")
    cfg = recipe_config("merge_dsmop", "dsmop", ["epochs=1", "collector.frames_per_epoch=512", "collector.workers=1",
                                                 "eval.run=false", "logger.backend=none", "logger.video=false",
                                                 "progress=false", f"output_dir={tmp_path}"])
    assert cfg["collector"]["envs_per_worker"] == "auto"  # the default
    module.train(OmegaConf.create(cfg))
    (row,) = metrics(tmp_path)
    assert row["collector/workers"] == 1 and row["collector/envs_per_worker"] == 4
    assert row["collector/episodes_restarted"] == 1.0  # a run's first epoch
    assert "steps per episode slot" not in capsys.readouterr().err


def test_resume_keeps_auto_and_refuses_a_change_to_or_from_it():
    """``auto`` is a setting like a count: a checkpoint trained with it resumes with it (the resolved N
    follows ``collector.workers``, which may change on resume); one without the key or with a count is
    refused with ``auto``, naming the key."""
    saved = {"collector": {"workers": 2, "envs_per_worker": "auto", "frames_per_epoch": 2048}}
    check_resume_compatible(saved, {"collector": {**saved["collector"], "workers": 1}})
    for before in ({"workers": 2, "frames_per_epoch": 2048}, {**saved["collector"], "envs_per_worker": 8}):
        with pytest.raises(ValueError, match="collector.envs_per_worker"):
            check_resume_compatible({"collector": before}, saved)


# ------------------------------------------------------------------ the batched simulator (issue 12)
_W_ANY = torch.randn(100, 5, generator=torch.Generator().manual_seed(1))


def any_shape_policy(td):
    """``deterministic_policy`` for any observation size (v0's is 5 x 5)."""
    flat = td["observation"].flatten(-2)
    td["action"] = torch.nn.functional.one_hot((flat @ _W_ANY[: flat.shape[-1]]).argmax(-1), 5)
    return td


@pytest.mark.parametrize("env_id,density,n", [(V1, "high", 4), (V1, "low", 1), ("dsmop/MergeRamp-v0", "medium", 3)])
def test_batched_simulator_rollout_is_the_serial_rollout(env_id, density, n):
    """``simulator="batched"`` (BatchedMergeSim) gives the serial path's rollout bit for bit: every key,
    dtype and value, over episodes that end and are reset inside the rollout."""
    rollouts = []
    for simulator in ("serial", "batched"):
        env = MergeRampBatchEnv(n, density, env_id=env_id, simulator=simulator)
        env.set_seed(7)
        rollouts.append(env.rollout(200, any_shape_policy, break_when_any_done=False))
        assert env.simulator == simulator
    serial, batched = rollouts
    assert int(serial["next", "done"].sum()) >= n  # episodes ended and were reset
    assert_same_rollout(serial, batched)


def test_batched_simulator_partial_resets_are_the_serial_ones():
    outs = []
    for simulator in ("serial", "batched"):
        env = make_merge_env("medium", env_id=V1, seed=0, num_envs=3)
        base = MergeRampBatchEnv(3, "medium", env_id=V1, simulator=simulator)
        env = env.__class__(base, env.transform.clone())
        env.set_seed(0)
        td = env.reset()
        for _ in range(5):
            td = env.step(deterministic_policy(td))
            td = td["next"].exclude("reward", "objectives", "cost")
        td.set("_reset", torch.tensor([[True], [False], [True]]))
        td = env.reset(td)
        outs.append(env.rollout(30, deterministic_policy, tensordict=td, auto_reset=False,
                                break_when_any_done=False))
    assert_same_rollout(outs[0], outs[1])


def test_batched_simulator_refuses_what_it_does_not_reproduce():
    with pytest.raises(ValueError, match="action.type"):
        MergeRampBatchEnv(2, "high", config={"action": {"type": "ContinuousAction"}}, env_id=V1, simulator="batched")
    with pytest.raises(ValueError, match="simulator"):
        MergeRampBatchEnv(2, "high", env_id=V1, simulator="vectorised")


def test_auto_simulator_is_batched_where_supported_and_serial_otherwise():
    assert MergeRampBatchEnv(2, "high", env_id=V1).simulator == "batched"
    continuous = MergeRampBatchEnv(2, "high", config={"action": {"type": "ContinuousAction"}}, env_id=V1)
    assert continuous.simulator == "serial"
    with pytest.raises(ValueError, match="simulator='batched' needs num_envs"):
        make_merge_env("high", env_id=V1, simulator="batched")


@pytest.mark.parametrize("override, message", [
    ("collector.simulator=vectorised", "collector.simulator must be one of"),
    ("collector.simulator=batched +env.config.action.type=ContinuousAction",
     "collector.simulator=batched: the batched simulator supports action.type='DiscreteMetaAction' only"),
])
def test_bad_simulator_settings_name_the_key_before_training(override, message):
    cfg = recipe_config("merge_dsmop", "dsmop", override.split())
    with pytest.raises(ConfigError, match=message):
        _load_recipe("merge_dsmop").validate(OmegaConf.create(cfg))


@pytest.mark.slow
def test_training_with_the_batched_simulator_is_training_with_the_serial_one(tmp_path):
    """The batched simulator is exact, so a run is the same run with either: every logged metric of 2
    epochs of 2 episode slots is equal, and each run logs its simulator."""
    module = _load_recipe("merge_dsmop")
    runs = []
    for simulator in ("serial", "batched"):
        cfg = recipe_config("merge_dsmop", "dsmop", [
            "epochs=2", "collector.frames_per_epoch=512", "collector.workers=1", "collector.envs_per_worker=2",
            f"collector.simulator={simulator}", "eval.run=false", "logger.backend=none", "logger.video=false",
            "progress=false", f"output_dir={tmp_path / simulator}"])
        module.train(OmegaConf.create(cfg))
        runs.append(metrics(tmp_path / simulator))
    assert [row["collector/batched_simulator"] for row in runs[0]] == [0.0, 0.0]
    assert [row["collector/batched_simulator"] for row in runs[1]] == [1.0, 1.0]
    strip = [[{k: v for k, v in row.items() if k != "collector/batched_simulator"} for row in run] for run in runs]
    assert_same_metrics(strip[0], strip[1])
    assert_same_metrics(strip[1], strip[0])
