"""The docs site (mkdocs.yml) builds with ``mkdocs build --strict``, offline, and its API reference
shows every TorchRL key the losses and updaters accept. The site's two helpers, the griffe extension
(docs/griffe_docstrings.py) and the hook (docs/mkdocs_hooks.py), are checked on hand-written inputs."""
from __future__ import annotations

import dataclasses
import html
import importlib.util
import os
import re
import subprocess
import sys

import pytest
from recipe_helpers import ROOT


#: any HTTP(S) fetch during the build goes to a closed loopback port and fails: the build is offline
OFFLINE = {"HTTP_PROXY": "http://127.0.0.1:9", "HTTPS_PROXY": "http://127.0.0.1:9", "http_proxy": "http://127.0.0.1:9",
           "https_proxy": "http://127.0.0.1:9", "NO_PROXY": "", "no_proxy": ""}


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"docs_{name}", ROOT / "docs" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1", **OFFLINE})
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    return out


def _section(page: str, anchor: str) -> str:
    """The text of the object whose heading has id ``anchor``, up to the next object's heading."""
    assert f'id="{anchor}"' in page, f"the page has no entry {anchor}"
    start = page.index(f'id="{anchor}"')
    end = page.find('class="doc doc-heading"', start + len(anchor) + 10)
    return html.unescape(re.sub(r"<[^>]+>", " ", page[start:end if end > 0 else None]))


def _accepted_keys_classes():
    from dsmop_torchrl.objectives import CostQValueLoss, JEPALoss, MultiHeadValueLoss, NaturalGradientUpdater, NCRPGUpdater
    from dsmop_torchrl.objectives.multihead_sac import MultiHeadDiscreteSACLoss
    return {"value.MultiHeadValueLoss": MultiHeadValueLoss, "jepa.JEPALoss": JEPALoss,
            "cost_critic.CostQValueLoss": CostQValueLoss,
            "multihead_sac.MultiHeadDiscreteSACLoss": MultiHeadDiscreteSACLoss,
            "ncrpg.NCRPGUpdater": NCRPGUpdater, "trpo.NaturalGradientUpdater": NaturalGradientUpdater}


def test_the_api_reference_lists_every_accepted_key(site):
    page = (site / "api" / "objectives" / "index.html").read_text()
    missing = []
    for path, cls in _accepted_keys_classes().items():
        text = _section(page, f"dsmop_torchrl.objectives.{path}._AcceptedKeys")
        for field in dataclasses.fields(cls._AcceptedKeys):
            if not re.search(rf"\b{field.name}\b", text):
                missing.append(f"{path}: {field.name}")
    from dsmop_torchrl.hooks.constraint import ConstraintKeys
    hooks = _section((site / "api" / "hooks" / "index.html").read_text(), "dsmop_torchrl.hooks.constraint.ConstraintKeys")
    missing += [f"ConstraintKeys: {f.name}" for f in dataclasses.fields(ConstraintKeys) if not re.search(rf"\b{f.name}\b", hooks)]
    assert not missing, "accepted keys missing from the API reference:\n" + "\n".join(missing)
    assert "MultiHeadValueLoss" in (site / "components" / "losses" / "index.html").read_text()


def test_the_site_renders_the_tutorial_and_the_readme_recipes(site):
    tutorial = (site / "tutorials" / "any_env" / "index.html").read_text()
    assert "class HazardRoad" in html.unescape(re.sub(r"<[^>]+>", "", tutorial))  # the source, via snippets
    assert "EnvObjectives" in tutorial  # the docstring, via mkdocstrings
    assert "recipes/merge_dsmop.py" in (site / "recipes" / "index.html").read_text()


def test_joined_argument_entries_split_into_one_per_name():
    ext = _load("griffe_docstrings")
    doc = "Summary.\n\nArgs:\n    a, b: the pair,\n        two lines.\n    c, d, e: one.\n\nNot args, b: kept.\n"
    assert ext.split_joined_entries(doc) == ("Summary.\n\nArgs:\n    a: the pair,\n        two lines.\n    b: As `a`.\n"
                                             "    c: one.\n    d: one.\n    e: one.\n\nNot args, b: kept.\n")


def test_doctests_and_roles_become_markdown():
    ext = _load("griffe_docstrings")
    assert ext.fence_doctests("Text.\n>>> x['a'][0]\n1\n\nMore.") == "Text.\n\n```pycon\n>>> x['a'][0]\n1\n```\n\nMore."
    assert ext.fence_doctests("Example:\n    >>> 1\n    1") == "Examples:\n    >>> 1\n    1"
    assert ext.render_roles(":class:`~a.b.C` and :math:`x^2`") == \
        '<autoref identifier="a.b.C" optional><code>C</code></autoref> and `x^2`'


def test_list_code_blocks_are_indented_for_python_markdown():
    hooks = _load("mkdocs_hooks")
    md = "- item:\n\n      python run.py\n        --flag\n\n  more of the item\n\n    top-level code\n"
    assert hooks.reindent_list_code_blocks(md) == (
        "- item:\n\n        python run.py\n          --flag\n\n  more of the item\n\n    top-level code\n")
    assert hooks.reindent_list_code_blocks("1. item\n\n       cmd\n") == "1. item\n\n        cmd\n"
