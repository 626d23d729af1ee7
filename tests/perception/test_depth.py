"""The depth stage: joint depth against simulated truth, invalid cases, ROI vs whole frame, the floor,
depth-unit checks, and the numpy window baseline."""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import shutil

import numpy as np
import pytest
import yaml

from pipeline.core.config import load_config
from pipeline.core.errors import InputError, RecordingError
from pipeline.core.records import CameraIntrinsics, Extrinsics, Keypoints2D
from pipeline.core.recording import load_recording
from pipeline.simulator.recorder import simulate_recording
from pipeline.core.skeleton import MIRROR, N_JOINTS
from perception.depth import (FrameJointDepth, JointDepth, estimate_joint_depth, filtered_points, fit_floor,
                              frame_joint_depth, hidden_knees, hidden_leg_joints, point_cloud, positions, ray_depth_on_plane,
                              sample_joint_depth, thigh_samples, usable_keypoints, window_median_depth)
from perception.noise import load_noise_model

HALF_CAMERA = ["simulator.camera.width_px=424", "simulator.camera.height_px=240",
               "simulator.camera.fx_px=212", "simulator.camera.fy_px=212"]
"""Half the D435's resolution: a quarter of the pixels, twice the noise."""
CONFIG = load_config(None).perception.depth
NOISE = dataclasses.replace(load_noise_model(), c_per_m=2 * load_noise_model().c_per_m, source="half the D435's fx")
"""Half the focal length doubles the disparity noise in depth."""


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("depth") / "gait4m"
    simulate_recording(out, "gait4m", 3, 0, load_config(None, HALF_CAMERA).simulator)
    return load_recording(out)


@pytest.fixture(scope="module")
def joint_depth(recording) -> JointDepth:
    return estimate_joint_depth(recording, CONFIG, noise=NOISE)


@pytest.fixture(scope="module")
def truth_depth_m(recording) -> np.ndarray:
    """(F, 7) true depth of every joint centre at the camera frame times."""
    joints = recording.truth.joints
    at_frames = np.stack([[np.interp(recording.depth_t_s, joints.t_s, joints.joints_world_m[:, j, k])
                           for k in range(3)] for j in range(N_JOINTS)]).transpose(2, 0, 1)
    return recording.meta.camera_pose.to_camera(at_frames)[..., 2]


def detected(recording) -> np.ndarray:
    """(F, 7) keypoint detected and inside the image."""
    return usable_keypoints(recording.keypoints.uv_px, recording.keypoints.confidence, recording.meta.depth_intrinsics)


def test_the_record_is_complete_and_read_only(recording, joint_depth):
    jd = joint_depth
    F = recording.n_frames
    for name in ("depth_m", "surface_depth_m", "sigma_m", "n_points", "valid"):
        assert getattr(jd, name).shape == (F, N_JOINTS)
        assert not getattr(jd, name).flags.writeable
    assert jd.floor_plane.shape == (4,) and jd.t_s.shape == (F,)
    assert jd.noise == NOISE
    assert np.all(np.isfinite(jd.depth_m[jd.valid])) and np.all(np.isnan(jd.depth_m[~jd.valid]))
    assert np.all(jd.sigma_m[jd.valid] > 0) and np.all(jd.n_points[jd.valid] >= CONFIG.min_points)
    offset = np.broadcast_to(CONFIG.surface_offset_m, (F, N_JOINTS)) + 0 * jd.depth_m
    behind = ~np.isclose(jd.depth_m - jd.surface_depth_m, offset) & jd.valid
    # a joint hidden_leg_joints put behind the other leg (rare walking towards the camera) lies at most
    # leg_separation_m behind that leg's joint
    assert behind.mean() < 0.005
    other = jd.depth_m[:, list(MIRROR)]
    assert np.all((jd.depth_m - other)[behind] > 0)
    assert np.all((jd.depth_m - other)[behind] <= CONFIG.leg_separation_m + 1e-9)
    np.testing.assert_allclose(np.where(behind, offset, jd.depth_m - jd.surface_depth_m), offset)


def test_joint_depth_is_accurate_near_the_camera(joint_depth, truth_depth_m):
    near = joint_depth.valid & (truth_depth_m < 3.0)
    error = np.abs(joint_depth.depth_m - truth_depth_m)[near]
    assert near.sum() > 200
    assert np.median(error) < 0.02
    assert np.percentile(error, 90) < 0.06


def test_joint_depth_is_valid_where_the_keypoint_is_seen(recording, joint_depth, truth_depth_m):
    seen = detected(recording) & (truth_depth_m < 7.0)
    assert joint_depth.valid[seen].mean() > 0.95
    assert not joint_depth.valid[~detected(recording)].any()


def test_the_surface_offsets_match_the_simulated_body(joint_depth, truth_depth_m):
    """The defaults (an adult's limb and trunk radii) against the simulator's capsules, near the camera."""
    near = joint_depth.valid & (truth_depth_m < 3.0)
    for j in range(N_JOINTS):
        offset = np.median((truth_depth_m - joint_depth.surface_depth_m)[near[:, j], j])
        assert offset == pytest.approx(CONFIG.surface_offset_m[j], abs=0.02), j


def test_sigma_follows_the_noise_model(joint_depth, truth_depth_m):
    jd = joint_depth
    near, far = jd.valid & (truth_depth_m < 2.5), jd.valid & (truth_depth_m > 5.0)
    assert np.median(jd.sigma_m[far]) > 3 * np.median(jd.sigma_m[near])
    assert np.all(jd.sigma_m[jd.valid] >= CONFIG.offset_sigma_m)
    z_scores = np.abs(jd.depth_m - truth_depth_m)[jd.valid] / jd.sigma_m[jd.valid]
    assert 0.2 < np.median(z_scores) < 1.5


