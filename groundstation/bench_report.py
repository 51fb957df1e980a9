"""Dated Markdown results pages written by the benchmarks (``--report PATH.md``)."""

from __future__ import annotations

import datetime
import os
import platform
from pathlib import Path
from typing import Any


def machine() -> str:
    """One line on the machine the numbers come from."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores ({model}), {platform.system()} {platform.release()}"


def write_report(path: Path, title: str, intro: str, sections: list[tuple[str, str]]) -> None:
    """A page: title, date and machine, an introduction, then (heading, Markdown) sections."""
    today = datetime.date.today().isoformat()
    lines = [f"# {title}", "", f"Measured {today} on {machine()}.", "", intro, ""]
    for heading, body in sections:
        lines += [f"## {heading}", "", body.rstrip(), ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))


def table(header: list[str], rows: list[list[Any]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join("" if v is None else str(v) for v in row) + " |" for row in rows]
    return "\n".join(out)
