"""`koopgait train` and `koopgait models evaluate` end to end through the command line."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from pipeline.recording import write_motion_csv
from pipeline.records import ACTIVITIES, JointTrack

ROOT = Path(__file__).resolve().parents[2]


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, cwd=ROOT)


def _walk_csv(path: Path, labelled: bool) -> Path:
    from pipeline.config import DepthCameraConfig, GaitConfig
    from pipeline.simulator.clinical import simulate_motion
    from pipeline.simulator.motion import draw_participant

    body = simulate_motion("gait4m", draw_participant(5, GaitConfig()), DepthCameraConfig(),
                           np.random.default_rng(0)).body.every(3)
    activity = body.activity if labelled else np.full(len(body.t_s), -1, np.int8)
    write_motion_csv(path, JointTrack(body.t_s, body.joints_world_m, activity))
    return path


def test_train_then_evaluate_on_a_motion_csv(tmp_path):
    done = _cli("train", "all", "--config", "configs/train/tiny.yaml", "--out", str(tmp_path / "models"))
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "models" / "koopman.npz").is_file() and (tmp_path / "models" / "contact.npz").is_file()
    report = json.loads((tmp_path / "models" / "koopman.train.json").read_text())
    assert report["kind"] == "koopman" and report["training_seconds"] > 0
    csv = _walk_csv(tmp_path / "walk.csv", labelled=True)
    done = _cli("models", "evaluate", str(csv), "--koopman", str(tmp_path / "models" / "koopman.npz"),
                "--json", str(tmp_path / "eval.json"))
    assert done.returncode == 0, done.stderr
    assert "const.vel" in done.stdout and "walking" in done.stdout
    rows = json.loads((tmp_path / "eval.json").read_text())["rows"]
    one_step = [r for r in rows if r["activity"] == "walking" and r["horizon"] == 1][0]
    assert 0 < one_step["koopman_cm"] < one_step["constant_position_cm"]


def test_evaluate_without_activity_column_scores_every_model(tmp_path):
    csv = _walk_csv(tmp_path / "unlabelled.csv", labelled=False)
    done = _cli("models", "evaluate", str(csv))
    assert done.returncode == 0, done.stderr
    for name in ACTIVITIES:
        assert name in done.stdout


def test_bad_inputs_give_one_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,sternum_x\n0,1\n")
    for args in (["models", "evaluate", str(bad)],
                 ["train", "koopman", "--motion", str(bad), "--out", str(tmp_path / "m")],
                 ["train", "contact", "--motion", str(bad)],
                 ["models", "evaluate", str(_walk_csv(tmp_path / "w.csv", True)), "--koopman", str(bad)]):
        done = _cli(*args)
        lines = done.stderr.strip().splitlines()
        assert done.returncode != 0 and len(lines) == 1 and lines[0].startswith("koopgait: error:"), (args, done.stderr)
    unlabelled = _walk_csv(tmp_path / "u.csv", labelled=False)
    done = _cli("train", "koopman", "--motion", str(unlabelled), "--out", str(tmp_path / "m"))
    assert done.returncode != 0 and "activity column" in done.stderr
    assert not (tmp_path / "m" / "koopman.npz").exists()
