"""The paper's Table I and II, as reference numbers to compare against (copied from its tables).

>>> paper_results(PAPER_TABLE_I["DSMOP-Drive"])["levels"]["high"]["success_rate"]
0.9625
>>> paper_row("Table II", "DSMOP-Drive") is PAPER_TABLE_II["Full"], paper_row("Table I", "Expert")
(True, None)
"""
from __future__ import annotations

# (success rate, average cost, average step reward) per density level, from the paper.
PAPER_TABLE_I = {
    "PPO": {"low": (0.8875, 0.558, 0.666), "medium": (0.8425, 0.814, 0.581), "high": (0.5625, 1.637, 0.262)},
    "SAC": {"low": (0.7550, 1.240, 0.540), "medium": (0.7275, 1.529, 0.500), "high": (0.6125, 2.008, 0.419)},
    "PPO-Lag": {"low": (0.9450, 0.251, 0.663), "medium": (0.9100, 0.309, 0.590), "high": (0.8500, 0.518, 0.420)},
    "SAC-Lag": {"low": (0.9100, 0.290, 0.654), "medium": (0.8725, 0.391, 0.574), "high": (0.7625, 0.651, 0.431)},
    "CRPO": {"low": (0.9375, 0.310, 0.682), "medium": (0.8325, 0.549, 0.588), "high": (0.7325, 0.793, 0.472)},
    "DSMOP-Drive": {"low": (0.9675, 0.232, 0.689), "medium": (0.9725, 0.307, 0.657), "high": (0.9625, 0.457, 0.638)},
}
PAPER_TABLE_II = {
    "Full": PAPER_TABLE_I["DSMOP-Drive"],
    "w/o DC-JEPA": {"low": (0.9625, 0.300, 0.665), "medium": (0.9550, 0.412, 0.609), "high": (0.9525, 0.561, 0.535)},
    "w/o DSR-MOPO": {"low": (0.8725, 0.392, 0.641), "medium": (0.7800, 0.658, 0.557), "high": (0.7100, 0.933, 0.491)},
    "NPG": {"low": (0.8800, 0.365, 0.578), "medium": (0.8525, 0.387, 0.487), "high": (0.8300, 0.533, 0.386)},
}


def paper_results(values: dict) -> dict:
    keys = ("success_rate", "avg_cost", "avg_step_reward")
    return {"levels": {level: dict(zip(keys, v)) for level, v in values.items()}}


#: a grid row's name -> the paper's row it reproduces, per paper table (both DSMOP-Drive rows of
#: Table I reproduce the paper's method; Table II calls it "Full")
PAPER_ROW_NAMES = {
    "Table I": {"DSMOP-Drive (paper)": "DSMOP-Drive"},
    "Table II": {"DSMOP-Drive": "Full", "DSMOP-Drive (paper)": "Full"},
}
PAPER_TABLES = {"Table I": PAPER_TABLE_I, "Table II": PAPER_TABLE_II}


def paper_row(table: str, row: str) -> dict | None:
    """The paper's values for a grid ``row`` of the table titled ``table`` (None if the paper has no
    such row): that paper table's if the title is ``Table I`` or ``Table II``, else Table I's row,
    then Table II's."""
    titles = [table] if table in PAPER_TABLES else list(PAPER_TABLES)
    for title in titles:
        name = PAPER_ROW_NAMES[title].get(row, row)
        if name in PAPER_TABLES[title]:
            return PAPER_TABLES[title][name]
    return None
