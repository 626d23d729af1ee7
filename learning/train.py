"""Training and evaluation entry points of the learned priors (the CLI's `koopgait train` / `models evaluate`).

Every function takes the resolved config tree and is seeded by it: the same config gives a
byte-identical artifact. Training data are simulated clinical tests of the config's training
participants (or, for the Koopman prior, the user's own motion CSVs with an activity column); the
held-out participants are never trained on. Each artifact gets a sidecar `NAME.train.json` with the
training time, the data counts and the config (not inside the .npz, which must stay reproducible).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from learning.artifacts import MODELS_DIR
from pipeline.config import Config, config_to_dict
from pipeline.errors import ConfigError, InputError

log = logging.getLogger(__name__)

KOOPMAN_MODEL = MODELS_DIR / "koopman.npz"
"""The shipped Koopman prior."""
CONTACT_MODEL = MODELS_DIR / "contact.npz"
"""The shipped contact classifier."""
STGCN_MODEL = MODELS_DIR / "stgcn.npz"
"""The shipped ST-GCN activity classifier (header; its weights are stgcn.pt beside it)."""
STGCN_IMU_MODEL = MODELS_DIR / "stgcn_imu.npz"
"""Where `train_imu_baseline` writes the IMU-only ST-GCN baseline by default (not shipped)."""


@dataclass(frozen=True)
class TrainingResult:
    """What a training run wrote and how long it took."""

    path: Path
    config_hash: str
    seconds: float
    """Wall time of the whole run: data, fit, save."""
    counts: dict
    """Training data sizes (pairs per activity, or samples)."""

    @property
    def report_path(self) -> Path:
        return report_path(self.path)


def report_path(artifact: str | Path) -> Path:
    """The sidecar of an artifact: NAME.npz -> NAME.train.json."""
    return Path(artifact).with_suffix(".train.json")


def one_blas_thread():
    """Pin BLAS to one thread (threadpoolctl, when installed) for the fits.

    On two shared cores two OpenBLAS threads made the Koopman fit 2-8x slower (4-5 s against 8-39 s),
    and the Gram sums, hence the artifact bytes, depend on the thread count: one thread makes them
    the same on any machine with the same BLAS.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        log.debug("threadpoolctl not installed: BLAS keeps its own thread count")
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _hash(parts: dict) -> str:
    text = json.dumps(parts, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def koopman_config_hash(config: Config, motion: Sequence[Path] = ()) -> str:
    """Hash of everything the Koopman prior depends on: data and Koopman sections, gait, the motion files."""
    parts = {"data": config_to_dict(config.learning.data), "koopman": config_to_dict(config.learning.koopman)}
    if motion:
        parts["motion"] = [hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in motion]
        del parts["data"]["train_participants"], parts["data"]["held_out_participants"], parts["data"]["tests"]
    else:
        parts["gait"] = config_to_dict(config.simulator.gait)
    return _hash(parts)


def contact_config_hash(config: Config) -> str:
    """Hash of what the contact classifier depends on: data and contact sections, gait and IMU simulation."""
    return _hash({"data": config_to_dict(config.learning.data), "contact": config_to_dict(config.learning.contact),
                  "gait": config_to_dict(config.simulator.gait), "imu": config_to_dict(config.simulator.imu)})


def _participants(span: tuple[int, int], where: str) -> range:
    first, last = span
    if last < first or first < 0:
        raise ConfigError(None, f"learning.data.{where}: expected [first, last] with 0 <= first <= last, "
                                f"found {list(span)}")
    return range(first, last + 1)


def sessions(config: Config, held_out: bool = False) -> Iterator:
    """The simulated sessions of the training (or held-out) participants, in a fixed order."""
    from learning.datasets import simulated_sessions

    data = config.learning.data
    span = data.held_out_participants if held_out else data.train_participants
    people = _participants(span, "held_out_participants" if held_out else "train_participants")
    if not held_out and set(people) & set(_participants(data.held_out_participants, "held_out_participants")):
        raise ConfigError(None, "learning.data: train_participants and held_out_participants overlap")
    return simulated_sessions(people, data.tests, data.repeats, data.seed, config.simulator.gait)


def _count_sessions(config: Config) -> int:
    data = config.learning.data
    return len(_participants(data.train_participants, "train_participants")) * len(data.tests) * data.repeats


def keyframe_sequences(config: Config, held_out: bool = False, progress: bool = False) -> tuple:
    """Keyframe sequences of the simulated training (or held-out) participants."""
    from tqdm import tqdm

    rate = config.learning.data.keyframe_rate_hz
    items = sessions(config, held_out)
    return tuple(s.keyframes(rate) for s in tqdm(items, desc="simulating", unit="session", disable=not progress,
                                                   total=None if held_out else _count_sessions(config)))


def motion_sequences(paths: Sequence[str | Path], rate_hz: float) -> tuple:
    """Keyframe sequences of motion CSVs (the file stem is the participant unless it contains '__':
    'P07__walk1.csv' is participant P07)."""
    from learning.datasets import keyframes_from_track
    from pipeline.recording import read_motion_csv

    out = []
    for path in map(Path, paths):
        track = read_motion_csv(path)
        if not track.has_activity:
            raise InputError(path, "training needs the activity column (walking, standing, sitting, standing_up, "
                                   "sitting_down)")
        out.append(keyframes_from_track(track, rate_hz, path.stem.split("__")[0], str(path)))
    return tuple(out)


def _write_report(result: TrainingResult, kind: str, config: Config) -> None:
    report = {"kind": kind, "artifact": result.path.name, "config_hash": result.config_hash,
              "training_seconds": round(result.seconds, 2), "counts": result.counts,
              "learning": config_to_dict(config.learning)}
    report_path(result.path).write_text(json.dumps(report, indent=2) + "\n")


def train_koopman(config: Config, out_path: str | Path = KOOPMAN_MODEL, progress: bool = False,
                  motion: Sequence[str | Path] = ()) -> TrainingResult:
    """Fit the five Koopman matrices on the training participants (or on `motion` CSVs) and save them."""
    from learning.datasets import koopman_pairs
    from learning.koopman import fit_koopman

    start = time.perf_counter()
    digest = koopman_config_hash(config, [Path(p) for p in motion])
    rate = config.learning.data.keyframe_rate_hz
    sequences = motion_sequences(motion, rate) if motion else keyframe_sequences(config, progress=progress)
    pairs = koopman_pairs(sequences)
    if len(pairs) == 0:
        raise InputError(motion[0] if motion else None, "no training pairs (two consecutive complete, labelled "
                                                        "keyframes of one activity)")
    with one_blas_thread():
        prior = fit_koopman(pairs, config.learning.koopman, digest, progress=progress)
    path = prior.save(out_path)
    result = TrainingResult(path, digest, time.perf_counter() - start, pairs.counts())
    _write_report(result, "koopman", config)
    log.info("koopman: %s from %d pairs in %.1f s", path, len(pairs), result.seconds)
    return result


def contact_cases(items, imu_config) -> Iterator:
    """ContactCases of simulated sessions: IMUs simulated from each session's own seed."""
    from learning.contact import ContactCase
    from pipeline.records import Contacts
    from pipeline.simulator.imu import simulate_imus

    for session in items:
        body = session.motion.body
        streams, truth = simulate_imus(body, imu_config, np.random.default_rng(session.imu_seed))
        yield ContactCase(streams, truth.clock_offset_s, Contacts(body.t_s, body.contact), body.activity,
                          session.motion.events)


def train_contact(config: Config, out_path: str | Path = CONTACT_MODEL, progress: bool = False) -> TrainingResult:
    """Fit the contact classifier on the training participants' simulated IMUs and save it."""
    from tqdm import tqdm

    from learning.contact import contact_labels, fit_contact, foot_features

    start = time.perf_counter()
    digest = contact_config_hash(config)
    c = config.learning.contact
    rows, labels = [], []
    cases = contact_cases(sessions(config), config.simulator.imu)
    for case in tqdm(cases, desc="simulating", unit="session", total=_count_sessions(config), disable=not progress):
        t, features = foot_features(case.streams, c.windows_s, c.lags_s)
        t = t + case.clock_offset_s
        inside = (t >= case.truth.t_s[0]) & (t <= case.truth.t_s[-1])
        rows.append(features[inside].reshape(-1, features.shape[-1]))
        labels.append(contact_labels(case.truth, t[inside]).reshape(-1))
    X, y = np.concatenate(rows), np.concatenate(labels)
    with one_blas_thread():
        model = fit_contact(X, y, c, digest)
    path = model.save(out_path)
    counts = {"samples": int(len(y)), "fitted_samples": int(min(len(y), c.max_samples)),
              "contact_fraction": round(float(y.mean()), 4)}
    result = TrainingResult(path, digest, time.perf_counter() - start, counts)
    _write_report(result, "contact", config)
    log.info("contact: %s from %d samples in %.1f s", path, len(y), result.seconds)
    return result


# --------------------------------------------------------------------------------------------------
# ST-GCN activity classifier and its IMU-only baseline


def stgcn_config_hash(config: Config) -> str:
    """Hash of what the ST-GCN depends on: data and stgcn sections, gait simulation."""
    return _hash({"data": config_to_dict(config.learning.data), "stgcn": config_to_dict(config.learning.stgcn),
                  "gait": config_to_dict(config.simulator.gait)})


def stgcn_imu_config_hash(config: Config) -> str:
    """Hash of what the IMU-only baseline depends on: the ST-GCN's inputs and the IMU simulation."""
    return _hash({"data": config_to_dict(config.learning.data), "stgcn": config_to_dict(config.learning.stgcn),
                  "gait": config_to_dict(config.simulator.gait), "imu": config_to_dict(config.simulator.imu),
                  "inputs": "imu_rates"})


def train_stgcn(config: Config, out_path: str | Path = STGCN_MODEL, progress: bool = False) -> TrainingResult:
    """Train the skeleton ST-GCN on the training participants' simulated keyframes and save it (.npz + .pt).

    Seeded by learning.stgcn.seed and run on learning.stgcn.threads torch threads: the same config and
    thread count give the same weights. The sidecar records the wall time of the whole run.
    """
    from learning.stgcn import fit_activity_classifier, joint_window_set

    start = time.perf_counter()
    digest = stgcn_config_hash(config)
    c, rate = config.learning.stgcn, config.learning.data.keyframe_rate_hz
    data = joint_window_set(keyframe_sequences(config, progress=progress), rate, c.window)
    if len(data) == 0:
        raise InputError(None, "stgcn: no labelled keyframes to train on")
    with one_blas_thread():
        model = fit_activity_classifier(data, c, rate, digest, progress=progress)
    path = model.save(out_path)
    counts = {"windows": data.counts(), "rotations": c.rotations,
              "samples_drawn": c.epochs * min(c.samples_per_epoch, len(data) * c.rotations)}
    result = TrainingResult(path, digest, time.perf_counter() - start, counts)
    _write_report(result, "stgcn", config)
    log.info("stgcn: %s from %d windows in %.1f s", path, len(data), result.seconds)
    return result


def imu_cases(config: Config, held_out: bool = False, progress: bool = False) -> Iterator:
    """(keyframes, IMU streams, clock offset) of every simulated session, IMUs from each session's own seed."""
    from tqdm import tqdm

    from pipeline.simulator.imu import simulate_imus

    rate = config.learning.data.keyframe_rate_hz
    for session in tqdm(sessions(config, held_out), desc="simulating", unit="session", disable=not progress,
                        total=None if held_out else _count_sessions(config)):
        rng = np.random.default_rng(session.imu_seed)
        streams, truth = simulate_imus(session.motion.body, config.simulator.imu, rng)
        yield session.keyframes(rate), streams, truth.clock_offset_s


def train_imu_baseline(config: Config, out_path: str | Path = STGCN_IMU_MODEL, progress: bool = False
                       ) -> TrainingResult:
    """Train the IMU-only ST-GCN baseline (paper, section V-B) on the training participants' simulated IMUs."""
    from learning.stgcn import fit_imu_classifier, imu_window_set

    start = time.perf_counter()
    digest = stgcn_imu_config_hash(config)
    c, rate = config.learning.stgcn, config.learning.data.keyframe_rate_hz
    data = imu_window_set(list(imu_cases(config, progress=progress)), rate, c.window)
    with one_blas_thread():
        model = fit_imu_classifier(data, c, rate, digest, progress=progress)
    path = model.save(out_path)
    counts = {"windows": data.counts(), "samples_drawn": c.epochs * min(c.samples_per_epoch, len(data))}
    result = TrainingResult(path, digest, time.perf_counter() - start, counts)
    _write_report(result, "stgcn_imu", config)
    log.info("stgcn imu: %s from %d windows in %.1f s", path, len(data), result.seconds)
    return result


def evaluate_stgcn(config: Config, model: str | Path = STGCN_MODEL, held_out: bool = True):
    """Per-frame accuracy and confusion (learning.koopman.ClassifierReport) of an ST-GCN on the held-out
    (or training) participants' simulated keyframes, each sequence classified online from its start."""
    from learning.stgcn import ActivityClassifierModel, classifier_report

    classifier = ActivityClassifierModel.load(model)
    truth, predicted = [], []
    for seq in keyframe_sequences(config, held_out=held_out):
        truth.append(np.where(seq.valid, seq.activity, -1))
        predicted.append(classifier.classify(seq.joints_world_m, seq.t_s))
    return classifier_report(np.concatenate(truth), np.concatenate(predicted))


def evaluate_imu_baseline(config: Config, model: str | Path = STGCN_IMU_MODEL, held_out: bool = True):
    """Per-frame accuracy and confusion of the IMU-only baseline on the held-out (or training) participants."""
    from learning.stgcn import ImuActivityModel, classifier_report

    classifier = ImuActivityModel.load(model)
    truth, predicted = [], []
    for seq, streams, offset in imu_cases(config, held_out=held_out):
        truth.append(seq.activity)
        predicted.append(classifier.classify(streams, seq.t_s, offset))
    return classifier_report(np.concatenate(truth), np.concatenate(predicted))


# --------------------------------------------------------------------------------------------------
# evaluation


def evaluate_motion(path: str | Path, koopman: str | Path = KOOPMAN_MODEL, horizons: Sequence[int] = (1, 5, 15),
                    rate_hz: float = 30.0, classifier=None):
    """`koopgait models evaluate MOTION.csv`: Koopman one-step and iterated errors on a motion CSV.

    The CSV is resampled to the keyframe clock. With an activity column each window uses its label's
    matrix; without one, every window is evaluated with each of the five matrices (one row per model),
    so the user sees which model fits their data. `classifier` (an object with classify(joints, t_s),
    or the path of an ST-GCN artifact such as STGCN_MODEL) picks the matrices instead and, where the
    CSV has labels, adds its per-frame accuracy and confusion (learning.stgcn.format_confusion prints it).
    Returns a learning.koopman.KoopmanEvaluation (`.table()` for the terminal, `.to_dict()` for JSON).
    """
    from learning.datasets import keyframes_from_track
    from learning.koopman import KoopmanPrior, evaluate_koopman
    from pipeline.recording import read_motion_csv

    if isinstance(classifier, (str, Path)):
        from learning.stgcn import ActivityClassifierModel

        classifier = ActivityClassifierModel.load(classifier)
    path = Path(path)
    track = read_motion_csv(path)
    sequence = keyframes_from_track(track, rate_hz, path.stem, str(path))
    if int(sequence.valid.sum()) < 3:
        raise InputError(path, f"{int(sequence.valid.sum())} complete keyframes at {rate_hz:g} Hz; need at least 3 "
                               "to evaluate")
    prior = KoopmanPrior.load(koopman)
    return evaluate_koopman(prior, [sequence], horizons, classifier)
