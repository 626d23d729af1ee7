"""Data safety: the mistakes of a careless or hostile user, each through the real command line.

Every case runs `python -m pipeline.cli ...` on copies of a small simulated recording (a 4 m walk at a
quarter of the D435's resolution) and checks what a clinic needs: the command ends with one clear line
(`koopgait: error: ...`, no traceback) or with a correct result, and nothing of the user's is deleted,
overwritten or modified (every input file hashed before and after). tests/test_data_safety.py runs the
same cases; this script prints them as the table in BENCHMARKS.md ("Data safety").

Usage: .venv/bin/python benchmarks/bench_data_safety.py [--cases NAME ...] [--keep DIR]
Target: every case ok.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
TINY = ["simulator.camera.width_px=212", "simulator.camera.height_px=120",
        "simulator.camera.fx_px=106", "simulator.camera.fy_px=106"]
HALF = ["simulator.camera.width_px=424", "simulator.camera.height_px=240",
        "simulator.camera.fx_px=212", "simulator.camera.fy_px=212"]
QUICK = ["fusion.method=ekf", "outputs.report=false"]
"""A run that stops at the EKF and writes no report: the safety of the folder is what these cases check."""


@dataclass(frozen=True)
class Inputs:
    root: Path
    recording: Path
    """A simulated 4 m walk (quarter resolution)."""
    run: Path
    """A finished `koopgait run` of it."""
    noise: Path
    half: Path
    """A simulated TUG at half resolution: vision fine enough to check the IMUs against (the 4 m walk at a
    quarter of the resolution is not)."""
    half_noise: Path

    def overrides(self, *extra: str, noise: Path | None = None) -> list[str]:
        return [w for item in (f"perception.depth.noise_model={noise or self.noise}", *QUICK, *extra)
                for w in ("--set", item)]

    def copy_recording(self, where: Path) -> Path:
        shutil.copytree(self.recording, where)
        return where


@dataclass(frozen=True)
class Done:
    code: int
    stdout: str
    stderr: str
    seconds: float

    @property
    def error_line(self) -> str | None:
        """The one `koopgait: error:` line, when it is stderr's last and no traceback came before it."""
        lines = [line for line in self.stderr.splitlines() if line.strip()]
        errors = [line for line in lines if line.startswith("koopgait: error:")]
        if "Traceback" in self.stderr or len(errors) != 1 or lines[-1] != errors[0]:
            return None
        return errors[0]


@dataclass
class Result:
    observed: str
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass(frozen=True)
class Case:
    name: str
    expected: str
    check: Callable[[Inputs, Path], Result]
    needs_root: bool = False
    """Mounts a file system (a small tmpfs for a full disk)."""


def cli(*args: str, timeout_s: float = 300) -> Done:
    start = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout_s)
    return Done(proc.returncode, proc.stdout, proc.stderr, time.monotonic() - start)