def test_a_missing_keypoint_or_an_all_zero_frame_is_invalid(recording, joint_depth):
    K, kp = recording.meta.depth_intrinsics, recording.keypoints
    i = int(np.argmax(joint_depth.valid.all(axis=1)))
    depth = recording.depth_m(i)
    uv, confidence = kp.uv_px[i].copy(), kp.confidence[i].copy()
    uv[2], confidence[5] = np.nan, 0.0
    frame = frame_joint_depth(depth, uv, confidence, K, joint_depth.floor_plane, NOISE, CONFIG)
    assert not frame.valid[2] and not frame.valid[5] and frame.valid[[0, 1, 3, 4, 6]].all()
    assert np.isnan(frame.depth_m[[2, 5]]).all() and (frame.n_points[[2, 5]] == 0).all()
    zero = frame_joint_depth(np.zeros_like(depth), kp.uv_px[i], kp.confidence[i], K, joint_depth.floor_plane,
                             NOISE, CONFIG)
    assert not zero.valid.any() and np.isnan(zero.depth_m).all()
    none = frame_joint_depth(depth, np.full((N_JOINTS, 2), np.nan), np.zeros(N_JOINTS), K,
                             joint_depth.floor_plane, NOISE, CONFIG)
    assert not none.valid.any()


def test_roi_equals_the_whole_frame_on_the_body(recording, joint_depth):
    """The same points reach the joints either way, except that outlier removal's statistics are global:
    over the whole frame it drops a few other points, which now and then tips a window to another cluster
    (the cluster-size threshold is off: at half resolution many clusters lie near it, and those few points
    would flip them)."""
    K, kp = recording.meta.depth_intrinsics, recording.keypoints
    roi = dataclasses.replace(CONFIG, max_points=0, min_cluster_px=0.0)
    whole = dataclasses.replace(roi, roi=False)
    frames = np.flatnonzero(joint_depth.valid.sum(axis=1) >= 5)[::30]
    assert len(frames) >= 8
    differences, agree = [], []
    for i in frames:
        depth = recording.depth_m(int(i))
        a = frame_joint_depth(depth, kp.uv_px[i], kp.confidence[i], K, joint_depth.floor_plane, NOISE, roi)
        b = frame_joint_depth(depth, kp.uv_px[i], kp.confidence[i], K, joint_depth.floor_plane, NOISE, whole)
        both = a.valid & b.valid
        agree.append(a.valid == b.valid)
        differences.append(np.abs(a.surface_depth_m - b.surface_depth_m)[both] / NOISE.sigma_m(a.surface_depth_m[both]))
    differences = np.concatenate(differences)
    assert np.mean(agree) > 0.85  # 0.87 on this recording
    assert np.median(differences) == 0.0 and np.mean(differences < 0.5) > 0.9


def test_the_floor_is_fitted_and_removed(recording, joint_depth):
    K = recording.meta.depth_intrinsics
    pose = recording.meta.camera_pose
    floor = joint_depth.floor_plane
    up = pose.R_world_camera.T @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(floor[:3] @ up)) < 1.0
    assert floor[3] == pytest.approx(pose.t_world_camera_m[2], abs=0.02)
    np.testing.assert_allclose(fit_floor(recording, recording.keypoints, CONFIG), floor, atol=1e-6)

    i = 300  # the person is far away, small in the middle of the image
    depth = recording.depth_m(i)
    points, _ = filtered_points(depth, K, None, floor, NOISE, CONFIG)
    assert np.all(points @ floor[:3] + floor[3] > CONFIG.floor_clearance_m)
    # A keypoint on the floor near the camera: nothing left there once the floor is removed.
    uv = np.full((N_JOINTS, 2), np.nan)
    uv[3] = (K.width_px / 2 + 60, K.height_px - 12.0)
    confidence = np.where(np.isfinite(uv[:, 0]), 1.0, 0.0)
    assert depth[int(uv[3, 1]), int(uv[3, 0])] > 0
    removed = frame_joint_depth(depth, uv, confidence, K, floor, NOISE, CONFIG)
    kept = frame_joint_depth(depth, uv, confidence, K, np.full(4, np.nan), NOISE, CONFIG)
    assert kept.valid[3] and removed.n_points[3] < 0.1 * kept.n_points[3]
    floor_z = ray_depth_on_plane(floor, K.back_project(uv[3:4], np.ones(1)))[0]
    assert kept.surface_depth_m[3] == pytest.approx(floor_z, rel=0.05)


def test_the_window_baseline_takes_the_median_of_valid_pixels():
    depth = np.zeros((20, 30), np.float32)
    depth[5:10, 5:10] = 2.0
    depth[7, 7] = 9.0
    depth[6, 6] = 0.0
    uv = np.array([[7.0, 7.0], [25.0, 15.0], [np.nan, 3.0], [0.2, 0.4]])
    result = window_median_depth(depth, uv, half_window_px=2)
    assert result[0] == 2.0
    assert np.isnan(result[1]) and np.isnan(result[2]) and np.isnan(result[3])


def test_the_stage_is_not_worse_than_the_window_baseline(recording, joint_depth, truth_depth_m):
    kp = recording.keypoints
    frames = np.arange(0, recording.n_frames, 5)
    baseline = np.stack([window_median_depth(recording.depth_m(int(i)), kp.uv_px[i]) for i in frames])
    baseline = baseline + np.asarray(CONFIG.surface_offset_m)
    both = joint_depth.valid[frames] & np.isfinite(baseline)
    ours = np.abs(joint_depth.depth_m[frames] - truth_depth_m[frames])[both]
    theirs = np.abs(baseline - truth_depth_m[frames])[both]
    assert np.median(ours) <= np.median(theirs)


