"""One exception hierarchy, and the one handler that turns it into a single line for the user."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Callable

log = logging.getLogger(__name__)


class KoopgaitError(Exception):
    """Base of every error koopgait reports to a user. Its text is one line: what and where."""

    exit_code = 1


class InputError(KoopgaitError):
    """A file or folder given to koopgait is missing, malformed or inconsistent."""

    exit_code = 2

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{path}: {problem}")


class ConfigError(InputError):
    """A configuration file or override is invalid (unknown key, wrong type, bad value)."""


class RecordingError(InputError):
    """A recording folder violates the canonical format (DESIGN.md "The recording")."""


class NotImplementedStageError(KoopgaitError):
    """A stage or option that is planned but not built yet."""

    exit_code = 3


def run_cli(main: Callable[[], int | None], debug: bool) -> int:
    """Run `main`; a KoopgaitError becomes one line on stderr and its exit code (traceback with debug)."""
    try:
        return int(main() or 0)
    except KoopgaitError as exc:
        if debug:
            raise
        print(f"koopgait: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("koopgait: interrupted", file=sys.stderr)
        return 130