def tree(path: Path) -> dict[str, str]:
    """Every file under `path` with its hash (a file: itself)."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return {str(p.relative_to(path) if path.is_dir() else p.name): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in files}


def unchanged(before: dict[str, str], path: Path, what: str) -> list[str]:
    after = tree(path) if path.exists() else {}
    lost = [name for name in before if name not in after]
    changed = [name for name in before if name in after and after[name] != before[name]]
    return ([f"{what}: {len(lost)} files gone ({', '.join(lost[:3])})"] if lost else []) + \
           ([f"{what}: {len(changed)} files changed ({', '.join(changed[:3])})"] if changed else [])


def refused(done: Done, *words: str, code: int = 2) -> Result:
    """A refusal: exit `code`, one error line holding every one of `words`."""
    line = done.error_line
    result = Result(line or f"exit {done.code}; stderr ends {done.stderr.strip().splitlines()[-1:]}")
    if done.code != code:
        result.problems.append(f"exit {done.code}, expected {code}")
    if line is None:
        result.problems.append("not one clear error line")
    else:
        result.problems += [f"the line does not say {w!r}" for w in words if w not in line]
    return result


def refused_keeping(path: Path, what: str, args: tuple[str, ...], *words: str) -> Result:
    """`koopgait ARGS` refused (see `refused`), with every file under `path` as it was before."""
    before = tree(path)
    result = refused(cli(*args), *words)
    result.problems += unchanged(before, path, what)
    return result


# ---------------------------------------------------------------------------------------------------
# the cases


def batch_out_is_its_input(inputs: Inputs, tmp: Path) -> Result:
    folder = tmp / "in"
    good = inputs.copy_recording(folder / "good")
    (good / "config.yaml").write_text("# the user's own notes on this recording\n")
    return refused_keeping(folder, "the recordings", ("batch", str(folder), "--out", str(folder),
                                                      *inputs.overrides()), "holds the input")


def run_out_is_the_recording(inputs: Inputs, tmp: Path) -> Result:
    rec = inputs.copy_recording(tmp / "rec")
    (rec / "config.yaml").write_text("# a file named like an output\n")
    return refused_keeping(rec, "the recording", ("run", str(rec), "--out", str(rec), *inputs.overrides()),
                           "is the input")


def run_out_in_the_truth(inputs: Inputs, tmp: Path) -> Result:
    rec = inputs.copy_recording(tmp / "rec")
    return refused_keeping(rec, "the recording", ("run", str(rec), "--out", str(rec / "truth"), "--overwrite",
                                                  *inputs.overrides()), "inside the input")


def out_holds_the_users_files(inputs: Inputs, tmp: Path) -> Result:
    out = tmp / "out"
    out.mkdir()
    (out / "joints.csv").write_text("t_s,the user's own\n")
    return refused_keeping(out, "OUT", ("run", str(inputs.recording), "--out", str(out), *inputs.overrides()),
                           "holds files koopgait did not write", "joints.csv")


def overwrite_replaces_only_koopgaits_names(inputs: Inputs, tmp: Path) -> Result:
    out = tmp / "out"
    out.mkdir()
    (out / "joints.csv").write_text("t_s,the user's own\n")
    (out / "notes.txt").write_text("the user's notes\n")
    notes = tree(out / "notes.txt")
    done = cli("run", str(inputs.recording), "--out", str(out), "--overwrite", *inputs.overrides())
    result = Result(f"exit {done.code}; joints.csv replaced, notes.txt kept")
    if done.code != 0:
        result.problems.append(f"exit {done.code}: {done.stderr.strip().splitlines()[-1:]}")
    if (out / "joints.csv").read_text().startswith("t_s,the user's"):
        result.problems.append("joints.csv not written")
    result.problems += unchanged(notes, out / "notes.txt", "notes.txt")
    return result


def batch_rerun_keeps_a_users_file(inputs: Inputs, tmp: Path) -> Result:
    folder = tmp / "in"
    inputs.copy_recording(folder / "good")
    out = tmp / "out"
    first = cli("batch", str(folder), "--out", str(out), "--workers", "1", *inputs.overrides())
    if first.code != 0:
        return Result(f"the first batch failed: {first.stderr.strip().splitlines()[-1:]}", ["first batch failed"])
    (out / "good" / "my_notes.txt").write_text("notes beside the results\n")
    before = tree(out / "good" / "my_notes.txt")
    done = cli("batch", str(folder), "--out", str(out), "--workers", "1",
               *inputs.overrides("fusion.ekf.smooth=false"))
    summary = list(csv.DictReader(open(out / "summary.csv", newline="")))
    row = summary[0] if summary else {}
    result = Result(f"exit {done.code}; good: {row.get('status')}: {row.get('error', '')[:90]}")
    if done.code != 1 or row.get("status") != "failed" or "did not write" not in row.get("error", ""):
        result.problems.append("the recording was not refused")
    result.problems += unchanged(before, out / "good" / "my_notes.txt", "my_notes.txt")
    return result


def two_runs_into_one_out(inputs: Inputs, tmp: Path) -> Result:
    out = tmp / "out"
    first = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "run", str(inputs.recording), "--out", str(out),
                              *inputs.overrides()], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True)
    try:
        deadline = time.monotonic() + 120
        while not list(out.glob(".koopgait-staging-*")):  # the first holds OUT's lock
            if first.poll() is not None or time.monotonic() > deadline:
                return Result("the first run ended before the second could start", ["no overlap"])
            time.sleep(0.05)
        result = refused(cli("run", str(inputs.recording), "--out", str(out), *inputs.overrides()),
                         "in use by another koopgait command")
    finally:
        first.wait(300)
    if first.returncode != 0:
        result.problems.append(f"the first run failed: {first.stderr.strip().splitlines()[-1:]}")
    return result


def train_needs_an_out(inputs: Inputs, tmp: Path) -> Result:
    done = cli("train", "koopman", "--config", "configs/train/tiny.yaml")
    result = Result(done.stderr.strip().splitlines()[-1] if done.stderr.strip() else f"exit {done.code}")
    if done.code != 2 or "--out" not in done.stderr:
        result.problems.append("train ran without --out")
    return result


def train_into_the_shipped_models(inputs: Inputs, tmp: Path) -> Result:
    models = ROOT / "learning" / "models"
    return refused_keeping(models, "learning/models", ("train", "koopman", "--config", "configs/train/tiny.yaml",
                                                       "--out", str(models)), "shipped models")


def failed_rerun_keeps_the_previous_run(inputs: Inputs, tmp: Path) -> Result:
    rec = inputs.copy_recording(tmp / "rec")
    out = tmp / "out"
    first = cli("run", str(rec), "--out", str(out), *inputs.overrides())
    if first.code != 0:
        return Result("the first run failed", ["first run failed"])
    kept = {k: v for k, v in tree(out).items() if k not in ("run.log", "koopgait.json")}
    for path in (rec / "keypoints").glob("*.json"):
        path.write_text('{"version": 1.3, "people": []}')  # the keypoints emptied since
    done = cli("run", str(rec), "--out", str(out), *inputs.overrides())
    log_tail = (out / "run.log").read_text().strip().splitlines()[-2:]
    result = Result(f"exit {done.code}; the previous outputs unchanged; run.log ends: "
                    f"{log_tail[-1].split(' ', 2)[-1][:110]}")
    if done.code == 0:
        result.problems.append("the re-run succeeded on empty keypoints")
    if done.error_line is None:
        result.problems.append("not one clear error line")
    result.problems += unchanged(kept, out, "the previous run")
    if not any("ERROR run failed" in line for line in log_tail):
        result.problems.append("run.log does not end with the error")
    return result


def read_only_out(inputs: Inputs, tmp: Path) -> Result:
    ro = tmp / "ro"
    ro.mkdir()
    mounted = os.geteuid() == 0 and subprocess.run(["mount", "--bind", "-o", "ro", str(ro), str(ro)]).returncode == 0
    if not mounted:
        ro.chmod(0o500)
    try:
        done = cli("run", str(inputs.recording), "--out", str(ro / "out"), *inputs.overrides())
        result = refused(done, "cannot be written")
        if done.seconds > 15:
            result.problems.append(f"refused only after {done.seconds:.0f} s")
        result.observed += f" ({done.seconds:.1f} s)"
    finally:
        if mounted:
            subprocess.run(["umount", str(ro)], check=True)
        else:
            ro.chmod(0o700)
    return result


def full_disk(inputs: Inputs, tmp: Path) -> Result:
    disk = tmp / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(disk)]).returncode:
        return Result("a small tmpfs could not be mounted", ["not mounted"])
    try:
        done = cli("run", str(inputs.recording), "--out", str(disk / "out"), *inputs.overrides())
        result = refused(done, "the disk is full")
        left = [p.name for p in (disk / "out").iterdir() if p.name not in ("koopgait.json", ".koopgait.lock", "run.log")]
        if left:
            result.problems.append(f"partial results left: {left}")
    finally:
        subprocess.run(["umount", str(disk)], check=True)
    return result


def interrupted_batch_counts_what_finished(inputs: Inputs, tmp: Path) -> Result:
    folder = tmp / "in"
    for name in ("a", "b", "c", "d", "e", "f"):  # rounds of work left after the first finishes, whatever the load
        inputs.copy_recording(folder / name)
    out = tmp / "out"
    # Ctrl-C's own handling, also where this runs with SIGINT ignored (a shell's background job inherits that,
    # and a Python started so never raises KeyboardInterrupt)
    start = ("import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
             "runpy.run_module('pipeline.cli', run_name='__main__')")
    batch = subprocess.Popen([sys.executable, "-c", start, "batch", str(folder), "--out", str(out),
                              "--workers", "2", *inputs.overrides()], cwd=ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 240
    while not list(out.glob("*/done.json")) and batch.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(batch.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group
    batch.wait(120)
    marked = sorted(p.parent.name for p in out.glob("*/done.json"))
    rows = list(csv.DictReader(open(out / "summary.csv", newline="")))
    done = sorted(r["name"] for r in rows if r["status"] == "done")
    result = Result(f"exit {batch.returncode}; {len(marked)} finished, {len(done)} counted done in summary.csv")
    if done != marked:
        result.problems.append(f"summary says {done}, markers say {marked}")
    if batch.returncode != 130:
        result.problems.append(f"exit {batch.returncode}, expected 130")
    return result


def wrong_depth_scale(inputs: Inputs, tmp: Path) -> Result:
    rec = inputs.copy_recording(tmp / "rec")
    meta = rec / "recording.yaml"
    meta.write_text(meta.read_text().replace("depth_scale_m: 0.001", "depth_scale_m: 0.002"))
    return refused(cli("run", str(rec), "--out", str(tmp / "out"), *inputs.overrides()),
                   "depth_scale_m 0.002 is probably wrong, likely 0.001")


def imu_gap(inputs: Inputs, tmp: Path) -> Result:
    """1 s without IMU samples mid-walk: the gait events go on after it."""
    rec = inputs.copy_recording(tmp / "rec")
    lines = (rec / "imu.csv").read_text().splitlines(keepends=True)
    t0 = float(lines[1].split(",")[0])
    gap = (t0 + 2.0, t0 + 3.0)
    (rec / "imu.csv").write_text("".join([lines[0]] + [line for line in lines[1:]
                                                       if not gap[0] <= float(line.split(",")[0]) < gap[1]]))
    done = cli("run", str(rec), "--out", str(tmp / "out"), *inputs.overrides())

    def strikes(out: Path) -> list[float]:
        rows = csv.DictReader(open(out / "events.csv", newline=""))
        return [float(r["t_s"]) for r in rows if r["event"] == "heel_strike"]

    if done.code != 0:
        return Result(f"exit {done.code}: {done.stderr.strip().splitlines()[-1:]}", ["the run failed"])
    after, clean = [t for t in strikes(tmp / "out") if t >= gap[1]], [t for t in strikes(inputs.run) if t >= gap[1]]
    result = Result(f"exit 0; heel strikes after the gap: {len(after)} (without the gap: {len(clean)})")
    if len(after) < 0.9 * len(clean):
        result.problems.append("the events did not resume after the gap")
    return result


def _edit_imu(rec: Path, edit: Callable[[list[str]], list[str]]) -> None:
    """Rewrite imu.csv's rows (t_s, sensor, ...) with `edit`."""
    lines = (rec / "imu.csv").read_text().splitlines()
    (rec / "imu.csv").write_text("\n".join([lines[0], *edit([line.split(",") for line in lines[1:]])]) + "\n")


