"""Recipe config validation (dsmop_torchrl/train/spec/): every setting has a schema entry, and a
bad value of any kind is a ConfigError naming the key, raised before any work starts."""
import importlib.util
import math
import re

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from recipe_helpers import ROOT

from dsmop_torchrl.train.spec.compose import check_overrides
from dsmop_torchrl.train.spec.rules import check_run_config
from dsmop_torchrl.train.spec.schema import RUN_SPECS, ConfigError, ranges

CONFIG_DIR = ROOT / "recipes" / "config"
RECIPES = {"merge_dsmop": "dsmop", "merge_baselines": "ppo"}
#: every key either recipe's schema has
SCHEMA_KEYS = {path for spec in RUN_SPECS.values() for path in ranges(spec)}


def load_recipe(name):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def composed(name, overrides=()):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose(config_name=name, overrides=list(overrides))


def validate(name, overrides=()):
    """The recipe's own validate() on the Hydra-composed config (as the command line would give it)."""
    return load_recipe(name).validate(composed(name, overrides))


def leaves(node, prefix=""):
    for key, value in node.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from leaves(value, f"{path}.")
        else:
            yield path, value


def is_numeric_or_bool(value):
    if isinstance(value, (bool, int, float)):
        return True
    return isinstance(value, list) and bool(value) and all(isinstance(v, (int, float)) for v in value)


ALGOS = {"merge_dsmop": ("dsmop", "dsmop_paper", "dsmop_no_jepa", "dsmop_no_dsrmopo"),
         "merge_baselines": ("ppo", "sac", "ppo_lag", "sac_lag", "crpo", "npg", "ncr_sac")}
RUNS = [(name, algo) for name, algos in ALGOS.items() for algo in algos]


def group_file_settings(path):
    """The settings of one config file, as the dotted paths they get in the composed config."""
    node = OmegaConf.to_container(OmegaConf.load(path))
    node = {k: v for k, v in node.items() if k not in ("defaults", "hydra")}
    relative = path.relative_to(CONFIG_DIR)
    is_global = path.read_text().startswith("# @package _global_") or len(relative.parts) == 1
    return dict(leaves(node, "" if is_global else f"{relative.parts[0]}."))


def test_every_setting_of_every_file_has_a_schema_entry():
    files = sorted(CONFIG_DIR.rglob("*.yaml"))
    assert len(files) >= 15, files  # the groups: run, env, reward, ..., one file per algorithm
    found = [(str(path.relative_to(CONFIG_DIR)), setting) for path in files
             for setting in group_file_settings(path) if not setting.startswith("env.config.")]
    missing = [(file, setting) for file, setting in found if setting not in SCHEMA_KEYS]
    assert not missing, f"add these settings to dsmop_torchrl/train/spec/schema.py: {missing}"
    assert len(found) >= 100, found  # every file was read


@pytest.mark.parametrize("name, algo", RUNS)
def test_every_algorithm_config_passes(name, algo):
    c = validate(name, [f"algo={algo}"])
    assert c["algo"] == algo and c["reward"]["crash_penalty"] in (0.0, 1.0)


@pytest.mark.parametrize("name, override, message", [
    ("merge_dsmop", "algo=sac", "algo=sac is a baseline: run it with recipes/merge_baselines.py"),
    ("merge_baselines", "algo=dsmop", "algo=dsmop is DSMOP-Drive: run it with recipes/merge_dsmop.py"),
    ("merge_baselines", "+sac.lr=0.1", "unknown config key 'sac'"),  # algo=ppo has no sac section
    ("merge_dsmop", "+constraint.windw=5", "unknown config key 'constraint.windw'"),
    ("merge_dsmop", "+env.config.time_limt=5", "unknown config key 'env.config.time_limt'"),
    ("merge_dsmop", "algo=dsmop_no_jepa jepa.coef=0.5", "jepa.coef must be 0 for algo=dsmop_no_jepa"),
])
def test_wrong_algorithm_or_key_is_refused(name, override, message):
    with pytest.raises(ConfigError, match=message):
        validate(name, override.split())


def test_an_unknown_algorithm_names_the_files_there_are():
    from hydra.errors import MissingConfigException

    with pytest.raises(MissingConfigException, match=r"Could not find 'algo/sacc'[\s\S]*sac_lag"):
        composed("merge_baselines", ["algo=sacc"])


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_the_shipped_configs_pass(name):
    validate(name)


