"""The README is a front door and the manual lives in docs/: size, links and images that resolve.

Plain text checks, no dlotk import: every relative Markdown link and image in README.md,
docs/**/*.md and benchmarks/README.md names a file that exists next to the page that holds it,
and every docs page is reachable from the README.
"""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_LIMIT = 15_000  # bytes

# `[text](target)` and `![alt](target)`, with an optional "title" after the target.
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^[ \t]*(```|~~~).*?^[ \t]*\1[^\n]*$", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"(`+)(.+?)\1", re.DOTALL)
EXTERNAL = ("http://", "https://", "mailto:")


def _strip_code(text: str) -> str:
    """The text with fenced code blocks removed and brackets inside code spans neutralised.

    A code span may be a link's text (``[`x`](path)``), so spans are kept, only their
    brackets and parentheses, which are never Markdown syntax there, are replaced.
    """
    text = FENCE.sub("", text)
    return CODE_SPAN.sub(lambda m: m.group(1) + re.sub(r"[\[\]()]", "_", m.group(2)) + m.group(1), text)


def links(path: Path) -> list[str]:
    """Every relative link and image target in a Markdown file, without its ``#anchor``."""
    out = []
    for target in LINK.findall(_strip_code(path.read_text(encoding="utf-8"))):
        if target.startswith(EXTERNAL) or target.startswith("#"):
            continue
        out.append(unquote(target.split("#", 1)[0]))
    return out


def broken_links(path: Path) -> list[str]:
    """The relative targets in ``path`` that name no existing file, relative to its folder."""
    return [t for t in links(path) if not (path.parent / t).is_file()]


def _checked_pages() -> list[Path]:
    return [README, *sorted((ROOT / "docs").rglob("*.md")), ROOT / "benchmarks" / "README.md"]


def _docs_pages() -> list[Path]:
    """The written pages: a table that a command wrote beside its figure (same stem) is output, not a page."""
    pages = [*(ROOT / "docs").glob("*.md"), *(ROOT / "docs" / "results").glob("*.md")]
    return sorted(p for p in pages if not p.with_suffix(".png").exists())


def test_readme_is_a_front_door() -> None:
    size = README.stat().st_size
    assert size <= README_LIMIT, f"README.md is {size} bytes, over {README_LIMIT}: move text into docs/"


def test_every_relative_link_and_image_resolves() -> None:
    bad = {str(p.relative_to(ROOT)): broken_links(p) for p in _checked_pages()}
    bad = {page: targets for page, targets in bad.items() if targets}
    assert not bad, f"links to files that do not exist: {bad}"


def test_the_pages_hold_links() -> None:
    # Guards the checker itself: were the pattern to stop matching, every page would pass.
    assert len(links(README)) >= 20
    assert any(t.endswith(".png") for t in links(README))


def test_every_docs_page_is_linked_from_the_readme() -> None:
    linked = {(ROOT / t).resolve() for t in links(README)}
    pages = _docs_pages()
    assert {ROOT / "docs" / "simulator.md", ROOT / "docs" / "results" / "table1.md"} <= set(pages)
    missing = [str(p.relative_to(ROOT)) for p in pages if p.resolve() not in linked]
    assert not missing, f"docs pages the README does not link: {missing}"


def test_the_checker_finds_a_broken_link(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "there.md").write_text("# there\n")
    (tmp_path / "x.png").write_bytes(b"\x89PNG")
    page = tmp_path / "sub" / "page.md"
    page.write_text(
        "A [good link](there.md#a-section), an [image](../x.png) and ![an image](../x.png),\n"
        "a [web link](https://example.com/missing.md), [mail](mailto:a@b.c), [an anchor](#top),\n"
        "a [broken link](missing.md#part), ![a broken image](missing.png) and `[code](nowhere.md)`.\n"
        "\n```bash\necho [not a link](nowhere-either.md)\n```\n"
    )
    assert broken_links(page) == ["missing.md", "missing.png"]
    assert links(page) == ["there.md", "../x.png", "../x.png", "missing.md", "missing.png"]