def _copy_with_meta(recording, tmp_path, **changes):
    out = tmp_path / "copy"
    shutil.copytree(recording.path, out)
    meta = yaml.safe_load((out / "recording.yaml").read_text())
    meta.update(changes)
    (out / "recording.yaml").write_text(yaml.safe_dump(meta))
    return load_recording(out)


@pytest.mark.parametrize("scale, found", [(1e-6, r"median valid depth is 0\.00\d+ m"),
                                          (1.0, r"median valid depth is \d{4} m")])
def test_wrong_depth_units_are_refused(recording, tmp_path, scale, found):
    """Millimetre PNGs read as micrometres (metres stored as counts of 1 look the same) or as metres."""
    wrong = _copy_with_meta(recording, tmp_path, depth_scale_m=scale)
    with pytest.raises(RecordingError, match=found) as info:
        estimate_joint_depth(wrong, CONFIG, noise=NOISE)
    assert "depth_scale_m" in str(info.value) and "\n" not in str(info.value)


def test_keypoints_must_be_in_depth_pixels_and_present(recording):
    in_color = dataclasses.replace(recording, meta=dataclasses.replace(recording.meta, keypoints_in="color"))
    with pytest.raises(InputError, match="keypoints are in the color image"):
        estimate_joint_depth(in_color, CONFIG)
    with pytest.raises(InputError, match="no keypoints"):
        estimate_joint_depth(dataclasses.replace(recording, keypoints=None), CONFIG)
    short = Keypoints2D(recording.depth_t_s[:5], recording.keypoints.uv_px[:5], recording.keypoints.confidence[:5])
    with pytest.raises(InputError, match="one row per depth frame"):
        estimate_joint_depth(recording, CONFIG, keypoints=short)


HALF_COLOR = CameraIntrinsics(640, 360, 456.0, 455.5, 325.5, 181.0, "inverse_brown_conrady",
                              (0.11, -0.21, 0.002, -0.001, 0.09))
"""A D435's colour stream at half size, with its lens model."""


def _in_colour_pixels(recording, tmp_path, extrinsics):
    """A copy of the recording's first 60 frames with keypoints/ holding each keypoint as a colour camera
    `extrinsics` (colour to depth) away sees the point its depth pixel shows (the ray at infinity where the
    depth image has no depth there); keypoints_in: color."""
    from perception.detector import _depth_near
    from pipeline.core.recording import KEYPOINTS_DIR, keypoints_json_name, write_meta, write_openpose_json

    out = tmp_path / "in-colour"
    shutil.copytree(recording.path, out)
    write_meta(out / "recording.yaml", dataclasses.replace(recording.meta, keypoints_in="color",
                                                           color_intrinsics=HALF_COLOR, color_to_depth=extrinsics))
    depth = recording.meta.depth_intrinsics
    for i, people in enumerate(recording.keypoint_people[:60]):
        moved = people.copy()
        seen = people[..., 2] > 0
        uv = people[seen][:, :2]
        z = _depth_near(recording.depth_m(i), uv, 2)
        at = np.isfinite(z)
        point = depth.back_project(uv, np.where(at, z, 1.0))
        point_color = np.where(at[:, None], point - extrinsics.t_m, point) @ extrinsics.R  # R^T (p - t)
        moved[seen, :2] = HALF_COLOR.project(point_color)
        write_openpose_json(out / KEYPOINTS_DIR / keypoints_json_name(i), list(moved))
    colour = load_recording(out)
    return dataclasses.replace(colour, depth_t_s=colour.depth_t_s[:60], depth_files=colour.depth_files[:60],
                               keypoints=Keypoints2D(colour.depth_t_s[:60], colour.keypoints.uv_px[:60],
                                                     colour.keypoints.confidence[:60]),
                               keypoint_people=colour.keypoint_people[:60], imu=(), truth=None)


def test_keypoints_in_colour_pixels_are_registered_to_the_depth_image(recording, tmp_path, caplog):
    """OpenPose JSON in the pixels of a distorted colour camera 15 mm beside the depth camera (keypoints_in:
    color): the perception stage registers it to the depth image frame by frame and finds the keypoints and
    joint depths of the same JSON given in depth pixels; read as depth pixels they would be far off."""
    from perception.stage import keypoints_in_depth_pixels, perceive

    R = np.array([[0.9999, -0.0100, 0.0050], [0.0100, 0.9999, 0.0020], [-0.0050, -0.0020, 1.0]])
    u, _, vt = np.linalg.svd(R)
    extrinsics = Extrinsics(u @ vt, np.array([-0.0148, -0.0002, -0.0003]))
    colour = _in_colour_pixels(recording, tmp_path, extrinsics)
    config = dataclasses.replace(load_config(None).perception, depth=dataclasses.replace(CONFIG, seed=0))
    given = perceive(_first_frames(recording, 60), config, NOISE)
    registered = perceive(colour, config, NOISE)
    seen = given.keypoints.confidence > 0
    np.testing.assert_array_equal(registered.keypoints.confidence > 0, seen)
    off_px = np.linalg.norm(registered.keypoints.uv_px - given.keypoints.uv_px, axis=-1)[seen]
    assert np.max(off_px) < 0.01, np.percentile(off_px, [50, 95, 100])
    np.testing.assert_array_equal(registered.depth.valid, given.depth.valid)
    np.testing.assert_allclose(registered.depth.depth_m, given.depth.depth_m, atol=1e-6)
    unregistered = np.linalg.norm(colour.keypoints.uv_px - given.keypoints.uv_px, axis=-1)[seen]
    assert np.median(unregistered) > 10.0
    # the folder's own keypoints stay in colour pixels; without extrinsics: a warning, one shared centre
    assert colour.meta.keypoints_in == "color" and keypoints_in_depth_pixels(recording) is recording
    shared = keypoints_in_depth_pixels(dataclasses.replace(colour, meta=dataclasses.replace(colour.meta,
                                                                                            color_to_depth=None)))
    assert "keypoints in colour pixels without color_to_depth" in caplog.text
    assert shared.meta.keypoints_in == "depth"
    shared_off = np.linalg.norm(shared.keypoints.uv_px - given.keypoints.uv_px, axis=-1)[seen]
    assert 1.0 < np.median(shared_off) < 5.0, np.median(shared_off)  # the parallax and the rotation


