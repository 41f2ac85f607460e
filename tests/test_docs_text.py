"""README and docs speak of baku and its users: no notes about how they were written, no local paths, and
every relative link or file they name resolves inside the repository (a clone can follow it)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
WORDS = [r"\bissue \d+\b", r"\bsessions? (here|of ours)\b", r"\bour machines?\b", r"\bniced test run",
         r"\.\./shared/", r"(?<![\w.])/tmp/[a-z]", r"(?<![\w.])/work/", r"\bother agents\b", r"\bagents (shared|worked)\b"]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_page_speaks_of_baku(page):
    text = page.read_text()
    hits = [f"{page.name}:{n}: {line.strip()[:100]}" for n, line in enumerate(text.splitlines(), 1)
            for w in WORDS if re.search(w, line, re.IGNORECASE)]
    assert not hits, "\n".join(hits)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_relative_links_resolve(page):
    missing = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue
        path = target.split("#", 1)[0]
        if path and not (page.parent / path).exists():
            missing.append(target)
    assert not missing, f"{page.name} links to files that are not in the repository: {missing}"


def test_the_scan_finds_what_it_looks_for(tmp_path):
    bad = "A niced test run of ours (issue 12) wrote /tmp/x; see ../shared/notes.md"
    assert sum(bool(re.search(w, bad, re.IGNORECASE)) for w in WORDS) >= 4
    assert LINK.findall("[a](docs/missing.md) [b](https://x.org) [c](#here)") == ["docs/missing.md",
                                                                                 "https://x.org", "#here"]
