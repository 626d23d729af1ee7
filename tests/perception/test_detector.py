"""The built-in detector on real video (data/media, CC BY 4.0): a person found, legs not swapped, joints on
the body; bad inputs refused in one line with nothing written."""

from __future__ import annotations

import dataclasses
import json
import sys
from functools import cache
from pathlib import Path

import numpy as np
import pytest


from perception.detector import (detect_frames, interpolated, keypoints_command, read_video, register_to_depth,
                                 to_body25)
from pipeline.core.config import DetectorConfig
from pipeline.core.errors import ConfigError, InputError, RecordingError
from pipeline.core.records import CameraIntrinsics, Extrinsics
from pipeline.core.skeleton import BODY25, SIDES

MEDIA = Path(__file__).resolve().parents[2] / "data" / "media"
WALKING = MEDIA / "walking.mp4"
BEHIND = {10: (372, 530, 10, 405), 20: (385, 545, 60, 400), 40: (385, 545, 60, 400)}
"""Frames of walking.mp4 annotated by hand: the person seen from behind (their right on the image's right),
and the box (u0, u1, v0, v1) holding their body, in pixels."""


@cache
def walking() -> list[np.ndarray]:
    frames, _ = read_video(WALKING)
    return detect_frames(frames, DetectorConfig())


def test_a_person_is_found_in_nearly_every_frame():
    found = np.array([len(d) == 1 for d in walking()])
    assert found.mean() >= 0.95, found.mean()


def test_left_and_right_match_the_hand_annotated_frames():
    for frame in BEHIND:
        joints = walking()[frame][0]
        for right, left in zip(SIDES["r"], SIDES["l"]):
            assert joints[right, 0] > joints[left, 0], (frame, right, joints)


def test_the_joints_lie_on_the_body():
    for frame, (u0, u1, v0, v1) in BEHIND.items():
        joints = walking()[frame][0]
        assert np.all(joints[:, 2] > 0.5), joints
        assert np.all((joints[:, 0] > u0) & (joints[:, 0] < u1) & (joints[:, 1] > v0) & (joints[:, 1] < v1)), joints
        feet, hips, sternum = joints[[3, 6], 1], joints[[1, 4], 1], joints[0, 1]
        assert np.all(feet > hips.max()) and np.all(hips > sternum), joints


def test_the_same_video_gives_the_same_keypoints():
    frames, _ = read_video(WALKING)
    again = detect_frames(frames[:15], DetectorConfig())
    for a, b in zip(again, walking()[:15]):
        np.testing.assert_array_equal(a, b)


def test_detecting_every_second_frame_interpolates_between():
    frames, _ = read_video(WALKING)
    config = DetectorConfig(every_n_frames=2)
    sparse = detect_frames(frames[:20], config)  # frames 0, 2, ..., 18 and the last, 19, detected
    assert len(sparse) == 20 and all(len(d) == 1 for d in sparse)
    for i in range(1, 19, 2):
        np.testing.assert_allclose(sparse[i][0, :, :2], (sparse[i - 1][0, :, :2] + sparse[i + 1][0, :, :2]) / 2)
        np.testing.assert_array_equal(sparse[i][0, :, 2], np.minimum(sparse[i - 1][0, :, 2], sparse[i + 1][0, :, 2]))
    joints = sparse[10][0]  # a hand-annotated frame: detected, legs not swapped
    for right, left in zip(SIDES["r"], SIDES["l"]):
        assert joints[right, 0] > joints[left, 0]
    gap = interpolated([walking()[0], None, np.zeros((0, 7, 3))])
    assert len(gap[1]) == 0  # no one on one side: no one between


def test_the_command_writes_body25_json_per_frame(tmp_path):
    result = keypoints_command(WALKING, tmp_path / "out", DetectorConfig())
    files = sorted((tmp_path / "out" / "keypoints").glob("*_keypoints.json"))
    assert result.n_frames == len(files) == 60 and not result.registered
    people = json.loads(files[20].read_text())["people"]
    body25 = np.array(people[0]["pose_keypoints_2d"]).reshape(25, 3)
    np.testing.assert_allclose(body25[list(BODY25)], walking()[20][0])
    assert np.all(np.delete(body25, list(BODY25), axis=0) == 0)


