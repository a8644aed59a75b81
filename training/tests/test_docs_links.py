"""Every relative link of the user-facing docs resolves: README.md, bench/README.md,
training/README.md and the reports in training/results/*.md.

A link is checked the way GitHub renders it: the path is relative to the file that holds it, it
must name a file or a folder of the checkout, and a ``#anchor`` on a Markdown file must be one of
that file's headings under GitHub's anchor rules. The docs moved between files in issue 34; this
is what keeps a moved section from leaving dead links behind. Pure text work: well under a second.
"""

from __future__ import annotations

import re
import sys
import unicodedata
from pathlib import Path
from urllib.parse import unquote

import pytest

REPO = Path(__file__).resolve().parents[2]
DOCS = ["README.md", "bench/README.md", "training/README.md",
        *sorted(p.relative_to(REPO).as_posix() for p in (REPO / "training" / "results").glob("*.md"))]

FENCE = re.compile(r"^\s*(```|~~~)")
CODE_SPAN = re.compile(r"(`+)(?:.+?)\1")
# [text](target) and ![alt](target); the text may hold one level of brackets (a badge, `[x]`)
INLINE = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
HTML_ID = re.compile(r"<a\s+(?:name|id)=\"([^\"]+)\"", re.I)


def prose_lines(text: str):
    """(line number, line) outside fenced code blocks, inline code spans blanked out."""
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield n, line


def slug(heading: str) -> str:
    """GitHub's anchor for a heading's text: the rendered text (links reduced to their text, code
    and emphasis marks gone), lower-cased, every character but letters, digits, ``_``, ``-`` and
    spaces dropped, spaces turned into hyphens (github-slugger, which github.com uses).

    >>> slug("Does conditioning on the region help?")
    'does-conditioning-on-the-region-help'
    >>> slug("Semi-supervised loop (`python -m anyd_train.ssl`, `training/ssl.sh`)")
    'semi-supervised-loop-python--m-anyd_trainssl-trainingsslsh'
    >>> slug("Results: the hidden benchmark (generator 2.0), 20 epochs — **today**")
    'results-the-hidden-benchmark-generator-20-20-epochs--today'
    """
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # [text](url) → text
    text = re.sub(r"<[^>]+>", "", text)  # inline HTML tags
    text = text.replace("`", "").replace("*", "")
    text = re.sub(r"(?<!\w)_+|_+(?!\w)", "", text)  # _emphasis_, not snake_case
    text = text.lower()
    kept = "".join(c for c in text if c in " -_" or unicodedata.category(c)[0] in "LNM")
    return kept.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor GitHub gives ``path``: its headings' slugs (a repeated one gets -1, -2, …) and
    explicit ``<a name=…>``/``<a id=…>``."""
    seen: dict[str, int] = {}
    out = set()
    for _, line in prose_lines(path.read_text(encoding="utf-8")):
        out.update(HTML_ID.findall(line))
        m = HEADING.match(line)
        if not m:
            continue
        s = slug(m.group(2))
        if s in seen:
            seen[s] += 1
            out.add(f"{s}-{seen[s]}")
        else:
            seen[s] = 0
            out.add(s)
    return out


def links(path: Path):
    """(line number, target) of every link in ``path``'s prose."""
    for n, line in prose_lines(path.read_text(encoding="utf-8")):
        line = CODE_SPAN.sub(lambda m: " " * len(m.group(0)), line)
        for target in INLINE.findall(line):
            yield n, target
        m = REFERENCE.match(line)
        if m:
            yield n, m.group(1)


def broken_links(doc: Path) -> list[str]:
    """What is wrong with ``doc``'s relative links, one line each (empty: nothing)."""
    problems, cache = [], {}
    for n, target in links(doc):
        if not target or re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("//"):
            continue  # absolute URLs (https:, mailto:) are not the checkout's to resolve
        where = f"{doc.relative_to(REPO)}:{n}: ({target})"
        file_part, _, anchor = target.partition("#")
        dest = (doc.parent / unquote(file_part)).resolve() if file_part else doc
        if file_part and not dest.exists():
            problems.append(f"{where} {dest.relative_to(REPO) if dest.is_relative_to(REPO) else dest} does not exist")
            continue
        if anchor and dest.is_file() and dest.suffix.lower() == ".md":
            if dest not in cache:
                cache[dest] = anchors(dest)
            if unquote(anchor).lower() not in cache[dest]:
                problems.append(f"{where} no heading of {dest.relative_to(REPO)} has the anchor #{anchor}")
    return problems


@pytest.mark.parametrize("doc", DOCS)
def test_every_relative_link_resolves(doc):
    path = REPO / doc
    assert path.is_file(), f"{doc} is gone: update DOCS in this test"
    problems = broken_links(path)
    assert not problems, "broken links:\n" + "\n".join(problems)


def test_the_checker_finds_broken_links(tmp_path, monkeypatch):
    """The check itself: a missing file, a missing anchor and a good link of each kind."""
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    (tmp_path / "b.md").write_text("# Bee's `knees` (1.0)\n\n## Twice\n\n## Twice\n")
    doc = tmp_path / "a.md"
    doc.write_text("[ok](b.md) [ok](b.md#bees-knees-10) [ok](b.md#twice-1) [ok](#top) [web](https://x.y/z)\n"
                   "# Top\n[gone](c.md) [bad anchor](b.md#knees) `[in code](nowhere.md)`\n"
                   "```\n[fenced](nowhere.md)\n```\n[ref]: missing/file.txt\n")
    problems = broken_links(doc)
    assert len(problems) == 3, problems
    assert "c.md does not exist" in problems[0] and "#knees" in problems[1] and "missing/file.txt" in problems[2]
