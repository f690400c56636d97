"""The graph of imports between dsmop_torchrl's modules, drawn from the source with ``ast``.

    python scripts/import_graph.py             # cycles, layers (bottom first), the longest chain
    python scripts/import_graph.py --packages  # the arrows between subpackages (envs -> keys, ...)

Every ``import`` counts, module-level or inside a function: a function-local import hides a cycle from
the interpreter, not from the design. An edge goes to the module an import names (``from
dsmop_torchrl.envs import merge_ramp`` -> ``dsmop_torchrl.envs.merge_ramp``; ``from dsmop_torchrl.envs
import make_merge_env`` -> ``dsmop_torchrl.envs``, the package's ``__init__``); the parent packages
that Python runs first are not counted as edges, or every ``__init__`` that re-exports a submodule
would close a loop with it. tests/test_layout.py asserts the rules on this graph.
"""
from __future__ import annotations

import argparse
import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "dsmop_torchrl"


def module_files(root: Path = ROOT, package: str = PACKAGE) -> dict[str, Path]:
    """Dotted module name -> source file, for every module of ``package`` under ``root``."""
    files = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        files[".".join(parts)] = path
    return files


def imported_names(path: Path, module: str, is_package: bool) -> list[tuple[str, int]]:
    """The absolute dotted names ``path`` imports (``from A import B`` gives ``A.B``; resolving whether
    that is a module or a name in ``A`` is :func:`import_graph`'s), with their line numbers."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = module.split(".") if is_package else module.split(".")[:-1]
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = here[: len(here) - node.level + 1] if node.level else []
            if node.level and node.level - 1 > len(here):
                raise ValueError(f"{path}:{node.lineno}: relative import above the package")
            start = ".".join(base + ([node.module] if node.module else []))
            names += [(f"{start}.{alias.name}" if alias.name != "*" else start, node.lineno)
                      for alias in node.names]
    return names


def import_graph(root: Path = ROOT, package: str = PACKAGE) -> dict[str, dict[str, int]]:
    """Module -> {imported module of the package: first line of the import}; every module is a key."""
    files = module_files(root, package)
    graph: dict[str, dict[str, int]] = {m: {} for m in files}
    for module, path in files.items():
        for name, line in imported_names(path, module, path.name == "__init__.py"):
            if name != package and not name.startswith(package + "."):
                continue
            target = name
            while target not in files:  # ``from A import f``: the edge goes to A
                target = target.rpartition(".")[0]
            if target != module:
                graph[module].setdefault(target, line)
    return graph


def cycles(graph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, on_stack, stack, found = {}, {}, set(), [], []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def cycle_path(graph, component) -> list[str]:
    """One shortest loop through a cycle's first module, for a readable message: a -> b -> ... -> a."""
    members, start = set(component), component[0]
    previous, frontier = {start: None}, [start]
    while frontier:  # breadth-first inside the component until a module imports start back
        for v in frontier:
            if start in graph[v]:
                walk = [v]
                while previous[walk[-1]] is not None:
                    walk.append(previous[walk[-1]])
                return walk[::-1] + [start]
        nxt = []
        for v in frontier:
            for w in sorted(graph[v]):
                if w in members and w not in previous:
                    previous[w] = v
                    nxt.append(w)
        frontier = nxt
    raise ValueError(f"{component} is not a cycle")


def _condensed(graph):
    """Each module's component (a cycle's modules share one) and the component graph, a DAG."""
    component_of = {v: (v,) for v in graph}
    for component in cycles(graph):
        for v in component:
            component_of[v] = tuple(component)
    dag = defaultdict(set)
    for v, targets in graph.items():
        dag[component_of[v]]  # every component is a key
        for w in targets:
            if component_of[w] != component_of[v]:
                dag[component_of[v]].add(component_of[w])
    return component_of, dag


def _heights(dag):
    height = {}

    def visit(c):
        if c not in height:
            height[c] = 1 + max((visit(d) for d in dag[c]), default=-1)
        return height[c]

    for c in dag:
        visit(c)
    return height


def layers(graph) -> dict[str, int]:
    """Module -> layer: 0 imports no module of the package, else one more than the highest layer it
    imports (a cycle's modules share a layer)."""
    component_of, dag = _condensed(graph)
    height = _heights(dag)
    return {v: height[component_of[v]] for v in graph}


def longest_chain(graph) -> list[tuple[str, ...]]:
    """The longest chain of imports, top first: each link a module, or a cycle's modules together
    (the condensed graph's longest path)."""
    _, dag = _condensed(graph)
    height = _heights(dag)
    chain = [max(dag, key=lambda c: (height[c], c))]
    while height[chain[-1]] > 0:
        chain.append(min(d for d in dag[chain[-1]] if height[d] == height[chain[-1]] - 1))
    return chain


def package_arrows(graph, package: str = PACKAGE) -> dict[str, set[str]]:
    """Subpackage (or top-level module) -> the others it imports, e.g. ``eval -> {envs, keys, ...}``."""
    def part(module):
        pieces = module.split(".")
        return pieces[1] if len(pieces) > 1 else "(root)"

    arrows = defaultdict(set)
    for v, targets in graph.items():
        arrows[part(v)]
        for w in targets:
            if part(w) != part(v):
                arrows[part(v)].add(part(w))
    return dict(arrows)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--packages", action="store_true", help="print the arrows between subpackages")
    parser.add_argument("--root", type=Path, default=ROOT, help="the checkout to read (default: this one)")
    args = parser.parse_args(argv)
    graph = import_graph(args.root)

    def short(module):
        return module.removeprefix(PACKAGE + ".") or PACKAGE

    if args.packages:
        for part, targets in sorted(package_arrows(graph).items()):
            print(f"{part:>12} -> {', '.join(sorted(targets)) or '-'}")
        return
    found = cycles(graph)
    print(f"{len(graph)} modules, {sum(map(len, graph.values()))} imports, {len(found)} cycles")
    for component in found:
        path = cycle_path(graph, component)
        rest = sorted(set(component) - set(path))
        print("  cycle: " + " -> ".join(map(short, path)) + (f" (and {', '.join(map(short, rest))})" if rest else ""))
    layer = layers(graph)
    print("layers (0 imports nothing of the package):")
    for n in range(max(layer.values()) + 1):
        print(f"  {n:2d}: " + ", ".join(sorted(short(v) for v in graph if layer[v] == n)))
    chain = longest_chain(graph)
    links = [short(c[0]) if len(c) == 1 else "{" + ", ".join(map(short, c)) + "}" for c in chain]
    print(f"longest chain ({len(chain)} links): " + " -> ".join(links))


if __name__ == "__main__":
    main()