def test_an_all_zero_recording_gives_invalid_depth_without_a_floor(recording, tmp_path):
    import cv2

    out = tmp_path / "zeros"
    shutil.copytree(recording.path, out)
    for png in sorted((out / "depth").glob("*.png"))[:40]:
        cv2.imwrite(str(png), np.zeros((240, 424), np.uint16))
    rec = load_recording(out)
    rec = dataclasses.replace(rec, depth_t_s=rec.depth_t_s[:40], depth_files=rec.depth_files[:40],
                              keypoints=Keypoints2D(rec.depth_t_s[:40], rec.keypoints.uv_px[:40],
                                                    rec.keypoints.confidence[:40]))
    result = estimate_joint_depth(rec, CONFIG, noise=NOISE)
    assert not result.valid.any() and np.isnan(result.floor_plane).all()


@pytest.mark.parametrize("processes, started", [(2, False), (3, False), (2, True)])
def test_the_stage_on_several_processes_is_the_same_bit_for_bit(recording, joint_depth, monkeypatch, processes,
                                                                started):
    """Shared in pieces of 7 frames (several each), on helpers it starts or on helpers started before."""
    import perception.depth

    monkeypatch.setattr(perception.depth, "MIN_FRAMES_PER_PROCESS", 10)  # split this short recording too
    monkeypatch.setattr(perception.depth, "PIECE_FRAMES", 7)
    helpers = perception.depth.start_helpers(processes) if started else None
    try:
        split = estimate_joint_depth(recording, CONFIG, noise=NOISE, processes=1 if started else processes,
                                     helpers=helpers)
    finally:
        if helpers is not None:
            helpers.shutdown()
    for field in dataclasses.fields(JointDepth):
        value = getattr(split, field.name)
        if isinstance(value, np.ndarray):
            assert np.array_equal(value, getattr(joint_depth, field.name), equal_nan=True), field.name


def test_decoding_only_the_rows_of_interest_changes_nothing(recording, joint_depth, monkeypatch):
    """Each frame's depth is decoded over its region of interest's rows only; decoding every row gives
    the same result bit for bit, and the rows are the box's."""
    import perception.depth

    K = recording.meta.depth_intrinsics
    i = recording.n_frames // 2
    uv, conf = recording.keypoints.uv_px[i], recording.keypoints.confidence[i]
    v0, v1 = perception.depth.needed_rows(uv, conf, K, CONFIG)
    ok = perception.depth.usable_keypoints(uv, conf, K, CONFIG.min_keypoint_confidence)
    assert 0 <= v0 < uv[ok, 1].min() and uv[ok, 1].max() < v1 <= K.height_px
    assert perception.depth.needed_rows(uv, np.zeros(7), K, CONFIG) == (0, 0)
    monkeypatch.setattr(perception.depth, "needed_rows", lambda *args: None)
    whole = estimate_joint_depth(recording, CONFIG, noise=NOISE)
    for field in dataclasses.fields(JointDepth):
        value = getattr(whole, field.name)
        if isinstance(value, np.ndarray):
            assert np.array_equal(value, getattr(joint_depth, field.name), equal_nan=True), field.name