@pytest.mark.parametrize("name, override, message", [
    # silent before: out-of-range values were accepted
    ("merge_dsmop", "critic.gamma=1.5", r"critic.gamma must be a finite number in \(0, 1\], got 1.5"),
    ("merge_baselines", "critic.gamma=1.5", r"critic.gamma must be a finite number in \(0, 1\], got 1.5"),
    ("merge_dsmop", "critic.lmbda=2", r"critic.lmbda must be a finite number in \[0, 1\], got 2"),
    ("merge_dsmop", "critic.cost_lmbda=1.5", r"critic.cost_lmbda must be a finite number in \[0, 1\] \(or null\), got 1.5"),
    ("merge_dsmop", "critic.max_grad_norm=-1", r"critic.max_grad_norm must be a finite number in \(0, 1000000\], got -1"),
    ("merge_baselines", "ppo.max_grad_norm=-1", r"ppo.max_grad_norm must be a finite number in \(0, 1000000\]"),
    ("merge_baselines", "algo=sac sac.max_grad_norm=0", r"sac.max_grad_norm must be a finite number in \(0, 1000000\]"),
    ("merge_dsmop", "updater.cg_damping=nan", r"updater.cg_damping must be a finite number in \[0, 1000\], got nan"),
    ("merge_baselines", "algo=npg trpo.cg_damping=nan", r"trpo.cg_damping must be a finite number in \[0, 1000\]"),
    ("merge_dsmop", "model.actor_hidden=[0]", r"model.actor_hidden must be a list of values, each an integer in \[1, 65536\]"),
    ("merge_baselines", "model.critic_hidden=[64,-1]", "model.critic_hidden must be a list of values"),
    ("merge_dsmop", "model.latent_dim=0", r"model.latent_dim must be an integer in \[1, 65536\]"),
    ("merge_dsmop", "jepa.tau=1.0", r"jepa.tau must be a finite number in \[0, 1\)"),
    ("merge_dsmop", "critic.reward_scale=[1,1,1]", "critic.reward_scale must be a list of 4 values"),
    ("merge_dsmop", "updater.psi1=inf", r"updater.psi1 must be a finite number in \[0, 1000\]"),
    ("merge_baselines", "algo=sac sac.gamma=1.0", r"sac.gamma must be a finite number in \(0, 1\)"),
    ("merge_baselines", "algo=sac sac.warmup_frames=-5", r"sac.warmup_frames must be an integer in \[0, 1000000000\]"),
    ("merge_baselines", "algo=ppo_lag lagrangian.betas=[0.9,1.0]", "lagrangian.betas must be a list of 2 values"),
    ("merge_baselines", "algo=ppo_lag lagrangian.upper_bound=0", r"lagrangian.upper_bound must be a finite number in \(0, 1000000\] \(or null\)"),
    ("merge_dsmop", "reward.xi=[1,nan,1]", "reward.xi must be a list of 3 values"),
    ("merge_dsmop", "reward.lambda_c=inf", r"reward.lambda_c must be a finite number in \[0, 1000\]"),
    ("merge_dsmop", "seed=1.5", r"seed must be an integer in \[0, 1000\)"),
    ("merge_dsmop", "epochs=0", r"epochs must be an integer in \[1, 1000000\]"),
    ("merge_dsmop", "logger.video=yes", "logger.video must be true or false, got 'yes'"),
    ("merge_dsmop", "logger.backend=mlflow", "logger.backend must be one of"),
    ("merge_dsmop", "updater.reuse_batches=0", r"updater.reuse_batches must be an integer in \[1, 1000\]"),
    ("merge_dsmop", "updater.reuse_batches=1.5", r"updater.reuse_batches must be an integer in \[1, 1000\]"),
    ("merge_dsmop", "constraint.window=0", r"constraint.window must be an integer in \[1, 10000\]"),
    ("merge_dsmop", "constraint.window=2.5", r"constraint.window must be an integer in \[1, 10000\]"),
    ("merge_dsmop", "constraint.z=-1", r"constraint.z must be a finite number in \[0, 100\]"),
    # confusing before: a TypeError escaped validation
    ("merge_dsmop", "constraint.cost_limit=abc", r"constraint.cost_limit must be a finite number in \[0, 1000000\], got 'abc'"),
    ("merge_baselines", "constraint.tolerance=abc", r"constraint.tolerance must be a finite number in \[0, 1000000\], got 'abc'"),
    ("merge_dsmop", "collector.frames_per_epoch=many", r"collector.frames_per_epoch must be an integer in \[2, 10000000\]"),
    ("merge_dsmop", "collector.workers=two", r"collector.workers must be 'auto' or an integer in \[1, 1024\]"),
    # the runs are CPU-only: there is no device setting
    ("merge_dsmop", "+device=cuda", "unknown config key 'device'"),
    # late before: eval.* was checked only after training
    ("merge_dsmop", "eval.workers=0", r"eval.workers must be in \[1, 1024\], got 0"),
    ("merge_baselines", "eval.workers=x", "eval.workers must be 'auto' or an integer"),
    ("merge_dsmop", "eval.episodes=0", r"eval.episodes must be an integer in \[1, 100000\]"),
    ("merge_dsmop", "eval.levels=[low,extreme]", r"eval.levels: unknown density level\(s\) \['extreme'\]"),
    ("merge_dsmop", "eval.levels=[]", "eval.levels must be a non-empty list"),
    ("merge_dsmop", "eval.run=maybe", "eval.run must be true or false"),
    # the env config's values, up front
    ("merge_dsmop", "+env.config.time_limit=-1", "env.config: time_limit must be a positive number"),
    ("merge_dsmop", "+env.config.w_steer=nan", "env.config: w_steer must be finite"),
    ("merge_dsmop", "+env.config.goal_x=nan", "env.config: goal_x must be finite, got nan"),
    ("merge_baselines", "+env.config.goal_x=1e30", r"env.config: goal_x must be a number in \(0, 460\]"),
    ("merge_dsmop", "+env.config.time_limit=1e30", r"env.config: time_limit must be a positive number of seconds \(at most 3600\)"),
    # fails after training before: the evaluation seeds' layout holds 100000 episodes per level
    ("merge_dsmop", "eval.episodes=100001", r"eval.episodes must be an integer in \[1, 100000\], got 100001"),
])
def test_bad_setting_is_a_config_error_naming_it(name, override, message):
    with pytest.raises(ConfigError, match=message) as info:
        validate(name, override.split())
    assert isinstance(info.value, ValueError)
    if override.startswith("eval.workers"):
        assert "collector.workers" not in str(info.value)


