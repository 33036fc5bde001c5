"""The front door stays usable: every relative link in README.md and docs/*.md resolves (file and,
for markdown targets, the #anchor), the README stays short and keeps `make test` (CI reads it),
and no page outside CHANGELOG.md carries work-tracking words ("issue 9") or commit hashes."""
from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^\s*(```|~~~)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
ISSUE = re.compile(r"\bissues?\s*#?\d+", re.IGNORECASE)
HASH = re.compile(r"\b(?:at|commit|commits)\s+`?((?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40})\b")  # letters and digits


def prose(text: str) -> list[str]:
    """The lines of ``text`` outside fenced code blocks."""
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append(line)
    return out


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, markup and punctuation dropped, spaces to hyphens."""
    text = re.sub(r"`|\*\*?|_{2}", "", heading)
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    text = "".join(ch for ch in text.lower()
                   if ch in " -_" or unicodedata.category(ch)[0] in "LN")
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in prose(path.read_text()):
        m = HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path) -> list[str]:
    return [m.group(1) for line in prose(path.read_text()) for m in LINK.finditer(line)]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(REPO).as_posix())
def test_every_relative_link_resolves(page):
    broken = []
    for target in links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("//"):
            continue  # http(s), mailto: not checked here
        file_part, _, anchor = target.partition("#")
        dest = page if not file_part else (page.parent / file_part).resolve()
        if not dest.exists():
            broken.append(f"{target} (no file {dest.relative_to(REPO) if dest.is_relative_to(REPO) else dest})")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target} (no heading #{anchor} in {dest.name})")
    assert not broken, f"{page.name}: broken links:\n" + "\n".join(broken)


def test_readme_is_a_front_door():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    assert "make test" in text and "make reproduce" in text
    assert "<!-- results:begin -->" in text and "<!-- results:end -->" in text
    for page in ("docs/library.md", "docs/getting-started.md", "docs/results.md"):
        assert f"({page})" in text, page


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(REPO).as_posix())
def test_no_work_tracking_words_or_commit_hashes(page):
    text = page.read_text()
    assert not ISSUE.findall(text), f"{page.name}: {ISSUE.findall(text)}"
    assert not HASH.findall(text), f"{page.name}: commit hashes {HASH.findall(text)}"
    assert not re.search(r"\b(this|last|previous) session\b", text, re.IGNORECASE)


def test_the_checks_catch_what_they_should(tmp_path):
    assert slug("Exp. 3: real production-ACC data (OpenACC)") == "exp-3-real-production-acc-data-openacc"
    assert slug("Benchmarks (`make bench`)") == "benchmarks-make-bench"
    assert ISSUE.search("Targets (issue 9; 60 s windows)") and not ISSUE.search("no issuer certificate")
    assert HASH.search("from a fresh clone at ca492df") and HASH.search("main at 8534f97")
    assert not HASH.search("at 1000000 vehicles") and not HASH.search("at defaced")
    assert not HASH.search("at 12 m/s")
    page = tmp_path / "p.md"
    page.write_text("# Top\n\n[ok](#top) [bad](#nowhere)\n```\n[in code](nowhere.md)\n```\n")
    assert links(page) == ["#top", "#nowhere"] and anchors(page) == {"top"}
