"""The simulated Intel RealSense D435 depth stream, ray-cast with Open3D (DESIGN.md "Sensor numbers").

The ideal depth is z along the optical axis of the left imager (the D435's reference), one ray per pixel
centre; pixel (u, v) = (column, row) sees the ray through u = fx x / z + cx, v = fy y / z + cy (integer
pixel coordinates are pixel centres, as in `CameraIntrinsics.project`). The static scene (floor, boxes)
is ray-cast once per camera; each frame casts only the body, over the pixel box its mesh projects to,
and keeps the nearer hit. The D435 model is then applied to the ideal depth:

1. occlusion shadows: a point the right imager (at +baseline along the optical x axis) cannot see;
2. flying pixels at depth edges (a depth between foreground and background);
3. spatially correlated Gaussian noise in disparity d = fx b / z, quantised to the disparity step;
4. random holes, holes at grazing incidence, and range loss (falloff, then nothing past range_max_m).

Output frames are uint16 millimetres, 0 = invalid.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from typing import NamedTuple

import numpy as np

from pipeline.core.config import DepthCameraConfig
from pipeline.core.records import CameraIntrinsics, CameraPose
from pipeline.core.skeleton import LINKS, frames_from_axes
from pipeline.simulator.body import BodyShape, Box, Scene, look_at_pose

log = logging.getLogger(__name__)

CAPSULE_AROUND = 16
"""Vertices around each capsule ring."""
CAPSULE_HEMI_RINGS = 4
"""Rings per hemispherical cap (pole excluded); a capsule has 2 x 4 = 8 rings along its axis."""
ROI_PAD_PX = 2
"""Padding of the body's projected pixel box."""
SHADOW_MARGIN_M = 0.01
"""An occluder must lie this far in front of a point (along the right imager's ray) to shadow it."""
MIN_DEPTH_M = 0.05
"""Body vertices nearer than this to the camera plane make the body ROI the full frame."""


class TriangleMesh(NamedTuple):
    """A triangle mesh as plain arrays (unpacks as `vertices, triangles`)."""

    vertices_m: np.ndarray
    """(V, 3) float32, world frame."""
    triangles: np.ndarray
    """(F, 3) uint32 vertex indices, counter-clockwise seen from outside."""


class IdealFrame(NamedTuple):
    """The noise-free frame the D435 model starts from; all (H, W)."""

    depth_m: np.ndarray
    """float32 z-depth along the optical axis, inf where the ray hits nothing."""
    cos_incidence: np.ndarray
    """|cos| of the angle between the pixel's ray and the surface normal."""
    shadow: np.ndarray
    """bool: the right imager cannot see the point (occlusion shadow)."""
    edge_fg_m: np.ndarray
    """Foreground depth at depth-edge pixels, NaN elsewhere."""
    edge_bg_m: np.ndarray
    """Background depth at depth-edge pixels, NaN elsewhere."""


def depth_intrinsics(config: DepthCameraConfig) -> CameraIntrinsics:
    """The depth stream's pinhole intrinsics; principal point at the image centre."""
    return CameraIntrinsics(
        width_px=config.width_px, height_px=config.height_px, fx_px=config.fx_px, fy_px=config.fy_px,
        cx_px=config.width_px / 2.0, cy_px=config.height_px / 2.0,
    )


def noise_sigma_m(config: DepthCameraConfig, z_m: float | np.ndarray) -> float | np.ndarray:
    """Single-pixel depth noise sigma_z(z) = z^2 sqrt(subpixel^2 + step^2 / 12) / (fx baseline)."""
    disparity_var = config.subpixel_px**2 + config.disparity_step_px**2 / 12.0
    return np.asarray(z_m, dtype=float) ** 2 * np.sqrt(disparity_var) / (config.fx_px * config.baseline_m)


# --- meshes -------------------------------------------------------------------------------------------


