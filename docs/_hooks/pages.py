"""MkDocs hooks: the home page is README.md (one text for the repository and the site), and
the results index lists the dated results pages the benchmarks write, newest first."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"
DATED = re.compile(r"^(\d{4}-\d{2}-\d{2})-(.+)\.md$")


def on_page_markdown(markdown: str, page: Any, **_: Any) -> str:
    if page.file.src_uri == "index.md":
        # README links point into docs/ from the repository root; the site's root is docs/.
        readme = (ROOT / "README.md").read_text()
        return readme.replace("](docs/results/)", "](results/index.md)").replace("](docs/", "](")
    if page.file.src_uri == "results/index.md":
        rows = []
        for path in sorted(RESULTS.glob("*.md"), reverse=True):
            match = DATED.match(path.name)
            if match is None:
                continue
            title = path.read_text().splitlines()[0].lstrip("# ").strip()
            rows.append(f"- {match.group(1)}: [{title}]({path.name})")
        return markdown.split("<!--")[0] + "\n".join(rows) + "\n"
    return markdown
