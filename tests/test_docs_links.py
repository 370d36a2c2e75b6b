"""Every relative link in the repository's Markdown files points at a file that exists and, with
an anchor, at a heading of that file (GitHub's anchor rule), so moving a section never leaves
a reader at a dead link."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
DOCS = sorted(p for p in ROOT.glob("**/*.md")
              if not any(part.startswith(".") or part.endswith(".egg-info")
                         for part in p.relative_to(ROOT).parts))


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(markdown: Path) -> set[str]:
    headings = re.findall(r"^#+\s+(.*)$", markdown.read_text(encoding="utf-8"), re.MULTILINE)
    return {github_anchor(h) for h in headings}


def relative_links(markdown: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", markdown.read_text(encoding="utf-8"), flags=re.DOTALL)
    return [target for target in LINK.findall(text)
            if not re.match(r"[a-z]+:", target)]


def test_the_anchor_rule_on_headings_of_these_docs():
    assert github_anchor("Designing lqg for a drivetrain (jointsim design)") == \
        "designing-lqg-for-a-drivetrain-jointsim-design"
    assert github_anchor("lqg's tool-jump detector") == "lqgs-tool-jump-detector"


@pytest.mark.parametrize("markdown", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(markdown: Path):
    broken = []
    for target in relative_links(markdown):
        path, _, anchor = target.partition("#")
        linked = markdown if not path else (markdown.parent / path).resolve()
        if not linked.exists():
            broken.append(f"{target}: no such file")
        elif anchor and linked.suffix == ".md" and anchor not in anchors(linked):
            broken.append(f"{target}: no heading with anchor #{anchor}")
    assert not broken, f"{markdown.relative_to(ROOT)}: " + "; ".join(broken)
