"""Every relative link and image in README.md and docs/*.md resolves (no DDS).

A link is ``[text](target)`` or ``![alt](target)``; a relative target must name an
existing file or directory, and a ``#fragment`` must be a heading of that page
(GitHub's anchor rule: lower case, punctuation dropped, spaces to ``-``).
Links inside fenced code blocks and inline code are not links.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from conftest import REPO

PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.M | re.S)
INLINE_CODE = re.compile(r"`+[^`\n]*`+")
HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.M)


def prose(text: str) -> str:
    """The page without fenced code blocks and inline code spans."""
    return INLINE_CODE.sub("", FENCE.sub("", text))


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces -> '-'."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading: its text
    text = text.strip().lower().replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for m in HEADING.finditer(FENCE.sub("", page.read_text())):
        base = anchor(m.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(page: Path) -> list[str]:
    return [m.group(1) for m in LINK.finditer(prose(page.read_text()))]


def broken(page: Path) -> list[str]:
    """The relative links of ``page`` that do not resolve, as 'target: why'."""
    out = []
    for target in links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto:
            continue
        path, _, fragment = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            out.append(f"{target}: no such file {dest}")
        elif fragment and dest.suffix == ".md" and fragment not in anchors(dest):
            out.append(f"{target}: no heading #{fragment} in {dest.name}")
    return out


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(REPO)) for p in PAGES])
def test_relative_links_resolve(page: Path) -> None:
    assert not broken(page), f"{page.relative_to(REPO)}: broken links {broken(page)}"


def test_the_check_catches_a_broken_link_and_anchor(tmp_path: Path) -> None:
    (tmp_path / "there.md").write_text("# A page\n\n## Launch files: `ros2 launch`\n")
    (tmp_path / "img.png").write_bytes(b"\x89PNG")
    page = tmp_path / "page.md"
    page.write_text(
        "[ok](there.md) [ok](there.md#launch-files-ros2-launch) ![ok](img.png) [web](https://x.org)\n"
        "[gone](missing.md) ![gone](img/none.png) [bad anchor](there.md#nope)\n"
        "`[not a link](code.md)`\n```\n[not a link](fenced.md)\n```\n")
    assert broken(page) == [
        f"missing.md: no such file {tmp_path / 'missing.md'}",
        f"img/none.png: no such file {tmp_path / 'img/none.png'}",
        "there.md#nope: no heading #nope in there.md",
    ]


def test_readme_fits_one_screen_and_links_every_page() -> None:
    """The README stays a first screen; every docs page is reachable from it."""
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 90, "README.md grew: move reference material to docs/"
    linked = {(REPO / t.partition("#")[0]).resolve() for t in links(REPO / "README.md")}
    missing = [p.name for p in PAGES[1:] if p.resolve() not in linked]
    assert not missing, f"README.md does not link {missing}"


def test_engine_page_quotes_lines_that_exist() -> None:
    """docs/engine.md leads to the exact line that applies a CPAP command: each
    "`path.py`: `code`" it quotes is in that file (a rename breaks this test)."""
    text = (REPO / "docs" / "engine.md").read_text()
    quotes = re.findall(r"`([\w/]+\.py)`: `([^`]+)`", text)
    assert len(quotes) >= 2
    package = REPO / "src" / "preterm_lung_sim" / "preterm_lung_sim"
    for path, code in quotes:
        assert code in (package / path).read_text(), (path, code)
