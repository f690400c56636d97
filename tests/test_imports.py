"""The subpackages import on their own, and the transforms do not pull in the env (no import loop)."""
from __future__ import annotations

import subprocess
import sys

import pytest

SUBPACKAGES = ["dsmop_torchrl.info", "dsmop_torchrl.rewards", "dsmop_torchrl.transforms", "dsmop_torchrl.envs",
               "dsmop_torchrl.objectives", "dsmop_torchrl.hooks", "dsmop_torchrl.eval", "dsmop_torchrl.checkpoint",
               "dsmop_torchrl.train"]


def _modules_after_import(name: str) -> set[str]:
    code = f"import sys, {name}; print('\\n'.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return set(out.split())


@pytest.mark.slow
@pytest.mark.parametrize("name", SUBPACKAGES)
def test_subpackage_imports_alone(name):
    assert name in _modules_after_import(name)


def test_transforms_do_not_import_the_env():
    """envs imports the transforms (inside make_merge_env); the transforms must not import envs back
    (they share only dsmop_torchrl.info and dsmop_torchrl.rewards).  Checked on the import statements,
    since the package's __init__ registers the env ids and so loads envs whatever is imported."""
    import ast
    from pathlib import Path

    import dsmop_torchrl.transforms as transforms

    for path in Path(transforms.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else (
                [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            for name in names:
                assert not name.startswith(("dsmop_torchrl.envs", "highway_env")), f"{path.name} imports {name}"
