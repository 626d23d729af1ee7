"""The simulated D435: ray-cast geometry, the disparity noise model, shadows, flying pixels, range."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.core.config import DepthCameraConfig
from pipeline.simulator.body import BodyShape, Box, Scene, look_at_pose
from pipeline.simulator.depth_camera import (
    SHADOW_MARGIN_M,
    DepthRenderer,
    _depth_edges,
    body_mesh,
    camera_rays,
    capsules_mesh,
    depth_intrinsics,
    noise_sigma_m,
    reference_depth_m,
    scene_mesh,
    wall_frames,
)

CONFIG = DepthCameraConfig()
SHAPE = BodyShape(
    link_radius_m=np.array([0.06, 0.07, 0.05, 0.06, 0.07, 0.05]),
    torso_radius_m=0.15, torso_top_m=0.1, head_radius_m=0.1, head_height_m=0.25, foot_radius_m=0.04,
)
LEVEL_CAMERA = look_at_pose(np.array([0.0, 0.0, 1.0]), yaw_rad=0.0, pitch_deg=0.0)
"""At the world origin, 1 m up, looking along +x; image right is world -y."""


def standing_body(x_m: float, y_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Joints (7, 3) and toes (2, 3) of a person standing upright at (x, y), facing the camera."""
    joints = np.array([
        [0.0, 0.0, 1.35], [0.0, -0.1, 0.9], [0.0, -0.1, 0.5], [0.0, -0.1, 0.08],
        [0.0, 0.1, 0.9], [0.0, 0.1, 0.5], [0.0, 0.1, 0.08],
    ])
    joints[:, 0] += x_m
    joints[:, 1] += y_m
    toes = joints[[3, 6]] + [-0.15, 0.0, -0.04]
    return joints, toes


def wall_at(distance_m: float) -> Scene:
    return Scene(boxes=(Box(np.array([distance_m + 0.05, 0.0, 3.0]), np.array([0.1, 30.0, 6.0])),))


def wall_rows(distance_m: float) -> slice:
    """Image rows that see the wall above the horizon (the camera is level)."""
    return slice(0, int(depth_intrinsics(CONFIG).cy_px) - 5)


def test_noise_sigma_matches_the_design_numbers():
    sigma = noise_sigma_m(CONFIG, np.array([1.0, 3.0, 10.0]))
    np.testing.assert_allclose(sigma, [0.0038, 0.034, 0.38], rtol=0.1)
    assert noise_sigma_m(CONFIG, 5.0) == pytest.approx(25 * noise_sigma_m(CONFIG, 1.0))


def test_capsule_vertices_lie_on_the_capsule_surface():
    a = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    b = np.array([[0.0, 0.0, 0.5], [1.0, 1.0, 1.0]])  # a capsule along z, then a sphere
    vertices, triangles = capsules_mesh(a, b, [0.1, 0.2])
    assert triangles.max() < len(vertices) and triangles.dtype == np.uint32
    per = len(vertices) // 2
    first, sphere = vertices[:per].astype(float), vertices[per:].astype(float)
    axis_z = np.clip(first[:, 2], 0.0, 0.5)
    on_axis = np.c_[np.zeros((per, 2)), axis_z]
    np.testing.assert_allclose(np.linalg.norm(first - on_axis, axis=1), 0.1, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(sphere - 1.0, axis=1), 0.2, atol=1e-6)


@pytest.mark.parametrize("distance_m", [1.0, 2.0, 3.0, 5.0, 7.0, 10.0])
def test_wall_noise_matches_the_model_and_is_unbiased(distance_m):
    frames = np.stack([f for _, f in wall_frames(CONFIG, [distance_m], frames_per_distance=3, seed=7)])
    wall = frames[:, wall_rows(distance_m)].astype(float) / 1000.0
    residual = wall[wall > 0] - distance_m
    assert residual.size > 0.9 * wall.size
    assert np.std(residual) == pytest.approx(noise_sigma_m(CONFIG, distance_m), rel=0.1)
    assert abs(np.mean(residual)) < 0.003 * distance_m


def test_no_depth_past_range_max_and_fill_falls_off():
    distances = [9.0, 10.5, 11.0, 11.5, 12.5]
    fractions = {}
    for distance, frame in wall_frames(CONFIG, distances, frames_per_distance=2, seed=3):
        assert frame.max() <= CONFIG.range_max_m * 1000
        wall = frame[wall_rows(distance)]
        fractions.setdefault(distance, []).append(np.mean(wall > 0))
    fraction = [np.mean(fractions[d]) for d in distances]
    falloff_m = CONFIG.range_max_m - CONFIG.fill_falloff_start_m
    expected = np.clip((CONFIG.range_max_m - np.array(distances)) / falloff_m, 0, 1)
    np.testing.assert_allclose(fraction, expected * (1 - CONFIG.hole_probability), atol=0.05)
    assert fraction[-1] == 0.0