def _capsule_template() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit-capsule template: directions (V, 3) on the unit sphere, top-cap flags (V,), triangles (F, 3).

    A capsule vertex is a + R (r dir + L top e3) for axis a -> b of length L, radius r, R z along the axis.
    Vertices: bottom pole, 4 bottom rings, 4 top rings, top pole, rings of CAPSULE_AROUND.
    """
    n, m = CAPSULE_AROUND, CAPSULE_HEMI_RINGS
    lat_bottom = np.linspace(-np.pi / 2, 0.0, m + 1)[1:]
    lat_top = np.linspace(0.0, np.pi / 2, m + 1)[:-1]
    lat = np.concatenate([lat_bottom, lat_top])  # (2m,)
    lon = np.arange(n) * (2 * np.pi / n)
    rings = np.stack([
        np.cos(lat)[:, None] * np.cos(lon)[None, :],
        np.cos(lat)[:, None] * np.sin(lon)[None, :],
        np.broadcast_to(np.sin(lat)[:, None], (2 * m, n)),
    ], axis=-1).reshape(-1, 3)
    directions = np.concatenate([[[0.0, 0.0, -1.0]], rings, [[0.0, 0.0, 1.0]]])
    top = np.concatenate([[0.0], np.repeat(np.r_[np.zeros(m), np.ones(m)], n), [1.0]])

    def ring(i):  # vertex indices of ring i (0-based), each shifted by the bottom pole
        return 1 + i * n + np.arange(n)

    nxt = np.roll(np.arange(n), -1)
    tris = []
    first, last, top_pole = ring(0), ring(2 * m - 1), 1 + 2 * m * n
    tris.append(np.stack([np.zeros(n, int), first[nxt], first], axis=-1))
    for i in range(2 * m - 1):
        lo, hi = ring(i), ring(i + 1)
        tris.append(np.stack([lo, lo[nxt], hi[nxt]], axis=-1))
        tris.append(np.stack([lo, hi[nxt], hi], axis=-1))
    tris.append(np.stack([last, last[nxt], np.full(n, top_pole)], axis=-1))
    return directions, top, np.concatenate(tris)


_TEMPLATE = _capsule_template()


def capsules_mesh(a_m: np.ndarray, b_m: np.ndarray, radius_m: np.ndarray) -> TriangleMesh:
    """Capsules from a (N, 3) to b (N, 3) with radii (N,), one mesh; a == b gives a sphere."""
    a_m, b_m = np.asarray(a_m, dtype=float), np.asarray(b_m, dtype=float)
    radius_m = np.broadcast_to(np.asarray(radius_m, dtype=float), a_m.shape[:1])
    directions, top, template_tris = _TEMPLATE
    axis = b_m - a_m
    length = np.linalg.norm(axis, axis=-1)
    axis = np.where(length[:, None] > 1e-9, axis, [0.0, 0.0, 1.0])
    R = frames_from_axes(axis, np.array([1.0, 0.0, 0.0]))  # (N, 3, 3)
    local = radius_m[:, None, None] * directions[None]  # (N, V, 3)
    local[..., 2] += length[:, None] * top[None, :]
    vertices = a_m[:, None, :] + np.einsum("nij,nvj->nvi", R, local)
    offsets = np.arange(len(a_m))[:, None, None] * len(directions)
    triangles = (template_tris[None] + offsets).reshape(-1, 3)
    return TriangleMesh(vertices.reshape(-1, 3).astype(np.float32), triangles.astype(np.uint32))


def body_mesh(shape: BodyShape, joints_world_m: np.ndarray, toes_world_m: np.ndarray) -> TriangleMesh:
    """The body surface for one frame from joints (7, 3) and toe tips (2, 3): 10 capsules.

    One capsule per link (radius shape.link_radius_m), a torso from the hip centre to torso_top_m above
    the sternum, a head sphere head_height_m above the sternum, a foot from each ankle to its toe.
    """
    joints = np.asarray(joints_world_m, dtype=float)
    toes = np.asarray(toes_world_m, dtype=float)
    up = np.array([0.0, 0.0, 1.0])
    hip_centre = 0.5 * (joints[1] + joints[4])
    head = joints[0] + shape.head_height_m * up
    parents, children = zip(*LINKS)
    a = np.concatenate([joints[list(parents)], [hip_centre, head], joints[[3, 6]]])
    b = np.concatenate([joints[list(children)], [joints[0] + shape.torso_top_m * up, head], toes])
    radius = np.concatenate([
        np.asarray(shape.link_radius_m, dtype=float),
        [shape.torso_radius_m, shape.head_radius_m, shape.foot_radius_m, shape.foot_radius_m],
    ])
    return capsules_mesh(a, b, radius)


_BOX_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
_BOX_TRIANGLES = np.array([  # corner index = 4 ix + 2 iy + iz; counter-clockwise seen from outside
    [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # -x, +x
    [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # -y, +y
    [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],  # -z, +z
])


def scene_mesh(scene: Scene) -> TriangleMesh:
    """The static geometry: the floor quad (z = 0, +-floor_half_size_m) and every box."""
    h = scene.floor_half_size_m
    vertices = [np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])]
    triangles = [np.array([[0, 1, 2], [0, 2, 3]])]
    for box in scene.boxes:
        c, s = np.cos(box.yaw_rad), np.sin(box.yaw_rad)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        corners = (_BOX_CORNERS * np.asarray(box.size_m, dtype=float)) @ Rz.T + box.centre_world_m
        triangles.append(_BOX_TRIANGLES + sum(len(v) for v in vertices))
        vertices.append(corners)
    return TriangleMesh(
        np.concatenate(vertices).astype(np.float32), np.concatenate(triangles).astype(np.uint32)
    )


# --- ray casting ----------------------------------------------------------------------------------------


def _raycasting_scene(*meshes: TriangleMesh):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for vertices, triangles in meshes:
        scene.add_triangles(
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(triangles, dtype=np.uint32)),
        )
    return scene


def _tensor(array: np.ndarray):
    import open3d as o3d

    return o3d.core.Tensor.from_numpy(np.ascontiguousarray(array, dtype=np.float32))


def _cast(scene, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """z-depth (...) (inf on a miss) and primitive normals (..., 3) for rays (..., 6) scaled to unit z."""
    hit = scene.cast_rays(_tensor(rays))
    return hit["t_hit"].numpy(), hit["primitive_normals"].numpy()


def camera_rays(intrinsics: CameraIntrinsics, pose: CameraPose) -> np.ndarray:
    """Rays (H, W, 6) float32 in the world frame through every pixel centre.

    Each direction is R_world_camera [(u - cx)/fx, (v - cy)/fy, 1], so a hit distance t is the depth z
    along the optical axis.
    """
    u = np.arange(intrinsics.width_px, dtype=float)
    v = np.arange(intrinsics.height_px, dtype=float)
    d_camera = np.stack(np.broadcast_arrays(
        ((u - intrinsics.cx_px) / intrinsics.fx_px)[None, :],
        ((v - intrinsics.cy_px) / intrinsics.fy_px)[:, None],
        np.ones((1, 1)),
    ), axis=-1)
    d_world = d_camera @ pose.R_world_camera.T
    origin = np.broadcast_to(pose.t_world_camera_m, d_world.shape)
    return np.concatenate([origin, d_world], axis=-1).astype(np.float32)


def reference_depth_m(
    config: DepthCameraConfig, pose: CameraPose, scene: Scene, body: TriangleMesh | None = None
) -> np.ndarray:
    """Ideal z-depth (H, W) float32 of everything cast in one full-frame pass, inf where nothing is hit.

    The straightforward render that `DepthRenderer.ideal_depth_m` must equal; for tests and debugging.
    """
    meshes = [scene_mesh(scene)] + ([TriangleMesh(*body)] if body is not None else [])
    depth, _ = _cast(_raycasting_scene(*meshes), camera_rays(depth_intrinsics(config), pose))
    return depth


def _depth_edges(depth_m: np.ndarray, jump_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Foreground and background depth (H, W) at edge pixels, NaN elsewhere.

    A pixel is at an edge when it and a 4-neighbour are both valid (finite) and differ by more than
    `jump_m`; its foreground / background are the nearest / farthest of itself and its valid neighbours.
    """
    padded = np.pad(depth_m, 1, mode="edge")
    neighbours = np.stack([padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]])
    valid = np.isfinite(neighbours) & np.isfinite(depth_m)
    near = np.min(np.where(valid, neighbours, np.inf), axis=0)
    far = np.max(np.where(valid, neighbours, -np.inf), axis=0)
    fg, bg = np.minimum(near, depth_m), np.maximum(far, depth_m)
    with np.errstate(invalid="ignore"):  # inf - inf where a pixel has no valid neighbour
        edge = valid.any(axis=0) & (bg - fg > jump_m)
    return np.where(edge, fg, np.nan).astype(np.float32), np.where(edge, bg, np.nan).astype(np.float32)