def test_without_extrinsics_a_colour_pixel_maps_to_the_depth_pixel_of_the_same_ray():
    color = CameraIntrinsics(1280, 720, 910.0, 910.0, 640.0, 360.0)
    depth = CameraIntrinsics(848, 480, 420.0, 420.0, 424.0, 240.0)
    joints = np.array([[[640.0, 360.0, 0.9], [1190.0, 60.0, 0.5]]])
    out = register_to_depth(joints, color, depth)
    np.testing.assert_allclose(out[0, 0], [424.0, 240.0, 0.9])
    np.testing.assert_allclose((out[0, 1, :2] - [424.0, 240.0]) / 420.0, (joints[0, 1, :2] - [640.0, 360.0]) / 910.0)
    assert to_body25(out[:, :1].repeat(7, axis=1)).shape == (1, 25, 3)


D435_COLOR = CameraIntrinsics(1280, 720, 912.0, 911.0, 651.0, 362.0, "inverse_brown_conrady",
                              (0.11, -0.21, 0.002, -0.001, 0.09))
D435_DEPTH = CameraIntrinsics(848, 480, 421.0, 421.0, 425.0, 239.0)
COLOR_TO_DEPTH = Extrinsics(np.array([[0.9999, -0.0100, 0.0050], [0.0100, 0.9999, 0.0020],
                                      [-0.0050, -0.0020, 1.0]]), np.array([-0.0148, -0.0002, -0.0003]))


