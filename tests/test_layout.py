"""The house drawn from the imports (scripts/import_graph.py): no circles, no arrow from eval/ into
train/, no study inside the library. Every import counts, function-local ones included."""
import importlib.util
import sys

from recipe_helpers import ROOT

spec = importlib.util.spec_from_file_location("import_graph", ROOT / "scripts" / "import_graph.py")
import_graph = importlib.util.module_from_spec(spec)
sys.modules["import_graph"] = import_graph
spec.loader.exec_module(import_graph)

GRAPH = import_graph.import_graph()

#: one-off studies, which live in recipes/studies/ and not in the library
STUDIES = ("step_effect",)


def test_the_graph_sees_module_level_and_function_local_imports():
    envs = GRAPH["dsmop_torchrl.envs.merge_ramp"]
    assert "dsmop_torchrl.envs.geometry" in envs  # module level
    assert "dsmop_torchrl.envs.fast_road" in envs  # inside MergeRampEnv._make_road
    assert "dsmop_torchrl.rewards" in envs  # ``from dsmop_torchrl import rewards``: the module, not the package
    assert "dsmop_torchrl.envs" in GRAPH["dsmop_torchrl.eval.protocol"]  # a name of the package's __init__


def test_cycle_finding_on_a_small_graph():
    graph = {"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1, "d": 1}, "d": {}, "e": {"d": 1, "e2": 1}, "e2": {"e": 1}}
    assert import_graph.cycles(graph) == [["a", "b", "c"], ["e", "e2"]]
    assert import_graph.cycle_path(graph, ["a", "b", "c"]) == ["a", "b", "c", "a"]
    assert import_graph.layers(graph) == {"a": 1, "b": 1, "c": 1, "d": 0, "e": 1, "e2": 1}
    assert import_graph.cycles({"a": {"b": 1}, "b": {}}) == []


def test_no_import_cycles():
    loops = [f"{' -> '.join(import_graph.cycle_path(GRAPH, c))} (all of {c})" for c in import_graph.cycles(GRAPH)]
    assert not loops, "import cycles (function-local imports count):\n" + "\n".join(loops)


def test_eval_does_not_import_train():
    arrows = [f"{m} -> {t} (line {line})" for m, targets in GRAPH.items() if m.startswith("dsmop_torchrl.eval")
              for t, line in targets.items() if t.startswith("dsmop_torchrl.train")]
    assert not arrows, "eval/ sits below train/ (train's loop evaluates), so eval imports nothing of train:\n" + \
        "\n".join(arrows)


def test_no_study_code_in_the_library():
    files = import_graph.module_files()
    in_library = sorted(m for m in files if m.rpartition(".")[2] in STUDIES)
    assert not in_library, f"one-off studies belong in recipes/studies/, not the library: {in_library}"
    for name in STUDIES:
        assert (ROOT / "recipes" / "studies" / f"{name}.py").is_file(), name
    # and the library never reaches into the recipes, studies, benchmarks or tests
    outside = ("recipes", "studies", "benchmarks", "tests", *STUDIES)
    for module, path in files.items():
        for name, line in import_graph.imported_names(path, module, path.name == "__init__.py"):
            assert name.split(".")[0] not in outside, f"{path.relative_to(ROOT)}:{line} imports {name}"
