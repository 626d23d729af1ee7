"""`koopgait live`: the fixed-lag graph on a stream of camera frames, outcomes printed as they complete, and
at the end the same files as `koopgait run`.

A stream is a recording played back (a recording folder, or one holding a RealSense or ROS camera file:
as fast as it can be processed, or with `realtime` at the speed it was recorded) or a connected RealSense
camera. It is perceived causally, in blocks of live.block_s:

- The first live.warmup_s fix what the rest is perceived with (`LiveEngine._first_block`): the floor plane,
  the camera pose (recording.yaml's, else measured) and the depth noise model.
- Each block's frames, with the live.context_s before them, go through the perception stage (person
  tracking, swap repair, joint depth and hidden legs) with that floor and pose, and the EKF on the same
  frames gives each new keyframe its starting point.
- The graph starts once the IMUs' labels, gyro bias and clock offset are found on the frames so far (the
  offset estimated, given in recording.yaml, or live.clock_sync_max_s passed: `_imu_synced`) and every joint
  has been seen with its depth; their mounting and the link lengths' first guess come from those frames.
  From then on the IMU samples up to each block's last frame are put on the camera clock with that offset,
  and the contact classifier reads them.
- The keyframes enter fusion.graph.FixedLagGraph one at a time, as far as the contact classifier has the IMU
  samples it looks ahead to; one that leaves the window is final (its joints on the lengths of that moment).

Nothing of a frame after a block is read while the block is processed (tests/pipeline/test_live.py
changes the frames after a time and checks that every keyframe estimated before is the same bit for bit).
So a recording gives the same output whatever the speed it is played at. Its latency per keyframe is
the wall time from the frame's arrival (its time in the recording, for `realtime`) to its estimate
leaving the window.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Iterable, Iterator, NamedTuple

import numpy as np

from pipeline.core.config import Config, config_hash
from pipeline.core.errors import CameraLostError, InputError
from pipeline.core.records import Keypoints2D, Recording, RecordingMeta
from pipeline.core.skeleton import N_JOINTS

log = logging.getLogger(__name__)

GRAPH_METHODS = ("baseline", "cv", "koopman")
TIME_TOLERANCE_S = 1e-4
"""Time spans are compared with this slack: frame times read from different files (a CSV's decimals, a camera
file's milliseconds) differ in their last bits, and a block must not end one frame earlier for it."""
MAX_WARMUP_S = 30.0
"""The longest a stream may take to show the person whole (every joint with its depth) before it is refused."""
TIMED_OUTCOMES = ("gait_speed", "tug_time", "five_times_sit_to_stand_time")


class StreamFrame(NamedTuple):
    """One camera frame as the stream delivers it."""

    t_s: float
    """Frame time on the camera clock."""
    depth_m: np.ndarray
    """(H, W) float32 metres, 0 where invalid."""
    people: np.ndarray
    """(P, K, 3) every person detected, OpenPose layout [u_px, v_px, confidence] in depth-image pixels."""
    arrival_s: float
    """time.perf_counter() when the frame was there to be read."""


def check_method(config: Config) -> None:
    if config.fusion.method not in GRAPH_METHODS:
        raise InputError(None, f"live runs the fixed-lag graph: fusion.method must be one of "
                               f"{', '.join(GRAPH_METHODS)}, found {config.fusion.method!r}")


class _HeldFrames:
    """The depth frames of one block and its context, as a Recording's camera (records.DepthSource)."""

    stores_counts = False
    color_intrinsics = None
    color_to_depth = None

    def __init__(self, source: Path, t_s: np.ndarray, depth: list[np.ndarray], meta: RecordingMeta):
        self.source, self.depth_t_s, self._depth = source, t_s, depth
        self.intrinsics, self.depth_scale_m = meta.depth_intrinsics, meta.depth_scale_m
        self.n_frames = len(depth)

    def depth_m(self, index: int) -> np.ndarray:
        return self._depth[index]

    def color_rgb(self, index: int) -> None:
        return None


@dataclass(frozen=True)
class LiveResult:
    """What the stream gave, estimated keyframe by keyframe (each keyframe's joints on the link lengths
    estimated when it left the window; GraphResult.lengths_m: the last estimate)."""

    perception: object
    """perception.stage.Perception of every frame (as each block perceived its own)."""
    guess: object
    """The EKF starting points (t_s, root_m, R_world_link, lengths_m, joints_m, joint_sigma_m)."""
    contact_probability: np.ndarray | None
    graph: object
    """fusion.graph.GraphResult of the fixed-lag graph."""
    latency_s: np.ndarray
    """(K,) wall time from each frame's arrival to its estimate leaving the window (or the end)."""
    n_frames: int


class _Guess(NamedTuple):
    t_s: np.ndarray
    root_m: np.ndarray
    R_world_link: np.ndarray
    lengths_m: np.ndarray
    joints_m: np.ndarray
    joint_sigma_m: np.ndarray
    before: tuple[np.ndarray, np.ndarray] | None = None
    """The same EKF's root and rotations of the frame before the first (FixedLagGraph.step's `previous`: two
    blocks' EKFs can differ by much far from the camera, and their difference is no step of the person)."""


@contextlib.contextmanager
def _quiet(*names: str):
    """The loggers `names` at ERROR while a block is processed: what they say of each block's window
    (its gaps, its floor) was said once of the warm-up."""
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def _until(stream, t_end_s: float):
    """An ImuStream's samples up to t_end_s (its own clock)."""
    keep = stream.t_s <= t_end_s
    return dataclasses.replace(stream, t_s=stream.t_s[keep], gyro_rad_s=stream.gyro_rad_s[keep],
                               acc_m_s2=stream.acc_m_s2[keep])


def _cat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0)


