"""`koopgait compare REC --out OUT`: every method of the comparison on one recording, side by side.

Perception and the EKF initial guess run once (OUT/stages/, OUT/config.yaml, OUT/run.log); each method
then runs the graph and outputs stages from those artifacts in its own folder (OUT/<method>/, the stage
artifacts hard-linked, or copied where the filesystem has no links). Written next to them:

    OUT/compare.json   per method: the paper's scores (pipeline.outputs.evaluate; without truth the ones that need
                       none), clinical outcomes (with truth: the truth's value and the error), stage times
    OUT/compare.csv    one row per method, the same numbers flat (metres, seconds; units in the names)
    OUT/fig4_form_error.png, fig5_centroid_depth.png, fig6_side_views.png   the paper's Figs. 4-6
                       (Fig. 4 needs truth)
    OUT/compare.html   one self-contained page with the tables and figures
                       (figures=False, as the bench runs it: neither figures nor page)
"""

from __future__ import annotations

import csv
import dataclasses
import html
import io
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.config import Config

log = logging.getLogger(__name__)

METHODS = ("vision", "ekf", "baseline", "cv", "koopman")
"""koopman last: Fig. 6 picks its keyframes on it (side_view_rows)."""
SHARED_STAGES = ("keypoints", "perception", "init")
"""What every method reads and no method changes: run once."""
SIDE_VIEW_DEPTH_M = 9.0
"""Fig. 6 shows a walk at about this distance: inside the 7-10 m bin, where depth is noisy but still there."""
FIGURE_FILES = {"form_error": "fig4_form_error.png", "depth": "fig5_centroid_depth.png",
                "side_views": "fig6_side_views.png"}


@dataclass(frozen=True)
class CompareResult:
    out_dir: Path
    summary: dict
    """What compare.json holds."""
    files: tuple[Path, ...]
    samples: dict | None = None
    """Per method the pipeline.outputs.evaluate.Samples its scores pool (None without truth): `koopgait bench`
    pools them over recordings."""


def compare_recording(recording_path: str | Path, out_dir: str | Path, config: Config, figures: bool = True,
                      progress: bool = False, processes: int = 1, overwrite: bool = False) -> CompareResult:
    """Perception (its depth frames on `processes` processes) and init once into out_dir, then every method
    of METHODS from them; tables and figures. Assembled in a staging folder and moved into place when all
    is done (pipeline.core.outdir.OutputFolder), so a failure leaves the previous comparison as it was."""
    from pipeline.core.outdir import OutputFolder, link_file
    from pipeline.run import RUN_LOG, colour_options, posed_recording, run_stages
    from pipeline.sources import open_recording, ros_topics
    from pipeline.core.stages import stage_path

    # a bad recording is refused before OUT is made
    colour = colour_options(recording_path, SHARED_STAGES)
    recording = open_recording(recording_path, realsense=colour,
                               ros=ros_topics(config.perception.ros, images=colour is not None))
    out = Path(out_dir)
    with OutputFolder(out, "compare", inputs=[recording_path], overwrite=overwrite, log_name=RUN_LOG) as folder:
        work = folder.staging
        shared = tuple(s for s in SHARED_STAGES if s != "keypoints" or recording.keypoints is None)
        timings = {"shared": run_stages(recording, work, config, shared, progress, processes)}
        recording = posed_recording(recording, work)  # the camera pose perception used (given or measured)
        for method in METHODS:
            for stage in shared:
                link_file(stage_path(work, stage), stage_path(work / method, stage))
            method_config = dataclasses.replace(config, fusion=dataclasses.replace(config.fusion, method=method))
            timings[method] = run_stages(recording, work / method, method_config, ("graph", "outputs"), progress)
            log.info("compare: %s done (%s)", method,
                     ", ".join(f"{k} {v:.1f} s" for k, v in timings[method].items()))
        estimates = method_estimates(work)
        sampled = method_samples(recording, estimates)
        summary = summarise(recording, estimates, {m: json.loads((work / m / "outcomes.json").read_text())
                                                   for m in METHODS}, timings, config, sampled)
        files = {"compare.json": (json.dumps(summary, indent=2, allow_nan=False) + "\n").encode(),
                 "compare.csv": compare_csv(summary).encode()}
        pngs = comparison_figures(recording, estimates, config.outputs.report_dpi) if figures else {}
        for key, png in pngs.items():
            files[FIGURE_FILES[key]] = png
        if figures:
            files["compare.html"] = compare_html(summary, pngs).encode()
        for name, data in files.items():
            (work / name).write_bytes(data)
    return CompareResult(out, summary, tuple(out / name for name in files), sampled)


