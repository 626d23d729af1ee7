"""The folders and files koopgait writes: what it may replace, and how a result lands only when complete.

Every folder koopgait writes into holds a manifest of what koopgait wrote there:

    OUT/koopgait.json   {"files": {relative path: {"bytes", "sha256"}}, "folders": [...], "state", "command", ...}
    OUT/.koopgait.lock  held (flock) while a command writes OUT: a second command is refused, not interleaved

koopgait replaces or removes a file only where that manifest lists it with the same size and hash: any other
file is the user's. An OUT holding files koopgait did not write is refused, unless `overwrite`, which lets
koopgait replace the files whose names it writes and leaves every other file alone. An OUT equal to,
inside or holding an input recording is refused always. `folders` lists sub-folders that are output folders of their
own (a batch's OUT/<recording>/), each with its own manifest.

A command's new files are written into a hidden staging folder inside OUT (`OutputFolder.staged`) and
moved into place when the command succeeds (`commit`), so OUT never mixes two runs: a failed run leaves the
previous run's files as they were, and the failure is appended to OUT/run.log when the command keeps one.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import shutil
import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, Iterable, Iterator

from pipeline import __version__
from pipeline.core.errors import KoopgaitError, OutputError, atomic_file

log = logging.getLogger(__name__)

MANIFEST = "koopgait.json"
LOCK = ".koopgait.lock"
_STAGING = ".koopgait-staging-"
_PARTIAL = ".partial"
"""atomic_file's temporary names end so: one left by a killed process is koopgait's own."""
_LISTED_FOREIGN = 5
"""A refusal names at most this many of the files koopgait did not write."""


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _entry(path: Path) -> dict:
    return {"bytes": path.stat().st_size, "sha256": _sha256(path)}


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def check_not_input(out: Path, inputs: Iterable[str | Path]) -> None:
    """Refuse an output path equal to or inside an input (a recording folder or file), or holding one."""
    out = Path(out).resolve()
    for source in inputs:
        source = Path(source).resolve()
        if _inside(out, source):
            raise OutputError(out, f"is {'the input' if out == source else 'inside the input'} {source}; "
                                  "koopgait never writes into its inputs: choose an --out outside it")
        if source.parent != source and _inside(source, out) and source.is_dir():
            raise OutputError(out, f"holds the input {source}; choose an --out that holds no input")


def writable_error(exc: OSError) -> str:
    """The reason an OSError gives for a folder or file that cannot be written, for one line."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return "the disk is full"
    if exc.errno == errno.EROFS:
        return "on a read-only file system"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return "permission denied (read-only or immutable)"
    return exc.strerror or str(exc)


