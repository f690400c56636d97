"""The markdown of a grid's summary (``<out>/table.md``), rendered from its ``summary.json`` data alone.

A spec with ``tables`` gets one table per entry, in its method order (docs/protocol.md): mean ± sample
std over the evaluated training seeds per density and metric, the paper's value in brackets
(:func:`dsmop_torchrl.eval.paper.paper_row`), then a row of the seeds evaluated of those the spec
lists (a row with none reads ``pending``), the CPU model(s) of its seeds and the commit(s) they ran on.
Fixed rows (``--fixed-row``: one evaluation, no training seeds, e.g. the expert) join the first
table. Then rliable's CIs per table, and the spec's ``comparisons``, each with its outcome and numbers
(:mod:`dsmop_torchrl.eval.compare`), or ``pending`` while one of its rows has seeds to finish.
Every function here is pure: the same summary gives the same bytes.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from dsmop_torchrl.envs import DENSITY_LEVELS
from dsmop_torchrl.eval.compare import PRIMARY_LEVEL, deviation_verdicts, format_numbers, format_outcome
from dsmop_torchrl.eval.paper import paper_results, paper_row
from dsmop_torchrl.eval.tables import TABLE_METRICS, _level_title, format_table_i, format_value

#: a results.json without a ``machine`` record (evaluated before it was recorded)
NO_CPU = "not recorded"
#: the table whose rows are the default, the paper's configuration, then the default with one of its
#: deviations off each (docs/protocol.md, "Adopted deviations")
DEVIATIONS_TABLE = "Deviations"


def format_intervals(methods: Mapping[str, Mapping[str, Any]]) -> str:
    """rliable's CIs of each method (``methods[name]["intervals"]``): rows (density, metric), a column
    per method, ``mean [CI] / IQM [CI]``."""
    titles = {k: t for k, t, _ in TABLE_METRICS}
    names = list(methods)
    rows = ["| Density | Metric | " + " | ".join(names) + " |", "|---|---|" + "|".join(["---:"] * len(names)) + "|"]
    first = methods[names[0]]["intervals"]
    for level in (lv for lv in DENSITY_LEVELS if lv in first):
        for i, metric in enumerate(first[level]):
            cells = []
            for name in names:
                e = methods[name]["intervals"].get(level, {}).get(metric)
                if e is None:
                    cells.append("–")
                    continue
                f = lambda v: format_value(metric, v)  # noqa: E731
                cells.append(f"{f(e['mean'])} [{f(e['mean_ci'][0])}, {f(e['mean_ci'][1])}] / "
                             f"{f(e['iqm'])} [{f(e['iqm_ci'][0])}, {f(e['iqm_ci'][1])}]")
            rows.append(f"| {_level_title(level) if i == 0 else ''} | {titles.get(metric, metric)} | "
                        + " | ".join(cells) + " |")
    return "\n".join(rows)


def group_seeds(values: Mapping[int, str]) -> dict[str, list[int]]:
    """``{seed: value}`` -> ``{value: [seeds]}``, values in the order of their first seed.

    >>> group_seeds({100: "AMD", 101: "Intel", 102: "AMD"})
    {'AMD': [100, 102], 'Intel': [101]}
    """
    out: dict[str, list[int]] = {}
    for seed, value in sorted(values.items()):
        out.setdefault(value, []).append(seed)
    return out


def cpu_numbers(rows: Sequence[Mapping[str, Sequence[int]]]) -> dict[str, int]:
    """A number for each CPU model of ``rows`` (each ``{cpu: [seeds]}``), in order of appearance."""
    numbers: dict[str, int] = {}
    for cpus in rows:
        for cpu in cpus:
            numbers.setdefault(cpu, len(numbers) + 1)
    return numbers


def cpu_cell(cpus: Mapping[str, Sequence[int]], numbers: Mapping[str, int]) -> str:
    """``[1]``, or for a row whose seeds ran on more than one CPU type ``mixed: [1] 100, 101; [2] 102``."""
    if not cpus:
        return "–"
    if len(cpus) == 1:
        return f"[{numbers[next(iter(cpus))]}]"
    return "mixed: " + "; ".join(f"[{numbers[cpu]}] " + ", ".join(map(str, seeds)) for cpu, seeds in cpus.items())


def commit_cell(commits: Mapping[str, Sequence[int]]) -> str:
    """The short commit(s) the row's trials ran on (``abc1234``; ``abc1234: 100, 101; def5678: 102``)."""
    if not commits:
        return "–"
    if len(commits) == 1:
        return _short(next(iter(commits)))
    return "; ".join(f"{_short(c)}: " + ", ".join(map(str, seeds)) for c, seeds in commits.items())