def method_estimates(out_dir: str | Path, methods: Sequence[str] = METHODS
                     ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(t_s (K,), joints_m (K, 7, 3)) of each of `methods` (default all) from OUT/<method>/stages/graph.npz."""
    from pipeline.core.stages import load_stage

    estimates = {}
    for method in methods:
        graph = load_stage(Path(out_dir) / method, "graph")
        estimates[method] = (np.asarray(graph.arrays["t_s"], float), np.asarray(graph.arrays["joints_m"], float))
    return estimates


def outcome_rows(estimate: dict, truth: dict | None) -> dict:
    """Per top-level outcome (report.OUTCOME_ORDER) in the estimate or the truth: value, unit, and with
    truth the truth's value and the error (estimate - truth; None where the estimate has no value)."""
    from pipeline.outputs.report import OUTCOME_ORDER

    rows = {}
    for key in OUTCOME_ORDER:
        mine, true = estimate.get(key), (truth or {}).get(key)
        if mine is None and true is None:
            continue
        row = {"value": None if mine is None else mine["value"], "unit": (mine or true)["unit"]}
        if truth is not None:
            row["truth"] = None if true is None else true["value"]
            row["error"] = None if mine is None or true is None else round(mine["value"] - true["value"], 6)
        rows[key] = row
    return rows


def method_samples(recording, estimates: dict) -> dict | None:
    """Per method the pipeline.outputs.evaluate.Samples of its estimate against the recording's truth; None without."""
    from pipeline.outputs.evaluate import samples

    if recording.truth is None:
        return None
    return {method: samples(t, joints, recording.truth.joints, recording.meta.camera_pose)
            for method, (t, joints) in estimates.items()}


def summarise(recording, estimates: dict, outcomes: dict, timings: dict, config: Config,
              sampled: dict | None) -> dict:
    """compare.json: the recording, and per method its scores (from `sampled`, the method_samples),
    outcomes and stage times."""
    from pipeline.outputs.evaluate import evaluate_motion, scores
    from pipeline.outputs.outcomes import truth_outcomes
    from pipeline.outputs.stage import _jsonable

    meta, truth = recording.meta, recording.truth
    true_outcomes = truth_outcomes(recording, config.outputs)
    t_s = recording.depth_t_s
    summary = {"recording_id": meta.id, "test": meta.test, "participant": meta.participant,
               "duration_s": float(t_s[-1] - t_s[0]), "frames": int(len(t_s)), "truth": truth is not None,
               "timings_s": timings["shared"], "methods": {}}
    for method, (t, joints) in estimates.items():
        scored = (scores([sampled[method]]) if truth is not None else evaluate_motion(t, joints, meta.camera_pose))
        summary["methods"][method] = {"scores": scored, "outcomes": outcome_rows(outcomes[method], true_outcomes),
                                      "timings_s": timings[method]}
    return _jsonable(summary)


def _slug(text: str) -> str:
    return text.replace(" ", "").replace("/", "_")


def compare_csv(summary: dict) -> str:
    """One row per method: form error, jumps, jerk, per distance bin depth RMSE and jitter, outcomes, times."""
    rows = []
    for method, entry in summary["methods"].items():
        scores = entry["scores"]
        row = {"method": method}
        for stat in ("median", "p95", "max"):
            if "form_error_m" in scores:
                row[f"form_error_{stat}_m"] = scores["form_error_m"].get(stat)
        row |= {"jumps": scores["jumps"], "mean_jerk_m_s3": scores["mean_jerk_m_s3"]}
        for name, b in scores["bins"].items():
            row[f"keyframes_{_slug(name)}"] = b["keyframes"]
            if "depth_rmse_m" in b:
                row[f"depth_rmse_m_{_slug(name)}"] = b["depth_rmse_m"]
            row[f"jitter_p95_m_{_slug(name)}"] = b["jitter_p95_m"]
        for key, o in entry["outcomes"].items():
            unit = _slug(o["unit"])
            row[f"{key}_{unit}"] = o["value"]
            if "truth" in o:
                row[f"{key}_truth_{unit}"], row[f"{key}_error_{unit}"] = o["truth"], o["error"]
        row |= {f"{stage}_s": seconds for stage, seconds in entry["timings_s"].items()}
        rows.append(row)
    columns = list(dict.fromkeys(k for row in rows for k in row))
    text = io.StringIO()
    writer = csv.DictWriter(text, columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: "" if v is None else v for k, v in row.items()} for row in rows)
    return text.getvalue()


