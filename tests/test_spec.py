"""The run spec (dsmop_torchrl/train/spec/): each key's range comes from its type and bounds written
once in the schema; every key of every algorithm's composed config has a schema entry and every entry
is some algorithm's key; the key-count command and docs/architecture.md agree."""
import dataclasses
import functools
import importlib.util
import math
import re
import shutil
from typing import Literal

import pytest
from recipe_helpers import ROOT

from dsmop_torchrl.train.spec.compose import (
    algorithms,
    config_keys,
    key_counts,
    main,
    recipe_reference,
    uncovered_keys,
)
from dsmop_torchrl.train.spec.resolve import resolve_crash_penalty, resolve_envs_per_worker, resolve_workers
from dsmop_torchrl.train.spec.schema import (
    RUN_SPECS,
    ConfigError,
    check_settings,
    ranges,
    section,
    sections,
    setting,
    settings,
)

CONFIG_DIR = ROOT / "recipes" / "config"
DSMOP_ALGOS = {"dsmop", "dsmop_no_jepa", "dsmop_no_dsrmopo"}
BASELINE_ALGOS = {"ppo", "sac", "ppo_lag", "sac_lag", "crpo", "npg", "ncr_sac"}


@functools.cache
def shipped_algorithms() -> dict:
    return algorithms(CONFIG_DIR)


@functools.cache
def shipped_key_counts() -> dict:
    return {algo: n for algo, (_, n) in key_counts(CONFIG_DIR).items()}


@dataclasses.dataclass
class Toy:
    n: int = setting("a count", low=1)
    x: float = setting("a rate", low=0, high=1, open_high=True)
    flag: bool = setting("a switch")
    mode: Literal["a", "b"] = setting("a mode")
    widths: list[int] = setting("widths", low=1)
    pair: list[float] = setting("a pair", length=2, low=0)
    workers: int | Literal["auto"] = setting("workers", low=1)
    limit: float | None = setting("a bound", low=0, open_low=True)
    name: str = setting("a name")


@dataclasses.dataclass
class Outer:
    seed: int = setting("a seed", low=0)
    toy: Toy = section("always there")
    extra: Toy | None = section("some configs only")


def test_the_kind_of_a_value_comes_from_the_type():
    kinds = {path: (r.kind, r.none_ok, r.auto_ok) for path, r in ranges(Toy).items()}
    assert kinds == {"n": ("int", False, False), "x": ("float", False, False), "flag": ("bool", False, False),
                     "mode": ("choice", False, False), "widths": ("int_list", False, False),
                     "pair": ("float_list", False, False), "workers": ("int", False, True),
                     "limit": ("float", True, False), "name": ("str", False, False)}
    assert settings(Toy)["workers"].type == "int | 'auto'" and settings(Toy)["limit"].type == "float | null"
    assert settings(Toy)["mode"].doc == "a mode"


@pytest.mark.parametrize("key, value, message", [
    ("n", 0, "n must be an integer >= 1, got 0"),
    ("n", 1.5, "n must be an integer >= 1, got 1.5"),
    ("n", True, "n must be an integer >= 1, got True"),  # a bool is not a count
    ("x", 1.0, r"x must be a finite number in \[0, 1\), got 1.0"),
    ("x", math.nan, r"x must be a finite number in \[0, 1\), got nan"),
    ("x", "abc", r"x must be a finite number in \[0, 1\), got 'abc'"),
    ("flag", "yes", "flag must be true or false, got 'yes'"),
    ("mode", "c", r"mode must be one of \['a', 'b'\], got 'c'"),
    ("widths", [4, 0], "widths must be a list of values, each an integer >= 1, got"),
    ("widths", "64", "widths must be a list of values"),
    ("pair", [1.0], "pair must be a list of 2 values, each a finite number >= 0"),
    ("pair", [1.0, math.inf], "pair must be a list of 2 values"),
    ("workers", 0, "workers must be >= 1, got 0"),
    ("workers", "two", "workers must be 'auto' or an integer >= 1, got 'two'"),
    ("limit", 0, r"limit must be a finite number > 0 \(or null\), got 0"),
    ("limit", -math.inf, r"limit must be a finite number > 0 \(or null\), got -inf"),
    ("name", "", "name must be a non-empty string, got ''"),
    ("name", 3, "name must be a non-empty string, got 3"),
])
def test_a_bad_value_names_the_key_the_range_and_the_value(key, value, message):
    with pytest.raises(ConfigError, match=message):
        check_settings({key: value}, Toy)


