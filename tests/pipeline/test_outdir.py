"""pipeline.core.outdir: koopgait replaces only what it wrote, a result lands whole or not at all, one command per folder."""

import json
import os
import subprocess

import pytest

from pipeline.core.errors import InputError, OutputError
from pipeline.core.outdir import (LOCK, MANIFEST, OutputFolder, check_output_file, check_output_folder, foreign_files,
                             is_complete, output_file, read_manifest, replace_folder, temporary_sibling)


def _run(out, files, **kwargs):
    """One staged command writing `files` {relpath: text}; returns the folder object."""
    with OutputFolder(out, "run", log_name="run.log", **kwargs) as folder:
        for rel, text in files.items():
            (folder.staging / rel).parent.mkdir(parents=True, exist_ok=True)
            (folder.staging / rel).write_text(text)
    return folder


def test_a_run_lands_whole_with_its_manifest(tmp_path):
    out = tmp_path / "out"
    _run(out, {"joints.csv": "a", "stages/graph.npz": "g", "run.log": "log\n"})
    manifest = read_manifest(out)
    assert manifest["state"] == "complete" and set(manifest["files"]) == {"joints.csv", "stages/graph.npz", "run.log"}
    assert sorted(p.name for p in out.iterdir()) == sorted([LOCK, MANIFEST, "joints.csv", "run.log", "stages"])
    # a second run replaces koopgait's files and removes those it no longer writes
    _run(out, {"joints.csv": "b", "run.log": "log 2\n"})
    assert (out / "joints.csv").read_text() == "b" and not (out / "stages").exists()
    assert set(read_manifest(out)["files"]) == {"joints.csv", "run.log"} and foreign_files(out, read_manifest(out)) == []


def test_a_failed_run_leaves_the_previous_one_and_logs_the_error(tmp_path):
    out = tmp_path / "out"
    _run(out, {"joints.csv": "first", "outcomes.json": "{}", "run.log": "first run\n"})
    with pytest.raises(InputError, match="keypoints emptied"):
        with OutputFolder(out, "run", log_name="run.log") as folder:
            (folder.staging / "joints.csv").write_text("second, half done")
            (folder.staging / "run.log").write_text("second run\n")
            raise InputError(out / "keypoints", "keypoints emptied")
    assert (out / "joints.csv").read_text() == "first" and (out / "outcomes.json").exists()
    log = (out / "run.log").read_text().splitlines()
    assert log[:2] == ["first run", "second run"]
    assert "previous run" in log[2] and "ERROR run failed" in log[3] and "keypoints emptied" in log[3]
    assert len(log) == 4  # the log ends with the error
    manifest = read_manifest(out)
    assert manifest["state"] == "complete" and "keypoints emptied" in manifest["last_error"]
    assert foreign_files(out, manifest) == [] and [p for p in out.iterdir() if "staging" in p.name] == []


def test_a_first_run_that_fails_leaves_its_log_and_no_result(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ZeroDivisionError):
        with OutputFolder(out, "run", log_name="run.log") as folder:
            (folder.staging / "outcomes.json").write_text("{}")
            1 / 0
    assert sorted(p.name for p in out.iterdir()) == sorted([LOCK, MANIFEST, "run.log"])
    assert "ZeroDivisionError" in (out / "run.log").read_text() and not is_complete(out)


def test_files_koopgait_did_not_write_are_refused_and_kept(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "joints.csv").write_text("the user's own")
    (out / "notes.txt").write_text("notes")
    with pytest.raises(OutputError, match=r"holds files koopgait did not write \(joints.csv, notes.txt\)"):
        _run(out, {"joints.csv": "ours"})
    assert (out / "joints.csv").read_text() == "the user's own" and not (out / MANIFEST).exists()
    # --overwrite replaces the names koopgait writes and leaves every other file alone
    _run(out, {"joints.csv": "ours"}, overwrite=True)
    assert (out / "joints.csv").read_text() == "ours" and (out / "notes.txt").read_text() == "notes"
    assert foreign_files(out, read_manifest(out)) == ["notes.txt"]


def test_a_file_of_ours_the_user_edited_is_theirs(tmp_path):
    out = tmp_path / "out"
    _run(out, {"joints.csv": "ours", "events.csv": "e"})
    (out / "joints.csv").write_text("edited by hand")
    with pytest.raises(OutputError, match=r"\(joints.csv\)"):
        _run(out, {"joints.csv": "new"})
    assert (out / "joints.csv").read_text() == "edited by hand"
    _run(out, {"angles.csv": "a"}, overwrite=True)  # stale files of ours go, the user's stays
    assert (out / "joints.csv").read_text() == "edited by hand" and not (out / "events.csv").exists()