@pytest.mark.parametrize("name, algo", RUNS)
def test_no_type_error_escapes_for_any_ranged_setting(name, algo):
    """Every setting of the table, given a string (or a number where a string is due), is a ConfigError."""
    from recipe_helpers import recipe_config

    ref = recipe_config(name, algo)
    base = recipe_config(name, algo)
    if base["reward"]["crash_penalty"] == "auto":
        base["reward"]["crash_penalty"] = 1.0
    checked = 0
    RANGES = ranges(RUN_SPECS[name])
    for path in RANGES:
        section, _, key = path.rpartition(".")
        node = base
        for part in filter(None, section.split(".")):
            node = node.get(part, {})
        if key not in node:
            continue
        for bad in ("abc", math.nan, [1, "x"], 7 if RANGES[path].kind == "choice" else "abc"):
            c = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
            target = c
            for part in filter(None, section.split(".")):
                target[part] = dict(target[part])
                target = target[part]
            target[key] = bad
            if RANGES[path].accepts(bad):
                continue
            with pytest.raises(ConfigError, match=path.replace(".", r"\.")):
                check_run_config(c, ref, (algo,), RUN_SPECS[name])
        checked += 1
    assert checked >= 20


@pytest.mark.parametrize("name, overrides, message", [
    ("merge_dsmop", ["updater.reuse_batchs=3"],
     r"unknown config key 'updater.reuse_batchs' \(did you mean 'updater.reuse_batches'\?\); valid keys here: .*max_kl"),
    ("merge_dsmop", ["algo=dsmop_no_jepa", "jepa.cooef=1"], r"'jepa.cooef' \(did you mean 'jepa.coef'\?\)"),
    ("merge_dsmop", ["updatr.max_kl=0.1"], r"'updatr.max_kl' \(did you mean 'updater'\?\); valid keys at the top"),
    ("merge_dsmop", ["seed.x=1"], r"'seed.x': 'seed' is a value, not a section"),
    ("merge_dsmop", ["eval=3"], r"eval=3: Config group override must be a string or a list"),
    ("merge_dsmop", ["updatr.max_kl=0.1", "eval=3"], r"^eval=3: Config group override"),  # not the other bad one
    ("merge_baselines", ["algo=ppo", "ppo.lrr=3"], r"'ppo.lrr' \(did you mean 'ppo.lr'\?\)"),
    ("merge_baselines", ["algo=ppo", "sac.lr=3"], r"unknown config key 'sac.lr'; valid keys at the top"),  # ppo has no sac
])
def test_an_unknown_command_line_key_is_named_with_the_closest_valid_ones(name, overrides, message):
    """check_overrides (the recipes' first step): before Hydra's 'Key ... is not in struct'."""
    with pytest.raises(ConfigError, match=message):
        check_overrides(CONFIG_DIR, name, overrides)
    check_overrides(CONFIG_DIR, name, ["updater.reuse_batches=2" if name == "merge_dsmop" else "ppo.lr=3", "-m", "--cfg"])
    check_overrides(CONFIG_DIR, name, ["+foo=1"])  # added on purpose: the run's unknown-key check decides


