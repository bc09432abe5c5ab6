"""The docs as a newcomer meets them: a short README with its results table on the first screen, a design document
without a dated diary, and every experiments row ID resolvable to files under ``results/``.

Reads text files only (no package imports), so it runs in well under a second.
"""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DESIGN = ROOT / "docs" / "design.md"
EXPERIMENTS = ROOT / "docs" / "experiments.md"
RESULTS_INDEX = ROOT / "results" / "README.md"

# A row ID is the first cell of a row in a table whose header's first cell is "#" (experiments.md's convention):
# letters, digits, dots, dashes, slashes and spaces, starting with a letter (R1, D5 seed 1, T-0 / T-W,
# TPWS80-15-1, S13-E1). A trailing "(section N)" or "(section N's table)" marks a row repeated from another
# section: it shares that row's ID. Rows whose first cell is "-" carry no ID.
ROW_ID = re.compile(r"^([A-Za-z][A-Za-z0-9.\-/ ]*?)(?: \(section \d+[^)]*\))?$")
DATE = re.compile(r"\b\d{4}-\d{2}-\d{2}\b")
ISSUE_REF = re.compile(r"\bissues? \d+", re.IGNORECASE)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _is_separator(line: str) -> bool:
    return set(line.strip()) <= set("|-: ")


def _id_cells(text: str):
    """The first cell of every body row of the ``#``-headed tables, in order."""
    header = None
    for line in text.splitlines():
        if not line.startswith("|"):
            header = None
            continue
        cells = _cells(line)
        if header is None:
            header = cells[0]
        elif header == "#" and not _is_separator(line):
            yield cells[0]


def experiment_row_ids(text: str) -> list[str]:
    """Every row ID of the ``#``-headed tables, in order of first appearance, each once."""
    ids = []
    for cell in _id_cells(text):
        match = ROW_ID.match(cell)
        if match and match.group(1) not in ids:
            ids.append(match.group(1))
    return ids


def duplicate_row_ids(text: str) -> list[str]:
    """IDs given to two different rows (a repeated row says "(section N)" and is not counted again)."""
    seen, dups = set(), []
    for cell in _id_cells(text):
        if "(section" in cell:
            continue
        if cell in seen:
            dups.append(cell)
        seen.add(cell)
    return dups


def index_entries(text: str) -> dict[str, list[str]]:
    """results/README.md's row-ID table: backticked ID in the first column -> backticked paths in the last."""
    entries, in_table = {}, False
    for line in text.splitlines():
        if line.startswith("| row ID |"):
            in_table = True
            continue
        if not in_table:
            continue
        if not line.startswith("|"):
            break
        if _is_separator(line):
            continue
        cells = _cells(line)
        match = re.fullmatch(r"`([^`]+)`", cells[0])
        if match:
            entries[match.group(1)] = re.findall(r"`([^`]+)`", cells[-1])
    return entries


def index_paths(text: str) -> list[str]:
    return sorted(set(re.findall(r"`(results/[^`]*)`", text)))


def test_readme_is_short_with_a_results_table_on_the_first_screen():
    lines = README.read_text().splitlines()
    assert len(lines) < 150, f"README.md has {len(lines)} lines (under 150 wanted)"
    first = lines[:60]
    table_at = [i for i in range(len(first) - 1) if first[i].startswith("|") and _is_separator(first[i + 1])
                and first[i + 1].startswith("|")]
    assert table_at, "no markdown table (header and separator rows) within README.md's first 60 lines"


def test_design_has_no_dates_and_no_issue_references():
    text = DESIGN.read_text()
    dates = DATE.findall(text)
    issues = ISSUE_REF.findall(text)
    assert not dates, f"docs/design.md has dates (the dated record belongs in docs/experiments.md): {dates[:5]}"
    assert not issues, f"docs/design.md refers to issues: {issues[:5]}"


def test_row_id_pattern_reads_the_ids_experiments_uses():
    ids = experiment_row_ids(EXPERIMENTS.read_text())
    for expected in ("R1", "D5", "M48", "TPWS80-15-1", "S13-E1"):
        assert expected in ids
    assert len(ids) > 100


def test_experiments_row_ids_are_unique():
    assert duplicate_row_ids(EXPERIMENTS.read_text()) == []


def test_every_experiments_row_id_has_a_results_entry():
    ids = experiment_row_ids(EXPERIMENTS.read_text())
    entries = index_entries(RESULTS_INDEX.read_text())
    missing = [i for i in ids if i not in entries]
    assert not missing, f"row IDs of docs/experiments.md without an entry in results/README.md: {missing}"


def test_every_path_in_the_results_index_exists():
    text = RESULTS_INDEX.read_text()
    paths = index_paths(text)
    assert paths, "results/README.md names no paths"
    missing = [p for p in paths if not (ROOT / p).exists()]
    assert not missing, f"paths in results/README.md that do not exist: {missing}"


@pytest.mark.parametrize("bad, check", [
    ("| # | x |\n|---|---|\n| ZZ9-1 | y |\n", "id"),
    ("built " + "-".join(("2026", "12", "21")) + " by issue " + "16\n", "design"),  # a dated, numbered line
])
def test_the_checks_can_fail(bad, check):
    if check == "id":
        assert experiment_row_ids(bad) == ["ZZ9-1"]
        assert "ZZ9-1" not in index_entries(RESULTS_INDEX.read_text())
    else:
        assert DATE.findall(bad) and ISSUE_REF.findall(bad)
