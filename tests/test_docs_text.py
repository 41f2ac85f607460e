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


# "LIBERO's `scripts/create_dataset.py`" is another project's file, named as such
NAMED = re.compile(r"(?<!'s )`((?:docs|benchmarks|src|scripts|clients|tests)/[\w./-]+\.(?:md|py|sh|toml|json))`")
FILE_REF = re.compile(r"(?<![\w/.-])((?:docs|benchmarks|src|scripts|clients|tests)/[\w./-]*\w)")


def _help_pages():
    from cli_walk import parsers
    return [(name, parser.format_help()) for name, parser in parsers()]


def test_help_texts_speak_of_baku_and_name_files_that_exist():
    """Every command's --help: none of the words above, and each repository file it names exists."""
    bad = []
    for name, text in _help_pages():
        flat = " ".join(text.split())  # argparse wraps lines: judge the words, not the layout
        bad += [f"{name}: {w}" for w in WORDS if re.search(w, flat, re.IGNORECASE)]
        bad += [f"{name}: names {ref}, not in the repository" for ref in FILE_REF.findall(flat)
                if not (ROOT / ref).exists() and not any(ch in ref for ch in "*<")]
    assert not bad, "\n".join(bad)
    assert len(_help_pages()) > 15


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_files_named_in_the_text_exist(page):
    """A file a page names in backticks (`docs/x.md`, `benchmarks/y.py`, `src/baku/z.py`) is in the tree."""
    names = NAMED.findall(page.read_text())
    missing = sorted({n for n in names if not (ROOT / n).exists()})
    assert not missing, f"{page.name} names files that are not in the repository: {missing}"


def test_the_file_check_finds_a_missing_file():
    text = "see `docs/missing.md` and `benchmarks/libero.py`; LIBERO's `scripts/create_dataset.py`"
    names = NAMED.findall(text)
    assert names == ["docs/missing.md", "benchmarks/libero.py"]
    assert FILE_REF.findall("see docs/missing.md, or src/baku/cli.py.") == ["docs/missing.md", "src/baku/cli.py"]


def test_no_install_hint_names_the_index_s_other_baku():
    """The index's `baku` is another project: every hint says `baku-policy[...]` or the checkout's `.[...]`."""
    files = [*PAGES, *sorted((ROOT / "src").rglob("*.py")), *sorted((ROOT / "tests").glob("*.py"))]
    wrong = re.compile(r"install\s+['\"]?baku\\?\[")  # also a regex that expects it: baku\[
    hits = [f"{f.relative_to(ROOT)}:{n}" for f in files for n, line in enumerate(f.read_text().splitlines(), 1)
            if wrong.search(line) and f.name != "test_docs_text.py"]
    assert not hits, hits
    assert wrong.search("pip install 'baku[libero]'") and wrong.search(r"pip install 'baku\[libero")
    assert not wrong.search("pip install 'baku-policy[libero]'")
