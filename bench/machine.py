"""The machine line every benchmark prints."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe(extra: str = "") -> str:
    return f"machine: {cpu_name()}; {os.cpu_count()} cores; Python {platform.python_version()}" + (
        f"; {extra}" if extra else ""
    )