def _short(commit: str) -> str:
    head, _, dirty = commit.partition(" ")
    return head[:7] + (f" {dirty}" if dirty else "")


def seeds_cell(done: Sequence[int], planned: Sequence[int]) -> str:
    """``5/5``, ``3/5``, or ``pending (0/5)``."""
    return f"{len(done)}/{len(planned)}" if done else f"pending (0/{len(planned)})"


def format_grid_table(title: str, names: Sequence[str], summary: Mapping[str, Any],
                      fixed: Sequence[str] = ()) -> str:
    """One table of a ``tables`` spec: a column per method of ``names`` (then the ``fixed`` rows),
    rows (density, Table I metric), then Seeds, CPU and Code rows, and the CPU legend below."""
    methods, fixed_rows, planned = summary["methods"], summary["fixed_rows"], summary["planned_seeds"]
    columns = [(n, methods[n]["aggregate"] if n in methods else None) for n in names]
    columns += [(n, {"levels": fixed_rows[n]["levels"]}) for n in fixed]
    references = {n: paper_results(p) for n in [*names, *fixed] if (p := paper_row(title, n)) is not None}
    cpus = [methods[n]["cpus"] if n in methods else {} for n in names] + [{fixed_rows[n]["cpu"]: []} for n in fixed]
    numbers = cpu_numbers(cpus)
    extra = {
        "Seeds": [seeds_cell(methods.get(n, {}).get("seeds", []), planned[n]) for n in names]
        + ["1 evaluation"] * len(fixed),
        "CPU": [cpu_cell(c, numbers) for c in cpus],
        "Code": [commit_cell(methods[n]["commits"]) if n in methods else "–" for n in names] + ["–"] * len(fixed),
    }
    lines = [format_table_i(columns, metrics=TABLE_METRICS[:3], references=references).rstrip("\n")]
    lines += [f"| | {key} | " + " | ".join(cells) + " |" for key, cells in extra.items()]
    legend = "CPUs: " + ", ".join(f"[{i}] {cpu}" for cpu, i in numbers.items()) if numbers else "CPUs: none yet"
    recorded = [cpu for cpu in numbers if cpu != NO_CPU]
    if len(recorded) > 1:
        legend += f". This table mixes {len(recorded)} CPU types."
    return "\n".join(lines) + "\n\n" + legend + "\n"


def format_comparisons(comparisons: Sequence[Mapping[str, Any]]) -> str:
    """The spec's comparisons, each its outcome and numbers, or what it waits for."""
    rows = ["| a | b | outcome | P(a > b) [95% CI] | McNemar: discordant pairs, exact p | "
            "cost(a) − cost(b) [95% CI] |", "|---|---|---|---:|---:|---:|"]
    for c in comparisons:
        if c["status"] == "pending":
            waits = ", ".join(f"{row} {seeds}" for row, seeds in c["waiting_for"].items())
            rows.append(f"| {c['a']} | {c['b']} | pending (seeds finished: {waits}) | – | – | – |")
        else:
            rows.append(f"| {c['a']} | {c['b']} | **{format_outcome(c)}** | {format_numbers(c)} |")
    return "\n".join(rows) + "\n"


def deviations_markdown(rows: Sequence[str], comparisons: Sequence[Mapping[str, Any]]) -> list[str]:
    """docs/protocol.md's verdict on each deviation (:func:`~dsmop_torchrl.eval.compare.deviation_verdicts`):
    ``rows`` are the default, the paper's row, then one row per deviation turned off; the verdict
    needs the comparisons of the default against each of them (none: no section), and waits while
    one of those is pending."""
    if len(rows) < 3:
        return []
    default, paper, off = rows[0], rows[1], list(rows[2:])
    by_pair = {(c["a"], c["b"]): c for c in comparisons}
    pairs = [(default, r) for r in (paper, *off)]
    if any(p not in by_pair for p in pairs):
        return []
    lines = [f"## {DEVIATIONS_TABLE}: kept or reverted", "",
             f"By docs/protocol.md's rule: if {default} against {paper} is a better, each deviation stays unless "
             f"turning it off is better (b better); otherwise a deviation stays only if {default} against the row "
             "with it off is a better.", ""]
    waiting = [b for a, b in pairs if by_pair[a, b]["status"] == "pending"]
    if waiting:
        return lines + [f"Pending: the comparisons with {', '.join(waiting)} wait for seeds.", ""]
    joint = by_pair[default, paper]["outcome"]
    verdicts = deviation_verdicts(joint, {r: by_pair[default, r]["outcome"] for r in off})
    lines += [f"{default} against {paper}: **{format_outcome(by_pair[default, paper])}**.", "",
              "| the default with the deviation off | outcome of the default against it | deviation |",
              "|---|---|---|"]
    lines += [f"| {r} | {format_outcome(by_pair[default, r])} | **{verdicts[r]}** |" for r in off]
    return lines + [""]


