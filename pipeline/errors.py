"""Errors and data safety: one exception hierarchy, the one handler that turns it into a single line for the
user, and the atomic file write every output goes through (a crash leaves the old file or none)."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import tempfile
from pathlib import Path
from typing import IO, Callable, Iterator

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


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "w") -> Iterator[IO]:
    """Open a temporary sibling of `path` for writing; rename it over `path` only if the block succeeds.

    The file gets the permissions a plain `open` would give (umask applied); the folder is created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".partial")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
