"""The self-contained ``report.html`` of a job.

One file, no external assets: inline CSS, no scripts, plots embedded as base64 PNG ``data:`` URIs. Every
string that comes from the user or their data (sequence names, topics, parameters, messages) is HTML-escaped.
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Mapping, Sequence
from typing import Any

from api_schemas.jobs import JobReport

_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto; max-width: 70em;
       color: #1d1d1f; padding: 0 1em; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 1.6em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.6em 0; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f3f3f3; } td.l, th.l { text-align: left; }
.warn { background: #fff4d6; border-left: 4px solid #e0a800; padding: 0.4em 0.8em; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
pre { background: #f6f6f6; padding: 0.6em; overflow-x: auto; font-size: 0.85em; }
.muted { color: #777; }
"""

MAX_FLAGGED_ROWS = 200
"""Flagged disagreement pairs listed in the HTML (all of them are in report.json)."""


def _e(value: Any) -> str:
    """Escape any value for HTML text and attribute context."""
    return html.escape(str(value), quote=True)


def _num(value: Any, digits: int = 3) -> str:
    """A number with ``digits`` decimals, ``–`` for None."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    try:
        return f"{float(value):.{digits}f}"
    except (TypeError, ValueError):
        return _e(value)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], left_cols: int = 1) -> str:
    """An HTML table; cells must already be escaped. The first ``left_cols`` columns are left-aligned."""
    head = "".join(f'<th class="{"l" if i < left_cols else ""}">{_e(h)}</th>' for i, h in enumerate(header))
    body = "".join(
        "<tr>" + "".join(f'<td class="{"l" if i < left_cols else ""}">{c}</td>' for i, c in enumerate(row)) + "</tr>"
        for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _kv_table(items: Mapping[str, Any]) -> str:
    rows = [[_e(k), _e(v) if not isinstance(v, (int, float)) or isinstance(v, bool) else _num(v)]
            for k, v in items.items()]
    return _table(["", "value"], rows, left_cols=2)


def _summary_section(report: JobReport) -> str:
    s = report.summary
    items = {
        "sequence": s.sequence,
        "estimators": ", ".join(s.estimators),
        "primary estimator": s.primary_estimator,
        "frames": s.frames,
        "frame pairs": s.pairs,
        "duration (s)": round(s.duration_s, 3),
        "estimated path length (m)": round(s.path_length_m, 3),
        "ground-truth path length (m)": "–" if s.gt_path_length_m is None else round(s.gt_path_length_m, 3),
        "processing time (s)": round(s.processing_s, 2),
    }
    for name, length in s.path_lengths_m.items():
        if name != s.primary_estimator:
            items[f"path length, {name} (m)"] = round(length, 3)
    out = ["<h2>Summary</h2>", _kv_table(items)]
    for warning in s.warnings:
        out.append(f'<p class="warn">{_e(warning)}</p>')
    return "\n".join(out)


def _evaluation_section(report: JobReport) -> str:
    evaluation = report.summary.evaluation
    if not evaluation:
        return '<h2>Evaluation</h2><p class="muted">The input has no ground truth, so nothing was evaluated.</p>'
    reports = {name: (r.model_dump() if hasattr(r, "model_dump") else dict(r)) for name, r in evaluation.items()}
    header = ["estimator", "alignment", "t_err (%)", "r_err (deg/100 m)", "ATE RMSE (m)", "RPE trans (m)",
              "RPE rot (deg)", "scale", "segments", "frames"]
    rows = [[_e(name), _e(r.get("alignment", "")), _num(r.get("t_err_pct")), _num(r.get("r_err_deg_per_100m")),
             _num(r.get("ate_rmse_m")), _num(r.get("rpe_trans_m"), 4), _num(r.get("rpe_rot_deg"), 4),
             _num(r.get("scale"), 4), _num(r.get("n_segments")), _num(r.get("n_frames"))]
            for name, r in reports.items()]
    out = ["<h2>Evaluation</h2>", _table(header, rows, left_cols=2)]
    for name, r in reports.items():
        if r.get("reason"):
            out.append(f'<p class="warn">{_e(name)}: {_e(r["reason"])}</p>')
    for key, unit, title in (("per_length", "length_m", "Errors per segment length"),
                             ("per_speed", "speed_kmh", "Errors per speed")):
        rows = []
        for name, r in reports.items():
            for seg in r.get(key) or []:
                rows.append([_e(name), _num(seg.get(unit), 1), _num(seg.get("t_err_pct")),
                             _num(seg.get("r_err_deg_per_100m")), _num(seg.get("n"))])
        if rows:
            label = "length (m)" if unit == "length_m" else "speed (km/h)"
            out.append(f"<h3>{_e(title)}</h3>")
            out.append(_table(["estimator", label, "t_err (%)", "r_err (deg/100 m)", "segments"], rows))
    return "\n".join(out)


def _disagreement_section(report: JobReport) -> str:
    d = report.summary.disagreement
    if d is None:
        return ""
    a, b = d.estimators
    items = {
        "compared": f"{a} vs {b}",
        "threshold (m)": d.threshold_m,
        "pairs compared": d.n_pairs,
        "pairs flagged": d.n_flagged,
        "mean translation difference (m)": "–" if d.mean_translation_m is None else round(d.mean_translation_m, 4),
        "max translation difference (m)": "–" if d.max_translation_m is None else round(d.max_translation_m, 4),
        "mean rotation difference (deg)": "–" if d.mean_rotation_deg is None else round(d.mean_rotation_deg, 4),
        "max rotation difference (deg)": "–" if d.max_rotation_deg is None else round(d.max_rotation_deg, 4),
    }
    out = ["<h2>Disagreement between the estimators</h2>", _kv_table(items)]
    flagged = [row for row in (report.disagreement_frames or []) if row.get("flagged")]
    if flagged:
        rows = [[_num(r["previous_index"]), _num(r["index"]), _num(r["translation_m"], 4), _num(r["rotation_deg"], 4)]
                for r in flagged[:MAX_FLAGGED_ROWS]]
        out.append(_table(["frame t", "frame t+1", "translation diff (m)", "rotation diff (deg)"], rows))
        if len(flagged) > MAX_FLAGGED_ROWS:
            out.append(f'<p class="muted">{len(flagged) - MAX_FLAGGED_ROWS} more flagged pairs in report.json.</p>')
    return "\n".join(out)


def _estimators_section(report: JobReport) -> str:
    out = ["<h2>Estimators</h2>"]
    for name, run in report.estimators.items():
        scalar_info = {k: v for k, v in run.info.items() if isinstance(v, (str, int, float, bool)) or v is None}
        out.append(f"<h3>{_e(name)}</h3>")
        if scalar_info:
            out.append(_kv_table(scalar_info))
        fallbacks = sum(1 for f in run.frames if f.get("fallback"))
        stationary = sum(1 for f in run.frames if f.get("stationary"))
        out.append(f"<p>{len(run.frames)} frames; motion fallback used on {fallbacks}; stationary on {stationary}.</p>")
    return "\n".join(out)


def _plots_section(images: Mapping[str, bytes]) -> str:
    if not images:
        return ""
    out = ["<h2>Plots</h2>"]
    for title, png in images.items():
        data = base64.b64encode(png).decode("ascii")
        out.append(f'<figure><img alt="{_e(title)}" src="data:image/png;base64,{data}">'
                   f"<figcaption>{_e(title)}</figcaption></figure>")
    return "\n".join(out)


def _details_section(report: JobReport) -> str:
    seq = report.sequence
    calibration = json.dumps(seq.calibration, indent=1, default=str)
    info = json.dumps(seq.info, indent=1, default=str)
    params = report.params.model_dump_json(indent=1)
    return "\n".join([
        "<h2>Input and parameters</h2>",
        f"<p>Frames {_num(seq.first_index)} to {_num(seq.last_index)} of <b>{_e(seq.name)}</b>; "
        f"ground truth: {'yes' if seq.has_ground_truth else 'no'}.</p>",
        f"<h3>Calibration</h3><pre>{_e(calibration)}</pre>",
        f"<h3>Reader</h3><pre>{_e(info)}</pre>",
        f"<h3>Job parameters</h3><pre>{_e(params)}</pre>",
    ])


def render_report_html(report: JobReport, images: Mapping[str, bytes] | None = None) -> str:
    """The job's report as one self-contained HTML page.

    Args:
        report: what ``report.json`` holds.
        images: plot title -> PNG bytes, embedded in this order as ``data:`` URIs.
    """
    title = f"tgvo report: {report.summary.sequence or 'sequence'}"
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{_e(title)}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        _summary_section(report),
        _evaluation_section(report),
        _disagreement_section(report),
        _plots_section(images or {}),
        _estimators_section(report),
        _details_section(report),
        "</body></html>",
    ]
    return "\n".join(p for p in parts if p) + "\n"
