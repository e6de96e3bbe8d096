"""Evaluation reports: how far an estimated trajectory is from ground truth.

These objects are the public contract for accuracy numbers. ``tgvo eval`` prints and writes them, and the
service puts them in job results. :func:`model.evaluation.evaluate` computes them. The conventions are
those of the KITTI odometry benchmark:

* translation error ``t_err`` in percent of the segment length; rotation error ``r_err`` in degrees per
  100 m; both averaged over every segment of 100, 200, ..., 800 m of ground-truth path that starts at
  every 10th ground-truth frame;
* ATE is the RMSE of camera-position differences after alignment, in metres;
* RPE is the mean error of the motion between consecutive frames, in metres and degrees.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

AlignmentMode = Literal["none", "scale", "scale_7dof", "6dof", "7dof"]
"""How the prediction is aligned to ground truth before scoring (positions of the frames both contain):

* ``none``: no alignment (both trajectories still start at the prediction's first frame);
* ``scale``: one least-squares scale on positions;
* ``scale_7dof``: fit a similarity (Umeyama with scale) and apply only its scale;
* ``6dof``: fit and apply a rigid transform (Umeyama without scale);
* ``7dof``: fit and apply a similarity (Umeyama with scale).
"""

ALIGNMENT_MODES: tuple[str, ...] = ("none", "scale", "scale_7dof", "6dof", "7dof")


class SegmentErrors(BaseModel):
    """Mean KITTI errors of the segments of one length."""

    model_config = ConfigDict(extra="forbid")

    length_m: float = Field(description="segment length measured along the ground-truth path, metres")
    t_err_pct: float = Field(description="mean translation error of these segments, percent of length_m")
    r_err_deg_per_100m: float = Field(description="mean rotation error of these segments, degrees per 100 m")
    n: int = Field(ge=1, description="number of segments of this length")


class SpeedErrors(BaseModel):
    """Mean KITTI errors of the segments driven at about one speed (10 Hz frames assumed, as the devkit)."""

    model_config = ConfigDict(extra="forbid")

    speed_kmh: float = Field(description="centre of the speed bin, km/h (bins are 2..24 m/s, +-2 m/s wide)")
    t_err_pct: float = Field(description="mean translation error of the segments in this bin, percent")
    r_err_deg_per_100m: float = Field(description="mean rotation error of the segments in this bin, deg/100 m")
    n: int = Field(ge=3, description="number of segments in this bin (bins with fewer than 3 are left out)")


class EvaluationReport(BaseModel):
    """Accuracy of one predicted trajectory against ground truth."""

    model_config = ConfigDict(extra="forbid")

    name: str | None = Field(None, description="label of the prediction, e.g. the estimator or file name")
    alignment: AlignmentMode = Field(description="alignment applied before scoring")
    scale: float = Field(1.0, description="scale the alignment applied to the prediction (1 when none)")
    n_frames: int = Field(ge=0, description="prediction frames evaluated (all must exist in ground truth)")
    n_gt_frames: int = Field(ge=0, description="ground-truth frames available")
    path_length_m: float = Field(
        ge=0, description="ground-truth path length from the prediction's first to its last frame, metres")
    t_err_pct: float | None = Field(
        description="KITTI translation error averaged over all segments, percent; null when no segment exists")
    r_err_deg_per_100m: float | None = Field(
        description="KITTI rotation error averaged over all segments, degrees per 100 m; null when no segment")
    reason: str | None = Field(None, description="why t_err_pct / r_err_deg_per_100m are null")
    n_segments: int = Field(ge=0, description="number of KITTI segments scored (all lengths together)")
    ate_rmse_m: float = Field(ge=0, description="RMSE of camera-position differences after alignment, metres")
    rpe_trans_m: float | None = Field(
        description="mean translation error of consecutive-frame motion, metres; null without a frame pair")
    rpe_rot_deg: float | None = Field(
        description="mean rotation error of consecutive-frame motion, degrees; null without a frame pair")
    n_rpe_pairs: int = Field(0, ge=0, description="number of consecutive frame pairs behind the RPE")
    per_length: list[SegmentErrors] = Field(
        default_factory=list, description="errors per segment length (lengths with at least one segment)")
    per_speed: list[SpeedErrors] = Field(
        default_factory=list, description="errors per driving speed (bins with at least three segments)")


class EvaluationResults(BaseModel):
    """Several evaluations, e.g. one per prediction file or per estimator."""

    model_config = ConfigDict(extra="forbid")

    results: list[EvaluationReport] = Field(description="one report per prediction, in input order")
