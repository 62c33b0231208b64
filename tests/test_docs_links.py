"""Every relative link in the README and the docs points at a file that exists, and every
``#anchor`` at a heading of that page (GitHub's slugs), so a moved file or a renamed section
cannot leave a dead link behind."""

from __future__ import annotations

import re
from pathlib import Path

from experiments.publish import documents

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*$", re.M)
FENCE = re.compile(r"^```.*?^```", re.M | re.S)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but ``-`` and ``_`` dropped,
    spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    text = FENCE.sub("", page.read_text())
    return {slug(h) for h in HEADING.findall(text)}


def links(page: Path) -> list[str]:
    text = FENCE.sub("", page.read_text())
    text = re.sub(r"`[^`\n]*`", "", text)
    return [t for t in LINK.findall(text) if not re.match(r"[a-z]+:", t)]


def test_slug_follows_github():
    assert slug("`make bench-gpu` — the grid on one GPU (`experiments/bench_gpu.py`)") == (
        "make-bench-gpu--the-grid-on-one-gpu-experimentsbench_gpupy"
    )
    assert slug("The quadruped with the paper's reward") == "the-quadruped-with-the-papers-reward"


def test_every_relative_link_resolves():
    dead = []
    for page in documents(ROOT):
        for target in links(page):
            path, _, anchor = target.partition("#")
            linked = (page.parent / path).resolve() if path else page
            if not linked.exists():
                dead.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and linked.suffix == ".md" and anchor not in anchors(linked):
                dead.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not dead, "dead links:\n" + "\n".join(dead)