def test_no_output_inside_or_around_an_input(tmp_path):
    recording = tmp_path / "rec"
    (recording / "truth").mkdir(parents=True)
    for out in (recording, recording / "truth", recording / "truth" / "deeper"):
        with pytest.raises(OutputError, match="koopgait never writes into its inputs"):
            OutputFolder(out, "run", inputs=[recording], overwrite=True)
    with pytest.raises(OutputError, match="holds the input"):
        OutputFolder(tmp_path, "run", inputs=[recording], overwrite=True)
    with pytest.raises(OutputError, match="inside the input"):
        check_output_file(recording / "truth" / "joints.csv", [recording], overwrite=True)
    assert sorted(p.name for p in recording.iterdir()) == ["truth"]


def test_one_command_per_folder(tmp_path):
    out = tmp_path / "out"
    with OutputFolder(out, "run"):
        with pytest.raises(OutputError, match="in use by another koopgait command"):
            OutputFolder(out, "run").__enter__()
        probe = subprocess.run(["python3", "-c", f"""
import fcntl, sys
f = open({str(out / LOCK)!r}, 'a')
try:
    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
except BlockingIOError:
    sys.exit(7)
"""])
        assert probe.returncode == 7  # another process sees the lock too
    _run(out, {"a.txt": "a"})  # released


def test_leftovers_of_a_killed_command_are_cleared(tmp_path):
    out = tmp_path / "out"
    _run(out, {"a.txt": "a"})
    (out / ".koopgait-staging-123-abcdef01").mkdir()
    (out / ".koopgait-staging-123-abcdef01" / "joints.csv").write_text("half")
    (out / ".a.txt.x1y2.partial").write_text("half")
    _run(out, {"a.txt": "b"})
    assert sorted(p.name for p in out.iterdir()) == sorted([LOCK, MANIFEST, "a.txt"])


def test_a_folder_is_replaced_whole_only_if_koopgait_wrote_all_of_it(tmp_path):
    target = tmp_path / "rec"

    def assemble(text):
        tmp = temporary_sibling(target, "partial")
        tmp.mkdir()
        (tmp / "imu.csv").write_text(text)
        replace_folder(tmp, target, overwrite=True, command="simulate")

    assemble("one")
    assemble("two")
    assert (target / "imu.csv").read_text() == "two" and json.loads((target / MANIFEST).read_text())["files"]
    (target / "my_notes.txt").write_text("a clinician's notes")
    with pytest.raises(OutputError, match="holds files koopgait did not write"):
        assemble("three")
    assert (target / "my_notes.txt").exists() and (target / "imu.csv").read_text() == "two"
    with pytest.raises(OutputError, match="not empty"):
        check_output_folder(target, overwrite=False)
    with pytest.raises(OutputError, match="holds files koopgait did not write"):
        check_output_folder(target, overwrite=True)  # what a writer checks before it assembles anything


def test_a_single_output_file_replaces_only_its_own(tmp_path):
    path = tmp_path / "eval.json"
    with output_file(path, "evaluate") as f:
        f.write("1")
    with output_file(path, "evaluate") as f:  # koopgait's own: replaced
        f.write("2")
    assert path.read_text() == "2"
    other = tmp_path / "mine.json"
    other.write_text("the user's")
    with pytest.raises(OutputError, match="not written by koopgait"):
        with output_file(other, "evaluate") as f:
            f.write("x")
    assert other.read_text() == "the user's"
    with pytest.raises(OutputError, match="not a regular file"):
        check_output_file(tmp_path)


@pytest.fixture
def small_disk(tmp_path):
    """A 256 kB tmpfs (needs root, as CI has); the fallback for others: none."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)]).returncode:
        pytest.skip("a full disk is simulated with a small tmpfs, which needs root")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


def test_a_full_disk_is_one_line_and_keeps_the_previous_run(small_disk):
    out = small_disk / "out"
    _run(out, {"joints.csv": "first"})
    with pytest.raises(OutputError, match="the disk is full; the new results were not kept"):
        with OutputFolder(out, "run", log_name="run.log") as folder:
            with open(folder.staging / "joints.csv", "wb") as f:
                f.write(b"x" * 1_000_000)
    assert (out / "joints.csv").read_text() == "first"
    assert [p for p in out.iterdir() if "staging" in p.name] == []


def test_a_read_only_folder_is_refused_before_any_work(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() == 0:
        assert subprocess.run(["mount", "--bind", "-o", "ro", str(ro), str(ro)]).returncode == 0
    else:
        ro.chmod(0o500)
    try:
        with pytest.raises(OutputError, match="cannot be written"):
            OutputFolder(ro / "out", "run").__enter__()
        with pytest.raises(OutputError, match="cannot be written"):
            check_output_file(ro / "eval.json")
    finally:
        if os.geteuid() == 0:
            subprocess.run(["umount", str(ro)], check=True)
        else:
            ro.chmod(0o700)
