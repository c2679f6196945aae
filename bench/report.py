"""Write one benchmark's results into its own section of BENCHMARKS.md.

Each benchmark owns the text between ``<!-- BEGIN name -->`` and ``<!-- END name -->``;
rerunning it replaces that section only, so benchmarks never clobber each other.
"""

from __future__ import annotations

import fcntl
import os
import platform
import re
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS = ROOT / "BENCHMARKS.md"
HEADER = "# Benchmarks\n\nEvery section below is written by the command it names; rerun that command to refresh it.\n"


def machine_line() -> str:
    return (
        f"_Measured {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC on {platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}._"
    )


def update_section(name: str, markdown: str) -> Path:
    """Replace (or append) the section called ``name`` with ``markdown``."""
    block = f"<!-- BEGIN {name} -->\n{markdown.rstrip()}\n\n{machine_line()}\n<!-- END {name} -->"
    lock = BENCHMARKS.with_suffix(".lock")
    with open(lock, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        text = BENCHMARKS.read_text() if BENCHMARKS.exists() else HEADER
        pattern = re.compile(rf"<!-- BEGIN {re.escape(name)} -->.*?<!-- END {re.escape(name)} -->", re.S)
        text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
        tmp = BENCHMARKS.with_suffix(".tmp")
        tmp.write_text(text)
        os.replace(tmp, BENCHMARKS)
    return BENCHMARKS