def imu_labels_swapped(inputs: Inputs, tmp: Path) -> Result:
    rec = tmp / "rec"
    shutil.copytree(inputs.half, rec)
    swap = {"r_shank": "l_shank", "l_shank": "r_shank"}
    _edit_imu(rec, lambda rows: [",".join([r[0], swap.get(r[1], r[1]), *r[2:]]) for r in rows])
    options = ("--to", "perception", *inputs.overrides(noise=inputs.half_noise))
    clean = cli("run", str(inputs.half), "--out", str(tmp / "clean"), *options)
    warned = cli("run", str(rec), "--out", str(tmp / "out"), *options)
    line = next((x for x in warned.stderr.splitlines() if "look swapped" in x), None)
    result = Result(f"exit {warned.code}; {line[:150] if line else 'no warning'}")
    if warned.code != 0 or line is None or "r_shank and l_shank" not in line:
        result.problems.append("the swap was not named")
    fixed = cli("run", str(rec), "--out", str(tmp / "fixed"), "--fix-imu-mapping", *options)
    if clean.code != 0 or fixed.code != 0 or not _same_arrays(tmp / "fixed", tmp / "clean", "perception"):
        result.problems.append("--fix-imu-mapping did not give the unswapped run's perception")
    else:
        result.observed += "; with --fix-imu-mapping the unswapped run's perception, array for array"
    return result