def test_a_bad_frame_in_a_helpers_share_gives_the_error_of_one_process(recording, tmp_path, monkeypatch):
    """A truncated PNG near the end (a helper process's frames) and one in the first share: the error of the
    first bad frame, as with one process, in one line (the error crosses from the helper intact)."""
    import perception.depth

    monkeypatch.setattr(perception.depth, "MIN_FRAMES_PER_PROCESS", 10)
    monkeypatch.setattr(perception.depth, "PIECE_FRAMES", 7)
    out = tmp_path / "bad"
    shutil.copytree(recording.path, out)
    pngs = sorted((out / "depth").glob("*.png"))
    for first_bad in (len(pngs) - 5, 3):
        data = pngs[first_bad].read_bytes()
        pngs[first_bad].write_bytes(data[:len(data) // 2])
        bad = load_recording(out)
        errors = []
        for processes in (1, 2):
            with pytest.raises(RecordingError) as info:
                estimate_joint_depth(bad, CONFIG, noise=NOISE, processes=processes)
            errors.append(str(info.value))
        assert errors[0] == errors[1] and pngs[first_bad].name in errors[0] and "\n" not in errors[0]


@pytest.mark.parametrize("dies_in", ["_frames_joint_depth", "_warm_up"])
def test_a_helper_process_that_dies_is_one_error_naming_its_frames(recording, monkeypatch, capsys, dies_in):
    """A helper killed mid-stage or while it starts (here it exits at once instead of working, as one
    killed for memory would): one line naming the recording and the frames, not a BrokenProcessPool
    traceback (dying at start, the pool is broken before the frames are handed out)."""
    import os
    from concurrent.futures import ProcessPoolExecutor

    import perception.depth
    import pipeline.core.processes
    from pipeline.core.errors import HelperProcessError, run_cli

    class DyingPool(ProcessPoolExecutor):
        def submit(self, fn, *args, **kwargs):
            if fn is getattr(perception.depth, dies_in):
                return super().submit(os._exit, 9)
            return super().submit(fn, *args, **kwargs)

    def dying_pool(workers, threads):
        return DyingPool(workers, mp_context=multiprocessing.get_context("spawn"))

    monkeypatch.setattr(perception.depth, "MIN_FRAMES_PER_PROCESS", 10)
    monkeypatch.setattr(pipeline.core.processes, "worker_pool", dying_pool)
    F = recording.n_frames
    with pytest.raises(HelperProcessError, match=rf"frames \d+-{F - 1} died"):  # the helper's pieces: the last
        estimate_joint_depth(recording, CONFIG, noise=NOISE, processes=2)
    assert run_cli(lambda: estimate_joint_depth(recording, CONFIG, noise=NOISE, processes=2), debug=False) == 1
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and str(recording.path) in error and "--workers 1" in error


def test_the_point_cloud_keeps_every_valid_pixel_at_any_depth():
    """Open3D drops depth at or beyond depth_max (3 m by default): it is set from the data."""
    K = CameraIntrinsics(20, 10, 10.0, 10.0, 10.0, 5.0)
    depth = np.full((10, 20), 11.5, np.float32)
    depth[2, 3], depth[4, :5] = 0.7, 0.0
    points = positions(point_cloud(depth, K))
    assert len(points) == np.count_nonzero(depth)
    np.testing.assert_allclose(np.sort(points[:, 2])[[0, -1]], [0.7, 11.5], rtol=1e-6)
    np.testing.assert_allclose(points, K.back_project(K.project(points), points[:, 2]), atol=1e-5)
    uv = K.project(positions(point_cloud(depth, K, box=(2, 1, 8, 6), stride=2)))
    assert len(uv) >= 6 and np.all((uv >= (2, 1)) & (uv < (8, 6)))
    np.testing.assert_allclose(np.rint(uv), uv, atol=1e-4)  # pixel centres ...
    assert np.all(np.rint(uv - (2, 1)).astype(int) % 2 == 0)  # ... every second one from the box corner


def _side_view_frame(left_foot_z_m: float) -> np.ndarray:
    """A side view at 3 m, depth (480, 848): the person's right side towards the camera. The right leg's
    flat patches (sternum, hip, knee, foot at 3 m) hide the left hip and knee, whose keypoints lie on the
    same pixels; the left foot is seen apart, 60 px (0.42 m) ahead of the right one, at left_foot_z_m."""
    depth = np.zeros((480, 848))
    for (u, v), z in (((424, 100), 3.0), ((424, 200), 3.0), ((424, 300), 3.0), ((424, 400), 3.0),
                      ((484, 400), left_foot_z_m)):
        depth[v - 15:v + 16, u - 15:u + 16] = z
    return depth


SIDE_VIEW_UV = np.array([[424, 100], [424, 200], [424, 300], [424, 400], [424, 200], [424, 300], [484, 400]], float)
"""Keypoints of _side_view_frame: sternum, right hip, knee, foot, left hip, knee, foot."""


@pytest.mark.parametrize("left_foot_z_m", [3.17, 3.0])
def test_a_joint_the_other_leg_hides_is_put_behind_it_or_left_without_depth(left_foot_z_m):
    """Seen from the side, the far leg's hip and knee windows hold only the near leg's surface: sampling
    alone gives them the near leg's depth; hidden_leg_joints moves them a hip width behind it where the
    feet, seen apart, tell which leg is nearer, and makes both legs' hidden pairs invalid where nothing does
    (the feet at one depth)."""
    K = CameraIntrinsics(848, 480, 424.0, 424.0, 424.0, 240.0)
    frames = [frame_joint_depth(_side_view_frame(left_foot_z_m), SIDE_VIEW_UV, np.ones(N_JOINTS), K,
                                np.full(4, np.nan), load_noise_model(), CONFIG) for _ in range(3)]
    sampled = FrameJointDepth(*(np.stack(column) for column in zip(*frames)))
    assert sampled.valid.all()
    offset = np.asarray(CONFIG.surface_offset_m)
    np.testing.assert_allclose(sampled.depth_m[:, [4, 5]] - offset[[4, 5]], 3.0, atol=1e-6)  # the near leg's
    np.testing.assert_array_equal(sampled.pair_mixed, [[True, True, False]] * 3)  # the feet 60 px apart
    out = hidden_leg_joints(sampled, np.arange(3) / 30.0, np.broadcast_to(SIDE_VIEW_UV, (3, N_JOINTS, 2)),
                            K.fx_px, CONFIG)
    assert not out.pair_mixed.any()  # a hidden joint's depth is its own again, or none
    np.testing.assert_array_equal(out.depth_m[:, [0, 3, 6]], sampled.depth_m[:, [0, 3, 6]])  # seen apart
    if left_foot_z_m > 3.0:
        np.testing.assert_array_equal(out.depth_m[:, [1, 2]], sampled.depth_m[:, [1, 2]])
        np.testing.assert_allclose(out.depth_m[:, [4, 5]] - offset[[1, 2]], 3.0 + CONFIG.leg_separation_m,
                                   atol=1e-6)
        assert out.valid.all() and np.all(out.sigma_m[:, [4, 5]] >= CONFIG.leg_separation_sigma_m)
    else:  # the feet at one depth: nothing tells which leg is nearer
        hidden = [1, 2, 4, 5]
        assert not out.valid[:, hidden].any() and np.isnan(out.depth_m[:, hidden]).all()
        assert (out.n_points[:, hidden] == 0).all() and out.valid[:, [0, 3, 6]].all()


def _seated_from_behind(hips_apart_px: float, sigma_m: float) -> tuple[FrameJointDepth, np.ndarray]:
    """20 frames 2 m from the camera: 10 standing (thighs 0.42 m down the image, knees at the hips' depth),
    then 10 seated with the thighs along the ray (knees 10 px below the hips, their windows on the hips'
    surface). hips_apart_px > 0 puts the right hip right of the left one: the person seen from behind."""
    F, z, fx = 20, 2.0, 424.0
    uv = np.zeros((F, N_JOINTS, 2))
    uv[:, 0] = (424.0, 100.0)
    for hip, knee, foot, side in ((1, 2, 3, 1.0), (4, 5, 6, -1.0)):
        u = 424.0 + side * hips_apart_px / 2
        uv[:, hip], uv[:, foot] = (u, 240.0), (u, 420.0)
        uv[:, knee] = (u, 240.0 + fx * 0.42 / z)
        uv[10:, knee, 1] = 250.0
    depth = np.full((F, N_JOINTS), z)
    frames = FrameJointDepth(depth, depth - 0.1, np.full((F, N_JOINTS), sigma_m), np.full((F, N_JOINTS), 50),
                             np.ones((F, N_JOINTS), bool), np.ones((F, 3), bool))
    return frames, uv


@pytest.mark.parametrize("hips_apart_px, sigma_m, hidden", [(30.0, 0.02, True), (-30.0, 0.02, False),
                                                            (2.0, 0.02, False), (30.0, 0.2, False)])
def test_knees_the_hips_hide_from_behind_lose_their_depth(hips_apart_px, sigma_m, hidden):
    """Seated and seen from behind, the knees' windows find the hips' surface and the thighs come out 5 cm
    long against 42 cm standing: those knees lose their depth (and their pair its mixed mark), nothing else
    does. Facing the camera (the knees in front, seen), with the hips on one spot (a side view) or with
    depths too noisy to tell, nothing changes; hidden_knee_fraction = 0 turns it off."""
    K = CameraIntrinsics(848, 480, 424.0, 424.0, 424.0, 240.0)
    frames, uv = _seated_from_behind(hips_apart_px, sigma_m)
    out = hidden_knees(frames, uv, K, CONFIG)
    dropped = np.zeros_like(frames.valid)
    if hidden:
        dropped[10:, [2, 5]] = True
    np.testing.assert_array_equal(out.valid, ~dropped)
    assert np.isnan(out.depth_m[dropped]).all() and np.isnan(out.sigma_m[dropped]).all()
    assert np.isnan(out.surface_depth_m[dropped]).all() and (out.n_points[dropped] == 0).all()
    np.testing.assert_array_equal(out.depth_m[~dropped], frames.depth_m[~dropped])
    np.testing.assert_array_equal(out.pair_mixed[:, 1], ~dropped[:, 2])
    np.testing.assert_array_equal(out.pair_mixed[:, [0, 2]], frames.pair_mixed[:, [0, 2]])
    off = hidden_knees(frames, uv, K, dataclasses.replace(CONFIG, hidden_knee_fraction=0.0))
    np.testing.assert_array_equal(off.valid, frames.valid)


def test_a_stream_seated_in_its_block_knows_the_thighs_from_earlier_frames():
    """A live stream's block that is seated throughout has no long thigh of its own: it drops no knee
    alone, and the same knees as the whole recording with the thigh_samples of the standing frames
    before it."""
    K = CameraIntrinsics(848, 480, 424.0, 424.0, 424.0, 240.0)
    frames, uv = _seated_from_behind(30.0, 0.02)
    whole = hidden_knees(frames, uv, K, CONFIG)
    standing, seated = slice(0, 10), slice(10, None)
    block = FrameJointDepth(*(a[seated] for a in frames))
    np.testing.assert_array_equal(hidden_knees(block, uv[seated], K, CONFIG).valid, block.valid)
    earlier = thigh_samples(frames.depth_m[standing], frames.valid[standing], frames.sigma_m[standing],
                            uv[standing], K)
    np.testing.assert_allclose(earlier, 0.42 - 2 * np.hypot(0.02, 0.02))
    after = hidden_knees(block, uv[seated], K, CONFIG, earlier)
    for a, b in zip(after, whole):
        np.testing.assert_array_equal(a, b[seated])


@pytest.mark.parametrize("apart_px, mixed", [(10.0, True), (15.0, True), (17.0, False), (30.0, False)])
def test_a_pair_whose_windows_overlap_is_marked_mixed(apart_px, mixed):
    """11 m away the windows have their smallest radius (8 px): knees less than two radii apart are one
    measurement (marked mixed), further apart two; with mixed_pair_overlap = 0 no pair is."""
    K = CameraIntrinsics(848, 480, 420.0, 420.0, 424.0, 240.0)
    uv = np.full((N_JOINTS, 2), np.nan)
    uv[0], uv[2], uv[5] = (424.0, 200.0), (424.0 - apart_px / 2, 250.0), (424.0 + apart_px / 2, 250.0)
    ok = np.isfinite(uv).all(axis=1)
    points = np.concatenate([_pixels_at(K, (424, 200), 6, 11.0), _pixels_at(K, (424, 250), 20, 11.1)])
    out = sample_joint_depth(points, uv, ok, 1, K, NOISE, CONFIG)
    assert out.valid[[0, 2, 5]].all() and not out.valid[[1, 3, 4, 6]].any()
    np.testing.assert_array_equal(out.pair_mixed, [False, mixed, False])
    never = sample_joint_depth(points, uv, ok, 1, K, NOISE, dataclasses.replace(CONFIG, mixed_pair_overlap=0.0))
    assert not never.pair_mixed.any()


def _pixels_at(K: CameraIntrinsics, centre_px, half_px: int, z_m: float, step: int = 1) -> np.ndarray:
    """Points (N, 3) at depth z_m back-projected from every step-th pixel of a square around centre_px."""
    u, v = np.meshgrid(*(np.arange(c - half_px, c + half_px + 1, step) for c in centre_px))
    uv = np.stack([u.ravel(), v.ravel()], -1).astype(float)
    return K.back_project(uv, np.full(len(uv), z_m))


def test_a_cluster_of_a_few_pixels_gives_no_depth_but_a_few_points_at_a_stride_do():
    """13 m away: the sternum on an 11 x 11 px patch has depth; a foot whose window holds 6 stray points
    2.5 m nearer (floor points left over) has none, though with min_cluster_px = 0 it takes their depth.
    Near the camera, 9 points at stride 4 stand for 144 pixels: valid."""
    K = CameraIntrinsics(848, 480, 420.0, 420.0, 424.0, 240.0)
    uv = np.full((N_JOINTS, 2), np.nan)
    uv[0], uv[3] = (424.0, 200.0), (424.0, 260.0)
    ok = np.isfinite(uv).all(axis=1)
    stray = K.back_project(np.array([[420.0, 262], [422, 263], [425, 263], [427, 262], [423, 264], [426, 264]]),
                           np.full(6, 10.5))
    points = np.concatenate([_pixels_at(K, (424, 200), 5, 13.0), stray])
    far = sample_joint_depth(points, uv, ok, 1, K, NOISE, CONFIG)
    assert far.valid[0] and not far.valid[3]
    np.testing.assert_allclose(far.surface_depth_m[0], 13.0, atol=1e-6)
    loose = sample_joint_depth(points, uv, ok, 1, K, NOISE, dataclasses.replace(CONFIG, min_cluster_px=0.0))
    assert loose.valid[3] and loose.surface_depth_m[3] < 11.0
    near = sample_joint_depth(_pixels_at(K, (424, 260), 4, 2.0, step=4), uv, ok, 4, K, NOISE, CONFIG)
    assert near.valid[3] and near.n_points[3] < CONFIG.min_cluster_px


def test_open3d_keeps_to_a_worker_processs_share_of_the_cores(monkeypatch):
    """Open3D's thread pool takes every core by default: in a worker (batch, depth helper) it takes the
    worker's share, which pipeline.core.processes sets."""
    import open3d as o3d

    import perception.depth
    from pipeline.core.processes import WORKER_THREADS

    before = o3d.utility.get_max_threads()
    monkeypatch.setenv(WORKER_THREADS, "1")
    perception.depth._open3d.cache_clear()
    try:
        assert perception.depth._open3d() is o3d and o3d.utility.get_max_threads() == 1
    finally:
        o3d.utility.set_max_threads(before)
        perception.depth._open3d.cache_clear()
    monkeypatch.delenv(WORKER_THREADS)
    perception.depth._open3d()
    assert o3d.utility.get_max_threads() == before


# --- a wrong depth_scale_m -------------------------------------------------------------------------------------


def _standing_joints(stature_m: float, frames: int = 20) -> np.ndarray:
    """(frames, 7, 3) a person of this stature standing straight, the legs plumb."""
    from pipeline.core.skeleton import link_lengths_from_stature

    _, thigh, shank, *_ = link_lengths_from_stature(stature_m)
    hip_z, half = 0.53 * stature_m, 0.05 * stature_m
    one = np.array([[0.0, 0.0, hip_z + 0.288 * stature_m],
                    [0.0, -half, hip_z], [0.0, -half, hip_z - thigh], [0.0, -half, hip_z - thigh - shank],
                    [0.0, half, hip_z], [0.0, half, hip_z - thigh], [0.0, half, hip_z - thigh - shank]])
    return np.repeat(one[None], frames, axis=0)


def _floor_at(recording, factor: float) -> np.ndarray:
    return np.array([0.0, -1.0, 0.0, factor * recording.meta.camera_pose.t_world_camera_m[2]])


def test_the_stature_of_the_legs():
    from perception.depth import stature_from_joints

    joints = _standing_joints(1.7)
    assert stature_from_joints(joints) == pytest.approx(1.7)
    joints[:, [3, 6]] = np.nan  # the feet out of the image near the camera: the thighs alone
    assert stature_from_joints(joints) == pytest.approx(1.7)
    joints[5:] = np.nan
    assert np.isnan(stature_from_joints(joints))


def test_a_floor_and_legs_twice_too_far_are_a_wrong_depth_scale(recording, caplog):
    from perception.depth import check_depth_scale

    twice = 2.0 * _standing_joints(1.7)
    with pytest.raises(RecordingError, match=r"depth_scale_m 0\.001 is probably wrong, likely 0\.0005") as info:
        check_depth_scale(recording, _floor_at(recording, 2.0), twice)
    message = str(info.value)
    assert "recording.yaml" in message and "2.00 times the camera height" in message and "3.40 m" in message
    assert "depth_scale_refuse=false" in message and "\n" not in message
    with caplog.at_level(logging.WARNING, logger="perception.depth"):
        notes = check_depth_scale(recording, _floor_at(recording, 2.0), twice, refuse=False)
    assert len(notes) == 1 and "likely 0.0005" in notes[0] and notes[0] in caplog.text
    # millimetres read as centimetres: ten times
    with pytest.raises(RecordingError, match=r"likely 0\.0001\b"):
        check_depth_scale(recording, _floor_at(recording, 10.0), 10.0 * _standing_joints(1.7))


def test_one_piece_of_evidence_alone_is_a_warning_not_a_refusal(recording):
    from perception.depth import check_depth_scale

    adult = _standing_joints(1.7)
    # the floor twice as far as the camera height, the legs adult: the height is more likely wrong
    (note,) = check_depth_scale(recording, _floor_at(recording, 2.0), adult)
    assert "camera_to_world's height or depth_scale_m 0.001 (then likely 0.0005)" in note and "1.70 m" in note
    # legs twice too long, the floor where camera_to_world says (the pose measured on the same depth)
    (note,) = check_depth_scale(recording, _floor_at(recording, 1.0), 2.0 * adult)
    assert "stature of 3.40 m" in note and "likely 0.0005" in note
    # no floor found: the legs alone
    (note,) = check_depth_scale(recording, np.full(4, np.nan), 2.0 * adult)
    assert "stature of 3.40 m" in note
    # a camera 30 cm higher than camera_to_world says, no scale's factor
    (note,) = check_depth_scale(recording, _floor_at(recording, 1.3), adult)
    assert "check camera_to_world" in note and "depth_scale_m" not in note
    # a few centimetres off, or no floor, with adult legs: nothing to say
    assert check_depth_scale(recording, _floor_at(recording, 1.04), adult) == ()
    assert check_depth_scale(recording, _floor_at(recording, 0.97), adult) == ()
    assert check_depth_scale(recording, np.full(4, np.nan), adult) == ()


def _first_frames(recording, n: int):
    """The first n frames of a recording, without its IMUs."""
    return dataclasses.replace(recording, depth_t_s=recording.depth_t_s[:n], depth_files=recording.depth_files[:n],
                               keypoints=Keypoints2D(recording.depth_t_s[:n], recording.keypoints.uv_px[:n],
                                                     recording.keypoints.confidence[:n]), imu=(), truth=None,
                               keypoint_people=None)


@pytest.mark.parametrize("changes, refused", [({"depth_scale_m": 0.002}, True), ({}, False),
                                              ({"camera_to_world.t_world_camera_m": [0.0, 0.0, 1.04]}, False)])
def test_the_perception_stage_refuses_a_doubled_depth_scale(recording, tmp_path, changes, refused):
    """The simulated 1.5-1.9 m adult, depths doubled: refused; as simulated: no note; the camera height
    4 cm off: the floor's note only. (The first 60 frames: the walk's start, within 5 m of the camera.)"""
    from perception.stage import perceive

    pose = changes.pop("camera_to_world.t_world_camera_m", None)
    meta = yaml.safe_load((recording.path / "recording.yaml").read_text())
    if pose is not None:
        changes["camera_to_world"] = {**meta["camera_to_world"], "t_world_camera_m": pose}
    rec = _first_frames(_copy_with_meta(recording, tmp_path, **changes), 60)
    config = dataclasses.replace(load_config(None).perception, depth=dataclasses.replace(CONFIG, seed=0))
    if refused:
        with pytest.raises(RecordingError, match=r"recording\.yaml: depth_scale_m 0\.002 is probably wrong, "
                                                 r"likely 0\.001: the floor is (1\.9\d|2\.0\d)\d m"):
            perceive(rec, config, NOISE)
        relaxed = dataclasses.replace(config, depth=dataclasses.replace(CONFIG, depth_scale_refuse=False))
        notes = perceive(rec, relaxed, NOISE).notes
        assert len(notes) == 2 and "likely 0.001" in notes[1]
        assert "the floor disagrees with camera_to_world" in notes[0]  # twice as far as the camera height
    elif pose is None:
        assert perceive(rec, config, NOISE).notes == ()
    else:  # 4 cm: within the depth-scale check's 10 cm, beyond the floor check's 3 cm
        (note,) = perceive(rec, config, NOISE).notes
        assert "the floor disagrees with camera_to_world" in note and "--camera-pose measured" in note


def test_no_floor_in_view_and_no_pose_is_refused_before_the_depth_of_every_frame(recording, tmp_path, caplog):
    """camera_to_world removed and the lower half of the first frames empty (a camera looking over a
    floor it does not see): one error naming recording.yaml and the cure, before any joint depth."""
    import cv2

    from perception.stage import perceive

    out = tmp_path / "no-floor"
    shutil.copytree(recording.path, out)
    meta = yaml.safe_load((out / "recording.yaml").read_text())
    (out / "recording.yaml").write_text(yaml.safe_dump({k: v for k, v in meta.items() if k != "camera_to_world"}))
    for png in sorted((out / "depth").glob("*.png"))[:CONFIG.floor_frames]:
        depth = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        depth[depth.shape[0] // 3:] = 0
        cv2.imwrite(str(png), depth)
    rec = _first_frames(load_recording(out), 60)
    config = dataclasses.replace(load_config(None).perception, depth=dataclasses.replace(CONFIG, seed=0))
    caplog.set_level(logging.INFO, logger="perception.depth")
    with pytest.raises(InputError, match="has no camera_to_world, and no floor plane was found in the first "
                                         "frames of the depth images to measure it from; add camera_to_world"
                       ) as info:
        perceive(rec, config, NOISE)
    assert info.value.path == out / "recording.yaml"
    assert "no floor plane within" in caplog.text and "joint depth:" not in caplog.text
    # with its camera_to_world the floor is not needed
    (out / "recording.yaml").write_text(yaml.safe_dump(meta))
    result = perceive(_first_frames(load_recording(out), 60), config, NOISE)
    assert np.isnan(result.depth.floor_plane).all() and result.camera_pose_info["source"] == "given"
