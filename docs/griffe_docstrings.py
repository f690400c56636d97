"""A griffe extension for the docs site (mkdocs.yml): reads this project's docstrings as written.

Two conventions of the docstrings that griffe's Google-style parser does not know:

* one ``Args:`` entry for several parameters, ``lr, betas: ...``: the entry is split into one entry
  per name (with the same description, or, when that takes more than a line, one that points to
  the first name), so that each name is checked against the signature (a
  renamed parameter still fails ``mkdocs build --strict``) and gets its own row and type;
* ``Example:`` (singular) before a doctest, and doctests outside any such section (a module's): read
  as an ``Examples:`` section, and fenced as Python console code, so that ``x["a"][0]`` is code, not a
  Markdown reference link;
* Sphinx roles, ``:class:`~dsmop_torchrl.objectives.NCRPGUpdater```: shown as code, linked to the
  object's API entry where the site has one (an optional autoref: an unresolved one stays plain
  code, so a role naming TorchRL or a private helper is not an error).

It rewrites only the docstring text griffe parses for the site; the package's docstrings, and so its
doctests and ``help()``, are unchanged.
"""
from __future__ import annotations

import html
import re

from griffe import Extension, Object

#: ``Args:`` and its synonyms, the sections whose entries name parameters
PARAMETER_SECTIONS = re.compile(r"^(\s*)(Args|Arguments|Parameters|Params|Keyword Args|Keyword Arguments|Other Parameters):\s*$")
#: ``a, b, c: description``: two or more plain names, comma-separated, then the colon
JOINED_ENTRY = re.compile(r"^(\s+)(\w+(?:, \w+)+):(.*)$")
#: ``Example:`` alone on its line
EXAMPLE_HEADER = re.compile(r"^(\s*)Example:\s*$")
#: the first line of a doctest
DOCTEST = re.compile(r"^(\s*)>>> ")
#: ``:class:`target``` (also func, meth, mod, attr, data, exc, obj); ``~`` shows the last component only
ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|attr|data|exc|obj):`(~?)([\w.]+)(\(\))?`")
#: ``:math:`x```: the LaTeX source, as code (the site has no math renderer)
MATH = re.compile(r":math:`([^`]+)`")


def split_joined_entries(text: str) -> str:
    """``a, b: desc`` (and its continuation lines) in a parameter section -> ``a: desc`` and ``b: desc``."""
    lines = text.split("\n")
    out: list[str] = []
    section_indent: int | None = None
    i = 0
    while i < len(lines):
        line = lines[i]
        header = PARAMETER_SECTIONS.match(line)
        if header:
            section_indent = len(header.group(1))
            out.append(line)
            i += 1
            continue
        if section_indent is not None and line.strip() and len(line) - len(line.lstrip()) <= section_indent:
            section_indent = None  # dedented back to the section's level: the section ended
        entry = JOINED_ENTRY.match(line) if section_indent is not None else None
        if not entry:
            out.append(line)
            i += 1
            continue
        indent, names, first = entry.group(1), entry.group(2).split(", "), entry.group(3)
        block = [first]
        i += 1
        while i < len(lines) and (not lines[i].strip() or len(lines[i]) - len(lines[i].lstrip()) > len(indent)):
            if not lines[i].strip() and (i + 1 >= len(lines) or len(lines[i + 1]) - len(lines[i + 1].lstrip()) <= len(indent)):
                break  # a blank line followed by a dedent ends the entry
            block.append(lines[i])
            i += 1
        out.append(f"{indent}{names[0]}:{block[0]}")
        out.extend(block[1:])
        # a one-line description is repeated; a longer one is said once, under the first name
        again = block[0] if len(block) == 1 else f" As `{names[0]}`."
        out.extend(f"{indent}{name}:{again}" for name in names[1:])
    return "\n".join(out)


def fence_doctests(text: str) -> str:
    """``Example:`` -> ``Examples:``; a doctest outside an ``Examples:`` section -> a fenced ``pycon`` block."""
    lines = text.split("\n")
    out: list[str] = []
    examples_indent: int | None = None
    i = 0
    while i < len(lines):
        line = lines[i]
        indent = len(line) - len(line.lstrip())
        if line.strip() and examples_indent is not None and indent <= examples_indent:
            examples_indent = None
        header = EXAMPLE_HEADER.match(line)
        if header or line.strip() == "Examples:":
            examples_indent = indent
            out.append(line.replace("Example:", "Examples:") if header else line)
            i += 1
            continue
        doctest = DOCTEST.match(line) if examples_indent is None else None
        if not doctest:
            out.append(line)
            i += 1
            continue
        block = []
        while i < len(lines) and lines[i].strip():
            block.append(lines[i])
            i += 1
        pad = doctest.group(1)
        if out and out[-1].strip():
            out.append("")
        out.extend([f"{pad}```pycon", *block, f"{pad}```"])
    return "\n".join(out)


def _role(match: re.Match) -> str:
    short, target, call = match.group(1), match.group(2), match.group(3) or ""
    title = html.escape((target.rsplit(".", 1)[-1] if short else target) + call)
    return f'<autoref identifier="{html.escape(target)}" optional><code>{title}</code></autoref>'


def render_roles(text: str) -> str:
    """Sphinx roles -> code, an optional cross-reference for the object roles."""
    return MATH.sub(lambda m: f"`{m.group(1)}`", ROLE.sub(_role, text))


class ProjectDocstrings(Extension):
    """Applies :func:`split_joined_entries`, :func:`fence_doctests` and :func:`render_roles` to every docstring griffe loads."""

    def on_instance(self, *, obj: Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = render_roles(fence_doctests(split_joined_entries(obj.docstring.value)))