def test_static_plus_roi_render_equals_a_full_frame_render():
    pose = look_at_pose(np.array([0.0, 0.0, 1.0]), yaw_rad=0.1, pitch_deg=5.0)
    scene = Scene(boxes=(
        Box(np.array([4.0, 0.5, 0.25]), np.array([0.5, 0.5, 0.5]), yaw_rad=0.4),
        Box(np.array([9.0, 0.0, 1.5]), np.array([0.2, 8.0, 3.0])),
    ))
    renderer = DepthRenderer(CONFIG, pose, scene, seed=0)
    # Near, at the box, far, past the far wall's end, and half out of view.
    for x, y in [(2.0, 0.0), (4.2, 0.3), (6.0, -1.0), (12.0, 6.5), (3.0, 2.6)]:
        body = body_mesh(SHAPE, *standing_body(x, y))
        ideal = renderer.ideal_depth_m(body)
        assert np.any(ideal < reference_depth_m(CONFIG, pose, scene, None))  # the body is in view
        np.testing.assert_array_equal(ideal, reference_depth_m(CONFIG, pose, scene, body))
    np.testing.assert_array_equal(renderer.ideal_depth_m(None), reference_depth_m(CONFIG, pose, scene))


def brute_force_shadow(config, pose, scene, body, depth_m: np.ndarray) -> np.ndarray:
    """(H, W) shadow mask from a right-imager ray to every hit pixel, against everything at once."""
    import open3d as o3d

    everything = o3d.t.geometry.RaycastingScene()
    for vertices, triangles in (scene_mesh(scene), body):
        everything.add_triangles(o3d.core.Tensor.from_numpy(vertices), o3d.core.Tensor.from_numpy(triangles))
    hit = np.isfinite(depth_m)
    directions = camera_rays(depth_intrinsics(config), pose)[hit][:, 3:]
    points = pose.t_world_camera_m + depth_m[hit][:, None] * directions
    right = pose.t_world_camera_m + config.baseline_m * pose.R_world_camera[:, 0]
    distance = np.linalg.norm(points - right, axis=-1, keepdims=True)
    shortened = (points - right) * (distance - SHADOW_MARGIN_M) / distance
    rays = np.c_[np.broadcast_to(right, points.shape), shortened]
    shadow = np.zeros(depth_m.shape, bool)
    shadow[hit] = everything.test_occlusions(o3d.core.Tensor(rays.astype(np.float32)), 0.0, 1.0).numpy()
    return shadow


def test_roi_shadows_and_edges_equal_full_frame_ones():
    pose = look_at_pose(np.array([0.0, 0.0, 1.0]), yaw_rad=0.0, pitch_deg=5.0)
    scene = Scene(boxes=(Box(np.array([2.5, -0.4, 0.3]), np.array([0.4, 0.4, 0.6])), wall_at(7.0).boxes[0]))
    renderer = DepthRenderer(CONFIG, pose, scene, seed=0)
    for x, y in [(1.5, 0.0), (3.2, -0.5), (5.0, 0.8)]:  # the body in front of, beside and behind the box
        body = body_mesh(SHAPE, *standing_body(x, y))
        ideal = renderer.ideal(body)
        shadow = brute_force_shadow(CONFIG, pose, scene, body, ideal.depth_m)
        assert shadow.sum() > 100
        np.testing.assert_array_equal(ideal.shadow, shadow)
        fg, bg = _depth_edges(ideal.depth_m, CONFIG.edge_jump_m)
        np.testing.assert_array_equal(ideal.edge_fg_m, fg)
        np.testing.assert_array_equal(ideal.edge_bg_m, bg)


def test_thigh_depth_is_the_capsule_surface():
    joints, toes = standing_body(3.0)
    body = body_mesh(SHAPE, joints, toes)
    renderer = DepthRenderer(CONFIG, LEVEL_CAMERA, wall_at(6.0), seed=1)
    thigh_m = LEVEL_CAMERA.to_camera(0.5 * (joints[1] + joints[2]))
    u, v = np.rint(renderer.intrinsics.project(thigh_m)).astype(int)
    expected = thigh_m[2] - SHAPE.link_radius_m[1]
    assert renderer.ideal_depth_m(body)[v, u] == pytest.approx(expected, abs=0.005)
    patches = np.stack([renderer.render(body, k)[v - 1:v + 2, u - 1:u + 2] for k in range(12)]).astype(float)
    assert np.mean(patches > 0) > 0.9
    assert np.mean(patches[patches > 0]) / 1000.0 == pytest.approx(expected, abs=0.03)