#: the markers around :func:`headline_markdown`'s block, which README.md carries verbatim
#: (tests/test_docs_links.py checks the copy against reference/v1/table/table.md)
HEADLINE_BEGIN, HEADLINE_END = "<!-- headline: begin -->", "<!-- headline: end -->"


def headline_markdown(spec: Mapping[str, Any], summary: Mapping[str, Any]) -> str:
    """The first table's rows at high density in a few lines, between :data:`HEADLINE_BEGIN` and
    :data:`HEADLINE_END`: success and cost as mean ± std over the evaluated seeds (``pending`` for a
    row with none), the seeds evaluated of those planned, and the paper's values."""
    title, names = next(iter(spec["tables"].items()))
    methods, fixed_rows, planned = summary["methods"], summary["fixed_rows"], summary["planned_seeds"]
    lines = [HEADLINE_BEGIN, f"| {title}, {_level_title(PRIMARY_LEVEL)} | success | cost | seeds | paper: success / cost |",
             "|---|---:|---:|---:|---:|"]
    for name in [*names, *fixed_rows]:
        paper = paper_row(title, name)
        paper_cell = "–" if paper is None else (f"{format_value('success_rate', paper[PRIMARY_LEVEL][0])} / "
                                                f"{format_value('avg_cost', paper[PRIMARY_LEVEL][1])}")
        if name in fixed_rows:
            level = fixed_rows[name]["levels"][PRIMARY_LEVEL]
            cells = [format_value(k, level[k]) for k in ("success_rate", "avg_cost")] + ["1 evaluation"]
        elif name in methods:
            level = methods[name]["aggregate"]["levels"][PRIMARY_LEVEL]
            cells = [format_value(k, level[k]) for k in ("success_rate", "avg_cost")]
            cells.append(seeds_cell(methods[name]["seeds"], planned[name]))
        else:
            cells = ["pending", "pending", seeds_cell([], planned[name])]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {paper_cell} |")
    return "\n".join([*lines, HEADLINE_END]) + "\n"


def tables_markdown(spec: Mapping[str, Any], summary: Mapping[str, Any]) -> list[str]:
    """The lines of ``table.md`` for a spec with ``tables``."""
    fixed = list(summary["fixed_rows"])
    lines = [f"# Grid {spec['name']}", "",
             "Mean ± sample std over the evaluated training seeds (the paper's value in brackets; a fixed row "
             "is one evaluation). Seeds: evaluated of those the spec lists; CPU: the CPU model of the "
             "row's seeds (results.json's machine); Code: the commit its trials ran on (trial.json).", "",
             headline_markdown(spec, summary)]
    for i, (title, names) in enumerate(spec["tables"].items()):
        lines += [f"## {title}", "", format_grid_table(title, names, summary, fixed if i == 0 else ())]
        done = {n: summary["methods"][n] for n in names if n in summary["methods"]}
        if done:
            lines += [f"95% stratified bootstrap CIs over seeds (rliable, {summary['reps']} replications): "
                      "mean [CI] / IQM [CI]:", "", format_intervals(done), ""]
    if summary["comparisons"]:
        lines += ["## Comparisons", "",
                  f"Each decided by docs/protocol.md's rule on the {PRIMARY_LEVEL}-density success rate: P(a > b) "
                  "over the training seeds (rliable, stratified bootstrap CI); McNemar's exact two-sided test "
                  "on the episode pairs of the seeds both rows have; the paired bootstrap CI of the mean cost "
                  f"difference over those pairs ({summary['reps']} replications, resampled within each seed). "
                  "a better: the PoI CI above 0.5, p < 0.05 with a ahead and the cost CI not wholly above 0; "
                  "trade-off: the same but the cost CI wholly above 0; b better / trade-off the other way "
                  "round; else not separated. A comparison waits for every seed of both rows.", "",
                  format_comparisons(summary["comparisons"])]
    if DEVIATIONS_TABLE in spec["tables"]:
        lines += deviations_markdown(spec["tables"][DEVIATIONS_TABLE], summary["comparisons"])
    return lines