def test_good_values_pass_and_absent_keys_are_skipped():
    check_settings({"n": 1, "x": 0, "flag": False, "mode": "b", "widths": [], "pair": [0, 2.5], "workers": "auto",
                    "limit": None, "name": "x"}, Toy)
    check_settings({"workers": 3, "limit": 1e-9}, Toy)
    check_settings({}, Toy)


def test_sections_nest_under_their_name():
    assert list(settings(Outer))[:3] == ["seed", "toy.n", "toy.x"] and "extra.name" in settings(Outer)
    assert {name: optional for name, (_, optional, _) in sections(Outer).items()} == {"toy": False, "extra": True}
    with pytest.raises(ConfigError, match=r"extra.x must be a finite number in \[0, 1\)"):
        check_settings({"toy": {"n": 1}, "extra": {"x": 2}}, Outer)
    check_settings({"toy": {"n": 1}, "extra": {"x": 2}}, Outer, prefix="toy.")  # only the toy section


def test_a_type_the_schema_cannot_judge_needs_a_check():
    @dataclasses.dataclass
    class Odd:
        t: tuple = setting("a tuple")

    with pytest.raises(TypeError, match="no kind for the type"):
        settings(Odd)


def test_every_key_has_a_one_line_doc():
    for spec in RUN_SPECS.values():
        for path, s in settings(spec).items():
            assert s.doc and "\n" not in s.doc and len(s.doc) <= 120, path


def test_every_algorithm_file_is_covered_by_its_recipes_schema():
    """A key added to a YAML file without a schema entry fails here, naming it."""
    found = shipped_algorithms()
    assert {a for a, r in found.items() if r == "merge_dsmop"} >= DSMOP_ALGOS
    assert {a for a, r in found.items() if r == "merge_baselines"} >= BASELINE_ALGOS
    for algo, recipe in found.items():
        c = recipe_reference(CONFIG_DIR, recipe, algo)
        assert not uncovered_keys(c, RUN_SPECS[recipe]), (algo, uncovered_keys(c, RUN_SPECS[recipe]))


def test_every_schema_entry_is_a_key_of_some_algorithm():
    """No dead entries: each key of a recipe's run class is in the composed config of one of its algorithms."""
    for recipe, spec in RUN_SPECS.items():
        used = {k for algo, r in shipped_algorithms().items() if r == recipe
                for k in config_keys(recipe_reference(CONFIG_DIR, recipe, algo))}
        assert set(settings(spec)) - used == set(), recipe


def test_an_algo_file_with_dsmops_sections_is_a_dsmop_run(tmp_path):
    """A new algo file (e.g. the paper's own configuration) with DSMOP-Drive's sections is covered by
    merge_dsmop's schema; a key the schema lacks is named."""
    config_dir = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, config_dir)
    text = (CONFIG_DIR / "algo" / "dsmop.yaml").read_text()
    (config_dir / "algo" / "dsmop_variant.yaml").write_text(text.replace("algo: dsmop\n", "algo: dsmop_variant\n"))
    (config_dir / "algo" / "dsmop_extra.yaml").write_text(
        "# @package _global_\ndefaults:\n  - dsmop\n  - _self_\nalgo: dsmop_extra\nupdater:\n  new_knob: 1\n")
    found = algorithms(config_dir)
    assert found["dsmop_variant"] == "merge_dsmop" and found["dsmop_extra"] == "merge_dsmop"
    variant = recipe_reference(config_dir, "merge_dsmop", "dsmop_variant")
    assert uncovered_keys(variant, RUN_SPECS["merge_dsmop"]) == []
    check_settings(variant, RUN_SPECS["merge_dsmop"])
    assert uncovered_keys(recipe_reference(config_dir, "merge_dsmop", "dsmop_extra"), RUN_SPECS["merge_dsmop"]) \
        == ["updater.new_knob"]