def _gaussian_kernel(sigma_px: float) -> np.ndarray:
    """1-D Gaussian taps (2r+1,) scaled so the separable 2-D kernel has unit sum of squares."""
    radius = max(int(np.ceil(4.0 * sigma_px)), 1)
    x = np.arange(-radius, radius + 1, dtype=float)
    k = np.exp(-0.5 * (x / sigma_px) ** 2)
    return (k / np.sqrt(np.sum(k**2))).astype(np.float32)


class DepthRenderer:
    """Renders D435 depth frames (uint16 mm) of a body in a static scene, from a fixed camera.

    Construction ray-casts the static scene (floor, boxes) once over the full frame, with its occlusion
    shadows and depth edges. `render` casts the body over its projected pixel box only.
    """

    def __init__(self, config: DepthCameraConfig, pose: CameraPose, scene: Scene, seed: int):
        self.config = config
        self.pose = pose
        self.seed = int(seed)
        self.intrinsics = depth_intrinsics(config)
        self._frame_counter = 0
        self._rays = camera_rays(self.intrinsics, pose)  # (H, W, 6)
        self._unit_dirs = self._rays[..., 3:] / np.linalg.norm(self._rays[..., 3:], axis=-1, keepdims=True)
        self._right_imager_m = pose.t_world_camera_m + config.baseline_m * pose.R_world_camera[:, 0]
        self._static_scene = _raycasting_scene(scene_mesh(scene))
        depth, normals = _cast(self._static_scene, self._rays)
        self._static_depth = depth
        self._static_cos = np.abs(np.sum(normals * self._unit_dirs, axis=-1))
        self._static_shadow = np.zeros(depth.shape, bool)
        hit = np.isfinite(depth)
        self._static_shadow[hit] = self._shadowed(depth[hit], self._rays[hit][:, 3:], self._static_scene)
        self._static_edge_fg, self._static_edge_bg = _depth_edges(depth, config.edge_jump_m)
        sigma = config.noise_correlation_px
        self._kernel = _gaussian_kernel(sigma) if sigma > 0 else None
        log.debug("static scene: %d of %d pixels hit, %d shadowed", hit.sum(), hit.size,
                  self._static_shadow.sum())

    # -- geometry --

    def _shadowed(self, depth_m: np.ndarray, directions: np.ndarray, *scenes) -> np.ndarray:
        """(N,) True where the right imager's view of the points (depth (N,), ray directions (N, 3)) is
        blocked by any of `scenes` at least SHADOW_MARGIN_M before the point."""
        points = self.pose.t_world_camera_m + depth_m[:, None] * directions
        to_point = points - self._right_imager_m
        distance = np.linalg.norm(to_point, axis=-1, keepdims=True)
        shortened = to_point * np.clip(distance - SHADOW_MARGIN_M, 0.0, None) / distance
        rays = np.concatenate([np.broadcast_to(self._right_imager_m, points.shape), shortened], axis=-1)
        blocked = np.zeros(len(points), bool)
        for scene in scenes:
            blocked |= scene.test_occlusions(_tensor(rays), tnear=0.0, tfar=1.0).numpy().astype(bool)
        return blocked

    def _body_pixel_box(self, body: TriangleMesh) -> tuple[int, int, int, int, float] | None:
        """Unclipped pixel box (u0, u1, v0, v1) (inclusive, padded) of the body and its nearest depth,
        None when it lies wholly behind the camera; the full frame when it straddles the camera plane."""
        p = self.pose.to_camera(np.asarray(body[0], dtype=float))
        z = p[:, 2]
        if np.all(z <= 0.0):
            return None
        if np.any(z < MIN_DEPTH_M):
            return 0, self.intrinsics.width_px - 1, 0, self.intrinsics.height_px - 1, MIN_DEPTH_M
        uv = self.intrinsics.project(p)
        u0, v0 = np.floor(uv.min(axis=0)).astype(int) - ROI_PAD_PX
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + ROI_PAD_PX
        return int(u0), int(u1), int(v0), int(v1), float(z.min())

    def _clip(self, u0: int, u1: int, v0: int, v1: int) -> tuple[slice, slice] | None:
        W, H = self.intrinsics.width_px, self.intrinsics.height_px
        u0, u1, v0, v1 = max(u0, 0), min(u1, W - 1), max(v0, 0), min(v1, H - 1)
        if u0 > u1 or v0 > v1:
            return None
        return slice(v0, v1 + 1), slice(u0, u1 + 1)

    def ideal(self, body: TriangleMesh | None = None) -> IdealFrame:
        """The noise-free frame of the static scene plus the body (a (vertices, triangles) mesh or None)."""
        depth = self._static_depth.copy()
        cos = self._static_cos.copy()
        shadow = self._static_shadow.copy()
        edge_fg, edge_bg = self._static_edge_fg.copy(), self._static_edge_bg.copy()
        box = self._body_pixel_box(body) if body is not None and len(body[1]) else None
        if box is None:
            return IdealFrame(depth, cos, shadow, edge_fg, edge_bg)
        u0, u1, v0, v1, z_near = box
        body_scene = _raycasting_scene(TriangleMesh(*body))
        roi = self._clip(u0, u1, v0, v1)
        body_hit = np.zeros(depth.shape, bool)
        if roi is not None:
            body_depth, body_normals = _cast(body_scene, self._rays[roi])
            nearer = body_depth < depth[roi]
            body_hit[roi] = nearer
            depth[roi] = np.where(nearer, body_depth, depth[roi])
            body_cos = np.abs(np.sum(body_normals * self._unit_dirs[roi], axis=-1))
            cos[roi] = np.where(nearer, body_cos, cos[roi])
        # A static point P is shadowed by a body point Q only on Q's row, left of Q by at most Q's
        # disparity fx b / z_Q (u_Q = u_P + d_Q - d_P): cast from the right imager only over that box.
        reach = int(np.ceil(self.config.fx_px * self.config.baseline_m / z_near)) + 1
        candidates = self._clip(u0 - reach, u1, v0, v1)
        if candidates is not None:
            region = np.zeros(depth.shape, bool)
            region[candidates] = True
            static_points = region & ~body_hit & np.isfinite(depth)
            shadow[static_points] |= self._shadowed(
                depth[static_points], self._rays[static_points][:, 3:], body_scene
            )
            shadow[body_hit] = self._shadowed(
                depth[body_hit], self._rays[body_hit][:, 3:], body_scene, self._static_scene
            )
        if roi is not None:
            self._refresh_edges(depth, edge_fg, edge_bg, roi)
        return IdealFrame(depth, cos, shadow, edge_fg, edge_bg)

    def _refresh_edges(self, depth, edge_fg, edge_bg, roi: tuple[slice, slice]) -> None:
        """Recompute, in place, the edges of the pixels whose 4-neighbourhood meets the changed ROI.

        Those are the ROI grown by one pixel; their neighbours all lie in the ROI grown by two, which is
        clipped to the image only where the image border is also the full-frame pass's border.
        """
        H, W = depth.shape
        rows, cols = roi

        def grow(s: slice, n: int, size: int) -> slice:
            return slice(max(s.start - n, 0), min(s.stop + n, size))

        block = grow(rows, 2, H), grow(cols, 2, W)
        target = grow(rows, 1, H), grow(cols, 1, W)
        fg, bg = _depth_edges(depth[block], self.config.edge_jump_m)
        inner = tuple(slice(t.start - b.start, t.stop - b.start) for t, b in zip(target, block))
        edge_fg[target], edge_bg[target] = fg[inner], bg[inner]

    def ideal_depth_m(self, body: TriangleMesh | None = None) -> np.ndarray:
        """Noise-free z-depth (H, W) float32 of the static scene plus the body; inf where nothing is hit."""
        return self.ideal(body).depth_m

    # -- the D435 model --

    def render(self, body: TriangleMesh | None = None, frame_index: int | None = None) -> np.ndarray:
        """One depth frame (H, W) uint16 in millimetres, 0 = invalid.

        `body` is a (vertices (V, 3), triangles (F, 3)) mesh in the world frame, or None for the empty
        scene. The noise is drawn from a generator seeded by (seed, frame_index); without a frame index
        an internal counter numbers the frames 0, 1, 2, ...
        """
        if frame_index is None:
            frame_index = self._frame_counter
        self._frame_counter = frame_index + 1
        rng = np.random.default_rng([self.seed, int(frame_index)])
        cfg = self.config
        depth, cos, shadow, edge_fg, edge_bg = self.ideal(body)
        valid = np.isfinite(depth) & ~shadow & (depth <= cfg.range_max_m)

        flying = np.flatnonzero(np.isfinite(edge_fg) & valid)
        flying = flying[rng.random(flying.size) < cfg.flying_pixel_probability]
        alpha = rng.random(flying.size, dtype=np.float32)
        depth.flat[flying] = edge_fg.flat[flying] + alpha * (edge_bg.flat[flying] - edge_fg.flat[flying])

        # A flying pixel is a mix of two surfaces, not a match on the slanted one: it escapes the
        # grazing test (otherwise the body side of every silhouette, seen edge-on, would be a hole).
        grazing = cos < cfg.grazing_hole_cos
        grazing.flat[flying] = False
        valid &= ~grazing
        n_holes = rng.binomial(valid.size, cfg.hole_probability)
        valid.flat[rng.integers(0, valid.size, n_holes)] = False
        far = np.flatnonzero(valid & (depth > cfg.fill_falloff_start_m))
        span = max(cfg.range_max_m - cfg.fill_falloff_start_m, 1e-9)
        keep = rng.random(far.size) < (cfg.range_max_m - depth.flat[far]) / span
        valid.flat[far[~keep]] = False

        out = np.zeros(depth.shape, np.uint16)
        rows = np.flatnonzero(valid.any(axis=1))
        if rows.size == 0:
            return out
        cols = np.flatnonzero(valid.any(axis=0))
        block = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        z = self._measured_depth(depth[block], rng)
        ok = valid[block] & (z > 0.0) & (z <= cfg.range_max_m)
        out[block] = np.where(ok, np.clip(np.rint(z * 1000.0), 0, 65535), 0).astype(np.uint16)
        return out

    def _measured_depth(self, depth_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Depth (h, w) after correlated Gaussian disparity noise and quantisation; <= 0 where invalid."""
        cfg = self.config
        fb = cfg.fx_px * cfg.baseline_m
        with np.errstate(divide="ignore"):
            disparity = np.float32(fb) / depth_m
        h, w = depth_m.shape
        if self._kernel is None:
            noise = rng.standard_normal((h, w), dtype=np.float32)
        else:
            import cv2

            r = len(self._kernel) // 2  # draw a margin so every pixel has the kernel's full support
            white = rng.standard_normal((h + 2 * r, w + 2 * r), dtype=np.float32)
            noise = cv2.sepFilter2D(white, -1, self._kernel, self._kernel)[r:-r, r:-r]
        disparity = disparity + np.float32(cfg.subpixel_px) * noise
        step = np.float32(cfg.disparity_step_px)
        disparity = np.rint(disparity / step) * step
        with np.errstate(divide="ignore"):
            return np.where(disparity > 0, np.float32(fb) / disparity, np.float32(0.0))


# --- calibration frames ---------------------------------------------------------------------------------


def wall_scene(config: DepthCameraConfig, distance_m: float) -> tuple[CameraPose, Scene]:
    """A level camera config.height_m above the floor facing a flat wall `distance_m` away (z-depth),
    perpendicular to the optical axis and covering the whole field of view."""
    pose = look_at_pose(np.array([0.0, 0.0, config.height_m]), yaw_rad=0.0, pitch_deg=0.0)
    half_width = 1.5 * distance_m * max(config.width_px / config.fx_px, config.height_px / config.fy_px) + 1.0
    height = config.height_m + half_width
    thickness = 0.1
    wall = Box(
        centre_world_m=np.array([distance_m + thickness / 2, 0.0, height / 2]),
        size_m=np.array([thickness, 2 * half_width, height]),
    )
    return pose, Scene(boxes=(wall,), floor_half_size_m=max(30.0, 2 * distance_m))


def wall_frames(
    config: DepthCameraConfig, distances_m: Sequence[float], frames_per_distance: int, seed: int
) -> Iterator[tuple[float, np.ndarray]]:
    """(distance_m, depth frame (H, W) uint16 mm) of a flat wall at each distance, as recorded for
    depth-noise calibration (see `wall_scene`)."""
    for i, distance in enumerate(distances_m):
        pose, scene = wall_scene(config, float(distance))
        distance_seed = int(np.random.SeedSequence([seed, i]).generate_state(1)[0])
        renderer = DepthRenderer(config, pose, scene, seed=distance_seed)
        for k in range(frames_per_distance):
            yield float(distance), renderer.render(None, frame_index=k)