# ---------------------------------------------------------------------------------------------------------
# figures (the paper's Figs. 4-6)


def form_error_figure(errors_cm: dict[str, np.ndarray], title: str, plt):
    """Fig. 4: a boxplot of the form error (cm) per method, every joint of every scored keyframe."""
    names = [m for m in errors_cm if len(errors_cm[m])]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.boxplot([errors_cm[m] for m in names], flierprops={"markersize": 2, "alpha": 0.3})
    ax.set_xticks(range(1, len(names) + 1), [f"{m}\n({len(errors_cm[m])} joints)" for m in names])
    ax.set_ylabel("form error (cm)")
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return fig


def centroid_depth(pose, joints_m: np.ndarray) -> np.ndarray:
    """(K,) depth (m) of the skeleton's centroid along the camera axis; NaN where a joint is missing."""
    return pose.to_camera(joints_m.mean(axis=1))[:, 2]


def depth_figure(traces: dict[str, list], truth: list, title: str, plt):
    """Fig. 5: a panel per method of centroid depth over time, a line per trajectory (t_s (K,), depth_m (K,))
    in traces[method], the truth's trajectories dashed in every panel."""
    fig, axes = plt.subplots(len(traces), 1, figsize=(10, 1.9 * len(traces) + 0.6), sharex=True, sharey=True,
                             squeeze=False)
    for ax, (method, lines) in zip(axes[:, 0], traces.items()):
        for t, depth in truth:
            ax.plot(t, depth, "k--", lw=0.7)
        for i, (t, depth) in enumerate(lines):
            ax.plot(t, depth, lw=0.9, color=f"C{i % 10}")
        ax.set_ylabel(f"{method}\ndepth (m)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title(title + (" (truth dashed)" if truth else ""))
    axes[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    return fig


def side_view_rows(estimates: dict, pose, truth=None):
    """Fig. 6's keyframes (walking: at about SIDE_VIEW_DEPTH_M), chosen on the truth (else on the koopman
    estimate) at the koopman keyframes, and a row per method (and truth) of the skeletons nearest those
    times: the arguments of report.side_view_figure but plt."""
    from pipeline.outputs.evaluate import truth_at
    from pipeline.outputs.report import side_view_keyframes, walking_direction

    t_ref, joints_ref = estimates[METHODS[-1]]
    if truth is not None:
        joints_ref = truth_at(truth, t_ref)
    keys, travels = side_view_keyframes(t_ref, joints_ref, pose, SIDE_VIEW_DEPTH_M)
    t_keys = t_ref[keys]
    rows = [(m, joints[np.abs(t[:, None] - t_keys[None, :]).argmin(axis=0)]) for m, (t, joints) in estimates.items()]
    if truth is not None:
        rows.append(("truth", truth_at(truth, t_keys)))
    return rows, t_keys, travels, walking_direction(t_ref, joints_ref, keys)


def comparison_figures(recording, estimates: dict, dpi: int) -> dict[str, bytes]:
    """The PNGs of Fig. 4 (with truth), Fig. 5 and Fig. 6 for one recording."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.outputs.evaluate import form_errors
    from pipeline.outputs.report import png_bytes, side_view_figure

    pose, truth = recording.meta.camera_pose, recording.truth
    truth = None if truth is None else truth.joints
    pngs = {}
    with plt.rc_context({"font.size": 9}):
        if truth is not None:
            errors = {m: 100 * _finite(form_errors(t, j, truth)) for m, (t, j) in estimates.items()}
            pngs["form_error"] = png_bytes(form_error_figure(
                errors, f"{recording.meta.id}: form error against truth (whiskers p5-p95)", plt), dpi)
        traces = {m: [(t, centroid_depth(pose, j))] for m, (t, j) in estimates.items()}
        true = [] if truth is None else [(truth.t_s, centroid_depth(pose, truth.joints_world_m))]
        pngs["depth"] = png_bytes(depth_figure(traces, true, f"{recording.meta.id}: centroid depth", plt), dpi)
        pngs["side_views"] = png_bytes(side_view_figure(*side_view_rows(estimates, pose, truth), plt), dpi)
    return pngs


def _finite(values: np.ndarray) -> np.ndarray:
    values = np.ravel(values)
    return values[np.isfinite(values)]


# ---------------------------------------------------------------------------------------------------------
# compare.html


def _cm(value) -> str:
    return "&ndash;" if value is None else f"{100 * value:.1f}"


def scores_table(methods: dict) -> str:
    """HTML table: per method form error median/p95/max (cm), jumps, and per bin depth RMSE / jitter p95 (cm)."""
    first = next(iter(methods.values()))["scores"]
    bins = list(first["bins"])
    truth = "form_error_m" in first
    head = "<tr><th>method</th>" + ("<th>form error median / p95 / max (cm)</th>" if truth else "")
    head += "<th>jumps &gt; 3 m/s</th>" + "".join(
        f"<th>{html.escape(b)}: {'depth RMSE / ' if truth else ''}jitter p95 (cm)</th>" for b in bins) + "</tr>"
    rows = []
    for method, entry in methods.items():
        s = entry["scores"]
        cells = [html.escape(method)]
        if truth:
            f = s["form_error_m"]
            cells.append(" / ".join(_cm(f.get(k)) for k in ("median", "p95", "max")))
        cells.append(str(s["jumps"]))
        for b in bins:
            v = s["bins"][b]
            cells.append((f"{_cm(v['depth_rmse_m'])} / " if truth else "") + _cm(v["jitter_p95_m"]))
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def outcomes_table(methods: dict) -> str:
    """HTML table: each outcome per method (and truth; errors in brackets)."""
    keys = list(dict.fromkeys(k for entry in methods.values() for k in entry["outcomes"]))
    if not keys:
        return "<p>No clinical outcome applies to this test.</p>"
    truth = any("truth" in o for entry in methods.values() for o in entry["outcomes"].values())
    head = "<tr><th>outcome</th>" + "".join(f"<th>{html.escape(m)}</th>" for m in methods)
    head += ("<th>truth</th>" if truth else "") + "</tr>"
    rows = []
    for key in keys:
        cells, true, unit = [html.escape(key.replace("_", " "))], None, ""
        for entry in methods.values():
            o = entry["outcomes"].get(key)
            if o is None or o["value"] is None:
                cells.append("&ndash;")
                continue
            unit, true = o["unit"], o.get("truth", true)
            error = f" ({o['error']:+.3f})" if o.get("error") is not None else ""
            cells.append(f"{o['value']:.3f}{error}")
        if truth:
            cells.append("&ndash;" if true is None else f"{true:.3f}")
        cells[0] += f" ({html.escape(unit)})" if unit else ""
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def compare_html(summary: dict, pngs: dict[str, bytes]) -> str:
    """compare.html: the recording, the score and outcome tables and the figures, all in one file."""
    from pipeline.outputs.report import data_uri, html_page

    methods = summary["methods"]
    shared = summary["timings_s"]
    times = ", ".join(f"{m} {sum(e['timings_s'].values()):.1f} s" for m, e in methods.items())
    sections = [f"<h1>koopgait compare: {html.escape(summary['recording_id'])}</h1>",
                f"<p>Test {html.escape(summary['test'])}, {summary['frames']} frames over "
                f"{summary['duration_s']:.1f} s. Perception and initial guess once "
                f"({', '.join(f'{k} {v:.1f} s' for k, v in shared.items())}); then graph and outputs per method: "
                f"{times}.</p>",
                "<h2>Scores" + (" against truth" if summary["truth"] else " (no truth: jumps and jitter only; "
                                "distance bins of each method's own depth)") + "</h2>",
                scores_table(methods), "<h2>Clinical outcomes</h2>", outcomes_table(methods)]
    titles = {"form_error": "Fig. 4: form error per method", "depth": "Fig. 5: centroid depth over time",
              "side_views": "Fig. 6: side views of consecutive keyframes"}
    for key, png in pngs.items():
        sections += [f"<h2>{titles[key]}</h2>", f'<img alt="{html.escape(titles[key])}" src="{data_uri(png)}">']
    return html_page(f"koopgait compare {summary['recording_id']}", sections)
