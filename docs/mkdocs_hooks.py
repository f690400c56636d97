"""MkDocs hooks for the docs site (mkdocs.yml ``hooks:``): the docs are written for GitHub's Markdown.

A code block inside a list item is indented by the item's content column plus 4 on GitHub
(CommonMark): 6 spaces under ``- item``, 7 under ``1. item``. Python-Markdown, which MkDocs uses,
puts a list item's content at 4 spaces whatever the marker, so it reads those blocks as text; this
hook indents them to 8 for the site. The files themselves stay as GitHub renders them.
"""
from __future__ import annotations

import re

#: a top-level list item: its marker and the column its content starts at
LIST_ITEM = re.compile(r"^([-*+]|\d+[.)]) +")
FENCE = re.compile(r"^\s*(```|~~~)")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip(" "))


def reindent_list_code_blocks(markdown: str) -> str:
    """Indent a GitHub list item's indented code block (content column + 4, under 8) to 8 spaces."""
    lines = markdown.split("\n")
    out: list[str] = []
    content_column: int | None = None  # of the top-level list item we are in, if any
    in_fence = False
    i = 0
    while i < len(lines):
        line = lines[i]
        if FENCE.match(line):
            in_fence = not in_fence
        if in_fence or not line.strip():
            out.append(line)
            i += 1
            continue
        item = LIST_ITEM.match(line)
        if item:
            content_column = item.end()
        elif _indent(line) == 0:
            content_column = None
        n = _indent(line)
        after_blank = bool(out) and not out[-1].strip()
        if content_column is not None and after_blank and content_column + 4 <= n < 8:
            shift = " " * (8 - n)
            while i < len(lines) and (not lines[i].strip() or _indent(lines[i]) >= n):
                if not lines[i].strip() and (i + 1 >= len(lines) or _indent(lines[i + 1]) < n):
                    break
                out.append(shift + lines[i] if lines[i].strip() else lines[i])
                i += 1
            continue
        out.append(line)
        i += 1
    return "\n".join(out)


def on_page_markdown(markdown: str, **kwargs) -> str:
    return reindent_list_code_blocks(markdown)