def _orthonormal(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def test_registration_undoes_the_lens_and_the_parallax_with_the_depth_image():
    """Points on a person-sized plane 1.5 m away, seen by a distorted colour camera 15 mm beside the depth
    camera: registered with the extrinsics and the depth image they land on their depth pixels (< 0.05 px);
    taken as one shared centre they are off by the parallax (4 px at 1.5 m) and the rotation, and without the lens model by
    more."""
    extrinsics = Extrinsics(_orthonormal(COLOR_TO_DEPTH.R), COLOR_TO_DEPTH.t_m)
    z_m = 1.5
    depth_image = np.full((480, 848), z_m, np.float32)  # a wall at 1.5 m: every depth pixel sees it
    uv_depth = np.array([[300.0, 100.0], [425.0, 239.0], [600.0, 420.0], [120.0, 400.0]])
    p_depth = D435_DEPTH.back_project(uv_depth, np.full(4, z_m))
    p_color = (p_depth - extrinsics.t_m) @ extrinsics.R  # R^T (p - t)
    joints = np.concatenate([D435_COLOR.project(p_color), np.full((4, 1), 0.8)], axis=1)
    registered = register_to_depth(joints, D435_COLOR, D435_DEPTH, extrinsics, depth_image)
    np.testing.assert_allclose(registered[:, :2], uv_depth, atol=0.05)
    np.testing.assert_array_equal(registered[:, 2], 0.8)
    shared = register_to_depth(joints, D435_COLOR, D435_DEPTH)
    parallax_px = np.linalg.norm(shared[:, :2] - uv_depth, axis=1)
    assert np.max(parallax_px) > 3.0, parallax_px
    no_lens = register_to_depth(joints, CameraIntrinsics(1280, 720, 912.0, 911.0, 651.0, 362.0), D435_DEPTH,
                                extrinsics, depth_image)
    assert np.max(np.linalg.norm(no_lens[:, :2] - uv_depth, axis=1)) > 2.0
    # no depth near a pixel: the ray at infinity (the parallax left in, the lens and rotation undone)
    holes = register_to_depth(joints, D435_COLOR, D435_DEPTH, extrinsics, np.zeros((480, 848), np.float32))
    at_infinity = D435_DEPTH.project(D435_COLOR.back_project(joints[:, :2], np.ones(4)) @ extrinsics.R.T)
    np.testing.assert_allclose(holes[:, :2], at_infinity)


@pytest.mark.parametrize("model", ["brown_conrady", "modified_brown_conrady", "inverse_brown_conrady"])
def test_lens_models_project_as_librealsense_does_and_invert(model):
    rs = pytest.importorskip("pyrealsense2")
    coeffs = (0.11, -0.21, 0.002, -0.001, 0.09)
    ours = CameraIntrinsics(1280, 720, 912.0, 911.0, 651.0, 362.0, model, coeffs)
    theirs = rs.intrinsics()
    theirs.width, theirs.height, theirs.fx, theirs.fy, theirs.ppx, theirs.ppy = 1280, 720, 912.0, 911.0, 651.0, 362.0
    theirs.model, theirs.coeffs = getattr(rs.distortion, model), list(coeffs)
    points = np.array([[0.3, -0.2, 1.5], [-0.9, 0.5, 2.0], [0.01, 0.02, 4.0], [1.1, 0.6, 2.5]])
    uv = ours.project(points)
    expected = np.array([rs.rs2_project_point_to_pixel(theirs, p.tolist()) for p in points])
    np.testing.assert_allclose(uv, expected, atol=2e-3)  # librealsense computes in float32
    np.testing.assert_allclose(ours.back_project(uv, points[:, 2]), points, atol=1e-6)
    if model != "modified_brown_conrady":  # librealsense deprojects modified Brown-Conrady without the lens
        back = np.array([rs.rs2_deproject_pixel_to_point(theirs, u.tolist(), float(z)) for u, z in
                         zip(uv, points[:, 2])])
        np.testing.assert_allclose(back, points, atol=2e-4)


def test_a_realsense_file_with_only_its_left_infrared_gives_keypoints_in_depth_pixels(tmp_path):
    """A .db3 written by librealsense whose only image stream is the left infrared (the real clip in grey, as
    a D435 in a dark room gives it): a person in every frame, the keypoints those of the grey frames, since
    the left infrared is the depth image's own viewpoint."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_readers import write_db3

    frames, _ = read_video(WALKING)
    grey = np.array([f.mean(axis=-1).round().astype(np.uint8) for f in frames[8:23]])
    n, height, width = grey.shape
    intrinsics = CameraIntrinsics(width, height, 380.0, 380.0, width / 2, height / 2)
    depth = np.full((n, height, width), 3000, np.uint16)  # 3 m everywhere, in millimetre counts
    t_ms = 1000.0 + np.arange(n) * 100.0
    db3 = write_db3(tmp_path / "ir.db3", depth, t_ms, infrared=grey, intrinsics=intrinsics)
    result = keypoints_command(db3, tmp_path / "out", DetectorConfig())
    assert result.registered and result.n_frames == n and result.n_with_person >= 0.95 * n
    expected = detect_frames([np.repeat(g[..., None], 3, axis=-1) for g in grey], DetectorConfig())
    files = sorted((tmp_path / "out" / "keypoints").glob("*_keypoints.json"))
    assert len(files) == n
    for path, joints in zip(files, expected):
        people = json.loads(path.read_text())["people"]
        assert len(people) == len(joints)
        if len(joints):
            body25 = np.array(people[0]["pose_keypoints_2d"]).reshape(25, 3)
            np.testing.assert_allclose(body25[list(BODY25)], joints[0], atol=1e-6)
    for frame in (10, 20):  # the hand-annotated frames: legs not swapped, joints on the body
        joints = expected[frame - 8][0]
        (u0, u1, v0, v1) = BEHIND[frame]
        assert np.all((joints[:, 0] > u0) & (joints[:, 0] < u1) & (joints[:, 1] > v0) & (joints[:, 1] < v1))
        for right, left in zip(SIDES["r"], SIDES["l"]):
            assert joints[right, 0] > joints[left, 0], (frame, right, joints)


def test_a_realsense_file_without_colour_or_infrared_is_one_line(tmp_path):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_readers import depth_counts, write_db3

    db3 = write_db3(tmp_path / "depth.db3", depth_counts())
    with pytest.raises(InputError, match=r"depth.db3: has neither a colour nor a left infrared stream"):
        keypoints_command(db3, tmp_path / "out", DetectorConfig())
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------------ bad input


def test_a_video_with_no_person_names_the_frames(tmp_path):
    with pytest.raises(InputError, match=r"empty.mp4: no person found in any of its 16 frames \(frames 0-15\)"):
        keypoints_command(MEDIA / "empty.mp4", tmp_path / "out", DetectorConfig())
    assert not (tmp_path / "out").exists()


def test_a_video_that_cannot_be_decoded(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(200))
    with pytest.raises(InputError, match="broken.mp4: cannot be opened as a video|broken.mp4: no frame could be"):
        keypoints_command(bad, tmp_path / "out", DetectorConfig())
    assert not (tmp_path / "out").exists()


def test_a_folder_with_neither_colour_images_nor_keypoints(tmp_path):
    (tmp_path / "rec").mkdir()
    with pytest.raises(RecordingError, match="has neither color/NNNNNN.png images, a camera file with colour or "
                                             "infrared, nor keypoints"):
        keypoints_command(tmp_path / "rec", tmp_path / "out", DetectorConfig())
    assert not (tmp_path / "out").exists()


def test_a_missing_rtmpose_model_file(tmp_path):
    config = DetectorConfig(name="rtmpose", model_path=str(tmp_path / "rtmpose-m.onnx"))
    with pytest.raises(ConfigError, match="rtmpose-m.onnx: RTMPose model file missing"):
        keypoints_command(WALKING, tmp_path / "out", config)
    assert not (tmp_path / "out").exists()


PROBE = Path(__file__).resolve().parent / "rtmpose_probe" / "probe.onnx"
PROBE_JOINTS_PX = np.array([[0, 10], [-6, 34], [-7, 50], [-7, 66], [6, 34], [7, 50], [7, 66]], float)
"""The 7 joints of the probe model's template (rtmpose_probe/build_probe.py), from its nose in model-input
pixels: the sternum is its shoulders' midpoint, the feet its ankles."""


def probe_frame(u: float, v: float) -> np.ndarray:
    """An 848x480 RGB frame: black, a red spot (Gaussian, sigma 8 px) at (u, v) and a blue square elsewhere (the
    probe reads red: handed RGB for BGR it would find the square)."""
    rows, cols = np.mgrid[:480, :848]
    frame = np.zeros((480, 848, 3), np.uint8)
    frame[..., 0] = 255 * np.exp(-((cols - u) ** 2 + (rows - v) ** 2) / (2 * 8.0 ** 2))
    frame[280:320, 580:620, 2] = 255
    return frame


def test_rtmpose_through_rtmlib_with_a_local_onnx_model(tmp_path):
    """The RTMPose path end to end on a constructed ONNX model of RTMPose's interface (no trained RTMPose model
    is reachable here): rtmlib's crop, BGR input and SimCC decoding, the tracked crop, COCO-17 -> the 7 joints,
    and the keypoints command writing BODY_25. The probe puts the keypoints at its red channel's brightest spot
    plus a fixed template, so each frame's joints must be that spot plus the template at one scale."""
    import cv2

    spots = [(300.0 + 8 * f, 60.0 + 3 * f) for f in range(4)]
    video = cv2.VideoWriter(str(tmp_path / "probe.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (848, 480))
    for spot in spots + [(-100.0, -100.0)]:  # the last frame: no spot, no one
        video.write(probe_frame(*spot)[:, :, ::-1])
    video.release()
    config = DetectorConfig(name="rtmpose", model_path=str(PROBE))
    result = keypoints_command(tmp_path / "probe.avi", tmp_path / "out", config)
    assert (result.n_frames, result.n_with_person) == (5, 4)
    files = sorted((tmp_path / "out" / "keypoints").glob("*_keypoints.json"))
    scales = []
    for f, spot in enumerate(spots):
        people = json.loads(files[f].read_text())["people"]
        joints = np.array(people[0]["pose_keypoints_2d"]).reshape(25, 3)[list(BODY25)]
        offset = joints[:, :2] - spot
        scale = float(np.sum(offset * PROBE_JOINTS_PX) / np.sum(PROBE_JOINTS_PX ** 2))  # frame px per model px
        # SimCC bins are half a model pixel (the spot's, the joint's): within a model pixel of the template
        np.testing.assert_allclose(offset, scale * PROBE_JOINTS_PX, atol=scale)
        assert np.all(joints[:, 2] > 0.6) and np.all(joints[:, 2] <= 1.0), joints
        for right, left in zip(SIDES["r"], SIDES["l"]):  # facing the camera: the right on the image's left
            assert joints[right, 0] < joints[left, 0]
        scales.append(scale)
    # the first frame is scanned whole (848 px wide at 192 model px with rtmlib's 1.25 padding: 5.5 px per
    # model px), the next ones in the crop around the joints before, which this template's fixed size shrinks
    assert scales[0] == pytest.approx(848 / 192 * 1.25, rel=0.02)
    assert all(a > b for a, b in zip(scales, scales[1:])), scales
    assert json.loads(files[4].read_text())["people"] == []


@pytest.mark.parametrize("content, problem", [
    (b"not a model", "cannot be loaded as an ONNX model"),
    ((PROBE.parent / "identity.onnx").read_bytes(), "is no RTMPose model: expected one image input"),
])
def test_an_rtmpose_model_file_that_is_no_rtmpose_model(tmp_path, content, problem):
    path = tmp_path / "model.onnx"
    path.write_bytes(content)
    with pytest.raises(ConfigError, match=f"model.onnx: {problem}"):
        keypoints_command(WALKING, tmp_path / "out", DetectorConfig(name="rtmpose", model_path=str(path)))
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------------ ROS bags

ROS_COLOR = CameraIntrinsics(768, 432, 600.0, 601.0, 386.0, 214.0, "brown_conrady", (0.04, -0.08, 0.001, -0.0005, 0.02))
ROS_DEPTH = CameraIntrinsics(384, 216, 300.0, 300.0, 192.0, 108.0)
"""A rig's colour camera on walking.mp4's 768x432 frames, and a depth camera of half its resolution."""
_YAW = np.radians(1.0)
ROS_COLOR_TO_DEPTH = Extrinsics(np.array([[np.cos(_YAW), 0.0, np.sin(_YAW)], [0.0, 1.0, 0.0],
                                          [-np.sin(_YAW), 0.0, np.cos(_YAW)]]), np.array([-0.015, 0.0002, 0.0003]))
ROS_FRAMES = slice(8, 23)
ROS_DEPTH_M = 3.0


def _ros_sets(image_topic: str | None = None) -> list[str]:
    from test_readers import IMAGE_INFO_TOPIC, IMAGE_TOPIC, TOPICS

    e = ROS_COLOR_TO_DEPTH
    sets = [f"perception.ros.depth={TOPICS.depth}", f"perception.ros.camera_info={TOPICS.camera_info}",
            f"perception.ros.image={image_topic or IMAGE_TOPIC}",
            f"perception.ros.image_camera_info={IMAGE_INFO_TOPIC}",
            f"perception.ros.color_to_depth_R={e.R.ravel().tolist()}",
            f"perception.ros.color_to_depth_t_m={e.t_m.tolist()}"]
    return [a for kv in sets for a in ("--set", kv)]


def _ros_bag(where: Path, ros2: bool, **changes) -> tuple[Path, list[np.ndarray]]:
    """A ROS1 .bag or ROS2 .db3 of the rig: 15 frames of walking.mp4 on the rgb8 colour topic, a wall 3 m
    away on the 16UC1 depth topic, both camera_infos; and the frames."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_readers import write_ros_bag

    rgb = read_video(WALKING)[0][ROS_FRAMES]
    depth = np.full((len(rgb), ROS_DEPTH.height_px, ROS_DEPTH.width_px), int(ROS_DEPTH_M * 1000), np.uint16)
    kwargs = {"images": rgb, "image_info": ROS_COLOR, **changes}
    return write_ros_bag(where, list(depth), ros2=ros2, intrinsics=ROS_DEPTH, imu_sensors=(), **kwargs), rgb


def _registered(rgb: list[np.ndarray]) -> list[np.ndarray]:
    """What the keypoints of the rig's bag must be: the detections on the colour frames, registered."""
    wall = np.full((ROS_DEPTH.height_px, ROS_DEPTH.width_px), ROS_DEPTH_M, np.float32)
    return [register_to_depth(d, ROS_COLOR, ROS_DEPTH, ROS_COLOR_TO_DEPTH, wall) if len(d) else d
            for d in detect_frames(rgb, DetectorConfig())]


@pytest.mark.parametrize("ros2", [False, True], ids=["ros1", "ros2"])
def test_the_keypoints_stage_detects_on_a_ros_bags_image_topic(tmp_path, ros2):
    """A recording folder whose camera file is a ROS bag with an rgb8 colour topic (the real clip) and no
    keypoints: the keypoints stage of `koopgait run` finds the person in nearly every frame, at the depth
    pixels register_to_depth gives with the lens of the colour camera_info and the configured extrinsics."""
    from pipeline.core.config import load_config
    from pipeline.core.recording import write_meta
    from pipeline.core.records import CameraPose, RecordingMeta
    from pipeline.core.stages import load_stage
    from pipeline.run import process_recording

    bag, rgb = _ros_bag(tmp_path / ("rig2" if ros2 else "rig.bag"), ros2)
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / f"camera{bag.suffix}").write_bytes(bag.read_bytes())
    write_meta(rec / "recording.yaml", RecordingMeta(id="ros-0001", test="10mwt", participant="P001",
                                                     depth_intrinsics=ROS_DEPTH, imus=(),
                                                     camera_pose=CameraPose(np.eye(3), np.array([0.0, 0.0, 1.0]))))
    sets = _ros_sets()[1::2]
    result = process_recording(rec, tmp_path / "out", load_config(None, sets), to_stage="keypoints")
    assert result.stages == ("keypoints",)
    arrays = load_stage(tmp_path / "out", "keypoints").arrays
    person, joints = arrays["person"], arrays["joints_px"]
    assert len(person) == len(rgb) and person.mean() >= 0.95, person.mean()
    expected = _registered(rgb)
    for k in range(len(rgb)):
        assert person[k] == (len(expected[k]) > 0)
        if person[k]:
            want = expected[k][0]
            np.testing.assert_allclose(joints[k], np.where(want[:, 2:] > 0, want, 0.0), atol=1e-6)
    # the extrinsics and the lens moved the pixels: the same detections taken as sharing one centre, without
    # the lens, land several pixels away
    k = int(np.argmax(person))
    plain = dataclasses.replace(ROS_COLOR, distortion="none")
    shared = register_to_depth(detect_frames(rgb[k:k + 1], DetectorConfig())[0], plain, ROS_DEPTH)
    assert np.max(np.linalg.norm(shared[0, :, :2] - joints[k, :, :2], axis=1)) > 3.0


def test_the_keypoints_command_reads_a_bare_ros2_bag(tmp_path, capsys):
    from pipeline.cli import main

    bag, rgb = _ros_bag(tmp_path / "rig2", ros2=True)
    assert main(["keypoints", str(bag), "--out", str(tmp_path / "out"), *_ros_sets()]) == 0
    assert "(depth pixels)" in capsys.readouterr().out
    files = sorted((tmp_path / "out" / "keypoints").glob("*_keypoints.json"))
    expected = _registered(rgb)
    assert len(files) == len(rgb) and sum(len(e) > 0 for e in expected) >= 0.95 * len(rgb)
    for path, want in zip(files, expected):
        people = json.loads(path.read_text())["people"]
        assert len(people) == len(want)
        if len(want):
            body25 = np.array(people[0]["pose_keypoints_2d"]).reshape(25, 3)
            np.testing.assert_allclose(body25[list(BODY25)], np.where(want[0, :, 2:] > 0, want[0], 0.0), atol=1e-6)


@pytest.mark.parametrize("command", ["keypoints", "run"])
@pytest.mark.parametrize("case, problem", [
    ("absent", "no topic /camera/color/missing (image); the bag has"),
    ("encoding", "/camera/color/image_raw (image): message 0 has encoding 'yuv422'; expected rgb8, bgr8, rgba8, "
                 "bgra8, mono8"),
])
def test_a_bad_ros_image_topic_is_one_line_from_the_command_line(tmp_path, capsys, command, case, problem):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_readers import N_FRAMES, depth_counts, write_ros_bag
    from pipeline.cli import main
    from pipeline.core.recording import write_meta
    from pipeline.core.records import RecordingMeta

    images = np.zeros((N_FRAMES, 12, 16, 2 if case == "encoding" else 3), np.uint8)
    rec = tmp_path / "rec"
    rec.mkdir()
    intrinsics = CameraIntrinsics(16, 12, 20.0, 21.0, 7.5, 5.5)
    bag = write_ros_bag(rec / "camera.bag", list(depth_counts()), imu_sensors=(), images=list(images),
                        image_encoding="yuv422" if case == "encoding" else "rgb8", image_info=intrinsics)
    write_meta(rec / "recording.yaml", RecordingMeta(id="ros-0002", test="10mwt", participant="P001",
                                                     depth_intrinsics=intrinsics, camera_pose=None, imus=()))
    sets = _ros_sets("/camera/color/missing" if case == "absent" else None)
    target = [str(bag)] if command == "keypoints" else [str(rec)]
    assert main([command, *target, "--out", str(tmp_path / "out"), *sets]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("koopgait: error: ") and f"{bag}: {problem}" in err[0], err
    assert not (tmp_path / "out").exists()


def test_a_ros_image_without_intrinsics_is_one_line(tmp_path):
    """No image camera_info, no identity extrinsics: a bare bag cannot say where its image pixels point."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_readers import IMAGE_TOPIC, TOPICS, color_images, depth_counts, write_ros_bag
    from perception.readers import ImuTopics

    bag = write_ros_bag(tmp_path / "rig.bag", list(depth_counts()), imu_sensors=(), images=list(color_images()))
    topics = dataclasses.replace(TOPICS, imu=ImuTopics(), image=IMAGE_TOPIC)
    with pytest.raises(InputError, match=f"{bag}: the image topic has no intrinsics: set "
                                         f"perception.ros.image_camera_info"):
        keypoints_command(bag, tmp_path / "out", DetectorConfig(), ros=topics)
    assert not (tmp_path / "out").exists()
