"""The README stays a user's document: short, undated, its outputs named on the first screen, its test
command the one CI runs, and no link in it or in docs/ pointing at a file that is not there."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")
LINK = re.compile(r"\]\(([^)#\s]+)")


def _markdown_files() -> list[Path]:
    return [README, REPO / "CHANGELOG.md", REPO / "CONTRIBUTING.md", REPO / "leaderboard" / "README.md",
            *sorted((REPO / "docs").rglob("*.md"))]


def test_readme_is_short_undated_and_names_its_outputs_first():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 250
    dated = [line for line in lines if DATE.search(line)]
    assert len(dated) <= 2, dated  # dated measurements belong in docs/measurements.md
    first_screen = "\n".join(lines[:60])
    for output in ("runs/leaderboard.md", "runs/report/index.html", "result.json"):
        assert output in first_screen, output
    assert (REPO / "docs" / "measurements.md").is_file() and (REPO / "CHANGELOG.md").is_file()


def test_ci_runs_exactly_the_readmes_test_command():
    quick_start = README.read_text(encoding="utf-8").split("## Quick start", 1)[1]
    commands = re.search(r"```bash\n(.*?)```", quick_start, flags=re.S).group(1).strip().splitlines()
    assert len(commands) == 2 and "offenc-bench run suites/quick.yaml" in commands[0]
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8").strip().splitlines()
    assert ci[-1] == commands[1]


def test_every_relative_link_in_the_documents_resolves():
    broken = []
    for path in _markdown_files():
        for target in LINK.findall(path.read_text(encoding="utf-8")):
            if not target.startswith(("http://", "https://", "mailto:")) and not (path.parent / target).exists():
                broken.append(f"{path.relative_to(REPO)}: {target}")
    assert broken == []


def test_the_link_check_finds_a_broken_link(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("see [there](missing.md) and [here](page.md)")
    found = [t for t in LINK.findall(page.read_text()) if not (page.parent / t).exists()]
    assert found == ["missing.md"]
