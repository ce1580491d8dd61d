"""Every relative link in README.md and docs/ points at a file that exists, and at a heading that exists.

Anchors are GitHub's: the heading lower-cased, punctuation other than hyphens dropped, spaces made hyphens,
``-1``, ``-2`` ... for repeats. Links inside code blocks are not links. A new user follows these links first;
a moved heading breaks them silently otherwise.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FENCE = re.compile(r"```.*?```", re.S)


def slug(heading: str) -> str:
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for m in re.finditer(r"^#{1,6} (.+)$", FENCE.sub("", path.read_text()), flags=re.M):
        base = slug(m.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def test_relative_links_and_anchors_resolve() -> None:
    files = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    bad = []
    for f in files:
        for m in re.finditer(r"\]\(([^)\s]+)\)", FENCE.sub("", f.read_text())):
            link = m.group(1)
            if link.startswith(("http://", "https://", "mailto:")):
                continue
            path, _, frag = link.partition("#")
            target = (f.parent / path).resolve() if path else f.resolve()
            where = f"{f.relative_to(ROOT)}: ({link})"
            if not target.exists():
                bad.append(f"{where}: no such file")
            elif frag and target.suffix == ".md" and frag not in anchors(target):
                bad.append(f"{where}: no heading #{frag} in {target.relative_to(ROOT)}")
    assert not bad, "\n".join(bad)
