"""ST-GCN activity classifier: graph partitions, shapes, windows, a tiny model that learns, labels that depend
on their windows only, artifacts, determinism, the IMU-only baseline and the `models evaluate` hook."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from learning.artifacts import ArtifactError, state_dict_path  # noqa: E402
from learning.stgcn import (IMU_KIND, KIND, VERSION, ActivityClassifierModel, ImuActivityModel,  # noqa: E402
                            NetworkSpec, build_network, centred_frames, classifier_report, fill_missing,
                            fit_activity_classifier, format_confusion, imu_partitions, imu_rates, joint_window_set,
                            keyframe_windows, normalised_partitions, predict_logits, skeleton_partitions,
                            sliding_logits, state_arrays, to_network_input, torch_network, weight_shapes)
from learning.koopman import Normalisation  # noqa: E402
from pipeline.core.records import ACTIVITIES, ImuStream, JointTrack  # noqa: E402
from pipeline.core.skeleton import LINKS, N_JOINTS  # noqa: E402

RATE = 30.0


@pytest.fixture(scope="module")
def stgcn_config(tiny_config):
    return tiny_config.learning.stgcn


LOOKAHEAD = 3
"""The tiny model's windows end this many keyframes after the keyframe they label (the shipped one's: 0)."""


@pytest.fixture(scope="module")
def train_windows(train_sequences):
    return joint_window_set(train_sequences, RATE, 13, LOOKAHEAD)


@pytest.fixture(scope="module")
def model(train_windows, stgcn_config):
    return fit_activity_classifier(train_windows, stgcn_config, RATE, "test")


# --------------------------------------------------------------------------------------------------
# graph


def test_skeleton_partitions_split_neighbours_by_distance_to_the_sternum():
    A = skeleton_partitions()
    assert A.shape == (3, N_JOINTS, N_JOINTS)
    np.testing.assert_array_equal(A[0], np.eye(N_JOINTS))  # on a tree only the joint itself is as far
    centripetal = np.zeros((N_JOINTS, N_JOINTS))
    for parent, child in LINKS:
        centripetal[child, parent] = 1.0  # the parent is one hop closer to the sternum
    np.testing.assert_array_equal(A[1], centripetal)
    np.testing.assert_array_equal(A[2], centripetal.T)  # children are farther
    assert A[1, 0].sum() == 0 and A[2, 3].sum() == 0 and A[2, 6].sum() == 0  # sternum, feet
    adjacency = np.eye(N_JOINTS)
    for a, b in LINKS:
        adjacency[a, b] = adjacency[b, a] = 1.0
    np.testing.assert_array_equal(A.sum(axis=0), adjacency)


def test_lambda_normalisation_follows_the_paper():
    A, alpha = skeleton_partitions(), 1e-3
    N = normalised_partitions(A, alpha)
    for j in range(3):
        lam = np.diag(A[j].sum(axis=1) + alpha)
        expected = np.diag(np.diag(lam) ** -0.5) @ A[j] @ np.diag(np.diag(lam) ** -0.5)
        np.testing.assert_allclose(N[j], expected)
    assert N[1, 1, 0] == pytest.approx(1.0 / np.sqrt((1.0 + alpha) * alpha))  # the sternum has no centripetal row
    assert N[0, 2, 2] == pytest.approx(1.0 / (1.0 + alpha))


def test_imu_graph_partitions():
    A = imu_partitions()  # r_thigh, r_shank, l_thigh, l_shank; thighs 1 hop from the pelvis, shanks 2
    assert A[0, 0, 2] == A[0, 2, 0] == 1.0  # thigh-thigh: the same distance
    assert A[1, 1, 0] == A[1, 3, 2] == 1.0 and A[2, 0, 1] == A[2, 2, 3] == 1.0
    assert A.sum() == 4 + 2 * 3


# --------------------------------------------------------------------------------------------------
# shapes and inputs


def test_network_shapes():
    spec = NetworkSpec(skeleton_partitions(), 1e-3, 3, (8, 16), 7, 13)
    network = build_network(spec)
    assert network(torch.zeros(5, 3, N_JOINTS, 13)).shape == (5, len(ACTIVITIES))
    assert weight_shapes(spec) == {name: tuple(value.shape) for name, value in network.state_dict().items()}
    windows = np.zeros((5, 13, N_JOINTS, 3), np.float32)
    x = to_network_input(windows, Normalisation(-1.0, 1.0))
    assert x.shape == (5, 3, N_JOINTS, 13) and x.dtype == np.float32
    with pytest.raises(ValueError, match="too short"):
        NetworkSpec(skeleton_partitions(), 1e-3, 3, (8, 16), 7, 12)


def test_the_numpy_forward_pass_is_the_torch_modules(model):
    """Inference runs in numpy (no torch import at run time); it computes what the torch module computes,
    on the trained tiny model and on a network whose norms and masks are far from their initial values."""
    rng = np.random.default_rng(0)
    inputs = rng.uniform(-1.0, 1.0, (40, 3, N_JOINTS, 13)).astype(np.float32)
    with torch.inference_mode():
        expected = torch_network(model.weights, model.spec)(torch.from_numpy(inputs)).numpy()
    np.testing.assert_allclose(predict_logits(model.weights, model.spec, inputs, batch=7), expected, atol=1e-4)
    spec = NetworkSpec(skeleton_partitions(), 1e-3, 3, (8, 16), 3, 9)
    weights = {name: (value if name == "adjacency" or value.ndim == 0 else
                      rng.uniform(0.5, 1.5, value.shape).astype(np.float32) if "running_var" in name else
                      rng.normal(0.0, 1.0, value.shape).astype(np.float32))
               for name, value in state_arrays(build_network(spec)).items()}
    long = rng.uniform(-1.0, 1.0, (1, 3, N_JOINTS, 30)).astype(np.float32)
    with torch.inference_mode():
        network = torch_network(weights, spec)
        expected = network(torch.from_numpy(inputs[:, :, :, :9])).numpy()
        sliding = network.sliding(torch.from_numpy(long), 9).numpy()
    np.testing.assert_allclose(predict_logits(weights, spec, inputs[:, :, :, :9]), expected, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(sliding_logits(weights, spec, long, batch=5), sliding, rtol=1e-4, atol=1e-3)


def test_windows_end_at_each_keyframe_and_repeat_the_first_frame():
    values = np.arange(20, dtype=float)[:, None, None] * np.ones((1, 2, 3))
    t = 0.5 + np.arange(20) / RATE
    w = keyframe_windows(values, t, RATE, 13)
    assert w.shape == (20, 13, 2, 3)
    np.testing.assert_array_equal(w[15, :, 0, 0], np.arange(3, 16))
    np.testing.assert_array_equal(w[4, :, 0, 0], [0] * 8 + [0, 1, 2, 3, 4])
    # at twice the rate the window takes every other frame
    fast = keyframe_windows(values, np.arange(20) / (2 * RATE), RATE, 5)
    np.testing.assert_allclose(fast[19, :, 0, 0], [11, 13, 15, 17, 19])
    with pytest.raises(ValueError, match="increasing"):
        keyframe_windows(values, t[::-1], RATE, 13)


def test_windows_with_a_lookahead_end_after_the_keyframe_and_repeat_the_last_frame():
    values = np.arange(20, dtype=float)[:, None, None] * np.ones((1, 2, 3))
    t = 0.5 + np.arange(20) / RATE
    w = keyframe_windows(values, t, RATE, 13, lookahead=6)
    np.testing.assert_array_equal(w[10, :, 0, 0], np.arange(4, 17))  # centred on keyframe 10
    np.testing.assert_array_equal(w[2, :, 0, 0], [0] * 4 + list(range(0, 9)))
    np.testing.assert_array_equal(w[17, :, 0, 0], list(range(11, 20)) + [19] * 4)
    later = np.concatenate([values, 100 + values])
    np.testing.assert_array_equal(keyframe_windows(later, 0.5 + np.arange(40) / RATE, RATE, 13, 6)[:14], w[:14])
    with pytest.raises(ValueError, match="lookahead 13"):
        NetworkSpec(skeleton_partitions(), 1e-3, 3, (8, 16), 7, 13, lookahead=13)


def test_fill_missing_holds_the_last_value():
    values = np.arange(6, dtype=float)[:, None, None] * np.ones((1, 2, 3))
    values[[0, 1], 0] = np.nan
    values[3, 0, 1] = np.nan
    values[:, 1] = np.nan
    filled, seen = fill_missing(values)
    np.testing.assert_array_equal(filled[:, 0, 0], [2, 2, 2, 2, 4, 5])
    np.testing.assert_array_equal(seen, [True, False])


def test_imu_rates_recover_a_constant_rotation_rate():
    w = np.array([0.3, -1.2, 0.5])
    t = np.arange(0, 3.0, 1 / 120)
    streams = [ImuStream(name, t, np.tile(w, (len(t), 1)), np.tile([0.0, 0.0, 9.81], (len(t), 1)))
               for name in ("r_thigh", "r_shank", "l_thigh", "l_shank")]
    keyframes = 0.5 + np.arange(30) / RATE
    rates = imu_rates(streams, keyframes, clock_offset_s=0.1)
    assert rates.shape == (30, 4, 3)
    np.testing.assert_allclose(rates, np.broadcast_to(w, rates.shape), atol=1e-9)
    with pytest.raises(ValueError, match="missing l_shank"):
        imu_rates(streams[:3], keyframes)


# --------------------------------------------------------------------------------------------------
# a tiny model


def _accuracy(model, sequences):
    truth = np.concatenate([s.activity for s in sequences])
    predicted = np.concatenate([model.classify(s.joints_world_m, s.t_s) for s in sequences])
    return classifier_report(truth, predicted)


def test_tiny_model_beats_chance_on_held_out_participants(model, held_out_sequences):
    report = _accuracy(model, held_out_sequences)
    labels = np.concatenate([s.activity for s in held_out_sequences])
    majority = np.bincount(labels[labels >= 0]).max() / np.sum(labels >= 0)
    assert report.frames == np.sum(labels >= 0)
    assert report.accuracy > max(0.75, majority + 0.25)
    assert report.confusion.shape == (5, 5) and report.confusion.sum() == report.frames
    assert "sitting_down" in format_confusion(report.confusion)


def test_a_label_depends_on_keyframes_up_to_its_lookahead_only(model, held_out_sequences):
    seq = held_out_sequences[1]
    joints, t = seq.joints_world_m, seq.t_s
    codes = model.classify(joints, t)
    assert codes.shape == (len(t),) and codes.dtype == np.int64 and model.spec.lookahead == LOOKAHEAD
    rng = np.random.default_rng(0)
    for k in (0, 5, 100, len(t) // 2):
        later = k + 1 + model.spec.lookahead  # keyframe k's window ends just before this one
        changed = joints.copy()
        changed[later:] = rng.normal(0.0, 1.0, changed[later:].shape)
        changed[later::7, 2] = np.nan
        np.testing.assert_array_equal(model.classify(changed, t)[:k + 1], codes[:k + 1])


def test_one_pass_over_the_sequence_equals_window_by_window(model, held_out_sequences):
    """classify runs the network once over keyframes on its clock; on dropped frames, window by window.
    Both give what each window's own forward pass gives."""
    seq = held_out_sequences[1]
    frames = centred_frames(seq.joints_world_m).astype(np.float32)
    ahead = model.spec.lookahead
    windows = keyframe_windows(frames, seq.t_s, RATE, model.spec.window, ahead)
    inputs = to_network_input(windows, model.normalisation)
    padded = to_network_input(np.concatenate([np.repeat(frames[:1], 12, axis=0), frames,
                                              np.repeat(frames[-1:], ahead, axis=0)])[None], model.normalisation)
    np.testing.assert_allclose(sliding_logits(model.weights, model.spec, padded, batch=100)[ahead:],
                               predict_logits(model.weights, model.spec, inputs), atol=1e-4)
    np.testing.assert_array_equal(model.classify(seq.joints_world_m, seq.t_s), model.predict_windows(windows))
    kept = np.sort(np.random.default_rng(1).choice(len(seq.t_s), len(seq.t_s) * 4 // 5, replace=False))
    irregular = keyframe_windows(frames[kept], seq.t_s[kept], RATE, 13, ahead)
    runs = np.lib.stride_tricks.sliding_window_view(np.concatenate([np.repeat(frames[kept][:1], 12, axis=0),
                                                                   frames[kept], np.repeat(frames[kept][-1:], ahead, 0)]),
                                                    13, axis=0)[ahead:]
    assert not np.allclose(runs.transpose(0, 3, 1, 2), irregular, atol=1e-3)  # resampled across the gaps: no runs
    np.testing.assert_array_equal(model.classify(seq.joints_world_m[kept], seq.t_s[kept]),
                                  model.predict_windows(irregular))


def test_the_last_code_alone_equals_the_last_of_all_codes(model, held_out_sequences):
    """classify_last (what a fixed-lag window asks for each keyframe) is classify(...)[-1], on runs on the
    model's clock, on dropped frames, on windows shorter than the network's, and with a lost joint."""
    seq = held_out_sequences[1]
    joints, t = seq.joints_world_m, seq.t_s
    kept = np.sort(np.random.default_rng(2).choice(len(t), len(t) * 3 // 4, replace=False))
    for j, ts in ((joints, t), (joints[kept], t[kept])):
        for end in (1, 5, 13, 40, len(ts)):
            window = slice(max(0, end - 20), end)  # a fixed-lag window: the last 20 keyframes at most
            assert model.classify_last(j[window], ts[window]) == model.classify(j[window], ts[window])[-1]
    lost = joints[:20].copy()
    lost[:, 5] = np.nan
    assert model.classify_last(lost, t[:20]) == -1
    with pytest.raises(ValueError, match=r"K >= 1"):
        model.classify_last(joints[:0], t[:0])


def test_missing_joints_are_held_and_a_lost_joint_gives_unknown(model, held_out_sequences):
    seq = held_out_sequences[0]
    joints = seq.joints_world_m.copy()
    joints[50:60, 3] = np.nan  # the centring foot
    codes = model.classify(joints, seq.t_s)
    assert codes.shape == (len(joints),) and np.all(codes >= 0)
    joints[:, 5] = np.nan
    np.testing.assert_array_equal(model.classify(joints, seq.t_s), -1)
    assert model.classify(joints[:0], seq.t_s[:0]).shape == (0,)
    with pytest.raises(ValueError, match=r"\(K, 7, 3\)"):
        model.classify(joints[:, :6], seq.t_s)


def test_same_seed_same_weights(train_windows, stgcn_config, model):
    small = replace(stgcn_config, epochs=1, samples_per_epoch=1024)
    one = fit_activity_classifier(train_windows, small, RATE, "test").weights
    two = fit_activity_classifier(train_windows, small, RATE, "test").weights
    other = fit_activity_classifier(train_windows, replace(small, seed=1), RATE, "test").weights
    assert one.keys() == two.keys()
    assert all(np.array_equal(one[k], two[k]) for k in one)
    assert not all(np.array_equal(one[k], other[k]) for k in one)


# --------------------------------------------------------------------------------------------------
# artifacts


def _rewrite_header(path, **changes):
    with np.load(path, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    header = json.loads(str(arrays["header"]))
    header.update(changes)
    arrays["header"] = np.array(json.dumps(header))
    np.savez(path, **arrays)


def test_artifact_round_trip(model, held_out_sequences, tmp_path):
    path = model.save(tmp_path / "stgcn.npz")
    assert state_dict_path(path).is_file()
    again = model.save(tmp_path / "again" / "stgcn.npz")
    assert path.read_bytes() == again.read_bytes()
    assert state_dict_path(path).read_bytes() == state_dict_path(again).read_bytes()
    loaded = ActivityClassifierModel.load(path)
    assert loaded.config_hash == "test" and loaded.spec.channels == model.spec.channels
    assert loaded.normalisation == model.normalisation and loaded.rate_hz == RATE
    seq = held_out_sequences[0]
    np.testing.assert_array_equal(loaded.classify(seq.joints_world_m, seq.t_s),
                                  model.classify(seq.joints_world_m, seq.t_s))


@pytest.mark.parametrize("changes, message", [
    ({"version": VERSION + 1}, "format version"),
    ({"skeleton_hash": "0123456789abcdef"}, "skeleton"),
    ({"kind": IMU_KIND}, "expected a 'stgcn' model"),
    ({"inputs": "imu_rates"}, "expected 'joints'"),
    ({"channels": [16, 64]}, "weights do not fit"),
])
def test_wrong_artifacts_name_the_file(model, tmp_path, changes, message):
    path = model.save(tmp_path / "bad.npz")
    _rewrite_header(path, **changes)
    with pytest.raises(ArtifactError, match=message) as info:
        ActivityClassifierModel.load(path)
    assert "bad." in str(info.value)


def _rewrite_arrays(path, change):
    with np.load(path, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    change(arrays)
    np.savez(path, **arrays)


@pytest.mark.parametrize("change, message", [
    (lambda a: a.pop("weights.classifier.bias"), r"classifier.bias: missing"),
    (lambda a: a.update({"weights.layers.1.temporal.bias": np.zeros(3, np.float32)}), r"\(3,\), expected"),
    (lambda a: a.update({"weights.adjacency": a["weights.adjacency"] * 2}), "adjacency differs"),
])
def test_weights_that_do_not_fit_name_the_file(model, tmp_path, change, message):
    path = model.save(tmp_path / "bad.npz")
    _rewrite_arrays(path, change)
    with pytest.raises(ArtifactError, match=message) as info:
        ActivityClassifierModel.load(path)
    assert "bad.npz" in str(info.value)


def test_the_torch_state_dict_is_the_same_network(model, tmp_path):
    """NAME.pt holds the .npz's weights for torch users (weights_only=True); inference does not need it."""
    path = model.save(tmp_path / "stgcn.npz")
    network = ActivityClassifierModel.load_torch_network(path)
    assert all(np.array_equal(network.state_dict()[k].numpy(), v) for k, v in model.weights.items())
    state = torch.load(state_dict_path(path), weights_only=True)
    state["classifier.bias"] += 1.0
    torch.save(state, state_dict_path(path))
    with pytest.raises(ArtifactError, match=r"stgcn.pt.*not those of stgcn.npz"):
        ActivityClassifierModel.load_torch_network(path)
    state_dict_path(path).unlink()
    assert ActivityClassifierModel.load(path).spec.channels == model.spec.channels
    with pytest.raises(ArtifactError, match="stgcn.pt"):
        ActivityClassifierModel.load_torch_network(path)


def test_classifying_with_the_shipped_model_does_not_import_torch():
    """Importing torch takes ~1.5 s, a sixth of a 10MWT's run: the shipped classifier runs without it."""
    code = ("import sys, numpy as np; from learning.stgcn import ActivityClassifierModel; "
            "from learning.train import STGCN_MODEL; m = ActivityClassifierModel.load(STGCN_MODEL); "
            "t = np.arange(60) / 30.0; j = np.zeros((60, 7, 3)) + np.arange(7)[:, None] * 0.1; "
            "c = m.classify(j, t); print(len(c), int(c.min()) >= 0, 'torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["60", "True", "False"]


# --------------------------------------------------------------------------------------------------
# training entry points


@pytest.fixture(scope="module")
def trained(tiny_config, tmp_path_factory):
    from pipeline.training_data import train_model

    out = tmp_path_factory.mktemp("stgcn")
    return (train_model("stgcn", tiny_config, out / "stgcn.npz"),
            train_model("stgcn-imu", tiny_config, out / "stgcn_imu.npz"))


def test_training_entry_points_write_models_and_reports(trained, tiny_config):
    from learning.train import report_path, stgcn_config_hash, stgcn_imu_config_hash

    skeleton, imu = trained
    assert ActivityClassifierModel.load(skeleton.path).config_hash == stgcn_config_hash(tiny_config)
    assert ImuActivityModel.load(imu.path).config_hash == stgcn_imu_config_hash(tiny_config)
    for result, kind in ((skeleton, KIND), (imu, IMU_KIND)):
        report = json.loads(report_path(result.path).read_text())
        assert report["kind"] == kind and report["training_seconds"] == round(result.seconds, 2) > 0
        assert report["learning"]["stgcn"]["channels"] == [16, 32]
    assert skeleton.counts["windows"]["walking"] > 100
    with pytest.raises(ArtifactError, match="expected a 'stgcn_imu' model"):
        ImuActivityModel.load(skeleton.path)


def test_held_out_evaluation_of_both_models(trained, tiny_config):
    from learning.train import evaluate_imu_baseline, evaluate_stgcn
    from pipeline.training_data import imu_cases, simulated_keyframes

    skeleton = evaluate_stgcn(trained[0].path, simulated_keyframes(tiny_config, held_out=True))
    imu = evaluate_imu_baseline(trained[1].path, imu_cases(tiny_config, held_out=True))
    assert skeleton.frames == imu.frames > 1000
    assert skeleton.accuracy > 0.75 and imu.accuracy > 0.6


def test_models_evaluate_reports_the_classifier(trained, tiny_config, tmp_path):
    from pipeline.core.config import GaitConfig
    from pipeline.core.recording import write_motion_csv
    from pipeline.training_data import evaluate_motion_csv, simulated_sessions, train_model

    session = next(simulated_sessions([1002], ["5xsts"], 1, 0, GaitConfig()))
    body = session.motion.body.every(3)
    csv = tmp_path / "sts.csv"
    write_motion_csv(csv, JointTrack(body.t_s, body.joints_world_m, body.activity))
    koopman = train_model("koopman", tiny_config, tmp_path / "koopman.npz").path
    report = evaluate_motion_csv(csv, koopman, horizons=(1,), classifier=trained[0].path)
    assert report.classifier is not None and report.classifier.confusion.shape == (5, 5)
    assert report.classifier.accuracy > 0.6
    assert "activity classifier" in report.table()
    assert json.dumps(report.to_dict())
