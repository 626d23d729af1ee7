"""Per-keyframe activity classifier: the ST-GCN of the paper (sections II, III-B and V-B).

Input. The label of keyframe k comes from the window of the `window` (13) keyframes ending `lookahead`
keyframes after k (the model's; 0, online, from keyframes <= k only, for the shipped one), so it
depends on keyframes <= k + lookahead only. Before the first keyframe the window repeats the first
frame, after the last the last. Windows are taken on the model's keyframe clock (30 Hz) by time,
t_k + (lookahead - i) / rate_hz for i = 12..0, linearly interpolated between the keyframes around each
time (for a recording at 30 Hz, these are the keyframes k+lookahead-12..k+lookahead themselves). The
look ahead is what an activity change needs: its first keyframes (a start from rest) look like the
activity before until the body has moved, and the graph is a smoother that has the keyframes after each
one anyway (pipeline.core.config.StgcnTrainingConfig.lookahead: why the shipped model does not). Every
frame is centred on its own right foot and scaled with the training set's scalars c_min, c_max (paper
eq. n-map, the map N of learning.koopman.Normalisation), so the network sees
[B, 3, 7, 13]: coordinates x, y, z; 7 joints; 13 keyframes. A missing joint (NaN) holds its last value
(before it is first seen, its first value), so no label depends on more than its window; a joint never
seen at all makes every label -1 (unknown).

Graph. Spatial partitions (paper eq. spatial-convolution): the neighbours B(v_i) of joint i (itself and
the joints one link away) split by their hop distance to the sternum: the root subset (the same distance,
which is i itself on this tree), the centripetal subset (closer) and the centrifugal subset (farther),
A_j (3, 7, 7) with rows the centre joint i and columns the neighbour. Each is normalised as the paper
writes it (eq. st gcn): Lambda_j^-1/2 A_j Lambda_j^-1/2 with Lambda_j^ii = sum_m A_j^im + alpha. Note that
a node with no neighbour in a subset (the sternum has no centripetal one, the feet no centrifugal one)
gets Lambda^ii = alpha, so the edges from it carry a weight 1 / sqrt(alpha (1 + alpha)) (~32 for alpha =
1e-3); the learnable edge mask M_j (one per layer and subset, initialised to ones) and the batch norms
absorb that scale.

Network. Two spatio-temporal layers (128 and 256 channels), each: the spatial graph convolution
sum_j (A_j o M_j) F W_j (one 1x1 convolution to 3 x C_out channels, then the partition sum), batch norm,
ReLU, an unpadded temporal convolution of kernel Gamma = 7, batch norm, ReLU. Unpadded, the two temporal
convolutions take the 13 keyframes to 7 and then to exactly 1: the receptive field is the window, no zero
padding enters at its edges, and it costs a quarter of a padded network. The remaining features are
averaged over the joints and go through one fully connected layer to the 5 classes (records.ACTIVITIES).

Training (`fit_network`): every training window is copied `rotations` (8) times, rotated about the
vertical by multiples of 45 deg after the centring (the paper, section V-B); each epoch draws
`samples_per_epoch` (window, rotation) samples from that set, seeded, without replacement, the windows
near an activity change (`transition_frames`) `transition_weight` times as likely as the others: almost
every error of the classifier sits within a few keyframes of a change, and both sides of a change
are drawn alike, so the class odds of an ambiguous window stay as they are. AdamW, cross entropy, cosine
learning-rate decay; torch seeded and in deterministic mode, so the same config and thread count give
the same weights.

IMU-only baseline (the paper, section V-B): the same network on the graph of the four leg IMUs
(records.IMU_SENSORS as nodes; edges thigh-shank on each leg and thigh-thigh through the pelvis) fed with
the pre-integrated IMU angular velocity between consecutive keyframes, Log(R(t_{k-1})^T R(t_k)) / dt in
each sensor's frame (`imu_rates`). The paper grouped the IMU neighbours by comparing speeds with the
average of the four IMUs; here the subsets are fixed by hop distance to the pelvis (thighs 1, shanks 2),
so the thigh-thigh edge joins the root subset. The inputs live in the sensor frames, which do not turn
with the heading, so the baseline is trained without the rotation copies.

Inference (`predict_logits`, `sliding_logits`) is the torch module's eval-mode forward pass written in
numpy (tested equal): importing torch takes ~1.5 s, a sixth of a 10MWT's whole run, while the
inference takes ~0.2 s. torch is imported only to train, and inside the functions that need it; it is the
`train` extra (`pip install 'koopgait[train]'`), and `koopgait run` works without it.

Artifacts: NAME.npz (header: kind, version, skeleton hash, training-config hash, the network's shape;
arrays: the unnormalised partitions A, c_min, c_max and the state_dict's arrays) plus the same state_dict
as NAME.pt for torch, loaded with weights_only=True (`load_torch_network`; learning/artifacts.py).
"""

from __future__ import annotations

import contextlib
import functools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Mapping, Sequence

import numpy as np

from learning.artifacts import (ArtifactError, import_torch, load_artifact, load_torch_artifact,
                                save_torch_artifact, state_dict_path)
from learning.datasets import rotation_angles
from learning.koopman import ClassifierReport, Normalisation
from pipeline.core.records import ACTIVITIES, IMU_SENSORS, ImuStream
from pipeline.core.skeleton import CENTRE_JOINT, LINKS, N_JOINTS, ROOT

if TYPE_CHECKING:
    import torch

    from learning.datasets import KeyframeSequence
    from pipeline.core.config import StgcnTrainingConfig

log = logging.getLogger(__name__)

