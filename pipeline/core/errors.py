"""Errors and data safety: one exception hierarchy, the one handler that turns it into a single line for the
user, the atomic file write every output goes through (a crash leaves the old file or none), and the small
checks every reader validates with (a bounded quote of a bad value, finite numbers, small YAML files, regular
files)."""

from __future__ import annotations

import contextlib
import logging
import math
import os
import reprlib
import stat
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

    def __reduce__(self):  # pickled as its two arguments: it crosses from helper processes
        return type(self), (self.path, self.problem)


class OutputError(InputError):
    """An output path koopgait refuses or fails to write: an input, a folder holding files koopgait did not
    write, one in use by another koopgait command, or one that cannot be written."""


class ConfigError(InputError):
    """A configuration file or override is invalid (unknown key, wrong type, bad value)."""


class RecordingError(InputError):
    """A recording folder violates the canonical format (DESIGN.md "The recording")."""


class HelperProcessError(KoopgaitError):
    """A helper process died (killed, out of memory, crashed) before it returned its share of the work."""


class MissingExtraError(KoopgaitError):
    """An option needs an optional dependency (a koopgait extra) that is not installed."""

    exit_code = 3


class NotImplementedStageError(KoopgaitError):
    """A stage or option that is planned but not built yet."""

    exit_code = 3


class CameraLostError(KoopgaitError):
    """A connected camera stopped sending frames mid-stream (`koopgait live`); what was estimated is kept."""

    exit_code = 4


EXIT_CODES = (
    (0, "success"),
    (1, "a batch finished with failed recordings (see its summary.csv), a helper process died, or an internal "
        "error (a bug: --debug shows its traceback)"),
    (2, "bad input: a missing or malformed recording, file, config key or option (a usage error too), or an "
        "output koopgait refuses to write (an input, or a folder holding files it did not write, without "
        "--overwrite)"),
    (3, "an optional extra is not installed (the line names the pip install), or the option is not built yet"),
    (4, "koopgait live lost its camera mid-stream: the outputs of what was estimated until then are written"),
    (130, "interrupted (Ctrl-C): a run leaves its previous output as it was; a batch keeps the recordings that "
          "finished"),
)
"""The exit codes of `koopgait` (KoopgaitError.exit_code and its subclasses', run_cli, a batch's failures)."""


def exit_codes_text(width: int = 79) -> str:
    """EXIT_CODES as an aligned table wrapped to `width` columns, for `koopgait --help` and README."""
    import textwrap

    return "\n".join(textwrap.fill(meaning, width, initial_indent=f"  {code:>3}  ", subsequent_indent=" " * 7)
                     for code, meaning in EXIT_CODES)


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


# --------------------------------------------------------------------------------------------------
# checks at the boundary


MAX_YAML_BYTES = 1_000_000
"""recording.yaml, a config, a rig or a noise model holds a few kB; a bigger file is refused before it is
parsed (PyYAML's pure-Python parser takes about 0.4 s per MB)."""
MAX_QUOTE = 100
"""An error message quotes a bad value in at most about this many characters."""


class _ShortRepr(reprlib.Repr):
    """reprlib's bounded repr (it never builds the whole repr of a nested value), also for huge integers."""

    def __init__(self):
        super().__init__()
        self.maxlevel, self.maxlist, self.maxtuple, self.maxdict, self.maxset = 3, 6, 6, 4, 4
        self.maxstring, self.maxlong, self.maxother = 60, 40, 60

    def repr_int(self, x, level):
        if x.bit_length() > 128:  # repr() of a 5000-digit integer raises ValueError (int_max_str_digits)
            return f"<an integer of about {round(x.bit_length() * math.log10(2))} digits>"
        return super().repr_int(x, level)


_SHORT_REPR = _ShortRepr()


def quote(value) -> str:
    """repr(value) for an error message, at most about MAX_QUOTE characters. A bad value can be huge: a
    YAML alias bomb (a million strings from a 1 kB file), a 200 kB CSV cell, an integer of 400 digits."""
    text = _SHORT_REPR.repr(value)
    return text if len(text) <= MAX_QUOTE else text[:MAX_QUOTE - 3] + "..."


def finite_number(value) -> float | None:
    """A YAML or JSON number as a finite float; None for anything else: not a number (a bool is not one),
    NaN or infinite, or an integer too large for a float (float() raises OverflowError)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def load_yaml(path: str | Path, error: type[InputError] = InputError, missing: str = "not found"):
    """yaml.safe_load of a small input file, or one `error` naming it: missing (the problem `missing`),
    unreadable, bigger than MAX_YAML_BYTES, not UTF-8, or not valid YAML."""
    import yaml

    path = Path(path)
    size = regular_file(path, error, missing)
    try:
        if size > MAX_YAML_BYTES:
            raise error(path, f"{size / 1e6:.1f} MB; expected a small YAML file (at most {MAX_YAML_BYTES / 1e6:g} "
                              "MB)")
        with path.open("rb") as f:  # at most MAX_YAML_BYTES + 1 bytes, should the file grow after the check
            data = f.read(MAX_YAML_BYTES + 1)
        if len(data) > MAX_YAML_BYTES:
            raise error(path, f"more than {MAX_YAML_BYTES / 1e6:g} MB; expected a small YAML file")
        text = data.decode("utf-8")
    except FileNotFoundError:
        raise error(path, missing) from None
    except UnicodeDecodeError as exc:
        raise error(path, f"not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start}); "
                          "expected a YAML file") from None
    except OSError as exc:
        raise error(path, f"unreadable ({exc.strerror or exc})") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        first_line = str(exc).split("\n")[0][:MAX_QUOTE]
        raise error(path, f"not valid YAML ({first_line})") from None
    except ValueError as exc:  # a constructor: a date like 2001-13-45, an integer beyond int_max_str_digits
        raise error(path, f"not valid YAML (a value that cannot be read: {str(exc)[:MAX_QUOTE]})") from None
    except RecursionError:
        raise error(path, "not valid YAML (nested too deeply)") from None


def _file_kind(mode: int) -> str:
    for test, kind in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a device"),
                       (stat.S_ISBLK, "a device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return "not a plain file"


def regular_file(path: str | Path, error: type[InputError] = InputError, missing: str = "not found") -> int:
    """The size of the input file `path` (its st_size), or one `error` naming it: missing (the problem
    `missing`), or a folder, FIFO, device or socket. Checked with os.stat before any open: a FIFO with no
    writer blocks open() forever, and /dev/zero reports size 0 and never ends, so a size check alone
    trusts them (a symlink counts as what it points to)."""
    path = Path(path)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise error(path, missing) from None
    except OSError as exc:
        raise error(path, f"unreadable ({exc.strerror or exc})") from None
    if not stat.S_ISREG(info.st_mode):
        raise error(path, f"is {_file_kind(info.st_mode)}, not a regular file")
    return info.st_size
