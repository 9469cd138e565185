"""Every relative link in README.md and docs/*.md resolves.

A link to a file must name a file or folder of the repository; a `#anchor`
into a markdown page (or within the same page) must name one of its headings,
by GitHub's rule for heading ids, or an explicit `<a id=...>`. Links inside
code (fenced blocks, inline spans) are not links; `http:`, `https:` and
`mailto:` ones are not checked (no network here).
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

FENCE = re.compile(r"^[ \t]*(`{3,}|~{3,})[^\n]*\n.*?^[ \t]*\1[ \t]*$", re.M | re.S)
INLINE_CODE = re.compile(r"(`+)(?!`)(.+?)(?<!`)\1(?!`)")
# [text](target "title") and ![alt](target); the text may hold one level of [brackets].
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^()\s<>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE = re.compile(r"^[ \t]{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+\"[^\"]*\")?\s*$", re.M)
HTML_LINK = re.compile(r"<(?:a|img)\b[^>]*?\b(?:href|src)=\"([^\"]+)\"", re.I)
HTML_ANCHOR = re.compile(r"<a\b[^>]*?\b(?:id|name)=\"([^\"]+)\"", re.I)
ATX_HEADING = re.compile(r"^[ \t]{0,3}(#{1,6})[ \t]+(.*?)(?:[ \t]+#+)?[ \t]*$", re.M)
SCHEME = re.compile(r"^[a-z][a-z0-9+.-]*:", re.I)


def prose(text: str) -> str:
    """The text with code removed: fenced blocks dropped, inline spans
    replaced by a word (so `[`x`](y)` stays a link)."""
    text = FENCE.sub("", text)
    return INLINE_CODE.sub("code", text)


def slug(heading: str) -> str:
    """GitHub's id for a heading: the rendered text, lower-cased, every
    character but letters, digits, `_`, `-` and spaces dropped, spaces -> `-`."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link: its text
    text = re.sub(r"<[^>]+>", "", text)  # inline HTML
    text = text.replace("`", "").replace("*", "").replace("~~", "")
    return re.sub(r"[^\w\- ]", "", text.lower()).replace(" ", "-")


@cache
def anchors(page: Path) -> frozenset[str]:
    text = FENCE.sub("", page.read_text())
    seen: dict[str, int] = {}
    out = set(HTML_ANCHOR.findall(text))
    for _, heading in ATX_HEADING.findall(text):
        base = slug(heading)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")  # GitHub numbers repeats: x, x-1, x-2
    return frozenset(out)


def links(text: str) -> list[str]:
    body = prose(text)
    return INLINE_LINK.findall(body) + REFERENCE.findall(body) + HTML_LINK.findall(body)


def broken_links(page: Path, root: Path = ROOT) -> list[str]:
    problems = []
    for target in links(page.read_text()):
        if SCHEME.match(target):
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.is_relative_to(root.resolve()):
            problems.append(f"{target}: outside the repository")
        elif not dest.exists():
            problems.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            problems.append(f"{target}: no heading #{anchor} in {dest.name}")
    return problems


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    assert broken_links(page) == []


def test_the_pages_do_link():
    """The check has something to check: the README links every page of docs/."""
    readme = {t.partition("#")[0] for t in links((ROOT / "README.md").read_text())}
    assert {f"docs/{p.name}" for p in PAGES if p.parent.name == "docs"} <= readme


@pytest.mark.parametrize(
    "heading, expected",
    [
        ("Safety: what stops the robot, and the one thing that cannot", "safety-what-stops-the-robot-and-the-one-thing-that-cannot"),
        ("ROS 2: `run --ros2`", "ros-2-run---ros2"),
        ("Identities: `certs`", "identities-certs"),
        ("`D` McuData, 116 bytes (firmware of Nov 2025, the reference revision)", "d-mcudata-116-bytes-firmware-of-nov-2025-the-reference-revision"),
        ("Motion safety at the edges (`tests/test_safety.py`)", "motion-safety-at-the-edges-teststest_safetypy"),
        ("See [the page](usage.md) **now**", "see-the-page-now"),
    ],
)
def test_slugs_follow_github(heading, expected):
    assert slug(heading) == expected


def test_a_broken_link_or_anchor_is_reported(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# A\n\n## Same\n\n## Same\n\ntext\n")
    page = tmp_path / "README.md"
    page.write_text(
        "[ok](docs/a.md#same-1) [ok](#top) [ok](https://example.org/x)\n"
        "[gone](docs/b.md) [no anchor](docs/a.md#same-2) [here](#nowhere)\n"
        "[up](../outside.md)\n\n# Top\n\n```sh\n[not a link](nowhere.md)\n```\n`[nor this](nowhere.md)`\n"
    )
    assert broken_links(page, root=tmp_path) == [
        "docs/b.md: no such file",
        "docs/a.md#same-2: no heading #same-2 in a.md",
        "#nowhere: no heading #nowhere in README.md",
        "../outside.md: outside the repository",
    ]
