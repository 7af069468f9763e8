"""The README's evidence figures are the committed report's: the table and every difference of
the subsection "Every row at 16,000 policy steps" are read back from
benchmarks/results/evidence_16k_rows.json, so a rerun that changes the report fails here until
the README says so too (the README restates a selection of the report by hand, in words).

Checked: each table row is one of the report's cells with its seeds, success, both intervals,
seed-by-seed rates and stage score; the table lists every cell; each difference bullet
("... HVD - X: +d [+lo, +hi]; matched ...: +d [+lo, +hi]") is the report's difference for that
task (or mean), regime, row and matching, and the bullets list every difference; any other
signed "+d [+lo, +hi]" in the subsection (the "Read plainly" prose) is one of the report's
differences. Figures are compared at the README's two decimals.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REPORT = REPO / "benchmarks/results/evidence_16k_rows.json"
HEADING = "### Every row at 16,000 policy steps"
TOLERANCE = 0.005 + 1e-9  # the README rounds to two decimals
NUMBER = r"[+-]?\d+\.\d\d"
SIGNED_NUMBER = r"[+-]\d+\.\d\d"


def figure_pattern(number: str) -> re.Pattern:
    """'d [lo, hi]' with each of d, lo, hi matching `number`."""
    return re.compile(rf"({number}) \[({number}), ({number})\]")


FIGURE = figure_pattern(NUMBER)
SIGNED_FIGURE = figure_pattern(SIGNED_NUMBER)
TABLE_ROW = re.compile(r"^\| (\w+), (scarce|plentiful) \| (.+?) \(seeds ([\d,\-]+)\) \| (.*) \|$",
                       re.M)
# the README's words for the row HVD is compared with -> the report's row
MINUS = {"IL on the expert part": "il_expert", "IL on all data": "il_all", "%BC": "pct_bc",
         "the paper's weighting": "hvd_paper", "the flat critic": "hvd_flat",
         "the Table 15 order": "hvd_arms_first", "the residual decomposition": "hvd_residual"}
BULLET = re.compile(r"^- (?:\*\*)?(.+?), HVD - (.+?): (.*)$", re.M)


def subsection(readme: str) -> str:
    start = readme.index(HEADING)
    end = readme.find("\n### ", start + len(HEADING))
    return readme[start:] if end < 0 else readme[start:end]


def seeds_of(text: str) -> list[int]:
    """'1-3' -> [1, 2, 3]; '1,2' -> [1, 2]; '1' -> [1]."""
    if "-" in text:
        lo, hi = map(int, text.split("-"))
        return list(range(lo, hi + 1))
    return [int(s) for s in text.split(",")]


def close(quoted: str, value: float) -> bool:
    return abs(float(quoted) - value) <= TOLERANCE


def measured(report: dict) -> list[dict]:
    """The report's cells with a finished run (the others are its "Not run" line)."""
    return [c for c in report["cells"] if c["rollouts"]]


def table_problems(section: str, report: dict) -> list[str]:
    cells = {(c["task"], c["regime"], c["label"]): c for c in measured(report)}
    problems, seen = [], set()
    for task, regime, label, seeds, rest in TABLE_ROW.findall(section):
        where = f"table row {task}, {regime}, {label}"
        cell = cells.get((task, regime, label))
        if cell is None:
            problems.append(f"{where}: no such cell in the report")
            continue
        seen.add((task, regime, label))
        success, wilson, boot, by_seed, stage = rest.split(" | ")
        if seeds_of(seeds) != cell["seeds"]:
            problems.append(f"{where}: seeds {seeds}, the report has {cell['seeds']}")
        quoted = [success, *re.findall(NUMBER, wilson), *re.findall(NUMBER, boot), stage]
        values = [cell["success_rate"], *cell["ci95"], *cell["ci95_bootstrap"],
                  cell["stage_score"]]
        rates = [b["successes"] / b["rollouts"] for _, b in
                 sorted(cell["by_seed"].items(), key=lambda kv: int(kv[0]))]
        per_seed = by_seed.split(" / ")
        if len(quoted) != len(values) or len(per_seed) != len(rates) or not all(
                close(q, v) for q, v in zip(quoted + per_seed, values + rates, strict=True)):
            problems.append(f"{where}: quotes {rest!r}, the report has success "
                            f"{values[0]:.2f}, intervals {values[1:5]}, by seed {rates}, "
                            f"stage {values[5]:.2f}")
    missing = sorted(set(cells) - seen)
    if missing:
        problems.append(f"the table leaves out the report's cells {missing}")
    return problems


