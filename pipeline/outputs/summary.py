"""A loaded recording, summarised in text and in one overview figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.core.records import ACTIVITIES, Recording
from pipeline.core.skeleton import JOINTS, LINKS


def describe(rec: Recording, decoded: bool = False) -> str:
    """A few lines a user reads to check a recording before processing it (`decoded`: every depth frame was
    decoded, not only its header checked)."""
    m = rec.meta
    lines = [f"recording {m.id}: test {m.test}, participant {m.participant}"]
    if rec.n_frames:
        t = rec.depth_t_s
        rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 else float("nan")
        i = m.depth_intrinsics
        lines.append(f"  depth: {rec.n_frames} frames, {t[-1] - t[0]:.2f} s at {rate:.1f} Hz, "
                     f"{i.width_px}x{i.height_px}, fx {i.fx_px:.1f} px"
                     + (f"; every frame {'decoded' if decoded else 'header checked'}" if rec.depth_files else ""))
    if rec.keypoints is not None:
        seen = np.mean(rec.keypoints.confidence > 0, axis=0)
        lines.append("  keypoints: detected " + ", ".join(f"{j} {100 * s:.0f}%" for j, s in zip(JOINTS, seen)))
    else:
        lines.append("  keypoints: none")
    for s in rec.imu:
        rate = (len(s.t_s) - 1) / (s.t_s[-1] - s.t_s[0])
        lines.append(f"  imu {s.sensor}: {len(s.t_s)} samples at {rate:.1f} Hz")
    if not rec.imu:
        lines.append("  imu: none")
    if rec.truth is not None:
        tr = rec.truth.joints
        acts = [ACTIVITIES[a] for a in np.unique(tr.activity) if a >= 0]
        lines.append(f"  truth: {len(tr.t_s)} samples, activities: {', '.join(acts) or 'unlabelled'}"
                     + (f", {len(rec.truth.events.t_s)} gait events" if rec.truth.events is not None else ""))
    return "\n".join(lines)


def overview_figure(rec: Recording, path: str | Path) -> None:
    """A depth frame with the keypoints drawn on it, and (with truth) the joints' paths seen from above
    and the sternum's distance from the camera over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3 if rec.truth is not None else 1, figsize=(16, 4.5), squeeze=False)
    ax = axes[0, 0]
    if rec.n_frames:
        i = rec.n_frames // 3
        depth = rec.depth_m(i)
        image = ax.imshow(np.where(depth > 0, depth, np.nan), cmap="turbo", vmin=0.0)
        fig.colorbar(image, ax=ax, label="depth (m), white = invalid", shrink=0.8)
        drawn = rec.keypoints is not None and rec.meta.keypoints_in == "depth"  # colour pixels: registered in the run
        if drawn:
            uv = rec.keypoints.uv_px[i]
            for a, b in LINKS:
                ax.plot(uv[[a, b], 0], uv[[a, b], 1], "w-", lw=1.5)
            ax.plot(uv[:, 0], uv[:, 1], "wo", ms=3)
        ax.set_title(f"depth frame {i} (t = {rec.depth_t_s[i]:.2f} s)" + (" and keypoints" if drawn else ""))
    ax.set_axis_off()
    if rec.truth is not None:
        truth = rec.truth.joints
        cam = rec.meta.camera_pose.t_world_camera_m
        side = axes[0, 1]
        centre = len(truth.t_s) // 2
        step = max(int(round(0.1 / np.median(np.diff(truth.t_s)))), 1)  # every 0.1 s
        for k in range(centre - 5 * step, centre + 6 * step, step):
            if 0 <= k < len(truth.t_s):
                pose = truth.joints_world_m[k]
                for a, b in LINKS:
                    side.plot(pose[[a, b], 0], pose[[a, b], 2], "r-" if b in (2, 3) else "b-", lw=1)
        side.set_aspect("equal")
        side.set_xlabel("x (m)"), side.set_ylabel("z (m)")
        side.set_title(f"truth, side view every 0.1 s around t = {truth.t_s[centre]:.1f} s (right leg red)")
        dist = axes[0, 2]
        dist.plot(truth.t_s, np.linalg.norm(truth.joints_world_m[:, 0, :2] - cam[:2], axis=-1))
        dist.set_xlabel("t (s)"), dist.set_ylabel("sternum distance from camera (m)")
        dist.set_title("truth, distance")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
