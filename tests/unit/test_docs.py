"""The repository's own contract: every docs/ page and section the tree cites exists."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CITE = re.compile(r"docs/([a-z_]+\.md)(?:#([a-z0-9-]+))?")
OUTSIDE = "SPEC " + "§"
LINK = re.compile(r"\]\(([a-z_]+\.md)(?:#([a-z0-9-]+))?\)")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to dashes."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    headings = re.findall(r"^#+ (.+)$", page.read_text(encoding="utf-8"), re.M)
    return {slug(h) for h in headings}


def tracked() -> list[Path]:
    out = subprocess.run(
        ["git", "ls-files", "*.py", "*.md", "*.toml", "*.yaml", "*.json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    if out.returncode != 0:  # not a checkout (an sdist, say): walk the tree
        return [p for p in ROOT.rglob("*") if p.suffix in (".py", ".md") and ".venv" not in p.parts]
    return [ROOT / line for line in out.stdout.split()]


def test_slug_matches_githubs_anchors() -> None:
    assert slug("The paper's hyperparameters") == "the-papers-hyperparameters"
    assert slug("Tubes and selector parameters") == "tubes-and-selector-parameters"


def test_every_cited_page_and_section_exists() -> None:
    missing = []
    cited = 0
    for path in tracked():
        if path.name == "CHANGELOG.md":  # history may name pages since renamed
            continue
        text = path.read_text(encoding="utf-8", errors="replace")
        found = [(m, None) for m in CITE.finditer(text)]
        if path.parent.name == "docs":
            found += [(m, path.parent) for m in LINK.finditer(text)]
        for m, _ in found:
            page = ROOT / "docs" / m.group(1)
            cited += 1
            if not page.exists():
                missing.append(f"{path.relative_to(ROOT)}: {m.group(0)} (no page)")
            elif m.group(2) and m.group(2) not in anchors(page):
                missing.append(f"{path.relative_to(ROOT)}: {m.group(0)} (no such section)")
    assert cited > 50
    assert not missing, "\n".join(missing)


def test_the_tree_cites_no_outside_spec_nor_work_history() -> None:
    """The contract lives in docs/, and rules are stated in the present tense: no section
    sign pointing outside the repository, no session or issue cited by its number."""
    history = re.compile(r"\b(session|issue) #?[0-9]+", re.I)
    offenders = []
    for path in tracked():
        if path.name == "CHANGELOG.md":
            continue
        text = path.read_text(encoding="utf-8", errors="replace")
        for n, line in enumerate(text.splitlines(), 1):
            if OUTSIDE in line or history.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()[:80]}")
    assert not offenders, "\n".join(offenders)
