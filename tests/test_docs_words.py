"""The user documents read as documentation, not as a lab notebook.

README.md stays short enough to read in one go (at most 220 lines; the detail lives under
docs/), and neither it nor any page under docs/ names issue numbers or development stages
("this stop", "stop 3"): what changed when is what git's history is for. Relative links between
them, and their #anchors, resolve.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
USER_DOCS = [README, *DOCS]
README_MAX_LINES = 220

HISTORY_WORDS = [
    re.compile(r"\bissue\s+\d+", re.IGNORECASE),
    re.compile(r"\bissues?\s+#?\d+", re.IGNORECASE),
    re.compile(r"\b(this|previous|last|earlier|next) stop\b", re.IGNORECASE),
    re.compile(r"\bstop \d+\b", re.IGNORECASE),
]
MARKDOWN_LINK = re.compile(r"\]\(([^)\s]+)\)")


def heading_anchors(text: str) -> set[str]:
    """The ``#fragment`` names GitHub gives the headings of a markdown page."""
    anchors = set()
    for line in text.splitlines():
        match = re.match(r"#{1,6}\s+(.*)", line)
        if match:
            title = re.sub(r"[^\w\- ]", "", match.group(1).strip().lower())
            anchors.add(title.replace(" ", "-"))
    return anchors


def history_words(text: str) -> list[str]:
    """Every line of ``text`` with an issue number or a development-stage word, numbered."""
    found = []
    for number, line in enumerate(text.splitlines(), start=1):
        for pattern in HISTORY_WORDS:
            match = pattern.search(line)
            if match:
                found.append(f"{number}: {match.group(0)!r}")
                break
    return found


def test_the_patterns_catch_history_words_and_spare_plain_english():
    caught = "fixed in issue 25\nsee issues #31\nas this stop showed\nPrevious Stop\nstop 4 did"
    assert len(history_words(caught)) == 5
    plain = "the car brakes to a stop\n`--stop-at 1500`\nstop-and-go streets\nthe issue is"
    assert history_words(plain) == []


def test_readme_is_at_most_220_lines():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, (
        f"README.md has {len(lines)} lines (at most {README_MAX_LINES}): "
        "move detail into docs/"
    )


def test_the_docs_directory_has_pages():
    assert len(DOCS) >= 5, "docs/*.md not found: the test would check nothing"


@pytest.mark.parametrize("doc", USER_DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_no_issue_numbers_or_stop_words(doc: Path):
    found = history_words(doc.read_text(encoding="utf-8"))
    assert not found, f"{doc.relative_to(REPO)} has history words at lines {found}"


@pytest.mark.parametrize("doc", USER_DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(doc: Path):
    broken = []
    for target in MARKDOWN_LINK.findall(doc.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        path, _, anchor = target.partition("#")
        linked = doc.parent / path
        if not linked.exists() or (
            anchor and linked.suffix == ".md"
            and anchor not in heading_anchors(linked.read_text(encoding="utf-8"))
        ):
            broken.append(target)
    assert not broken, f"{doc.relative_to(REPO)} links to missing files or headings: {broken}"


def test_heading_anchors_follow_github():
    page = "# Results\n## The translation's length from the road\n### A `vo-run` flag: --pose\n"
    assert heading_anchors(page) == {
        "results", "the-translations-length-from-the-road", "a-vo-run-flag---pose"}