KIND = "stgcn"
IMU_KIND = "stgcn_imu"
VERSION = 2
"""Format version of stgcn and stgcn_imu artifacts; bump when the layout or the model's meaning changes (2: the
weights in the .npz too)."""
PARTITIONS = ("root", "centripetal", "centrifugal")
N_CLASSES = len(ACTIVITIES)
IMU_EDGES = ((0, 1), (2, 3), (0, 2))
"""Edges of the IMU graph over records.IMU_SENSORS (r_thigh, r_shank, l_thigh, l_shank)."""
IMU_DISTANCE = (1, 2, 1, 2)
"""Hop distance of each IMU to the pelvis (the IMU graph's centre)."""
_INFERENCE_BATCH = 256
"""Windows per chunk of predict_logits (its largest array ~40 MB at 256)."""
_SLIDING_BATCH = 4096
"""Windows per chunk of sliding_logits (its largest array ~90 MB at 4096; a 10MWT has ~830)."""
_NORM_ARRAYS = ("weight", "bias", "running_mean", "running_var")
_NORM_EPS = 1e-5
"""torch.nn.BatchNorm2d's default eps, which the network's norms keep."""
WEIGHTS_PREFIX = "weights."
"""The state_dict's arrays sit in the artifact's .npz under this prefix."""
RUN_TOLERANCE = 1e-5
"""Windows within this (metres, rad/s) of runs of keyframes are classified as runs (predict_keyframes)."""


# --------------------------------------------------------------------------------------------------
# graph


def hop_distances(n_nodes: int, edges: Sequence[tuple[int, int]], root: int) -> np.ndarray:
    """(N,) number of edges from `root` to every node of an undirected graph; ValueError if one is unreachable."""
    distance = np.full(n_nodes, -1)
    distance[root] = 0
    frontier = [root]
    while frontier:
        nxt = []
        for node in frontier:
            for a, b in edges:
                for here, there in ((a, b), (b, a)):
                    if here == node and distance[there] < 0:
                        distance[there] = distance[node] + 1
                        nxt.append(there)
        frontier = nxt
    if np.any(distance < 0):
        raise ValueError(f"hop_distances: nodes {np.flatnonzero(distance < 0).tolist()} are not connected to {root}")
    return distance


def spatial_partitions(n_nodes: int, edges: Sequence[tuple[int, int]], distance: Sequence[int]) -> np.ndarray:
    """A_j (3, N, N): the one-hop neighbourhoods split into root / centripetal / centrifugal subsets.

    A[j, i, m] = 1 where m is i itself or one edge from i and m is as far from the centre as i (j = 0),
    closer (j = 1) or farther (j = 2), by `distance` (N,).
    """
    distance = np.asarray(distance)
    A = np.zeros((len(PARTITIONS), n_nodes, n_nodes))
    pairs = [(i, i) for i in range(n_nodes)] + [p for a, b in edges for p in ((a, b), (b, a))]
    for i, m in pairs:
        j = 0 if distance[m] == distance[i] else (1 if distance[m] < distance[i] else 2)
        A[j, i, m] = 1.0
    return A


def normalised_partitions(A: np.ndarray, alpha: float) -> np.ndarray:
    """Lambda_j^-1/2 A_j Lambda_j^-1/2 (3, N, N) with Lambda_j^ii = sum_m A_j^im + alpha (paper eq. st gcn)."""
    lam = A.sum(axis=-1) + alpha  # (3, N)
    return A / np.sqrt(lam[:, :, None] * lam[:, None, :])


def skeleton_partitions() -> np.ndarray:
    """A_j (3, 7, 7) of the skeleton (pipeline.core.skeleton.LINKS), centred on the sternum."""
    return spatial_partitions(N_JOINTS, LINKS, hop_distances(N_JOINTS, LINKS, ROOT))


def imu_partitions() -> np.ndarray:
    """A_j (3, 4, 4) of the IMU graph (IMU_EDGES), centred on the pelvis (IMU_DISTANCE)."""
    return spatial_partitions(len(IMU_SENSORS), IMU_EDGES, IMU_DISTANCE)


# --------------------------------------------------------------------------------------------------
# inputs


