"""What the CLIs share: one `error:` line and exit code 2 for bad input (the traceback too with
`--verbose`), and for the absl-flag CLIs (train, evaluate, sweep) the flag parsing and XLA's
persistent compilation cache (`machine.compilation_cache`)."""

from __future__ import annotations

import logging as logging_std
import re
import sys
from collections.abc import Callable

from str2_jax.machine import compilation_cache


class _DropNotes(logging_std.Filter):
    """Drops log records that are notes, not warnings: orbax warns that a manager opened
    read-only (as `evaluate` does on purpose) is read only."""

    def filter(self, record: logging_std.LogRecord) -> bool:
        return "is read only" not in record.getMessage()


def quiet_logs() -> None:
    """orbax logs every file it writes at INFO through absl; keep warnings and errors only."""
    from absl import logging

    logging.set_verbosity(logging.WARNING)
    # absl's handler (under absl.app) and the "absl" logger itself (a CLI without absl.app)
    for target in (logging.get_absl_handler(), logging_std.getLogger("absl")):
        if not any(isinstance(f, _DropNotes) for f in target.filters):
            target.addFilter(_DropNotes())


EXIT_BAD_INPUT = 2
VERBOSE_HELP = "with an error, print its traceback too"


def bad_input(e: BaseException | str, verbose: bool = False, hint: str = "") -> int:
    """Says a bad-input error as one `error:` line (and `hint` on a second), after its traceback
    when `verbose`; returns EXIT_BAD_INPUT. A SystemExit(str) already carries its "error: ..."."""
    import traceback

    if verbose and isinstance(e, BaseException):
        traceback.print_exception(e.__cause__ or e.__context__ or e, file=sys.stderr)
    text = e.code if isinstance(e, SystemExit) else f"error: {e}"
    print(text + (f"\n{hint}" if hint else ""), file=sys.stderr)
    return EXIT_BAD_INPUT


def flag_error(e: BaseException) -> str:
    """One line for an error raised while the flags (and the config file they name) are parsed:
    ml_collections raises a KeyError / AttributeError whose text is a quoted repr with its
    "Did you mean" on a second line, and a missing file as a multi-line "Attempted ..." list."""
    text = str(e.args[0]) if e.args else str(e)
    missing = re.search(r"No such file or directory: '([^']+)'", text)
    if missing:
        return f"{missing.group(1)}: no such config file"
    text = text.strip()
    if len(text) > 1 and text[0] == text[-1] and text[0] in "'\"":  # a repr of the message
        text = text[1:-1].replace("\\'", "'").replace("\\n", "\n")
    return "; ".join(line.strip() for line in text.splitlines() if line.strip())


def run(body: Callable[[], int | None], argv: list[str] | None = None) -> int:
    """Parses the absl flags the caller defined, runs `body()` and returns its exit code (None: 0).
    A flag or config-file error is one `error:` line and exit code 2, before anything runs.
    absl's `app.run` ends in `sys.exit`; a clean exit is caught so the code gets out."""
    from absl import app, flags

    if "verbose" not in flags.FLAGS:
        flags.DEFINE_bool("verbose", False, VERBOSE_HELP)

    def parse(args: list[str]) -> list[str]:
        """absl's parse, with a flag or config-file error said in one line (exit 2)."""
        try:
            rest = flags.FLAGS(args)
            for name in list(flags.FLAGS):
                value = getattr(flags.FLAGS, name)
                if type(value).__module__.startswith("ml_collections"):
                    value.get("model_name")  # a config file's load error surfaces on first use
        except (flags.Error, KeyError, AttributeError, ValueError, TypeError, OSError) as e:
            print(f"error: {flag_error(e)}", file=sys.stderr)
            raise SystemExit(EXIT_BAD_INPUT) from None
        return rest

    result = {"code": 0}

    def main(_):
        from str2_jax.config import ConfigError
        from str2_jax.data.cache_source import CacheError
        from str2_jax.data.scenario import ScenarioError

        quiet_logs()
        compilation_cache()
        try:
            result["code"] = body() or 0
        except (ConfigError, ScenarioError, CacheError) as e:  # bad input, found while running
            result["code"] = bad_input(e, flags.FLAGS.verbose)
        except SystemExit as e:
            if not isinstance(e.code, str):
                raise
            result["code"] = bad_input(e, flags.FLAGS.verbose)

    try:
        app.run(main, argv=argv or sys.argv, flags_parser=parse)
    except SystemExit as e:
        if isinstance(e.code, str):  # SystemExit("error: ..."): bad input, said in one line
            print(e.code, file=sys.stderr)
            return EXIT_BAD_INPUT
        if e.code == EXIT_BAD_INPUT:
            return EXIT_BAD_INPUT
        if e.code not in (None, 0):
            raise
    return result["code"]


def run_config(spec: str, overrides: list[str]):
    """A run config as train, evaluate and simulate read `--config` (`configs/X.py[:arg]` and
    `--config.key=value` overrides, ml_collections' parsing); a bad one raises ValueError in one line."""
    from absl import flags
    from ml_collections import config_flags

    from str2_jax import config as cfg

    values = flags.FlagValues()
    argv = ["str2_jax", f"--config={spec}", *overrides]
    # ml_collections reads the overrides from sys.argv unless it is given the argv
    config_flags.DEFINE_config_file("config", None, "run config", flag_values=values, sys_argv=argv)
    try:
        values(argv)
        config = values.config
        config.get("model_name")  # a config file's load error surfaces on first use
        cfg.validate(config)
    except (flags.Error, KeyError, AttributeError, ValueError, TypeError, OSError) as e:
        raise ValueError(flag_error(e)) from e
    return config