def difference_key(where: str, minus: str, matched: bool) -> tuple:
    """('CupUpright scarce' or 'Scarce, mean over ...', README words) -> the report's key."""
    first, _, rest = where.partition(" ")
    regime = first.rstrip(",").lower()
    if regime in ("scarce", "plentiful"):
        return ("mean", regime, MINUS.get(minus, minus), matched)
    return (first, rest, MINUS.get(minus, minus), matched)


def report_key(difference: dict) -> tuple:
    task = "mean" if len(difference["tasks"]) > 1 else difference["task"]
    return (task, difference["regime"], difference["minus"], difference["matched"])


def difference_problems(section: str, report: dict) -> list[str]:
    differences = {report_key(d): d for d in report["differences"] if d["row"] == "hvd"}
    problems, seen = [], set()
    for where, minus, figures in BULLET.findall(section):
        unmatched, _, matched = figures.partition("; matched")
        for is_matched, text in ((False, unmatched), (True, matched)):
            if not text:
                continue
            figure = FIGURE.search(text)
            key = difference_key(where, minus, is_matched)
            difference = differences.get(key)
            if figure is None or difference is None:
                why = (f"no report difference {key}" if difference is None
                       else "no '+d [lo, hi]' figure")
                problems.append(f"bullet {where!r}, HVD - {minus}: {why}")
                continue
            seen.add(key)
            values = [difference["difference"], *difference["ci95_bootstrap"]]
            if not all(close(q, v) for q, v in zip(figure.groups(), values, strict=True)):
                problems.append(f"bullet {where!r}, HVD - {minus}{' (matched)' * is_matched}: "
                                f"quotes {figure.group(0)}, the report has "
                                f"{' '.join(f'{v:+.2f}' for v in values)}")
    missing = sorted(set(differences) - seen, key=str)
    if missing:
        problems.append(f"the bullets leave out the report's differences {missing}")
    return problems


def prose_problems(section: str, report: dict) -> list[str]:
    """Every signed '+d [+lo, +hi]' of the subsection is one of the report's differences."""
    known = [[d["difference"], *d["ci95_bootstrap"]] for d in report["differences"]]
    return [f"{m.group(0)!r} is none of the report's differences"
            for m in SIGNED_FIGURE.finditer(section)
            if not any(all(close(q, v) for q, v in zip(m.groups(), k, strict=True)) for k in known)]


def all_problems(section: str, report: dict) -> list[str]:
    return (table_problems(section, report) + difference_problems(section, report)
            + prose_problems(section, report))


def test_the_readme_quotes_the_committed_evidence_report():
    section = subsection((REPO / "README.md").read_text())
    report = json.loads(REPORT.read_text())
    assert len(TABLE_ROW.findall(section)) == len(measured(report)) >= 20
    assert len(BULLET.findall(section)) >= 20
    problems = all_problems(section, report)
    assert not problems, "\n".join(problems)


def test_a_changed_figure_is_caught():
    """The check is not vacuous: one changed rate, interval or difference each fails it."""
    section = subsection((REPO / "README.md").read_text())
    report = json.loads(REPORT.read_text())
    row = TABLE_ROW.search(section).group(0)
    bullet = BULLET.search(section).group(0)
    figure = FIGURE.search(bullet).group(0)
    for changed in (
        section.replace(row, row.replace(" | 0.", " | 9.", 1)),           # a success rate
        section.replace(bullet, bullet.replace(figure, "+0.99 [+0.90, +1.00]")),  # a difference
        section.replace(bullet, ""),                                       # a left-out bullet
        section + "\nRead plainly: HVD leads by +0.77 [+0.70, +0.80].\n",  # prose
    ):
        assert changed != section
        assert all_problems(changed, report), changed[:200]