def silhouette_rows(ideal: np.ndarray, body: np.ndarray, wall_m: float):
    """(row, leftmost body column, rightmost body column) for rows whose background is the wall."""
    for v in np.flatnonzero(body.any(axis=1)):
        cols = np.flatnonzero(body[v])
        u0, u1 = cols[0], cols[-1]
        inside = u0 > 10 and u1 < ideal.shape[1] - 10
        if inside and abs(ideal[v, u0 - 8] - wall_m) < 0.01 and abs(ideal[v, u1 + 8] - wall_m) < 0.01:
            yield v, u0, u1


def test_shadow_band_lies_left_of_the_silhouette_with_the_predicted_width():
    body_x, wall_x = 3.0, 6.0
    clean = dataclasses.replace(CONFIG, hole_probability=0.0, flying_pixel_probability=0.0)
    renderer = DepthRenderer(clean, LEVEL_CAMERA, wall_at(wall_x), seed=2)
    body = body_mesh(SHAPE, *standing_body(body_x))
    ideal = renderer.ideal_depth_m(body)
    frame = renderer.render(body)
    rows = list(silhouette_rows(ideal, ideal < 0.5 * (body_x + wall_x), wall_x))
    assert len(rows) > 100
    # The right imager sees a background point at u through the body when the body's disparity exceeds
    # the background's by the distance to the body edge: a band fx b (1/z_body - 1/z_wall) wide, on the left.
    predicted = CONFIG.fx_px * CONFIG.baseline_m * (1.0 / body_x - 1.0 / wall_x)
    widths, right_invalid = [], []
    for v, u0, u1 in rows:
        left = frame[v, :u0][::-1]
        widths.append(np.argmax(left > 0))
        right_invalid.append(np.mean(frame[v, u1 + 1:u1 + 6] == 0))
    assert np.median(widths) == pytest.approx(predicted, abs=1.0)
    assert np.mean(right_invalid) < 0.02


def test_flying_pixels_at_the_silhouette_edge():
    body_x, wall_x = 3.0, 6.0
    body = body_mesh(SHAPE, *standing_body(body_x))
    counts = {}
    for probability in (0.0, CONFIG.flying_pixel_probability):
        config = dataclasses.replace(CONFIG, flying_pixel_probability=probability)
        renderer = DepthRenderer(config, LEVEL_CAMERA, wall_at(wall_x), seed=4)
        frame = renderer.render(body).astype(float) / 1000.0
        # > 10 sigma from the body, > 4 sigma from the wall
        between = (frame > body_x + 0.4) & (frame < wall_x - 0.6)
        ideal = renderer.ideal_depth_m(body)
        rows = list(silhouette_rows(ideal, ideal < 0.5 * (body_x + wall_x), wall_x))
        counts[probability] = sum(between[v, u1 - 1:u1 + 3].sum() for v, _, u1 in rows)
        in_rows = between[[v for v, _, _ in rows]]  # rows of body against the wall (no floor)
        assert in_rows.sum() <= 4 * len(rows)  # only at edges (the legs add inner edges)
    assert counts[0.0] == 0
    # Two edge pixels per row (body and wall side), a uniform mix of which 2/3 falls in the window.
    expected = 2 * len(rows) * CONFIG.flying_pixel_probability * (2.0 / 3.0)
    assert counts[CONFIG.flying_pixel_probability] > 0.5 * expected


def test_no_depth_where_the_ideal_ray_missed():
    renderer = DepthRenderer(CONFIG, LEVEL_CAMERA, Scene(boxes=()), seed=5)  # only the floor: the sky misses
    body = body_mesh(SHAPE, *standing_body(2.5))
    reference = reference_depth_m(CONFIG, LEVEL_CAMERA, Scene(boxes=()), body)
    assert np.mean(np.isfinite(reference)) < 0.6
    for k in range(3):
        frame = renderer.render(body, k)
        assert np.all(np.isfinite(reference[frame > 0]))
        assert np.any(frame[: int(renderer.intrinsics.cy_px)] > 0)  # the body above the horizon


def test_same_seed_same_frames_other_seed_other_frames():
    scene, body = wall_at(5.0), body_mesh(SHAPE, *standing_body(3.0))
    a = DepthRenderer(CONFIG, LEVEL_CAMERA, scene, seed=11)
    b = DepthRenderer(CONFIG, LEVEL_CAMERA, scene, seed=11)
    c = DepthRenderer(CONFIG, LEVEL_CAMERA, scene, seed=12)
    first = [a.render(body) for _ in range(2)]  # the internal counter numbers frames 0, 1
    np.testing.assert_array_equal(first[0], b.render(body, 0))
    np.testing.assert_array_equal(first[1], b.render(body, 1))
    assert not np.array_equal(first[0], first[1])
    assert not np.array_equal(first[0], c.render(body, 0))
    assert first[0].dtype == np.uint16 and first[0].shape == (CONFIG.height_px, CONFIG.width_px)