def load_recipe(name):
    spec = importlib.util.spec_from_file_location(f"spec_recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name, overrides, message", [
    ("merge_baselines", ["algo=sac", "sac.buffer_size=100", "sac.batch_size=256"],
     r"sac.buffer_size must be >= sac.batch_size \(256\), got 100"),
    ("merge_dsmop", ["reward.xi=[0,0,0]"], r"reward.xi must have a positive sum"),
    ("merge_baselines", ["algo=ncr_sac", "reward.xi=[1,0,1]"], "reward.xi must be positive for algo=ncr_sac"),
    ("merge_dsmop", ["collector.workers=4", "collector.frames_per_epoch=6"],
     r"collector.frames_per_epoch must be >= 2 per worker \(4 workers\)"),
    ("merge_baselines", ["algo=ppo_lag", "lagrangian.method=newton"],
     r"lagrangian.method must be one of \['gradient', 'pid'\], got 'newton'"),
    ("merge_dsmop", ["env.density=[0.9,0.5]"], r"env.density must be a density level .* or a \[lo, hi\] pair"),
    ("merge_dsmop", ["env.density=extreme"], r"env.density: unknown density level 'extreme'"),
    ("merge_dsmop", ["critic.head_rewards=normal"], r"critic.head_rewards must be one of \['raw', 'absorbing'"),
])
def test_the_rules_between_settings_fail_before_training(name, overrides, message):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose(config_name=name, overrides=overrides)
    with pytest.raises(ConfigError, match=message):
        load_recipe(name).validate(cfg)


def test_auto_resolves_and_a_count_is_checked_with_the_schemas_range():
    assert resolve_crash_penalty("auto", constrained=True) == 0.0
    assert resolve_crash_penalty("auto", constrained=False) == 1.0
    assert resolve_crash_penalty(0.5, constrained=False) == 0.5
    assert resolve_workers(3) == 3 and resolve_workers("auto") >= 1
    with pytest.raises(ConfigError, match=r"eval.workers must be in \[1, 1024\], got 0"):
        resolve_workers(0, key="eval.workers")
    with pytest.raises(ConfigError, match=r"collector.envs_per_worker must be 'auto' or an integer in \[1, 65536\], got nan"):
        resolve_envs_per_worker({"workers": 1, "envs_per_worker": math.nan, "frames_per_epoch": 2048})


def test_the_key_count_command_prints_every_algorithms_count(capsys):
    main(["--key-counts"])
    rows = dict(re.findall(r"^\| `(\w+)` \| \w+ \| (\d+) \|$", capsys.readouterr().out, flags=re.M))
    assert {algo: int(n) for algo, n in rows.items()} == shipped_key_counts()
    assert set(rows) == set(shipped_algorithms())
    dsmop = recipe_reference(CONFIG_DIR, "merge_dsmop", "dsmop")
    assert int(rows["dsmop"]) == len(list(config_keys(dsmop))) and "env.config" in config_keys(dsmop)


def test_the_architecture_docs_list_every_algorithms_key_count():
    """docs/architecture.md's table is the command's output; after a config change, rerun
    ``python -m dsmop_torchrl.train.spec.compose --key-counts`` and paste it."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    documented = {algo: int(n) for algo, n in re.findall(r"^\| `(\w+)` \| \w+ \| (\d+) \|$", text, flags=re.M)}
    assert documented == shipped_key_counts()


def test_the_keys_command_prints_each_keys_type_range_and_doc(capsys):
    main(["--keys", "ppo"])
    lines = capsys.readouterr().out.splitlines()
    assert "ppo.clip_epsilon: float — a finite number in (0, 1] — the ratio's clip (1: ratios in [0, 2])" in lines
    assert "collector.workers: int | 'auto' — 'auto' or an integer in [1, 1024] — collector worker processes; auto: one per core" \
        in lines
    assert len(lines) == shipped_key_counts()["ppo"]