def fill_missing(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Causal fill of missing nodes: (K, N, C) -> (filled (K, N, C), seen (N,) bool).

    A node is missing at a frame where any of its coordinates is not finite. It takes its last earlier
    value (hold), so a label never depends on later frames; before its first value it takes that first
    value. A node never seen (seen[n] False) is left NaN.
    """
    values = np.asarray(values, dtype=float)
    ok = np.isfinite(values).all(axis=-1)  # (K, N)
    index = np.where(ok, np.arange(len(values))[:, None], -1)
    index = np.maximum.accumulate(index, axis=0)
    seen = ok.any(axis=0)
    first = np.argmax(ok, axis=0)
    index = np.where(index < 0, first[None, :], index)
    return np.take_along_axis(values, index[:, :, None], axis=0), seen


def keyframe_windows(values: np.ndarray, t_s: np.ndarray, rate_hz: float, length: int,
                     lookahead: int = 0) -> np.ndarray:
    """The window of every frame, ending `lookahead` keyframes after it: values (K, N, C) at t_s (K,) ->
    (K, length, N, C).

    Window k samples the times t_k + (lookahead - (length - 1 - i)) / rate_hz, i = 0..length-1, linearly
    between the frames around each time and never from a frame after t_k + lookahead / rate_hz; times
    before t_0 take frame 0, times after the last frame take the last (the ends repeated). At the
    model's rate these are frames k+lookahead-length+1 .. k+lookahead exactly.
    """
    t = np.asarray(t_s, dtype=float)
    values = np.asarray(values)
    if t.ndim != 1 or len(t) != len(values):
        raise ValueError(f"keyframe_windows: {len(values)} frames but t_s of shape {t.shape}")
    if len(t) > 1 and not np.all(np.diff(t) > 0):
        raise ValueError("keyframe_windows: t_s must be strictly increasing")
    end = t + lookahead / rate_hz  # (K,) the window's last time
    last = np.maximum(np.searchsorted(t, end + RUN_TOLERANCE, side="right") - 1, np.arange(len(t)))[:, None]
    tau = end[:, None] - (length - 1 - np.arange(length))[None, :] / rate_hz  # (K, length)
    left = np.minimum(np.clip(np.searchsorted(t, tau, side="right") - 1, 0, None), last)
    right = np.minimum(left + 1, last)
    span = t[right] - t[left]
    w = np.clip((tau - t[left]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    w = np.where(span > 0, w, 0.0)
    w = np.where(w < 1e-6, 0.0, np.where(w > 1.0 - 1e-6, 1.0, w))  # on a frame (rounding of t): take it
    w = w[:, :, None, None]
    out = (1.0 - w) * values[left] + w * values[right]
    return out.astype(values.dtype, copy=False)


def centred_frames(joints: np.ndarray) -> np.ndarray:
    """Every skeleton (..., 7, 3) minus its own right foot (the centring of the paper's map N)."""
    joints = np.asarray(joints, dtype=float)
    return joints - joints[..., CENTRE_JOINT:CENTRE_JOINT + 1, :]


def rotate_vertical(points: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """Points (B, ..., 3) rotated about the z axis by a per-sample angle (B,) -> (B, ..., 3)."""
    angle = np.asarray(angle_rad, dtype=float).reshape((-1,) + (1,) * (points.ndim - 2))
    c, s = np.cos(angle), np.sin(angle)
    x, y = points[..., 0], points[..., 1]
    return np.stack([c * x - s * y, s * x + c * y, points[..., 2]], axis=-1).astype(points.dtype, copy=False)


def to_network_input(windows: np.ndarray, normalisation: Normalisation) -> np.ndarray:
    """Centred windows (B, T, N, C) -> scaled float32 network input (B, C, N, T)."""
    scaled = (np.asarray(windows, dtype=np.float32) - np.float32(normalisation.c_min)) / np.float32(normalisation.scale)
    return np.ascontiguousarray(scaled.transpose(0, 3, 2, 1))


def scale_of(frames: np.ndarray, angles_rad: Sequence[float] = (0.0,)) -> Normalisation:
    """c_min, c_max over every coordinate of frames (F, N, 3) rotated by each angle (paper eq. n-map)."""
    frames = np.asarray(frames, dtype=float)
    lo, hi = [float(frames[..., 2].min())], [float(frames[..., 2].max())]
    for angle in angles_rad:
        c, s = np.cos(angle), np.sin(angle)
        for coordinate in (c * frames[..., 0] - s * frames[..., 1], s * frames[..., 0] + c * frames[..., 1]):
            lo.append(float(coordinate.min()))
            hi.append(float(coordinate.max()))
    return Normalisation(min(lo), max(hi))


def imu_rates(streams: Sequence[ImuStream], t_s: np.ndarray, clock_offset_s: float = 0.0,
              rate_hz: float = 30.0) -> np.ndarray:
    """Pre-integrated angular velocity of every IMU over each keyframe interval: (K, 4, 3) rad/s.

    Each sensor's orientation is integrated from its gyro (R_{i+1} = R_i Exp(w_i dt_i), the simulator's
    convention) and slerped at the keyframe times on the IMU clock (t_imu = t_camera - clock_offset_s);
    row k is Log(R(t_{k-1})^T R(t_k)) / (t_k - t_{k-1}) in the sensor frame, with t_{-1} = t_0 - 1 / rate_hz.
    Times outside the IMU's span are clamped to it. Nodes follow records.IMU_SENSORS; ValueError when
    one is missing.
    """
    from scipy.spatial.transform import Rotation, Slerp

    by_name = {s.sensor: s for s in streams}
    missing = [name for name in IMU_SENSORS if name not in by_name]
    if missing:
        raise ValueError(f"imu_rates: needs IMUs {', '.join(IMU_SENSORS)}; missing {', '.join(missing)}")
    t = np.asarray(t_s, dtype=float)
    times = np.concatenate([[t[0] - 1.0 / rate_hz], t]) - clock_offset_s
    out = np.zeros((len(t), len(IMU_SENSORS), 3))
    for n, name in enumerate(IMU_SENSORS):
        stream = by_name[name]
        t_imu, gyro = np.asarray(stream.t_s, dtype=float), np.asarray(stream.gyro_rad_s, dtype=float)
        steps = Rotation.from_rotvec(gyro[:-1] * np.diff(t_imu)[:, None]).as_matrix()
        R = np.empty((len(t_imu), 3, 3))
        R[0] = np.eye(3)
        for i, step in enumerate(steps):
            R[i + 1] = R[i] @ step
        at = Slerp(t_imu, Rotation.from_matrix(R))(np.clip(times, t_imu[0], t_imu[-1])).as_matrix()
        relative = np.swapaxes(at[:-1], -1, -2) @ at[1:]
        out[:, n] = Rotation.from_matrix(relative).as_rotvec() / np.diff(times)[:, None]
    return out


# --------------------------------------------------------------------------------------------------
# network


@dataclass(frozen=True)
class NetworkSpec:
    """The shape of an ST-GCN: what `build_network` needs besides the weights."""

    partitions: np.ndarray
    """(3, N, N) unnormalised A_j."""
    alpha: float
    in_channels: int
    channels: tuple[int, ...]
    temporal_kernel: int
    window: int
    lookahead: int = 0
    """Keyframes the window runs past the keyframe it labels (0: online, the window ends at it)."""

    def __post_init__(self):
        remaining = self.window - len(self.channels) * (self.temporal_kernel - 1)
        if remaining < 1:
            raise ValueError(f"a window of {self.window} keyframes is too short for {len(self.channels)} unpadded "
                             f"temporal convolutions of kernel {self.temporal_kernel}")
        if not 0 <= self.lookahead < self.window:
            raise ValueError(f"lookahead {self.lookahead} must lie in [0, {self.window - 1}] (the window's keyframes)")

    @property
    def n_nodes(self) -> int:
        return self.partitions.shape[-1]

    def header(self) -> dict:
        return {"alpha": self.alpha, "in_channels": self.in_channels, "channels": list(self.channels),
                "temporal_kernel": self.temporal_kernel, "window": self.window, "lookahead": self.lookahead}


@functools.lru_cache(maxsize=None)
def _network_class():
    """The torch module classes, defined on first use so that importing this module does not import torch."""
    import torch
    from torch import nn

    class SpatioTemporalLayer(nn.Module):
        """sum_j (A_j o M_j) F W_j, BN, ReLU, unpadded temporal conv (kernel G), BN, ReLU.

        (B, C_in, N, T) -> (B, C_out, N, T - G + 1).
        """

        def __init__(self, in_channels: int, out_channels: int, n_partitions: int, n_nodes: int, kernel: int):
            super().__init__()
            self.out_channels, self.n_partitions = out_channels, n_partitions
            self.spatial = nn.Conv2d(in_channels, n_partitions * out_channels, kernel_size=1)  # W_j, all j at once
            self.edge_mask = nn.Parameter(torch.ones(n_partitions, n_nodes, n_nodes))  # M_j
            self.spatial_norm = nn.BatchNorm2d(out_channels)
            self.temporal = nn.Conv2d(out_channels, out_channels, kernel_size=(1, kernel))
            self.temporal_norm = nn.BatchNorm2d(out_channels)
            self.kernel = kernel

        def forward(self, x: "torch.Tensor", adjacency: "torch.Tensor") -> "torch.Tensor":
            b, _, n, t = x.shape
            h = self.spatial(x).view(b, self.n_partitions, self.out_channels, n, t)
            h = torch.einsum("bkcmt,kim->bcit", h, adjacency * self.edge_mask)  # f_out(v_i) = sum_m A^im f(v_m) W
            h = torch.relu(self.spatial_norm(h))
            return torch.relu(self.temporal_norm(self.temporal(h)))

    class StgcnNetwork(nn.Module):
        """ST layers, mean over nodes and the remaining keyframes, fully connected: (B, C, N, T) -> logits (B, 5)."""

        def __init__(self, spec: NetworkSpec, n_classes: int):
            super().__init__()
            adjacency = normalised_partitions(spec.partitions, spec.alpha)
            self.register_buffer("adjacency", torch.as_tensor(adjacency, dtype=torch.float32))
            widths = (spec.in_channels, *spec.channels)
            self.layers = nn.ModuleList(
                SpatioTemporalLayer(a, b, len(adjacency), spec.n_nodes, spec.temporal_kernel)
                for a, b in zip(widths[:-1], widths[1:]))
            self.classifier = nn.Linear(widths[-1], n_classes)

        def forward(self, x: "torch.Tensor") -> "torch.Tensor":
            for layer in self.layers:
                x = layer(x, self.adjacency)
            return self.classifier(x.mean(dim=(2, 3)))

        def sliding(self, x: "torch.Tensor", window: int) -> "torch.Tensor":
            """forward of every `window` consecutive keyframes of one long input (1, C, N, T) in one pass:
            logits (T - window + 1, 5). Each layer works per keyframe or over unpadded keyframe runs, so
            the windows share their keyframes' work; the same function as forward on each window."""
            for layer in self.layers:
                x = layer(x, self.adjacency)
            remaining = window - sum(layer.kernel - 1 for layer in self.layers)  # keyframes left of a window
            features = torch.nn.functional.avg_pool1d(x.mean(dim=2), remaining, stride=1)  # (1, C, positions)
            return self.classifier(features[0].T)

    return StgcnNetwork


def build_network(spec: NetworkSpec, n_classes: int = N_CLASSES) -> "torch.nn.Module":
    """A freshly initialised ST-GCN (torch's default initialisation, from torch's current seed)."""
    return _network_class()(spec, n_classes)


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """torch's intra-op thread count set to `threads` (None: unchanged) inside the block."""
    import torch

    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextlib.contextmanager
def _deterministic(seed: int) -> Iterator[None]:
    import torch

    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    torch.manual_seed(seed)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before)


def weight_shapes(spec: NetworkSpec, n_classes: int = N_CLASSES) -> dict[str, tuple[int, ...]]:
    """The name and shape of every entry of the network's state_dict (what build_network's module holds)."""
    k, n, g = len(spec.partitions), spec.n_nodes, spec.temporal_kernel
    shapes: dict[str, tuple[int, ...]] = {"adjacency": (k, n, n)}
    widths = (spec.in_channels, *spec.channels)
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        shapes.update({f"layers.{i}.edge_mask": (k, n, n), f"layers.{i}.spatial.weight": (k * b, a, 1, 1),
                       f"layers.{i}.spatial.bias": (k * b,), f"layers.{i}.temporal.weight": (b, b, 1, g),
                       f"layers.{i}.temporal.bias": (b,)})
        for norm in ("spatial_norm", "temporal_norm"):
            shapes.update({f"layers.{i}.{norm}.{name}": (b,) for name in _NORM_ARRAYS})
            shapes[f"layers.{i}.{norm}.num_batches_tracked"] = ()
    shapes.update({"classifier.weight": (n_classes, widths[-1]), "classifier.bias": (n_classes,)})
    return shapes


def torch_network(weights: Mapping[str, np.ndarray], spec: NetworkSpec) -> "torch.nn.Module":
    """The torch module (eval mode) holding `weights` (a state_dict as numpy arrays, weight_shapes(spec))."""
    import torch

    network = build_network(spec)
    network.load_state_dict({name: torch.from_numpy(np.array(value)) for name, value in weights.items()}, strict=True)
    return network.eval()


def state_arrays(network: "torch.nn.Module") -> dict[str, np.ndarray]:
    """A torch module's state_dict as numpy arrays (copies)."""
    return {name: value.detach().cpu().numpy().copy() for name, value in network.state_dict().items()}


def _batch_norm_relu(x: np.ndarray, weights: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    """ReLU of the eval-mode batch norm `name` over the last axis (channels)."""
    scale = weights[f"{name}.weight"] / np.sqrt(weights[f"{name}.running_var"] + _NORM_EPS)
    return np.maximum(x * scale + (weights[f"{name}.bias"] - weights[f"{name}.running_mean"] * scale), 0.0)


_TAPS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _temporal_taps(weight: np.ndarray) -> np.ndarray:
    """The taps (G, C, O), contiguous, of a temporal convolution weight (O, C, 1, G): made once per weight
    array (a few recent ones kept), since the copy costs a quarter of a fixed-lag keyframe's classification."""
    hit = _TAPS.get(id(weight))
    if hit is None or hit[0] is not weight:
        if len(_TAPS) >= 16:
            _TAPS.clear()
        hit = _TAPS[id(weight)] = (weight, np.ascontiguousarray(weight[:, :, 0, :].transpose(2, 1, 0)))
    return hit[1]


def _features(weights: Mapping[str, np.ndarray], spec: NetworkSpec, x: np.ndarray) -> np.ndarray:
    """The ST layers of the torch module (SpatioTemporalLayer) in numpy, channels last:
    (B, N, T, C_in) -> (B, N, T - layers (G - 1), C_out)."""
    n_partitions = len(spec.partitions)
    for i in range(len(spec.channels)):
        layer = f"layers.{i}"
        w = weights[f"{layer}.spatial.weight"][:, :, 0, 0]  # (K C, C_in): W_j of every partition j
        b, n, t, _ = x.shape
        h = (x @ w.T + weights[f"{layer}.spatial.bias"]).reshape(b, n, t, n_partitions, -1)
        mixing = weights["adjacency"] * weights[f"{layer}.edge_mask"]  # (K, i, m): A_j o M_j
        h = _batch_norm_relu(np.einsum("bmtkc,kim->bitc", h, mixing, optimize=True), weights, f"{layer}.spatial_norm")
        # the unpadded temporal convolution: one product per kernel tap, each on contiguous keyframe runs
        kernel = _temporal_taps(weights[f"{layer}.temporal.weight"])  # (G, C, O)
        out_t = t - spec.temporal_kernel + 1
        conv = h[:, :, :out_t] @ kernel[0]
        for g in range(1, spec.temporal_kernel):
            conv += h[:, :, g:g + out_t] @ kernel[g]
        x = _batch_norm_relu(conv + weights[f"{layer}.temporal.bias"], weights, f"{layer}.temporal_norm")
    return x


def _classify_features(weights: Mapping[str, np.ndarray], features: np.ndarray) -> np.ndarray:
    return features @ weights["classifier.weight"].T + weights["classifier.bias"]


def predict_logits(weights: Mapping[str, np.ndarray], spec: NetworkSpec, inputs: np.ndarray,
                   batch: int = _INFERENCE_BATCH) -> np.ndarray:
    """Logits (B, 5) of network inputs (B, C, N, T = spec.window): the torch module's forward (eval mode)
    in numpy float32, in chunks of `batch` windows. No torch import: it costs more than the inference."""
    out = [np.zeros((0, N_CLASSES), np.float32)]
    for start in range(0, len(inputs), batch):
        x = np.ascontiguousarray(inputs[start:start + batch].transpose(0, 2, 3, 1), dtype=np.float32)
        out.append(_classify_features(weights, _features(weights, spec, x).mean(axis=(1, 2))))
    return np.concatenate(out)


def sliding_logits(weights: Mapping[str, np.ndarray], spec: NetworkSpec, inputs: np.ndarray,
                   batch: int = _SLIDING_BATCH) -> np.ndarray:
    """Logits (T - window + 1, 5) of every spec.window consecutive keyframes of one input (1, C, N, T), in
    chunks of `batch` windows. Each layer works per keyframe or over unpadded keyframe runs, so the
    windows share their keyframes' work; the same function as predict_logits on each window."""
    window = spec.window
    remaining = window - len(spec.channels) * (spec.temporal_kernel - 1)  # keyframes left of a window
    positions = inputs.shape[-1] - window + 1
    out = [np.zeros((0, N_CLASSES), np.float32)]
    for start in range(0, positions, batch):
        chunk = inputs[0, ..., start:min(start + batch, positions) + window - 1]
        x = np.ascontiguousarray(chunk.transpose(1, 2, 0)[None], dtype=np.float32)
        per_keyframe = _features(weights, spec, x)[0].mean(axis=0)  # (T', C)
        pooled = np.lib.stride_tricks.sliding_window_view(per_keyframe, remaining, axis=0).mean(axis=-1)
        out.append(_classify_features(weights, pooled))
    return np.concatenate(out)


@dataclass(frozen=True)
class WindowSet:
    """Labelled training or test windows (not yet rotated or scaled)."""

    windows: np.ndarray
    """(M, T, N, C) float32: centred joints (or IMU rates) of the window of each labelled keyframe."""
    labels: np.ndarray
    """(M,) int64 activity code of the labelled keyframe."""
    groups: np.ndarray
    """(M,) int index of the sequence each window comes from."""
    change_distance: np.ndarray
    """(M,) keyframes between the labelled keyframe and the nearest activity change of its sequence."""
    lookahead: int = 0
    """The windows end this many keyframes after the keyframe they label (keyframe_windows)."""

    def __len__(self) -> int:
        return len(self.labels)

    def counts(self) -> dict[str, int]:
        return {name: int(np.sum(self.labels == code)) for code, name in enumerate(ACTIVITIES)}


def change_distance(activity: np.ndarray) -> np.ndarray:
    """(K,) keyframes from each keyframe to the nearest label change (a k with activity[k] != activity[k-1])."""
    activity = np.asarray(activity)
    changes = np.flatnonzero(activity[1:] != activity[:-1]) + 1
    k = np.arange(len(activity))
    if len(changes) == 0:
        return np.full(len(activity), len(activity), np.int64)
    index = np.searchsorted(changes, k)
    before = changes[np.clip(index - 1, 0, len(changes) - 1)]
    after = changes[np.clip(index, 0, len(changes) - 1)]
    return np.minimum(np.abs(k - before), np.abs(k - after)).astype(np.int64)


def _concat(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], shape: tuple[int, ...], lookahead: int
            ) -> WindowSet:
    if not parts:
        empty = np.zeros(0, np.int64)
        return WindowSet(np.zeros((0, *shape), np.float32), empty, empty, empty, lookahead)
    return WindowSet(np.concatenate([w for w, _, _ in parts]).astype(np.float32),
                     np.concatenate([y for _, y, _ in parts]),
                     np.concatenate([np.full(len(y), i) for i, (_, y, _) in enumerate(parts)]),
                     np.concatenate([d for _, _, d in parts]), lookahead)


def joint_window_set(sequences: Sequence["KeyframeSequence"], rate_hz: float, window: int,
                     lookahead: int = 0) -> WindowSet:
    """Windows of every complete, labelled keyframe of `sequences` (missing joints filled as `classify` does)."""
    parts = []
    for seq in sequences:
        joints, seen = fill_missing(seq.joints_world_m)
        if not seen.all():
            log.warning("stgcn: %s lacks joints %s entirely; skipped", seq.source, np.flatnonzero(~seen).tolist())
            continue
        keep = seq.valid & (seq.activity >= 0)
        windows = keyframe_windows(centred_frames(joints).astype(np.float32), seq.t_s, rate_hz, window, lookahead)
        parts.append((windows[keep], np.asarray(seq.activity, dtype=np.int64)[keep],
                      change_distance(seq.activity)[keep]))
    return _concat(parts, (window, N_JOINTS, 3), lookahead)


def _weighted_draw(rng: np.random.Generator, log_weight: np.ndarray, n: int) -> np.ndarray:
    """n indices drawn without replacement, each with probability proportional to exp(log_weight) at every
    draw (Gumbel top-k), in a random order."""
    keys = log_weight + rng.gumbel(size=len(log_weight))
    chosen = np.argpartition(-keys, n - 1)[:n] if n < len(keys) else np.arange(len(keys))
    return rng.permutation(chosen)


def fit_network(data: WindowSet, spec: NetworkSpec, normalisation: Normalisation, config: "StgcnTrainingConfig",
                angles_rad: Sequence[float] = (0.0,), samples: np.ndarray | None = None,
                progress: bool = False, desc: str = "stgcn") -> tuple["torch.nn.Module", list[float]]:
    """Train an ST-GCN on (window, rotation) samples of `data`; returns (network in eval mode, loss per epoch).

    `samples` (S, 2) int: the (window index, angle index) pairs to draw from; default every window with
    every angle of `angles_rad`. Each epoch draws min(config.samples_per_epoch, S) of them without
    replacement (numpy, seeded by config.seed; a window within config.transition_frames of an activity
    change config.transition_weight times as likely), rotates each window about the vertical by its angle,
    scales it with `normalisation` and takes AdamW steps on the cross entropy in batches of
    config.batch_size, the learning rate cosine-annealed from config.lr to zero. torch is seeded with
    config.seed, in deterministic mode and on config.threads threads.
    """
    from tqdm import tqdm

    torch = import_torch("training the ST-GCN")

    from pipeline.core.errors import ConfigError

    for name in ("epochs", "samples_per_epoch", "batch_size", "transition_weight", "lr"):
        if not getattr(config, name) > 0:
            raise ConfigError(None, f"learning.stgcn.{name} must be positive, found {getattr(config, name)}")
    angles = np.asarray(angles_rad, dtype=float)
    if samples is None:
        samples = np.stack(np.meshgrid(np.arange(len(data)), np.arange(len(angles)), indexing="ij"), -1).reshape(-1, 2)
    if len(samples) == 0:
        raise ValueError("fit_network: no training samples")
    per_epoch = min(config.samples_per_epoch, len(samples))
    steps_per_epoch = -(-per_epoch // config.batch_size)
    rng = np.random.default_rng(config.seed)
    near = data.change_distance[samples[:, 0]] <= config.transition_frames
    log_weight = np.where(near, np.log(config.transition_weight), 0.0)
    losses = []
    with torch_threads(config.threads), _deterministic(config.seed):
        network = build_network(spec)
        optimiser = torch.optim.AdamW(network.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=max(config.epochs * steps_per_epoch, 1))
        network.train()
        with tqdm(total=config.epochs * steps_per_epoch, desc=desc, unit="batch", disable=not progress) as bar:
            for epoch in range(config.epochs):
                drawn = samples[_weighted_draw(rng, log_weight, per_epoch)]
                total = 0.0
                for start in range(0, per_epoch, config.batch_size):
                    index, angle = drawn[start:start + config.batch_size].T
                    windows = data.windows[index]
                    if np.any(angles[angle] != 0.0):
                        windows = rotate_vertical(windows, angles[angle])
                    x = torch.from_numpy(to_network_input(windows, normalisation))
                    y = torch.from_numpy(data.labels[index])
                    loss = torch.nn.functional.cross_entropy(network(x), y)
                    optimiser.zero_grad()
                    loss.backward()
                    optimiser.step()
                    schedule.step()
                    value = float(loss.detach())
                    total += value * len(index)
                    bar.update()
                    bar.set_postfix(epoch=epoch + 1, loss=f"{value:.4f}")
                losses.append(total / per_epoch)
                log.debug("%s: epoch %d loss %.5f", desc, epoch + 1, losses[-1])
    network.eval()
    return network, losses


# --------------------------------------------------------------------------------------------------
# the classifiers


@dataclass(frozen=True, eq=False)
class _StgcnModel:
    weights: Mapping[str, np.ndarray]
    """The trained network's state_dict as numpy arrays (float32; weight_shapes(spec))."""
    spec: NetworkSpec
    normalisation: Normalisation
    """c_min, c_max of the inputs (paper eq. n-map)."""
    rate_hz: float
    """The keyframe clock the windows are taken on."""
    config_hash: str
    """Hash of the training config that made it."""

    kind = KIND
    inputs = "joints"

    def predict_windows(self, windows: np.ndarray, angles_rad: np.ndarray | None = None) -> np.ndarray:
        """Codes (B,) of unscaled windows (B, T, N, C), each first rotated about the vertical by angles_rad (B,)."""
        if angles_rad is not None:
            windows = rotate_vertical(np.asarray(windows, dtype=np.float32), angles_rad)
        return predict_logits(self.weights, self.spec, to_network_input(windows, self.normalisation)).argmax(axis=1)

    def predict_keyframes(self, values: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """Codes (K,) of the window of every keyframe (ending spec.lookahead keyframes after it) of unscaled
        values (K, N, C) at t_s (K,).

        Where the keyframes keep the model's clock, the windows (keyframe_windows) are runs of keyframes
        (the first repeated before the start, the last after the end), within RUN_TOLERANCE of
        microsecond timestamp rounding: the network then runs once over the whole sequence
        (sliding_logits), a third of the work of window by window on the shipped model. Otherwise
        (dropped frames, another rate) window by window.
        """
        length, ahead = self.spec.window, self.spec.lookahead
        windows = keyframe_windows(values, t_s, self.rate_hz, length, ahead)
        padded = np.concatenate([np.repeat(values[:1], length - 1, axis=0), values,
                                 np.repeat(values[-1:], ahead, axis=0)])
        runs = np.lib.stride_tricks.sliding_window_view(padded, length, axis=0)[ahead:]  # (K, N, C, length)
        if len(values) and np.allclose(runs.transpose(0, 3, 1, 2), windows, rtol=0.0, atol=RUN_TOLERANCE):
            inputs = to_network_input(padded[None], self.normalisation)
            return sliding_logits(self.weights, self.spec, inputs)[ahead:].argmax(axis=1)
        return self.predict_windows(windows)

    def save(self, path: str | Path) -> Path:
        """Write NAME.npz (header, partitions, c_min, c_max, the weights) and NAME.pt (the same state_dict
        for torch, load_torch_network)."""
        torch = import_torch(f"writing {state_dict_path(path).name}")

        arrays = {"partitions": self.spec.partitions, "c_min": np.float64(self.normalisation.c_min),
                  "c_max": np.float64(self.normalisation.c_max),
                  **{WEIGHTS_PREFIX + name: value for name, value in self.weights.items()}}
        state = {name: torch.from_numpy(np.array(value)) for name, value in self.weights.items()}
        return save_torch_artifact(path, self.kind, VERSION, self.config_hash, state, arrays,
                                   activities=list(ACTIVITIES), inputs=self.inputs, rate_hz=self.rate_hz,
                                   **self.spec.header())

    @classmethod
    def _expected_partitions(cls) -> np.ndarray:
        return skeleton_partitions()

    @classmethod
    def load(cls, path: str | Path):
        """Read the .npz written by `save` (numpy only: the .pt is not needed); ArtifactError naming the
        file on any mismatch."""
        artifact = load_artifact(path, cls.kind, VERSION)
        if tuple(artifact.header.get("activities", ())) != ACTIVITIES:
            raise ArtifactError(artifact.path, f"activities {artifact.header.get('activities')}; expected "
                                               f"{list(ACTIVITIES)}")
        if artifact.header.get("inputs") != cls.inputs:
            raise ArtifactError(artifact.path, f"a classifier of {artifact.header.get('inputs')!r}; expected "
                                               f"{cls.inputs!r}")
        partitions = artifact["partitions"]
        if not np.array_equal(partitions, cls._expected_partitions()):
            raise ArtifactError(artifact.path, "its graph partitions differ from this koopgait's graph")
        try:
            spec = NetworkSpec(partitions, artifact.field("alpha", float), artifact.field("in_channels", int),
                               tuple(artifact.field("channels", list)), artifact.field("temporal_kernel", int),
                               artifact.field("window", int), int(artifact.header.get("lookahead", 0)))
        except (ValueError, TypeError) as exc:
            raise ArtifactError(artifact.path, f"its network shape does not hold ({exc})") from None
        weights = {name[len(WEIGHTS_PREFIX):]: value for name, value in artifact.arrays.items()
                   if name.startswith(WEIGHTS_PREFIX)}
        expected = weight_shapes(spec)
        wrong = sorted(set(expected) ^ set(weights)) or [name for name in expected
                                                          if weights[name].shape != expected[name]]
        if wrong:
            raise ArtifactError(artifact.path, f"weights do not fit the network in the header ({wrong[0]}: "
                                               f"{tuple(weights[wrong[0]].shape) if wrong[0] in weights else 'missing'}"
                                               f", expected {expected.get(wrong[0], 'none')})")
        if not np.allclose(weights["adjacency"], normalised_partitions(partitions, spec.alpha), atol=1e-6):
            raise ArtifactError(artifact.path, "its adjacency differs from its header's partitions")
        normalisation = Normalisation(float(artifact["c_min"]), float(artifact["c_max"]))
        return cls(weights, spec, normalisation, artifact.field("rate_hz", float), artifact.field("config_hash", str))

    @classmethod
    def load_torch_network(cls, path: str | Path) -> "torch.nn.Module":
        """The torch module (eval mode) of the artifact `path`, from its .pt state_dict, loaded with
        weights_only=True; ArtifactError if it is not the network of the .npz beside it."""
        model = cls.load(path)
        artifact, state = load_torch_artifact(path, cls.kind, VERSION)
        weights = state_dict_path(artifact.path)
        if state.keys() != model.weights.keys() or not all(
                np.array_equal(state[name].numpy(), model.weights[name]) for name in state):
            raise ArtifactError(weights, f"its weights are not those of {artifact.path.name}")
        return torch_network(model.weights, model.spec)


class ActivityClassifierModel(_StgcnModel):
    """The skeleton ST-GCN behind the ActivityClassifier protocol (fusion.prior, learning.koopman)."""

    def classify(self, joints: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """(K,) int activity codes for joints (K, 7, 3) at t_s (K,), one window per keyframe (predict_keyframes).

        Code k depends on keyframes 0..k + spec.lookahead only. Missing joints hold their last value (the
        first value before it is seen); if a joint is never seen, every code is -1 (unknown).
        """
        joints = np.asarray(joints, dtype=float)
        if joints.ndim != 3 or joints.shape[1:] != (N_JOINTS, 3):
            raise ValueError(f"classify: joints must be (K, {N_JOINTS}, 3), found {joints.shape}")
        if len(joints) == 0:
            return np.zeros(0, np.int64)
        values = _network_frames(joints)
        if values is None:
            log.warning("stgcn: a joint is missing in every keyframe; activities unknown")
            return np.full(len(joints), -1, np.int64)
        return self.predict_keyframes(values, t_s)

    def classify_last(self, joints: np.ndarray, t_s: np.ndarray) -> int:
        """classify(joints, t_s)[-1] from the last keyframe's window alone (a fixed-lag window needs no more)."""
        joints = np.asarray(joints, dtype=float)
        if joints.ndim != 3 or joints.shape[1:] != (N_JOINTS, 3) or len(joints) == 0:
            raise ValueError(f"classify_last: joints must be (K >= 1, {N_JOINTS}, 3), found {joints.shape}")
        values = _network_frames(joints)
        if values is None:
            return -1
        return int(self.predict_windows(keyframe_windows(values, t_s, self.rate_hz, self.spec.window,
                                                         self.spec.lookahead)[-1:])[0])


def _network_frames(joints: np.ndarray) -> np.ndarray | None:
    """Joints (K, 7, 3) as the network's frames: missing ones held (fill_missing), centred, float32; None
    where a joint is never seen."""
    filled, seen = fill_missing(joints)
    return centred_frames(filled).astype(np.float32) if seen.all() else None


class ImuActivityModel(_StgcnModel):
    """The IMU-only ST-GCN baseline: activities from the four leg IMUs' pre-integrated angular velocity."""

    kind = IMU_KIND
    inputs = "imu_rates"

    @classmethod
    def _expected_partitions(cls) -> np.ndarray:
        return imu_partitions()

    def classify(self, streams: Sequence[ImuStream], t_s: np.ndarray, clock_offset_s: float = 0.0) -> np.ndarray:
        """(K,) int activity codes at keyframe times t_s (K,) (camera clock) from the IMU streams."""
        rates = imu_rates(streams, t_s, clock_offset_s, self.rate_hz).astype(np.float32)
        return self.predict_keyframes(rates, t_s)


# --------------------------------------------------------------------------------------------------
# fitting and scoring


def fit_activity_classifier(data: WindowSet, config: "StgcnTrainingConfig", rate_hz: float, config_hash: str,
                            samples: np.ndarray | None = None, progress: bool = False) -> ActivityClassifierModel:
    """The skeleton ST-GCN from centred joint windows, with the rotation augmentation of `config`.

    c_min, c_max span every coordinate of the training windows' last frames under every rotation.
    `samples` (S, 2) restricts training to those (window, rotation) pairs (the paper's random split).
    """
    angles = rotation_angles(config.rotations, config.rotation_step_deg)
    used = np.unique(samples[:, 0]) if samples is not None else slice(None)
    normalisation = scale_of(data.windows[used, -1], angles)
    spec = NetworkSpec(skeleton_partitions(), config.alpha, 3, tuple(config.channels), config.temporal_kernel,
                       config.window, data.lookahead)
    network, losses = fit_network(data, spec, normalisation, config, angles, samples, progress, "stgcn")
    log.info("stgcn: %d windows x %d rotations, final loss %.4f", len(data), len(angles), losses[-1])
    return ActivityClassifierModel(state_arrays(network), spec, normalisation, float(rate_hz), config_hash)


def fit_imu_classifier(data: WindowSet, config: "StgcnTrainingConfig", rate_hz: float, config_hash: str,
                       progress: bool = False) -> ImuActivityModel:
    """The IMU-only baseline from IMU-rate windows (M, T, 4, 3); no rotation copies (sensor frames)."""
    values = data.windows[:, -1]
    normalisation = Normalisation(float(values.min()), float(values.max()))
    spec = NetworkSpec(imu_partitions(), config.alpha, 3, tuple(config.channels), config.temporal_kernel,
                       config.window, data.lookahead)
    network, losses = fit_network(data, spec, normalisation, config, (0.0,), None, progress, "stgcn imu")
    log.info("stgcn imu: %d windows, final loss %.4f", len(data), losses[-1])
    return ImuActivityModel(state_arrays(network), spec, normalisation, float(rate_hz), config_hash)


def imu_window_set(cases: Sequence[tuple["KeyframeSequence", Sequence[ImuStream], float]], rate_hz: float,
                   window: int, lookahead: int = 0) -> WindowSet:
    """Windows of IMU rates (M, T, 4, 3) at every labelled keyframe of (keyframes, streams, clock offset) cases."""
    parts = []
    for seq, streams, offset in cases:
        rates = imu_rates(streams, seq.t_s, offset, rate_hz).astype(np.float32)
        keep = np.asarray(seq.activity) >= 0
        parts.append((keyframe_windows(rates, seq.t_s, rate_hz, window, lookahead)[keep],
                      np.asarray(seq.activity, dtype=np.int64)[keep], change_distance(seq.activity)[keep]))
    return _concat(parts, (window, len(IMU_SENSORS), 3), lookahead)


def classifier_report(truth: np.ndarray, predicted: np.ndarray) -> ClassifierReport:
    """Per-frame accuracy and the (5, 5) confusion (rows true, columns predicted) where both are known."""
    truth, predicted = np.asarray(truth, dtype=np.int64), np.asarray(predicted, dtype=np.int64)
    known = (truth >= 0) & (predicted >= 0)
    confusion = np.zeros((N_CLASSES, N_CLASSES), np.int64)
    np.add.at(confusion, (truth[known], predicted[known]), 1)
    frames = int(confusion.sum())
    return ClassifierReport(float(np.trace(confusion) / frames) if frames else float("nan"), confusion, frames)


def format_confusion(confusion: np.ndarray) -> str:
    """The confusion matrix as a plain-text table (rows true activity, columns predicted)."""
    width = max(len(a) for a in ACTIVITIES) + 1
    corner = "true \\ predicted"
    lines = [f"{corner:<{width + 4}}" + "".join(f"{a:>{width}}" for a in ACTIVITIES)]
    for name, row in zip(ACTIVITIES, np.asarray(confusion)):
        lines.append(f"{name:<{width + 4}}" + "".join(f"{int(v):>{width}}" for v in row))
    return "\n".join(lines)
