"""The machine line every benchmark prints."""

from __future__ import annotations

import os
import platform

from str2_jax.machine import cpu_name


def describe(extra: str = "") -> str:
    return f"machine: {cpu_name()}; {os.cpu_count()} cores; Python {platform.python_version()}" + (
        f"; {extra}" if extra else ""
    )
