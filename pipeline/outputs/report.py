"""report.html: one self-contained page per recording, every figure embedded as a base64 PNG.

Sections: the outcomes table (estimate, and truth where the recording has it) and each outcome's
definition (outcomes.json's "definitions"), the centroid's depth from the camera over time, side views of
consecutive keyframes (the paper's Fig. 6), the activity timeline, hip and knee flexion with the gait
events, and with truth the form error (centroid-centred, as in pipeline.outputs.evaluate) as a boxplot
per joint. The page holds no script and loads nothing from outside.
"""

from __future__ import annotations

import base64
import html
import io
import logging
import weakref
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np

from pipeline.core.records import ACTIVITIES, CameraPose, GaitEvents, JointTrack, runs
from pipeline.core.skeleton import JOINTS, LINKS

log = logging.getLogger(__name__)

ACTIVITY_COLORS = ("#4c72b0", "#55a868", "#c44e52", "#dd8452", "#8172b3")
"""One color per ACTIVITIES entry; unknown is light grey."""
LINK_COLORS = ("k", "#c44e52", "#c44e52", "k", "#4c72b0", "#4c72b0")
"""Trunk-to-hip links black, right leg red, left leg blue."""
OUTCOME_ORDER = ("gait_speed", "tug_time", "five_times_sit_to_stand_time", "cadence", "step_length",
                 "stride_length", "step_time", "stride_time", "step_width")
SIDE_VIEW_CONSECUTIVE = 4
"""Consecutive keyframes in the side views of a walk (the paper's Fig. 6 shows three)."""
SIDE_VIEW_KEYFRAMES = 10
SIDE_VIEW_SPAN_S = 1.2
SIDE_VIEW_MIN_TRAVEL_M = 0.6
"""Below this pelvis travel over SIDE_VIEW_SPAN_S the body is not walking: the side views show
SIDE_VIEW_KEYFRAMES over that span side by side..."""
SIDE_VIEW_SPREAD_M = 0.5
"""...this far apart."""


@dataclass(frozen=True)
class ReportData:
    """Everything the report shows. Arrays on the estimate's keyframes unless named truth."""

    recording_id: str
    test: str
    method: str
    t_s: np.ndarray
    """(K,)"""
    joints_m: np.ndarray
    """(K, 7, 3) world frame, z up."""
    activity: np.ndarray
    """(K,) codes into ACTIVITIES, -1 unknown."""
    angles_rad: np.ndarray
    """(K, 4) in pipeline.outputs.outcomes.ANGLE_NAMES order."""
    angle_names: tuple[str, ...]
    events: GaitEvents
    outcomes: dict
    camera_pose: CameraPose
    truth: JointTrack | None = None
    truth_outcomes: dict | None = None
    scores: dict | None = None
    """pipeline.outputs.evaluate.evaluate_estimate of the estimate against truth."""


