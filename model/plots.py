"""Figures of trajectories and their errors, written as PNG files.

Matplotlib's non-interactive Agg backend is selected inside each function (never at import), so the module
imports cheaply and works without a display. Every function makes its own figure and closes it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model.trajectory import Trajectory

if TYPE_CHECKING:
    from api_schemas.reports import EvaluationReport

GT_STYLE = {"color": "black", "linewidth": 2.0, "linestyle": "--", "label": "ground truth"}


def _pyplot():
    """pyplot on the Agg backend (file output only)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)
    return path


def plot_top_view(path: str | os.PathLike, gt: Trajectory | None, estimates: dict[str, Trajectory]) -> Path:
    """Bird's-eye view of camera positions in the x-z plane (KITTI camera axes: x right, z forward).

    Trajectories are drawn as given (``T_world_cam`` positions, metres); pass them already in one world frame,
    e.g. aligned predictions mapped into ground truth's frame. A circle marks each start, equal axis scales.

    Args:
        path: PNG file to write.
        gt: ground truth, or None.
        estimates: label -> predicted trajectory.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    try:
        if gt is not None and len(gt):
            xyz = gt.positions
            ax.plot(xyz[:, 0], xyz[:, 2], **GT_STYLE)
            ax.plot(xyz[0, 0], xyz[0, 2], "o", color="black", markersize=9, markerfacecolor="none")
        for name, trajectory in estimates.items():
            if not len(trajectory):
                continue
            xyz = trajectory.positions
            (line,) = ax.plot(xyz[:, 0], xyz[:, 2], linewidth=1.5, label=name)
            ax.plot(xyz[0, 0], xyz[0, 2], "o", color=line.get_color(), markersize=6)
        ax.plot([], [], "o", color="grey", markerfacecolor="none", label="start")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_title("Trajectory, top view")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
        return _save(fig, path)
    finally:
        plt.close(fig)


def _plot_error_curves(path: str | os.PathLike, reports: dict[str, "EvaluationReport"], attribute: str,
                       x_field: str, x_label: str, title: str) -> Path:
    plt = _pyplot()
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(11, 4.5))
    try:
        drawn = 0
        for name, report in reports.items():
            rows = getattr(report, attribute)
            if not rows:
                continue
            x = np.array([getattr(row, x_field) for row in rows])
            ax_t.plot(x, [row.t_err_pct for row in rows], "s-", label=name)
            ax_r.plot(x, [row.r_err_deg_per_100m for row in rows], "s-", label=name)
            drawn += 1
        for ax, y_label in ((ax_t, "translation error (%)"), (ax_r, "rotation error (deg/100 m)")):
            ax.set_xlabel(x_label)
            ax.set_ylabel(y_label)
            ax.set_ylim(bottom=0)
            ax.grid(True, alpha=0.3)
            if drawn:
                ax.legend(loc="best")
            else:
                ax.text(0.5, 0.5, "no segments to score", transform=ax.transAxes, ha="center", va="center")
        fig.suptitle(title)
        return _save(fig, path)
    finally:
        plt.close(fig)


def plot_errors_vs_length(path: str | os.PathLike, reports: dict[str, "EvaluationReport"]) -> Path:
    """KITTI translation (%) and rotation (deg/100 m) errors against segment length (m), one line per report."""
    return _plot_error_curves(path, reports, "per_length", "length_m", "path length (m)",
                              "KITTI error vs segment length")


def plot_errors_vs_speed(path: str | os.PathLike, reports: dict[str, "EvaluationReport"]) -> Path:
    """KITTI translation (%) and rotation (deg/100 m) errors against driving speed (km/h), one line per report."""
    return _plot_error_curves(path, reports, "per_speed", "speed_kmh", "speed (km/h)",
                              "KITTI error vs speed (10 Hz assumed)")