class OutputFolder:
    """One command's hold on a folder it writes: locked, checked, with the manifest of koopgait's files.

        with OutputFolder(out, "run", inputs=[recording], overwrite=False) as folder:
            link_file(out / "stages/perception.npz", folder.staging / "stages/perception.npz")  # kept
            ... write the new files into folder.staging ...
        # success: the staged files replace the previous run's; failure: the previous run's stay

    `staged=False` writes go straight into OUT (a batch's summary, which shows progress) and are listed with
    `record`. `log_name`: the command's log, in the staging folder while it runs; on a failure it is
    appended to OUT's own, ending with the error.
    """

    def __init__(self, path: str | Path, command: str, inputs: Iterable[str | Path] = (), overwrite: bool = False,
                 staged: bool = True, log_name: str | None = None):
        self.path = Path(path)
        self.command, self.overwrite, self.staged, self.log_name = command, overwrite, staged, log_name
        if self.path.exists() and not self.path.is_dir():
            raise OutputError(self.path, "exists and is not a folder; choose another --out")
        check_not_input(self.path, inputs)
        check_writable(self.path)
        self.staging = self.path / f"{_STAGING}{os.getpid()}-{uuid.uuid4().hex[:8]}" if staged else self.path
        self._lock: IO | None = None
        self._created = False
        self._old: dict = {}
        self._foreign: set[str] = set()
        self.committed = False

    # ------------------------------------------------------------------ entering: check, lock, read
    def __enter__(self) -> OutputFolder:
        self._created = not self.path.exists()
        self._lock = _take_lock(self.path, self.path)
        try:
            self._old = read_manifest(self.path)
            self._clear_leftovers()
            self._foreign = set(foreign_files(self.path, self._old))
            if self._foreign and not self.overwrite:
                names = sorted(self._foreign)
                more = f" and {len(names) - _LISTED_FOREIGN} more" if len(names) > _LISTED_FOREIGN else ""
                raise OutputError(self.path, f"holds files koopgait did not write ({', '.join(names[:_LISTED_FOREIGN])}"
                                            f"{more}); choose an empty or new --out, or pass --overwrite to replace "
                                            "only the files koopgait writes")
            try:
                if self.staged:
                    self.staging.mkdir()
                elif not self._old:
                    self._write_manifest({}, "running")
            except OSError as exc:
                raise OutputError(self.path, f"cannot be written: {writable_error(exc)}") from None
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                try:
                    self.commit()
                except OSError as failure:
                    self._fail(failure)
                    exc = failure
            else:
                self._fail(exc)
        finally:
            self._release()
            if exc is not None and self._created:
                self._remove_if_empty()
        if isinstance(exc, OSError) and exc.errno in _UNWRITABLE:
            raise OutputError(self.path, f"cannot be written: {writable_error(exc)}; the new results were not "
                                        "kept") from None
        if exc_type is None and exc is not None:
            raise exc

    # ------------------------------------------------------------------ during the command
    def children(self, names: Iterable[str]) -> None:
        """`OUT/<name>` are output folders of their own (each with its own manifest): this one's checks skip
        them."""
        self._old = dict(self._old, folders=sorted(set(self._old.get("folders", ())) | set(names)))
        self._write_manifest(self._old.get("files", {}), self._old.get("state", "running"))

    def record(self, *relpaths: str) -> None:
        """Files written straight into OUT (staged=False) are koopgait's: list them now."""
        files = dict(self._old.get("files", {}))
        files.update({rel: _entry(self.path / rel) for rel in relpaths})
        self._write_manifest(files, self._old.get("state", "running"))

    @contextlib.contextmanager
    def open(self, relpath: str, mode: str = "w") -> Iterator[IO]:
        """atomic_file for a direct write (staged=False) that lists the file once it is in place."""
        with atomic_file(self.path / relpath, mode) as f:
            yield f
        self.record(relpath)

    def invalidate(self, relpaths: Iterable[str]) -> None:
        """Remove koopgait's own files of an earlier command that this one will write anew (staged=False): a
        failure then leaves none of them looking current."""
        files = dict(self._old.get("files", {}))
        for rel in relpaths:
            if rel in files and rel not in self._foreign:
                (self.path / rel).unlink(missing_ok=True)
                del files[rel]
        self._write_manifest(files, "running")

    # ------------------------------------------------------------------ leaving
    def commit(self) -> None:
        """Move the staged files into OUT, remove the previous run's files this run replaced or made stale,
        and write the manifest (state complete)."""
        old_files = self._old.get("files", {})
        if not self.staged:
            self._write_manifest(old_files, "complete")
            self.committed = True
            return
        new = sorted(str(p.relative_to(self.staging)) for p in self.staging.rglob("*") if p.is_file())
        entries = {rel: _entry(self.staging / rel) for rel in new}
        files = entries
        stale = [rel for rel in old_files if rel not in files and rel not in self._foreign]
        self._write_manifest(files, "committing")
        for rel in new:
            target = self.path / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(self.staging / rel, target)
        for rel in stale:
            (self.path / rel).unlink(missing_ok=True)
            _remove_empty_parents(self.path / rel, self.path)
        self._write_manifest(files, "complete")
        shutil.rmtree(self.staging, ignore_errors=True)
        self.committed = True
        log.debug("%s: committed %d files, removed %d stale", self.path, len(new), len(stale))

    def _fail(self, exc: BaseException) -> None:
        """Discard the staged files; append the command's log and its error to OUT's log."""
        with contextlib.suppress(OSError):
            staged_log = self.staging / self.log_name if self.staged and self.log_name else None
            self._old = _record_failure(self.path, self._old, self.command, self.log_name, exc, staged_log,
                                        self._foreign)
        if self.staged:
            shutil.rmtree(self.staging, ignore_errors=True)

    def _remove_if_empty(self) -> None:
        """A folder this command created and failed before writing anything into: removed again."""
        with contextlib.suppress(OSError):
            if {p.name for p in self.path.iterdir()} <= {MANIFEST, LOCK}:
                for name in (MANIFEST, LOCK):
                    (self.path / name).unlink(missing_ok=True)
                self.path.rmdir()

    def _release(self) -> None:
        if self._lock is not None:
            self._lock.close()  # releases the flock
            self._lock = None

    def _write_manifest(self, files: dict, state: str, error: str | None = None) -> None:
        self._old = _save_manifest(self.path, self.command, state, files, self._old.get("folders", ()), error)

    def _clear_leftovers(self) -> None:
        """A staging folder or partial file left by a killed koopgait (this folder is locked: none is live)."""
        for p in self.path.iterdir():
            if p.name.startswith(_STAGING) and p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            elif p.name.startswith(".") and p.name.endswith(_PARTIAL) and p.is_file():
                p.unlink(missing_ok=True)


_UNWRITABLE = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM)