def png_bytes(fig, dpi: int) -> bytes:
    """The figure as PNG bytes; the figure is closed."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    plt.close(fig)
    return buffer.getvalue()


def data_uri(png: bytes) -> str:
    """PNG bytes as a data: URI (base64), to embed in a self-contained page."""
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _depth_figure(data: ReportData, plt):
    fig, ax = plt.subplots(figsize=(10, 3.2))
    with np.errstate(invalid="ignore"):
        depth = data.camera_pose.to_camera(data.joints_m.mean(axis=1))[:, 2]
    ax.plot(data.t_s, depth, lw=1.2, label=data.method)
    if data.truth is not None:
        true = data.camera_pose.to_camera(data.truth.joints_world_m.mean(axis=1))[:, 2]
        ax.plot(data.truth.t_s, true, "k--", lw=0.8, label="truth")
    ax.set_xlabel("t (s)"), ax.set_ylabel("centroid depth (m)")
    ax.set_title("distance of the skeleton's centroid along the camera axis")
    ax.grid(alpha=0.3), ax.legend(loc="best")
    fig.tight_layout()
    return fig


def side_view_keyframes(t_s: np.ndarray, joints_m: np.ndarray, pose: CameraPose,
                        depth_m: float | None = None) -> tuple[np.ndarray, bool]:
    """Keyframes for the side views of joints_m (K, 7, 3), and whether the body travels across them.
    Walking: consecutive keyframes (as the paper's Fig. 6) where the pelvis, walking straight, is farthest
    from the camera (or nearest `depth_m` from it); otherwise (sit-to-stand) keyframes spread over the
    SIDE_VIEW_SPAN_S of the pelvis' largest rise or fall."""
    from pipeline.core.signal import fill_nan

    pelvis = fill_nan(0.5 * (joints_m[:, 1] + joints_m[:, 4]))
    dt = float(np.median(np.diff(t_s)))
    span = min(max(int(round(SIDE_VIEW_SPAN_S / dt)), 1), len(t_s) - 1)
    travel = np.linalg.norm(pelvis[span:, :2] - pelvis[:-span, :2], axis=-1)
    walking = np.flatnonzero(travel > SIDE_VIEW_MIN_TRAVEL_M)
    if len(walking):
        depth = pose.to_camera(pelvis[walking])[:, 2]
        start = int(walking[np.argmax(depth) if depth_m is None else np.argmin(np.abs(depth - depth_m))])
        return np.arange(start, min(start + SIDE_VIEW_CONSECUTIVE, len(t_s))), True
    rise = np.abs(pelvis[span:, 2] - pelvis[:-span, 2])
    start = int(np.argmax(rise))
    return np.unique(np.linspace(start, start + span, SIDE_VIEW_KEYFRAMES).round().astype(int)), False


def side_view_figure(rows, t_keys: np.ndarray, travels: bool, forward_xy: np.ndarray, plt):
    """Side views (the paper's Fig. 6), one row per (name, poses (N, 7, 3)) in `rows`, all at the keyframe
    times t_keys (N,), seen across the walking direction forward_xy (2,); forward is measured in each row
    from that row's mean pelvis (the rows compare the form and its change, not the position)."""
    axis = forward_xy / max(np.linalg.norm(forward_xy), 1e-9)
    spread = 0.0 if travels else SIDE_VIEW_SPREAD_M  # in place (sit-to-stand): side by side
    fig, axes = plt.subplots(len(rows), 1, figsize=(10, 2.8 * len(rows)), squeeze=False, sharex=True)
    for ax, (name, skeletons) in zip(axes[:, 0], rows):
        what = "consecutive keyframes" if travels else "keyframes"
        ax.set_title(f"{name}: side view of {len(t_keys)} {what} (increasing opacity), "
                     f"t = {t_keys[0]:.2f}-{t_keys[-1]:.2f} s (right leg red, left blue)")
        pelvis = 0.5 * (skeletons[:, 1, :2] + skeletons[:, 4, :2])
        if not np.isfinite(pelvis).any():
            ax.text(0.5, 0.5, "no complete skeleton at these keyframes", transform=ax.transAxes, ha="center")
            ax.set_yticks([])
            continue
        origin = np.nanmean(pelvis, axis=0)
        for i, pose in enumerate(skeletons):
            x = (pose[:, :2] - origin) @ axis + i * spread
            for (a, b), color in zip(LINKS, LINK_COLORS):
                ax.plot(x[[a, b]], pose[[a, b], 2], color=color, lw=1.4, alpha=0.35 + 0.65 * i / len(t_keys))
        ax.set_aspect("equal")
        ax.set_ylabel("z (m)")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("forward from the row's mean pelvis (m)" if travels else
                           f"forward (m), keyframes side by side {SIDE_VIEW_SPREAD_M:g} m apart")
    fig.tight_layout()
    return fig


def walking_direction(t_s: np.ndarray, joints_m: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """The body's mean forward direction (2,) in the world's xy plane over the keyframes `keys`."""
    from pipeline.outputs.outcomes import body_forward_xy

    return np.nanmean(body_forward_xy(t_s, joints_m)[keys], axis=0)


def _skeleton_figure(data: ReportData, plt):
    from pipeline.outputs.evaluate import truth_at

    keys, travels = side_view_keyframes(data.t_s, data.joints_m, data.camera_pose)
    rows = [(data.method, data.joints_m[keys])]
    if data.truth is not None:
        rows.append(("truth", truth_at(data.truth, data.t_s[keys])))
    return side_view_figure(rows, data.t_s[keys], travels, walking_direction(data.t_s, data.joints_m, keys), plt)


def _activity_figure(data: ReportData, plt):
    from matplotlib.patches import Patch

    rows = [(data.method, data.t_s, data.activity)]
    if data.truth is not None and data.truth.has_activity:
        rows.append(("truth", data.truth.t_s, data.truth.activity))
    fig, ax = plt.subplots(figsize=(10, 1.6 + 0.4 * len(rows)))
    colors = np.array([*ACTIVITY_COLORS, "#dddddd"])
    for r, (_, t, codes) in enumerate(rows):
        codes = np.asarray(codes).astype(int)
        starts, stops = runs(codes)
        edges = np.concatenate([t, [t[-1] + (t[-1] - t[-2] if len(t) > 1 else 0.0)]])
        spans = [(edges[a], edges[b] - edges[a]) for a, b in zip(starts, stops)]
        ax.broken_barh(spans, (r - 0.4, 0.8), facecolors=colors[codes[starts]])
    ax.set_yticks(range(len(rows)), [name for name, _, _ in rows])
    ax.set_xlabel("t (s)")
    ax.set_title("activity")
    handles = [Patch(color=c, label=a) for a, c in zip(ACTIVITIES, ACTIVITY_COLORS)]
    ax.legend(handles=handles + [Patch(color="#dddddd", label="unknown")], fontsize=7,
              loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    return fig


def _angles_figure(data: ReportData, plt):
    fig, axes = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    degrees = np.rad2deg(data.angles_rad)
    for ax, joint in zip(axes, ("hip", "knee")):
        for side, color in (("r", "#c44e52"), ("l", "#4c72b0")):
            c = data.angle_names.index(f"{side}_{joint}_flexion")
            ax.plot(data.t_s, degrees[:, c], color=color, lw=1.1, label=f"{'right' if side == 'r' else 'left'}")
            strikes = data.events.t_s[(data.events.foot == side) & (data.events.kind == "heel_strike")]
            ax.plot(strikes, np.interp(strikes, data.t_s, degrees[:, c]), "v", color=color, ms=4)
        ax.set_ylabel(f"{joint} flexion (deg)")
        ax.grid(alpha=0.3), ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title("sagittal joint angles (triangles: heel strikes)")
    axes[1].set_xlabel("t (s)")
    fig.tight_layout()
    return fig


def _form_error_figure(data: ReportData, plt):
    from pipeline.outputs.evaluate import form_errors

    error_cm = 100 * form_errors(data.t_s, data.joints_m, data.truth)
    seen = np.all(np.isfinite(error_cm), axis=1)
    error_cm = error_cm[seen]
    fig, ax = plt.subplots(figsize=(10, 3.5))
    ax.boxplot([*error_cm.T, error_cm.ravel()], showfliers=False)
    ax.set_xticks(range(1, len(JOINTS) + 2), [*JOINTS, "all"])
    ax.set_ylabel("form error (cm)")
    ax.set_title(f"{data.method}: centroid-centred joint error against truth ({int(seen.sum())} keyframes)")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return fig


def _value(entry: dict | None) -> str:
    if not entry:
        return "&ndash;"
    text = f"{entry['value']:.3f} {html.escape(entry['unit'])}"
    if "sd" in entry:
        text += f" (sd {entry['sd']:.3f}, n {entry['n']})"
    if "time_s" in entry:
        text += f" ({entry['distance_m']:g} m in {entry['time_s']:.2f} s)"
    if entry.get("ci95"):
        text += f"<br><small>95% interval {entry['ci95'][0]:.3f}-{entry['ci95'][1]:.3f}</small>"
    elif "ci95_note" in entry:
        text += f"<br><small>no 95% interval: {html.escape(entry['ci95_note'])}</small>"
    return text


def _used(entry: dict | None) -> str:
    if not entry or "t_start_s" not in entry:
        return ""
    frames = entry.get("frames")
    return (f"{entry['t_start_s']:.2f}-{entry['t_end_s']:.2f} s"
            + (f" (keyframes {frames[0]}-{frames[1]})" if frames else ""))


def _outcomes_table(data: ReportData) -> str:
    truth = data.truth_outcomes
    head = "<tr><th>outcome</th><th>" + html.escape(data.method) + "</th><th>times used</th>"
    head += "<th>truth</th></tr>" if truth is not None else "</tr>"
    rows = []
    for key in OUTCOME_ORDER:
        entry = data.outcomes.get(key)
        if entry is None and (truth is None or key not in truth):
            continue
        row = f"<tr><td>{html.escape(key.replace('_', ' '))}</td><td>{_value(entry)}</td><td>{_used(entry)}</td>"
        rows.append(row + (f"<td>{_value(truth.get(key))}</td></tr>" if truth is not None else "</tr>"))
        for phase, value in (entry or {}).get("phases", {}).items():
            other = (truth or {}).get(key, {}).get("phases", {}).get(phase) if truth is not None else None
            row = f"<tr class='phase'><td>&nbsp;&nbsp;{html.escape(phase.replace('_', ' '))}</td>"
            row += f"<td>{_value(value)}</td><td>{_used(value)}</td>"
            rows.append(row + (f"<td>{_value(other)}</td></tr>" if truth is not None else "</tr>"))
    if not rows:
        rows.append("<tr><td colspan='4'>no outcome could be measured</td></tr>")
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in data.outcomes.get("notes", []))
    events = data.outcomes.get("events")
    extra = (f"<p>Gait events from {html.escape(events['source'])}: {events['heel_strikes']} heel strikes, "
             f"{events['toe_offs']} toe-offs.</p>") if events else ""
    return f"<table>{head}{''.join(rows)}</table>{extra}" + (f"<ul class='notes'>{notes}</ul>" if notes else "")


def _definitions_table(data: ReportData) -> str:
    """What each outcome shown (in the estimate or the truth) is: outcomes.json's "definitions"."""
    from pipeline.outputs.outcomes import outcome_entry

    order = {key: i for i, key in enumerate(OUTCOME_ORDER)}  # the outcomes table's; phases after their outcome
    shown = sorted(((name, d) for name, d in data.outcomes.get("definitions", {}).items()
                    if outcome_entry(data.outcomes, name) is not None
                    or outcome_entry(data.truth_outcomes, name) is not None),
                   key=lambda item: order.get(item[0].split(".")[0], len(order)))
    rows = [f"<tr><td>{html.escape(name.split('.')[-1].replace('_', ' '))}</td><td>{html.escape(d['unit'])}</td>"
            f"<td>{html.escape(d['definition'])}<br><small>{html.escape(d['source'])}</small>"
            + (f"<br><small>95% interval: {html.escape(d['interval'])}</small>" if "interval" in d else "")
            + "</td></tr>"
            for name, d in shown]
    if not rows:
        return ""
    return ("<h3>Definitions</h3><table class='definitions'><tr><th>outcome</th><th>unit</th><th>definition "
            "<small>(and where its times and keyframes come from)</small></th></tr>" + "".join(rows) + "</table>")


def _scores_table(scores: dict) -> str:
    form = scores["form_error_m"]
    lines = [f"<p>Form error (centroid-centred): median {100 * form['median']:.1f} cm, p95 "
             f"{100 * form['p95']:.1f} cm, max {100 * form['max']:.1f} cm over {form['n']} joint samples; "
             f"{scores['jumps']} sudden jumps (&gt; 3 m/s).</p>" if form.get("n") else "<p>No form error.</p>",
             "<table><tr><th>distance</th><th>keyframes</th><th>depth RMSE</th><th>jitter p95</th></tr>"]
    for name, b in scores["bins"].items():
        rmse = "&ndash;" if b["depth_rmse_m"] is None else f"{100 * b['depth_rmse_m']:.1f} cm"
        jitter = "&ndash;" if b["jitter_p95_m"] is None else f"{100 * b['jitter_p95_m']:.1f} cm"
        lines.append(f"<tr><td>{html.escape(name)}</td><td>{b['keyframes']}</td><td>{rmse}</td><td>{jitter}</td></tr>")
    return "".join(lines) + "</table>"


STYLE = """body{font-family:sans-serif;max-width:1000px;margin:1em auto;color:#222}
table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}
tr.phase td{color:#555}table.definitions td{font-size:0.9em}
img{max-width:100%;display:block;margin:0.5em 0}.notes{color:#a33}"""


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _warm_up() -> None:
    """What figure_png and the outputs' outcome computations import, imported, and a first figure drawn
    (its fonts loaded): ~1 s, in a renderer process while the caller works."""
    import matplotlib.patches  # noqa: F401
    import scipy.ndimage  # noqa: F401  (outcomes.body_forward_xy)
    import scipy.signal  # noqa: F401  (outcomes: the angles' low-pass, the gait events' peaks)

    import pipeline.outputs.evaluate  # noqa: F401
    import pipeline.outputs.outcomes  # noqa: F401

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(2, 1))
    ax.plot([0, 1], [0, 1], label="warm-up")
    ax.legend()
    ax.set_title("warm-up")
    png_bytes(fig, 20)


RENDERERS = 1
"""Processes of start_renderer. Two drew the figures (~0.5 s) in half the time, but their start-up slowed
the stages before as much (`koopgait run` on a 10MWT, three runs each: 9.2 s with one, 9.4 s with two)."""


def start_renderer():
    """Spawned processes that draw the report's figures (render_report's `renderer`) and compute the
    outcomes (in_renderer), their matplotlib and scipy.signal imported at once: started stages ahead,
    they take the imports and the figures off this process's path (on spare cores). The caller shuts
    them down."""
    from pipeline.core.processes import worker_pool

    renderer = worker_pool(RENDERERS, 1)
    for _ in range(RENDERERS):
        renderer.submit(_warm_up)
    return renderer


FIGURES = {"Centroid depth": _depth_figure, "Side views": _skeleton_figure, "Activity": _activity_figure,
           "Joint angles": _angles_figure, "Form error": _form_error_figure}
"""The report's figures by title (the form error only with truth), in their order, and what draws each."""


def figure_png(title: str, data: ReportData, dpi: int) -> bytes:
    """The report's figure `title` (FIGURES) as PNG bytes."""
    plt = _pyplot()
    with plt.rc_context({"font.size": 9}):
        return png_bytes(FIGURES[title](data, plt), dpi)


_DEAD_RENDERERS: "weakref.WeakSet" = weakref.WeakSet()
"""Renderers found dead: each is warned of once."""


def in_renderer(renderer, function, *args):
    """A function that returns function(*args): computed by `renderer` (start_renderer, whose imports are
    warm) from now on, while the caller goes on, if given; else when called, here, and here too (with a
    warning) if the renderer has died."""
    future = None
    if renderer is not None:
        try:
            future = renderer.submit(function, *args)
        except BrokenProcessPool:
            pass  # computed here when asked for

    def result():
        if future is not None:
            try:
                return future.result()
            except BrokenProcessPool:
                pass
        if renderer is not None and renderer not in _DEAD_RENDERERS:
            _DEAD_RENDERERS.add(renderer)
            log.warning("the report's renderer process died (killed or out of memory?); computing here")
        return function(*args)

    return result


def render_report(data: ReportData, dpi: int = 80, renderer=None):
    """A function that returns the report as one HTML document (text). Its figures are drawn when it is
    called, or by `renderer` (start_renderer) from now on, while the caller goes on (in_renderer)."""
    titles = [title for title in FIGURES if title != "Form error" or data.truth is not None]
    figures = [in_renderer(renderer, figure_png, title, data, dpi) for title in titles]

    def html_text() -> str:
        pngs = [figure() for figure in figures]
        sections = [f"<h1>koopgait report: {html.escape(data.recording_id)}</h1>",
                    f"<p>Test {html.escape(data.test)}, method {html.escape(data.method)}, "
                    f"{len(data.t_s)} keyframes over {data.t_s[-1] - data.t_s[0]:.1f} s.</p>",
                    "<h2>Outcomes</h2>", _outcomes_table(data), _definitions_table(data)]
        if data.scores is not None:
            sections += ["<h2>Against truth</h2>", _scores_table(data.scores)]
        for title, png in zip(titles, pngs):
            sections += [f"<h2>{title}</h2>", f'<img alt="{html.escape(title)}" src="{data_uri(png)}">']
        log.info("report: %d figures", len(titles))
        return html_page(f"koopgait {data.recording_id}", sections)

    return html_text


def html_page(title: str, sections) -> str:
    """One self-contained HTML document of the body parts `sections` (HTML text), in the report's style."""
    return ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            f"<title>{html.escape(title)}</title><style>{STYLE}</style></head>"
            "<body>\n" + "\n".join(sections) + "\n</body></html>\n")