class LiveEngine:
    """The stream's frames pushed one at a time (`push`); `finish` ends it. See the module docstring."""

    def __init__(self, meta: RecordingMeta, path: Path, imu: tuple, config: Config):
        check_method(config)
        self.meta, self.path, self.imu_raw, self.config = meta, Path(path), tuple(imu), config
        self.t: list[float] = []
        self.arrival: list[float] = []
        self.people: list[np.ndarray] = []
        context = max(1, int(np.ceil(config.live.context_s * 120))) + 1  # frames, at up to 120 fps
        self.depth: deque[np.ndarray] = deque()
        self.depth_first = 0  # the frame number of self.depth[0]
        self.max_context = context
        self.done = 0  # frames perceived
        self.track: dict[str, list] = {k: [] for k in ("uv_px", "confidence", "sigma_px", "repaired", "person")}
        self.joint_depth: dict[str, list] = {k: [] for k in ("depth_m", "surface_depth_m", "sigma_m", "n_points",
                                                             "valid", "pair_mixed")}
        self.vision: list[np.ndarray] = []
        self.thighs: list[np.ndarray] = []  # perception.depth.thigh_samples of the frames perceived
        self.guesses: list[_Guess] = []
        self.contact: list[np.ndarray] = []
        self.started = False
        self.stepped = 0  # frames the graph has taken
        self.contact_model = None
        self.lag = None
        self.left: dict[int, object] = {}
        self.left_joints: dict[int, np.ndarray] = {}
        self.left_at: dict[int, float] = {}

    # ---------------------------------------------------------------------------------------- the stream

    def push(self, frame: StreamFrame) -> list[int]:
        """Take the next frame; returns the keyframes whose estimates are now final."""
        if self.t and not frame.t_s > self.t[-1]:
            raise InputError(self.path, f"frame {len(self.t)} at {frame.t_s:.6f} s is not after the previous "
                                        f"frame at {self.t[-1]:.6f} s")
        self.t.append(float(frame.t_s))
        self.arrival.append(float(frame.arrival_s))
        self.people.append(np.asarray(frame.people, dtype=float))
        self.depth.append(frame.depth_m)
        live = self.config.live
        if not self.started and self.t[-1] - self.t[0] < live.warmup_s - TIME_TOLERANCE_S:
            return []
        if self.t[-1] - self.t[self.done] >= live.block_s - TIME_TOLERANCE_S or not self.started:
            return self._block(len(self.t))
        return []

    def finish(self) -> LiveResult:
        """The frames not yet perceived, then the keyframes still in the window, as estimated now."""
        from fusion.graph import single_threaded_blas

        if len(self.t) < 2:
            raise InputError(self.path, f"the stream ended after {len(self.t)} frame(s), before any could be "
                                        "estimated")
        self._block(len(self.t), final=True)
        with single_threaded_blas():
            finished = self.lag.finish()
        self._keep(finished)
        return self._result()

    # ---------------------------------------------------------------------------------------- the blocks

    def _window(self, first: int, stop: int) -> Recording:
        """Frames [first, stop) as a Recording (depth held in memory, keypoints as detected, no IMU)."""
        t = np.asarray(self.t[first:stop])
        depth = [self.depth[i - self.depth_first] for i in range(first, stop)]
        unknown = Keypoints2D(t_s=t, uv_px=np.full((len(t), N_JOINTS, 2), np.nan),
                              confidence=np.zeros((len(t), N_JOINTS)))
        return Recording(path=self.path, meta=self.meta, depth_t_s=t, depth_files=(), keypoints=unknown, imu=(),
                         keypoint_people=tuple(self.people[first:stop]),
                         camera=_HeldFrames(self.path, t, depth, self.meta))

    def _block(self, stop: int, final: bool = False) -> list[int]:
        """Perceive frames [done, stop) with their context, then step the graph through the frames whose IMU
        samples the contact classifier has in full (all of them at the `final` block). The first block
        fixes the floor, the camera pose and the noise model; the graph starts once `_graph_ready`."""
        from fusion.graph import single_threaded_blas
        from perception.stage import perceive
        from pipeline.estimate import fusion_inputs

        first = self.done
        context = max(0, first - int(np.searchsorted(self.t, self.t[first] - self.config.live.context_s
                                                      - TIME_TOLERANCE_S)))
        lo = first - min(context, first - self.depth_first)
        window = self._window(lo, stop)
        with _quiet("perception", "fusion") if self.started else contextlib.nullcontext(), single_threaded_blas():
            if first < stop:
                if self.started:
                    seen = perceive(window, self.block_config.perception, self.noise, floor_plane=self.floor,
                                    earlier_thighs=_cat(self.thighs)[:lo])
                else:
                    seen = self._first_block(window)
                self._commit(seen, first - lo)
                self.done = stop
                if self.lag is not None:
                    self.guesses.append(self._guess(window, seen, first - lo))
            if self.lag is None and not self._graph_ready(final):
                self._drop_old_depth()
                return []
            imu = self._imu_until(self.t[stop - 1]) if self.imu_raw else None
            prefix = self._perception(imu)
            ready = stop
            if imu is not None and not final:
                ready = int(np.searchsorted(self.t, self.t[stop - 1] - self._contact_lookahead_s() + TIME_TOLERANCE_S,
                                            side="right"))
            first_step = self.stepped
            left = []
            if ready > first_step:
                if imu is not None:
                    self.contact.append(self._contact(prefix, np.asarray(self.t[first_step:ready])))
                contact = None
                if self.contact:
                    contact = np.full((stop, 2), np.nan)
                    contact[:ready] = _cat(self.contact)
                inputs = fusion_inputs(window, prefix, self.config, contact)
                if self.lag is None:
                    self._start_graph(inputs)
                else:
                    self.lag.extend_imus(inputs)
                root, R = _cat([g.root_m for g in self.guesses]), _cat([g.R_world_link for g in self.guesses])
                starts = np.cumsum([0] + [len(g.t_s) for g in self.guesses[:-1]])
                before = {int(k): g.before for k, g in zip(starts, self.guesses) if g.before is not None}
                for j in range(first_step, ready):
                    left += self._keep(self.lag.step(j, inputs, root[j], R[j], previous=before.get(j)))
                self.stepped = ready
        self._drop_old_depth()
        return left

    def _first_block(self, window: Recording):
        """The perception of the first live.warmup_s, which fixes the floor, the camera pose (recording.yaml's,
        else measured) and the depth noise model for the rest of the stream."""
        from perception.stage import perceive

        cfg = self.config.perception
        try:
            first = perceive(window, cfg)
        except InputError as exc:
            raise type(exc)(exc.path, f"{exc.problem} (in the first {self.t[-1] - self.t[0]:.1f} s of the stream, "
                                      "live.warmup_s)") from None
        self.meta = dataclasses.replace(self.meta, camera_pose=first.camera_pose)
        self.pose_info, self.notes = first.camera_pose_info, first.notes
        self.noise, self.floor = first.depth.noise, first.depth.floor_plane
        self.block_config = dataclasses.replace(self.config, perception=dataclasses.replace(cfg, camera_pose="given"))
        self.started = True
        log.info("live: the first %.2f s fix the floor and the camera pose (%s)", self.t[-1] - self.t[0],
                 self.pose_info.get("source"))
        return first

    def _commit(self, seen, skip: int) -> None:
        """Keep a block's perception of its own frames (from frame `skip` of its window)."""
        from perception.depth import thigh_samples

        keep = slice(skip, None)
        k, d = seen.keypoints, seen.depth
        for name in self.track:
            self.track[name].append(getattr(k, name)[keep])
        for name in self.joint_depth:
            value = getattr(d, name)
            self.joint_depth[name].append(np.zeros((len(d.t_s), 3), bool)[keep] if value is None else value[keep])
        self.vision.append(seen.vision_world_m[keep])
        self.thighs.append(thigh_samples(d.depth_m[keep], d.valid[keep], d.sigma_m[keep], k.uv_px[keep],
                                         self.meta.depth_intrinsics))

    def _graph_ready(self, final: bool) -> bool:
        """Whether the graph can start on the frames so far: the IMUs' clock offset estimated (or given in
        recording.yaml, or live.clock_sync_max_s passed) and every joint seen with its depth (the EKF's
        starting points over every frame so far). At the `final` block it must, or the stream is refused."""
        from fusion.ekf import run_ekf
        from pipeline.estimate import fusion_inputs

        live, span = self.config.live, self.t[self.done - 1] - self.t[0]
        prefix = self._perception(None)
        if self.imu_raw and not self._imu_synced(prefix, final or span >= live.clock_sync_max_s - TIME_TOLERANCE_S):
            return False
        try:
            ekf = run_ekf(fusion_inputs(SimpleNamespace(meta=self.meta), prefix, self.config),
                          self.config.fusion.ekf)
        except InputError:
            if final or span > MAX_WARMUP_S:
                raise InputError(self.path, f"the person was not seen whole (every joint with its depth) in the "
                                            f"first {span:.1f} s of the stream; start it with them standing in "
                                            "view") from None
            return False
        self.guesses = [_Guess(ekf.t_s, ekf.root_m, ekf.R_world_link, ekf.lengths_m, ekf.joints_m,
                               ekf.joint_sigma_m)]
        log.info("live: the graph starts after %.2f s of stream", span)
        return True

    def _imu_synced(self, prefix, last_try: bool) -> bool:
        """The IMUs cleaned on the frames so far (perception.imu.clean_imu: labels, clock offset, gyro bias),
        kept for the rest of the stream, once the offset is estimated, given, or this is the `last_try`;
        `prefix`: the perception of those frames."""
        from perception.imu import clean_imu, relabel, to_seconds
        from pipeline.core.records import JointTrack
        from perception.stage import vision_sigma_m

        cfg = self.config.perception.imu
        given = self.meta.imu_clock_offset_s
        seconds, _ = to_seconds(self.imu_raw, cfg.rate_hz)
        t = prefix.keypoints.t_s
        vision = JointTrack(t, prefix.vision_world_m, np.full(len(t), -1, np.int8))
        with _quiet("perception") if not last_try else contextlib.nullcontext():
            try:
                clean = clean_imu(tuple(_until(s, t[-1] - given) for s in seconds), cfg, vision, self.meta.imus,
                                  given, vision_sigma_m(prefix.keypoints, prefix.depth, self.meta.depth_intrinsics.fx_px))
            except InputError as exc:
                if not last_try:
                    return False
                raise type(exc)(exc.path or self.path, f"{exc.problem} (in the first {t[-1] - t[0]:.1f} s)") from None
        if not (clean.offset_estimated or given != 0.0 or last_try):
            return False
        self.imu_clean = clean
        self.imu_seconds, _ = to_seconds(relabel(self.imu_raw, clean.mapping) if clean.mapping else self.imu_raw,
                                         cfg.rate_hz)
        log.info("live: camera-IMU clock offset %.1f ms (%s) from the first %.1f s", 1e3 * clean.clock_offset_s,
                 "estimated" if clean.offset_estimated else "given" if given else "not estimated: 0 kept",
                 t[-1] - t[0])
        return True

    def _imu_until(self, t_end_s: float):
        """The IMU samples up to camera time t_end_s, resampled and on the camera clock, with the warm-up's
        offset and bias (perception.imu.ImuClean)."""
        from perception.imu import ImuClean, resample

        warm = self.imu_clean
        until = t_end_s - warm.clock_offset_s
        clipped = [_until(s, until) for s in self.imu_seconds]
        if any(len(s.t_s) < 2 for s in clipped):
            return None
        imu = resample(clipped, self.config.perception.imu)
        return ImuClean(sensors=imu.sensors, t_s=imu.t_s + warm.clock_offset_s, gyro_rad_s=imu.gyro_rad_s,
                        acc_m_s2=imu.acc_m_s2, gyro_bias_rad_s=warm.gyro_bias_rad_s,
                        bias_from_still=warm.bias_from_still, clock_offset_s=warm.clock_offset_s,
                        offset_quality=warm.offset_quality, offset_estimated=warm.offset_estimated,
                        gaps=tuple(g.shifted(warm.clock_offset_s) for g in imu.gaps), mapping=warm.mapping,
                        time_factor=warm.time_factor)

    def _keep(self, left: list) -> list[int]:
        """Keep the keyframes that left the window, each with its joints on the lengths estimated then (a
        keyframe's output is final when it leaves)."""
        from pipeline.core.skeleton import forward_kinematics

        now, L = time.perf_counter(), self.lag.lengths_m
        for out in left:
            self.left[out.k], self.left_at[out.k] = out, now
            self.left_joints[out.k] = forward_kinematics(out.root_m[None], out.R_world_link[None], L)[0]
        return [out.k for out in left]

    def _contact_lookahead_s(self) -> float:
        """How far past a keyframe the contact classifier reads the IMUs (its centred windows, its lags)."""
        model = self._contact_model()
        return 0.5 * max(model.windows_s, default=0.0) + max((abs(x) for x in model.lags_s), default=0.0)

    def _contact_model(self):
        if self.contact_model is None:
            from learning.contact import ContactModel
            from learning.train import CONTACT_MODEL

            self.contact_model = ContactModel.load(CONTACT_MODEL)
        return self.contact_model

    def _contact(self, prefix, t_s: np.ndarray) -> np.ndarray:
        from pipeline.estimate import contact_probability

        return contact_probability(prefix, t_s, self._contact_model())

    def _guess(self, window: Recording, seen, skip: int) -> _Guess:
        """The EKF over a block and its context (`seen`, the block from its frame `skip`): the new keyframes'
        starting points. Where a joint is not seen in them, the EKF over every frame so far."""
        from fusion.ekf import run_ekf
        from pipeline.estimate import fusion_inputs

        try:
            ekf = run_ekf(fusion_inputs(window, dataclasses.replace(seen, imu=None), self.config),
                          self.config.fusion.ekf)
        except InputError:  # the block's frames are kept already: the prefix holds them
            skip = self.done - (len(seen.vision_world_m) - skip)
            ekf = run_ekf(fusion_inputs(window, self._perception(None), self.config), self.config.fusion.ekf)
        s = slice(skip, None)
        before = (ekf.root_m[skip - 1], ekf.R_world_link[skip - 1]) if skip > 0 else None
        return _Guess(ekf.t_s[s], ekf.root_m[s], ekf.R_world_link[s], ekf.lengths_m, ekf.joints_m[s],
                      ekf.joint_sigma_m[s], before)

    def _start_graph(self, inputs) -> None:
        """The fixed-lag graph, its IMU mounting calibrated and its lengths guessed on the warm-up."""
        from fusion import factors as fa
        from fusion.graph import FixedLagGraph, calibrate_imus, single_threaded_blas
        from pipeline.estimate import graph_setup

        graph_config, prior, classifier = graph_setup(self.config)
        guess = self.guesses[0]
        with single_threaded_blas():
            imus = calibrate_imus(inputs, guess, graph_config)
        period = float(np.median(np.diff(self.t)))
        self.lag = FixedLagGraph(fa.Camera(inputs.intrinsics, inputs.camera_pose, graph_config.min_depth_m),
                                 graph_config, imus, guess.lengths_m, period, prior, classifier,
                                 graph_config.fixed_lag_sigma)
        self.graph_imus = imus

    def _drop_old_depth(self) -> None:
        """Keep the depth frames the next block's context can reach (a camera at up to 120 fps)."""
        keep_from = max(0, self.done - self.max_context)
        while self.depth_first < keep_from:
            self.depth.popleft()
            self.depth_first += 1

    # ---------------------------------------------------------------------------------------- results

    def _perception(self, imu):
        """perception.stage.Perception of the frames perceived so far."""
        from perception.depth import JointDepth
        from perception.keypoints import KeypointTrack, missing_runs
        from perception.stage import Perception

        t = np.asarray(self.t[:self.done])
        track = {k: _cat(v) for k, v in self.track.items()}
        cfg = self.config.perception.keypoints
        min_frames = int(np.ceil(cfg.min_gap_s / float(np.median(np.diff(t))) - 1e-9)) if len(t) > 1 else 1
        gaps = missing_runs((track["confidence"] > 0).any(axis=1), min_frames).reshape(-1, 2)
        depth = {k: _cat(v) for k, v in self.joint_depth.items()}
        return Perception(KeypointTrack(t_s=t, gaps=gaps, **track),
                          JointDepth(t_s=t, floor_plane=self.floor, noise=self.noise, **depth), imu,
                          _cat(self.vision), self.notes, self.meta.camera_pose, self.pose_info)

    def _result(self) -> LiveResult:
        from fusion.graph import GraphResult

        K = len(self.t)
        ks = range(K)
        root = np.stack([self.left[k].root_m for k in ks])
        R = np.stack([self.left[k].R_world_link for k in ks])
        sigma = None if self.left[0].joint_sigma_m is None else np.stack([self.left[k].joint_sigma_m for k in ks])
        L = self.lag.lengths_m
        lag = self.lag
        graph = GraphResult(t_s=np.asarray(self.t), root_m=root, R_world_link=R, lengths_m=L,
                            joints_m=np.stack([self.left_joints[k] for k in ks]), joint_sigma_m=sigma,
                            activity=lag.activity[:K].copy(), imu=self.graph_imus, iterations=K,
                            initial_error=float("nan"), final_error=lag.error(), converged=True, mode="fixed_lag",
                            timings_s=dict(lag.timings), progression_scale=lag.progression_scale,
                            roll_velocity_m_s=lag.roll_velocity_m_s)
        g = self.guesses
        guess = _Guess(_cat([x.t_s for x in g]), _cat([x.root_m for x in g]), _cat([x.R_world_link for x in g]),
                       g[0].lengths_m, _cat([x.joints_m for x in g]), _cat([x.joint_sigma_m for x in g]))
        latency = np.array([self.left_at[k] - self.arrival[k] for k in ks])
        imu = self._imu_until(self.t[-1]) if self.imu_raw else None
        return LiveResult(self._perception(imu), guess, _cat(self.contact) if self.contact else None, graph,
                          latency, K)

    def estimated(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """(t_s, joints_m, activity, contact) of the keyframes final so far (0 .. the last left)."""
        n = 0
        while n in self.left:
            n += 1
        if n < 2:
            return np.zeros(0), np.zeros((0, N_JOINTS, 3)), np.zeros(0, int), None
        joints = np.stack([self.left_joints[k] for k in range(n)])
        contact = _cat(self.contact)[:n] if self.contact else None
        return np.asarray(self.t[:n]), joints, self.lag.activity[:n].copy(), contact


# -------------------------------------------------------------------------------------------- sources


def recording_frames(recording: Recording, realtime: bool = False, detector_config=None) -> Iterator[StreamFrame]:
    """A recording's frames as a stream: its keypoints (keypoints/ or keypoints.csv), or else detected on its
    colour frames as they come; with `realtime` each frame arrives at its time in the recording."""
    from perception.detector import to_body25

    people = recording.keypoint_people
    single = None
    if people is None and recording.keypoints is not None:
        k = recording.keypoints
        single = np.concatenate([np.nan_to_num(k.uv_px), k.confidence[..., None]], axis=-1)
        single[k.confidence <= 0] = 0.0
    detect = images = None
    if people is None and single is None:
        images = _recording_images(recording)
        detect = _FrameDetector(recording.meta, detector_config)
    start = time.perf_counter()
    t0 = float(recording.depth_t_s[0])
    with detect if detect is not None else contextlib.nullcontext():
        for i, depth in enumerate(recording.depth_frames()):
            t = float(recording.depth_t_s[i])
            due = start + (t - t0)
            if realtime and due > time.perf_counter():
                time.sleep(due - time.perf_counter())
            arrival = due if realtime else time.perf_counter()
            if people is not None:
                found = people[i]
            elif single is not None:
                found = to_body25(single[i:i + 1]) if (single[i, :, 2] > 0).any() else np.zeros((0, 25, 3))
            else:
                found = detect(images(i), depth)
            yield StreamFrame(t, depth, found, arrival)


class _FrameDetector:
    """The detector on one image at a time, its joints registered to the depth image (BODY_25 layout)."""

    def __init__(self, meta: RecordingMeta, config):
        from perception.detector import open_detector

        self.meta = meta
        self.detector = open_detector(config)

    def __call__(self, image: np.ndarray | None, depth_m: np.ndarray) -> np.ndarray:
        from perception.detector import register_to_depth, to_body25

        if image is None:
            return np.zeros((0, 25, 3))
        found = self.detector.detect(image if image.ndim == 3 else np.repeat(image[..., None], 3, -1))
        if not len(found):
            return np.zeros((0, 25, 3))
        m = self.meta
        return to_body25(register_to_depth(found, m.color_intrinsics, m.depth_intrinsics, m.color_to_depth, depth_m))

    def __enter__(self) -> "_FrameDetector":
        return self

    def __exit__(self, *exc) -> None:
        self.detector.close()


def _recording_images(recording: Recording) -> Callable[[int], np.ndarray | None]:
    """Frame index -> the recording's colour (or infrared) image, where keypoints are to be detected."""
    from perception.detector import read_images
    from perception.stage import check_detectable

    _, _, files = check_detectable(recording)
    if files:
        return lambda i: next(read_images([files[i]]))
    return recording.camera.color_rgb


def realsense_frames(serial: str, config: Config, test: str, participant: str
                     ) -> tuple[RecordingMeta, Iterator[StreamFrame]]:
    """A connected RealSense camera (perception.readers.open_realsense_device): a recording.yaml-like
    description (its own intrinsics, no camera_to_world: measured in the warm-up) and its frames, the
    keypoints detected on each colour frame."""
    from perception.readers import open_realsense_device

    camera = open_realsense_device(serial, config.live.frame_timeout_s)
    meta = RecordingMeta(id=f"live-{participant}-{time.strftime('%Y%m%dT%H%M%S')}", test=test,
                         participant=participant, depth_intrinsics=camera.depth_intrinsics, camera_pose=None,
                         imus=(), color_intrinsics=camera.color_intrinsics, color_to_depth=camera.color_to_depth,
                         depth_scale_m=camera.depth_scale_m)

    def frames() -> Iterator[StreamFrame]:
        with contextlib.closing(camera.frames), _FrameDetector(meta, config.perception.detector) as detect:
            for t_s, depth_m, rgb in camera.frames:
                yield StreamFrame(t_s, depth_m, detect(rgb, depth_m), time.perf_counter())

    return meta, frames()


# -------------------------------------------------------------------------------------------- the command


@dataclass(frozen=True)
class LiveSummary:
    out_dir: Path
    n_frames: int
    duration_s: float
    latency_s: dict
    """median and p95 over the keyframes, and the window's own delay (K - 1 frame periods)."""
    stopped: str
    """'end' of the stream, 'interrupted' (Ctrl-C) or the camera lost's message."""


def live_session(source: Path | str, out: Path, config: Config, realtime: bool = False, overwrite: bool = False,
                 test: str | None = None, participant: str | None = None,
                 printer: Callable[[str], None] = print, frames: Iterable[StreamFrame] | None = None
                 ) -> LiveSummary:
    """`koopgait live`: `source` a recording folder (played back) or 'realsense[:SERIAL]' (a connected camera,
    with `test` and `participant`); the outputs are written into `out` as `koopgait run` writes them.
    `frames` (tests): the stream of the recording `source`, in place of its playback. A camera lost mid-stream
    (CameraLostError) still writes what was estimated, then is raised."""
    from pipeline.core.outdir import OutputFolder
    from pipeline.run import RUN_LOG, stage_log

    check_method(config)
    recording = None
    if str(source).startswith("realsense"):
        if test is None or participant is None:
            raise InputError(source, "a connected camera needs --test and --participant")
        meta, stream = realsense_frames(str(source).partition(":")[2], config, test, participant)
        path, imu = Path(str(source)), ()
        inputs = []
    else:
        from pipeline.run import colour_options
        from pipeline.sources import open_recording, ros_topics

        colour = colour_options(source, ("keypoints",))  # the images, where keypoints are to be detected
        recording = open_recording(source, realsense=colour,
                                   ros=ros_topics(config.perception.ros, images=colour is not None))
        meta, path, imu = recording.meta, recording.path, recording.imu
        stream = recording_frames(recording, realtime, config.perception.detector) if frames is None else frames
        inputs = [source]
    stopped, lost = "end", None
    with OutputFolder(out, "live", inputs=inputs, overwrite=overwrite, log_name=RUN_LOG) as folder:
        with stage_log(folder.staging, config):
            engine = LiveEngine(meta, path, imu, config)
            reporter = _Reporter(meta, config, printer)
            try:
                for frame in stream:
                    if engine.push(frame):
                        reporter.update(engine)
            except CameraLostError as exc:
                lost, stopped = exc, str(exc)
                log.error("%s", exc)
            except KeyboardInterrupt:
                stopped = "interrupted"
                log.warning("live: interrupted after %d frames; writing what was estimated", len(engine.t))
            result = engine.finish()
            summary = _write(result, engine, recording, folder.staging, config, out, stopped)
            reporter.final(folder.staging)
    if lost is not None:
        raise lost
    return summary


def _write(result: LiveResult, engine: LiveEngine, recording: Recording | None, work: Path, config: Config,
           out: Path, stopped: str) -> LiveSummary:
    """The stage artifacts and the outputs of a live run, into the staging folder `work`."""
    from perception.stage import perception_arrays
    from pipeline.core.stages import save_stage
    from pipeline.outputs.stage import write_outputs
    from pipeline.run import write_resolved_recording, graph_arrays, init_arrays

    meta = engine.meta
    arrays, header = perception_arrays(result.perception)
    save_stage(work, "perception", arrays, config_hash(config.perception), meta.id, header)
    save_stage(work, "init", init_arrays(result.guess, result.contact_probability), config_hash(config.fusion.ekf),
               meta.id, {"live": True})
    period = float(np.median(np.diff(result.graph.t_s)))
    window_s = (config.fusion.graph.fixed_lag_keyframes - 1) * period
    latency = {"median_s": float(np.median(result.latency_s)), "p95_s": float(np.percentile(result.latency_s, 95)),
               "window_s": window_s}
    graph, graph_header = graph_arrays(result.graph)
    save_stage(work, "graph", graph, config_hash(config.fusion), meta.id,
               {"method": config.fusion.method, **graph_header, "live": {"latency_s": latency, "stopped": stopped}})
    if recording is None:
        recording = Recording(path=engine.path, meta=meta, depth_t_s=result.graph.t_s, depth_files=(),
                              keypoints=None, imu=())
    recording = dataclasses.replace(recording, meta=meta)
    write_resolved_recording(recording, work)
    write_outputs(recording, work, config)
    log.info("live: %d frames over %.2f s; latency per keyframe median %.0f ms, p95 %.0f ms (the window of %d "
             "keyframes itself %.0f ms); stopped: %s", result.n_frames, result.graph.t_s[-1] - result.graph.t_s[0],
             1e3 * latency["median_s"], 1e3 * latency["p95_s"], config.fusion.graph.fixed_lag_keyframes,
             1e3 * window_s, stopped)
    return LiveSummary(out, result.n_frames, float(result.graph.t_s[-1] - result.graph.t_s[0]), latency, stopped)


class _Reporter:
    """Outcomes on the keyframes estimated so far, every live.report_every_s of stream; each printed once,
    when it first has a value (the timed tests' when their end has been estimated)."""

    def __init__(self, meta: RecordingMeta, config: Config, printer: Callable[[str], None]):
        self.meta, self.config, self.printer = meta, config, printer
        self.outputs = dataclasses.replace(config.outputs, ci_bootstrap=1, ci_samples=1)
        self.printed: set[str] = set()
        self.next_s = None

    def update(self, engine: LiveEngine) -> None:
        from pipeline.outputs.outcomes import clinical_outcomes, outcome_entries

        t, joints, activity, contact = engine.estimated()
        if len(t) < 2 or (self.next_s is not None and t[-1] < self.next_s - TIME_TOLERANCE_S):
            return
        self.next_s = t[-1] + self.config.live.report_every_s
        with _quiet("pipeline.outputs"):
            outcomes = clinical_outcomes(t, joints, activity, self.meta.test, self.meta.course, contact,
                                         self.outputs)
        for name, entry in outcome_entries(outcomes).items():
            if name in self.printed or entry.get("value") is None:
                continue
            if name not in TIMED_OUTCOMES and "." not in name:
                continue  # the gait parameters change with every step: printed at the end
            self.printed.add(name)
            self.printer(f"t = {t[-1]:6.1f} s  {name} {_value(entry)}")

    def final(self, work: Path) -> None:
        import json

        outcomes = json.loads((work / "outcomes.json").read_text())
        from pipeline.outputs.outcomes import outcome_entries

        for name, entry in outcome_entries(outcomes).items():
            if entry.get("value") is not None:
                self.printer(f"final  {name} {_value(entry)}")


def _value(entry: dict) -> str:
    value, unit = entry["value"], entry.get("unit", "")
    text = f"{value:.3f}" if isinstance(value, float) else str(value)
    ci = entry.get("ci95")
    return f"{text} {unit}".strip() + (f" (95% {ci[0]:.3f}-{ci[1]:.3f})" if ci else "")
