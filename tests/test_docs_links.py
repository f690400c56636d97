"""The docs' cross-references resolve. There are two kinds: a relative markdown link
(``[text](path)``) in README.md or docs/ names a file that exists, and a quoted section
(``docs/notebook/v1.md, "NCR-SAC"``) named in the docs, the code or the configs occurs in the file it
names. The notebook (docs/notebook/) is a record of its day, so only its links are checked, not
its quotes."""
import re

from recipe_helpers import ROOT

LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
#: ``docs/<file>.md, "Section"`` or ``docs/<file>.md ("Section"``, across a line break and a comment's ``#``
QUOTE = re.compile(r"(docs/[\w/]+\.md),? \(?\"([^\"]{4,160})\"")


def _flat(text: str) -> str:
    return re.sub(r"\s*\n\s*(?:#\s*)?", " ", text)


def _sources():
    yield ROOT / "README.md"
    yield ROOT / "reference" / "README.md"
    for folder, patterns in (("docs", ("*.md",)), ("dsmop_torchrl", ("*.py",)), ("recipes", ("*.py", "*.yaml")),
                             ("benchmarks", ("*.py",)), ("scripts", ("*.py", "*.sh")), ("tests", ("*.py",))):
        for pattern in patterns:
            yield from sorted((ROOT / folder).rglob(pattern))


def test_relative_markdown_links_name_existing_files():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    broken = [f"{page.relative_to(ROOT)} -> {m.group(1)}" for page in pages
              for m in LINK.finditer(page.read_text()) if not m.group(1).startswith(("http:", "https:", "mailto:"))
              and not (page.parent / m.group(1)).exists()]
    assert not broken, "links to missing files:\n" + "\n".join(broken)


def test_quoted_sections_occur_in_the_file_they_name():
    missing = []
    for source in _sources():
        if source == ROOT / "tests" / "test_docs_links.py" or "notebook" in source.relative_to(ROOT).parts:
            continue
        for m in QUOTE.finditer(_flat(source.read_text())):
            target = ROOT / m.group(1)
            if not target.is_file():
                missing.append(f"{source.relative_to(ROOT)}: {m.group(1)} does not exist")
            elif m.group(2) not in _flat(target.read_text()):
                missing.append(f'{source.relative_to(ROOT)}: "{m.group(2)}" is not in {m.group(1)}')
    assert not missing, "quoted sections not found where they are said to be:\n" + "\n".join(missing)


def test_readme_and_results_page_carry_the_shipped_headline():
    """README's and docs/results.md's headline of Table I is the block that the shipped table.md holds
    (``recipes/grid.py ... --summary-only`` regenerates it): a new trial that changes a cell fails this
    until the pages carry the new numbers."""
    from dsmop_torchrl.grid_tables import HEADLINE_BEGIN, HEADLINE_END

    def block(path):
        text = path.read_text()
        assert HEADLINE_BEGIN in text and HEADLINE_END in text, f"{path.relative_to(ROOT)} has no headline block"
        return text.split(HEADLINE_BEGIN)[1].split(HEADLINE_END)[0]

    shipped = block(ROOT / "reference" / "v1" / "table" / "table.md")
    for page in (ROOT / "README.md", ROOT / "docs" / "results.md"):
        assert block(page) == shipped, f"{page.relative_to(ROOT)}'s headline differs from reference/v1/table/table.md's"