def _take_lock(folder: Path, shown: Path) -> IO:
    """Create `folder` if need be and take its lock, or one InputError naming `shown`: it cannot be written,
    or another koopgait command holds it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        handle = open(folder / LOCK, "a")
    except OSError as exc:
        raise OutputError(shown, f"cannot be written: {writable_error(exc)}") from None
    try:
        import fcntl
    except ImportError:  # no flock where fcntl is missing: no lock
        return handle
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise OutputError(shown, "is in use by another koopgait command; wait for it to finish or choose another "
                                "--out") from None
    return handle


def _save_manifest(folder: Path, command: str, state: str, files: dict, folders: Iterable[str] = (),
                   error: str | None = None) -> dict:
    manifest = {"koopgait_version": __version__, "command": command, "state": state,
                "folders": sorted(folders), "files": dict(sorted(files.items()))}  # no clock: the same run, the same bytes
    if error is not None:
        manifest["last_error"] = error
    with atomic_file(folder / MANIFEST) as f:
        json.dump(manifest, f, indent=1)
    return manifest


def link_file(source: Path, target: Path) -> None:
    """target becomes the same file as source (a hard link, else a copy), replacing it atomically."""
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(f".{target.name}.link{_PARTIAL}")
    partial.unlink(missing_ok=True)
    try:
        os.link(source, partial)
    except OSError:
        shutil.copyfile(source, partial)
    os.replace(partial, target)


def _record_failure(folder: Path, manifest: dict, command: str, log_name: str | None, exc: BaseException,
                    staged_log: Path | None = None, foreign: set[str] = frozenset()) -> dict:
    """Append the failed command's log (`staged_log`) and its error to the folder's log, where that log is
    koopgait's or absent, and note the error in the manifest (whose state stays complete where a previous
    command's result stands)."""
    error = "interrupted" if isinstance(exc, KeyboardInterrupt) else (
        str(exc) if isinstance(exc, KoopgaitError) else f"{type(exc).__name__}: {exc}")
    files = dict(manifest.get("files", {}))
    complete = manifest.get("state") == "complete"
    log_path = None if log_name is None else folder / log_name
    if log_path is not None and log_name not in foreign and (log_name in files or not log_path.exists()):
        lines = [staged_log.read_text(errors="replace")] if staged_log is not None and staged_log.exists() else []
        if complete:
            lines.append(f"{_now()} INFO the files in this folder are those of the previous {command}, unchanged\n")
        lines.append(f"{_now()} ERROR {command} failed: {error}\n")
        with open(log_path, "a") as f:
            f.write("".join(lines))
        files[log_name] = _entry(log_path)
    return _save_manifest(folder, command, "complete" if complete else "failed", files, manifest.get("folders", ()),
                          error)


def note_failure(path: str | Path, command: str, log_name: str, exc: BaseException) -> None:
    """A command refused before it took OUT (a bad input): where OUT is koopgait's, its log ends with the
    error, so the folder does not look as if the command had never been tried."""
    path = Path(path)
    if not read_manifest(path):
        return
    try:
        handle = _take_lock(path, path)
    except OutputError:
        return
    try:
        manifest = read_manifest(path)
        with contextlib.suppress(OSError):
            _record_failure(path, manifest, command, log_name, exc, foreign=set(foreign_files(path, manifest)))
    finally:
        handle.close()


def _remove_empty_parents(path: Path, top: Path) -> None:
    for parent in path.parents:
        if parent == top or top not in parent.parents:
            return
        try:
            parent.rmdir()
        except OSError:
            return


def read_manifest(folder: str | Path) -> dict:
    """The folder's manifest, or {} where there is none or it cannot be read (then nothing is koopgait's)."""
    path = Path(folder) / MANIFEST
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or not isinstance(data.get("files"), dict):
        return {}
    return data


def is_complete(folder: str | Path) -> bool:
    """Whether the folder holds a finished result: its manifest says so."""
    return read_manifest(folder).get("state") == "complete"


def is_ours(folder: Path, relpath: str, manifest: dict) -> bool:
    """Whether `relpath` in `folder` is the file koopgait wrote there (same size and hash as listed)."""
    entry = manifest.get("files", {}).get(relpath)
    path = folder / relpath
    if not isinstance(entry, dict) or path.is_symlink() or not path.is_file():
        return False
    try:
        return path.stat().st_size == entry.get("bytes") and _sha256(path) == entry.get("sha256")
    except OSError:
        return False


def foreign_files(folder: Path, manifest: dict) -> list[str]:
    """Every file or link under `folder` koopgait did not write (relative paths), child folders skipped."""
    skip = {MANIFEST, LOCK}
    children = {str(c) for c in manifest.get("folders", ())}
    foreign = []
    for root, dirs, names in os.walk(folder):
        rel_root = Path(root).relative_to(folder)
        keep_dirs = []
        for d in dirs:
            rel = str(rel_root / d) if str(rel_root) != "." else d
            if rel in children:
                continue
            if os.path.islink(os.path.join(root, d)):
                foreign.append(rel)
                continue
            keep_dirs.append(d)
        dirs[:] = keep_dirs
        for name in names:
            rel = str(rel_root / name) if str(rel_root) != "." else name
            if rel in skip:
                continue
            if not is_ours(folder, rel, manifest):
                foreign.append(rel)
    return foreign