def test_a_section_set_to_a_value_is_refused_naming_its_keys():
    """updater=x replaced the section by a string and crashed with a TypeError in the range checks."""
    with pytest.raises(ConfigError, match=r"updater is a section of settings \(cg_damping, .*\), got 'x'"):
        validate("merge_dsmop", ["updater=x"])


@pytest.mark.slow
def test_the_recipe_exits_2_with_the_suggestion(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "merge_dsmop.py"), "updater.reuse_batchs=3",
                           f"output_dir={tmp_path}/run"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "error: unknown config key 'updater.reuse_batchs' (did you mean 'updater.reuse_batches'?)" in proc.stderr
    assert not (tmp_path / "run").exists()


#: the values no numeric setting may take: absurd, not a number, infinite
ABSURD = (1e30, math.nan, math.inf, -math.inf)


def _numeric_keys(spec, c):
    """The numeric keys of the composed config ``c`` (the --keys listing's int / float / list ones)
    and env.density's [lo, hi] form."""
    from dsmop_torchrl.train.spec.compose import config_keys

    known = ranges(spec)
    return [k for k in config_keys(c) if known[k].kind in ("int", "float", "int_list", "float_list")
            or k == "env.density"]


def _with(c, key, value):
    import copy

    out = copy.deepcopy(c)
    *parents, leaf = key.split(".")
    node = out
    for part in parents:
        node = node[part]
    if key == "env.density":
        node[leaf] = [0.5, value]
    elif isinstance(node[leaf], list):
        node[leaf] = [value, *node[leaf][1:]] if node[leaf] else [value]
    else:
        node[leaf] = value
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name, algo", RUNS)
def test_an_absurd_or_non_finite_value_of_any_numeric_key_is_refused_naming_it(name, algo, monkeypatch):
    """Every numeric key of every algorithm's composed config (``python -m
    dsmop_torchrl.train.spec.compose --keys ALGO``) at 1e30, nan, inf and -inf: the recipe's
    validate() (what a run calls before any work) refuses each, naming the key. An integer key gets
    10**30 for 1e30 (a float there is refused for its type already)."""
    from dsmop_torchrl.train.spec import compose as spec_compose

    recipe = load_recipe(name)
    reference = spec_compose.recipe_reference(CONFIG_DIR, name, algo)
    monkeypatch.setattr(recipe, "recipe_reference", lambda *args: reference)  # composed once, not per value
    base = OmegaConf.to_container(composed(name, [f"algo={algo}"]), resolve=True)
    recipe.validate(OmegaConf.create(base))  # the default passes
    keys = _numeric_keys(RUN_SPECS[name], base)
    assert len(keys) >= 30, keys  # not a vacuous sweep
    known = ranges(RUN_SPECS[name])
    for key in keys:
        for value in ABSURD:
            if value == 1e30 and known[key].kind.startswith("int"):
                value = 10**30
            with pytest.raises(ConfigError, match=rf"^{re.escape(key)}\b"):
                recipe.validate(OmegaConf.create(_with(base, key, value)))