def _same_arrays(a: Path, b: Path, stage: str) -> bool:
    """The two runs' artifacts of `stage` hold the same arrays (their headers may differ)."""
    import numpy as np

    from pipeline.core.stages import load_stage

    x, y = load_stage(a, stage).arrays, load_stage(b, stage).arrays
    return x.keys() == y.keys() and all(np.array_equal(x[k], y[k], equal_nan=x[k].dtype.kind in "fc") for k in x)


def imu_clock_in_milliseconds(inputs: Inputs, tmp: Path) -> Result:
    rec = inputs.copy_recording(tmp / "rec")
    _edit_imu(rec, lambda rows: [",".join([repr(float(r[0]) * 1000), *r[1:]]) for r in rows])
    done = cli("run", str(rec), "--out", str(tmp / "out"), *inputs.overrides())
    warnings = [x for x in done.stderr.splitlines() if x.startswith("WARNING")]
    result = Result(f"exit {done.code}; {len(warnings)} warning line(s): {warnings[0][:110] if warnings else ''}")
    if done.code != 0 or not any("milliseconds" in w for w in warnings) or len(warnings) > 3:
        result.problems.append("not converted with one warning")
    return result


def imu_clock_from_the_epoch(inputs: Inputs, tmp: Path) -> Result:
    rec = inputs.copy_recording(tmp / "rec")
    _edit_imu(rec, lambda rows: [",".join([f"{float(r[0]) + 1.7e9:.6f}", *r[1:]]) for r in rows])
    done = cli("run", str(rec), "--out", str(tmp / "out"), *inputs.overrides())
    line = next((x for x in done.stderr.splitlines() if "Unix epoch" in x), "")
    result = Result(f"exit {done.code}; {line[:150] or done.stderr.strip().splitlines()[-1:]}")
    if done.code == 0 and line:
        return result
    if done.code == 2 and done.error_line is not None:  # a refusal in one line is an answer too
        return result
    result.problems.append("neither aligned with a warning nor refused in one line")
    return result


