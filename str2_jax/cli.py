"""What the absl-flag CLIs (train, evaluate, sweep) share."""

from __future__ import annotations

import sys
from collections.abc import Callable


def quiet_logs() -> None:
    """orbax logs every file it writes at INFO through absl; keep warnings and errors only."""
    from absl import logging

    logging.set_verbosity(logging.WARNING)


def run(body: Callable[[], int | None], argv: list[str] | None = None) -> int:
    """Parses the absl flags the caller defined, runs `body()` and returns its exit code (None: 0).
    absl's `app.run` ends in `sys.exit`; a clean exit is caught so the code gets out."""
    from absl import app

    result = {"code": 0}

    def main(_):
        quiet_logs()
        result["code"] = body() or 0

    try:
        app.run(main, argv=argv or sys.argv)
    except SystemExit as e:
        if e.code not in (None, 0):
            raise
    return result["code"]