def check_output_folder(path: Path, overwrite: bool) -> None:
    """Refuse `path` as a folder to write whole (a recording): a file is never replaced, a non-empty folder
    only with `overwrite`, and only if koopgait wrote every file in it."""
    if path.exists() and not path.is_dir():
        raise OutputError(path, "exists and is not a folder; refusing to replace it")
    if not path.is_dir() or not any(path.iterdir()):
        return
    if not overwrite:
        raise OutputError(path, "exists and is not empty; choose a new folder or pass --overwrite")
    foreign = foreign_files(path, read_manifest(path))
    if foreign:
        raise OutputError(path, f"holds files koopgait did not write ({', '.join(sorted(foreign)[:_LISTED_FOREIGN])}"
                                f"{' ...' if len(foreign) > _LISTED_FOREIGN else ''}); --overwrite replaces only a "
                                "folder koopgait wrote: choose a new folder")


def temporary_sibling(path: Path, tag: str) -> Path:
    """A hidden, unique sibling of `path` to assemble (tag "partial") or set aside ("old") a folder in."""
    return path.parent / f".{path.name}.{tag}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def replace_folder(tmp: Path, path: Path, overwrite: bool, command: str) -> None:
    """List every file of the finished folder `tmp` in its manifest and rename it to `path` (checked again
    by check_output_folder). An old `path` is moved aside first and removed only after the rename, so a
    failure leaves the old folder in place."""
    write_manifest_of(tmp, command)
    check_output_folder(path, overwrite)
    old = None
    if path.is_dir():
        if any(path.iterdir()):
            old = temporary_sibling(path, "old")
            path.rename(old)
        else:
            path.rmdir()
    try:
        tmp.rename(path)
    except BaseException:
        if old is not None:
            old.rename(path)
        raise
    if old is not None:
        shutil.rmtree(old)


def write_manifest_of(folder: Path, command: str) -> None:
    """List every file of a folder koopgait has just assembled (a recording) as koopgait's."""
    files = {str(p.relative_to(folder)): _entry(p) for p in sorted(folder.rglob("*"))
             if p.is_file() and p.name != MANIFEST}
    _save_manifest(folder, command, "complete", files)


def check_output_file(path: str | Path, inputs: Iterable[str | Path] = (), overwrite: bool = False) -> Path:
    """Refuse one output file before the work that makes it: a folder or an input there, a file koopgait
    did not write there (unless `overwrite`), or a folder that cannot be written."""
    path = Path(path)
    if path.exists() and not path.is_file():
        raise OutputError(path, "exists and is not a regular file; choose another path")
    check_not_input(path, inputs)
    if path.exists() and not overwrite and not is_ours(path.parent, path.name, read_manifest(path.parent)):
        raise OutputError(path, "exists and was not written by koopgait; choose another path or pass --overwrite")
    check_writable(path.parent)
    return path


def check_writable(path: Path) -> None:
    """Refuse a folder to write (made if need be) whose nearest existing ancestor cannot be written: found
    before any work, not after it."""
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not os.access(existing, os.W_OK | os.X_OK):
        reason = "on a read-only file system" if _read_only_fs(existing) else "permission denied"
        raise OutputError(path, f"cannot be written: {reason} ({existing})")


def _read_only_fs(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def record_output_file(path: str | Path, command: str) -> None:
    """List an output file koopgait has just written in its folder's manifest."""
    path = Path(path)
    handle = _take_lock(path.parent, path)
    try:
        manifest = read_manifest(path.parent)
        files = dict(manifest.get("files", {}), **{path.name: _entry(path)})
        _save_manifest(path.parent, manifest.get("command", command), manifest.get("state", "complete"), files,
                       manifest.get("folders", ()), manifest.get("last_error"))
    except OSError as exc:
        raise OutputError(path, f"cannot be written: {writable_error(exc)}") from None
    finally:
        handle.close()


@contextlib.contextmanager
def output_file(path: str | Path, command: str, inputs: Iterable[str | Path] = (), overwrite: bool = False,
                mode: str = "w") -> Iterator[IO]:
    """Write one output file (an evaluation's JSON, a batch's marker) atomically: checked by
    check_output_file, then listed in its folder's manifest."""
    path = check_output_file(path, inputs, overwrite)
    try:
        with atomic_file(path, mode) as f:
            yield f
    except OSError as exc:
        raise OutputError(path, f"cannot be written: {writable_error(exc)}") from None
    record_output_file(path, command)