def config_out_of_range(inputs: Inputs, tmp: Path) -> Result:
    results = [refused(cli("run", str(inputs.recording), "--out", str(tmp / "out"), "--set", item), key, words)
               for item, key, words in (("perception.imu.rate_hz=0", "perception.imu.rate_hz", "must be > 0"),
                                        ("perception.depth.sor_neighbors=-5", "perception.depth.sor_neighbors",
                                         "must be an integer >= 1"))]
    result = Result(" / ".join(r.observed for r in results), [p for r in results for p in r.problems])
    if (tmp / "out").exists():
        result.problems.append("OUT was made")
    return result


def model_with_nan(inputs: Inputs, tmp: Path) -> Result:
    import numpy as np

    with np.load(ROOT / "learning" / "models" / "koopman.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    name = next(k for k, v in arrays.items() if v.dtype.kind == "f" and v.size)
    arrays[name] = arrays[name].copy()
    arrays[name].flat[0] = np.nan
    np.savez(tmp / "koopman.npz", **arrays)
    return refused(cli("models", "evaluate", str(inputs.recording / "truth" / "joints.csv"), "--koopman",
                       str(tmp / "koopman.npz")), "holds NaN or Inf")


def _imu_csv_replaced(name: str, make: Callable[[Path], None], words: str) -> Callable[[Inputs, Path], Result]:
    """A case: imu.csv replaced by what `make` puts at its path (a FIFO, a link to a device)."""
    def check(inputs: Inputs, tmp: Path) -> Result:
        rec = inputs.copy_recording(tmp / "rec")
        (rec / "imu.csv").unlink()
        make(rec / "imu.csv")
        done = cli("inspect", str(rec), timeout_s=60)
        result = refused(done, "imu.csv", words)
        result.observed += f" ({done.seconds:.1f} s)"
        return result
    check.__name__ = name
    return check


imu_csv_is_a_fifo = _imu_csv_replaced("imu_csv_is_a_fifo", os.mkfifo, "is a FIFO")
imu_csv_is_dev_zero = _imu_csv_replaced("imu_csv_is_dev_zero", lambda path: path.symlink_to("/dev/zero"), "is a device")


def depth_png_is_text(inputs: Inputs, tmp: Path) -> Result:
    rec = inputs.copy_recording(tmp / "rec")
    frame = sorted((rec / "depth").glob("*.png"))[40]
    frame.write_text("not an image\n")
    return refused(cli("inspect", str(rec)), frame.name, "no PNG signature")


def calibrate_on_a_walk(inputs: Inputs, tmp: Path) -> Result:
    done = cli("calibrate-depth", str(inputs.recording), "--out", str(tmp / "noise.yaml"))
    result = refused(done, "record frames of a flat wall")
    if done.seconds > 30:
        result.problems.append(f"refused only after {done.seconds:.0f} s")
    result.observed += f" ({done.seconds:.1f} s)"
    return result


CASES = [
    Case("batch --out INPUT", "refused; every recording file kept", batch_out_is_its_input),
    Case("run --out REC", "refused; the recording kept", run_out_is_the_recording),
    Case("run --out REC/truth --overwrite", "refused; the truth kept", run_out_in_the_truth),
    Case("run --out holding a user's joints.csv", "refused; the file kept", out_holds_the_users_files),
    Case("the same with --overwrite", "koopgait's names replaced, other files kept",
         overwrite_replaces_only_koopgaits_names),
    Case("batch re-run with another --set, a user's file in OUT/<rec>/", "that recording refused; the file kept",
         batch_rerun_keeps_a_users_file),
    Case("two runs into one OUT", "the second refused while the first runs", two_runs_into_one_out),
    Case("train without --out", "usage error", train_needs_an_out),
    Case("train --out learning/models", "refused; the shipped models kept", train_into_the_shipped_models),
    Case("re-run after the keypoints emptied", "one line; the previous run's files kept; run.log ends with the "
         "error", failed_rerun_keeps_the_previous_run),
    Case("read-only OUT", "one line, before perception", read_only_out),
    Case("full disk", "one line; nothing partial", full_disk, needs_root=True),
    Case("Ctrl-C during a batch", "summary.csv counts the recordings that finished",
         interrupted_batch_counts_what_finished),
    Case("depth_scale_m 0.002 instead of 0.001", "refused, naming the likely value", wrong_depth_scale),
    Case("1 s IMU gap mid-walk", "gait events resume after the gap", imu_gap),
    Case("IMU labels r_shank and l_shank swapped", "a warning naming the swap; --fix-imu-mapping fixes it",
         imu_labels_swapped),
    Case("IMU times in milliseconds", "converted, one warning", imu_clock_in_milliseconds),
    Case("IMU times on the Unix epoch", "aligned from the motion with one warning, or one line",
         imu_clock_from_the_epoch),
    Case("config values out of range", "one line naming the key and its range", config_out_of_range),
    Case("a Koopman model holding NaN", "refused at load", model_with_nan),
    Case("imu.csv is a FIFO", "one line, no hang", imu_csv_is_a_fifo),
    Case("imu.csv is /dev/zero", "one line, no hang", imu_csv_is_dev_zero),
    Case("a depth PNG that is text (inspect)", "one line naming the frame", depth_png_is_text),
    Case("calibrate-depth on a walking recording", "refused within seconds", calibrate_on_a_walk),
]


def prepare(root: Path) -> Inputs:
    """The shared inputs: a simulated 4 m walk (quarter resolution), its noise model and one finished run of
    it; a simulated TUG at half resolution and its noise model."""
    from perception.noise import load_noise_model, save_noise_model
    from pipeline.core.config import load_config
    from pipeline.simulator.recorder import simulate_recording

    recording, run, noise = root / "recording", root / "run", root / "noise.yaml"
    half, half_noise = root / "half", root / "half_noise.yaml"
    if not (recording / "recording.yaml").exists():
        simulate_recording(recording, "gait4m", 1, 0, load_config(None, TINY).simulator)
        save_noise_model(load_noise_model().for_focal_length(106), noise)
    if not (half / "recording.yaml").exists():
        simulate_recording(half, "tug", 2, 0, load_config(None, HALF).simulator)
        save_noise_model(load_noise_model().for_focal_length(212), half_noise)
    inputs = Inputs(root, recording, run, noise, half, half_noise)
    if not (run / "outcomes.json").exists():
        done = cli("run", str(recording), "--out", str(run), *inputs.overrides())
        if done.code != 0:
            raise SystemExit(f"the shared run failed: {done.stderr}")
    return inputs


def run_case(case: Case, inputs: Inputs) -> Result:
    with tempfile.TemporaryDirectory(dir=inputs.root) as tmp:
        return case.check(inputs, Path(tmp))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", help="names (substrings) of the cases to run (default all)")
    parser.add_argument("--keep", type=Path, help="folder for the shared inputs, kept between runs")
    args = parser.parse_args()
    cases = [c for c in CASES if not args.cases or any(word in c.name for word in args.cases)]
    with tempfile.TemporaryDirectory() as scratch:
        root = args.keep or Path(scratch)
        root.mkdir(parents=True, exist_ok=True)
        inputs = prepare(root)
        print(f"Measured {date.today()} with `.venv/bin/python benchmarks/bench_data_safety.py`.\n")
        print("| case | expected | result | ok |\n|---|---|---|---|")
        failed = 0
        for case in cases:
            if case.needs_root and os.geteuid() != 0:
                print(f"| {case.name} | {case.expected} | not run: needs root | - |")
                continue
            result = run_case(case, inputs)
            failed += not result.ok
            observed = re.sub(r"/tmp\w+/", "/", result.observed.replace(str(root), "...")).replace("|", "\\|")
            verdict = "yes" if result.ok else "**no**: " + "; ".join(result.problems)
            print(f"| {case.name} | {case.expected} | {observed} | {verdict} |", flush=True)
    print(f"\n{len(cases) - failed} of {len(cases)} cases ok")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
