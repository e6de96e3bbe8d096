"""One job, start to finish, as plain functions: open the input, estimate, evaluate, write the artifacts.

The Celery task and ``tgvo run`` both call :func:`run_pipeline`; nothing here knows about Celery or HTTP.

Stages, in order, each reported as ``progress(stage, done, total_or_None)``:

``opening``      open the input (KITTI layout, folder layout, archive or MCAP log);
``finetuning``   self-supervised fine-tuning of the learned model on the job's frames (when enabled);
``classical``    the OpenCV stereo VO (estimator ``classical`` or ``both``), per frame;
``learned``      the learned F2FPE estimator (estimator ``learned`` or ``both``), per frame;
``evaluating``   KITTI metrics, ATE and RPE against the input's ground truth (when it has some) and, for
                 ``both``, the per-frame disagreement of the two estimates;
``writing``      the artifacts, one at a time.

Artifacts in ``out_dir`` (every file written atomically: a reader sees the old file or the new one):

``trajectory.kitti.txt``, ``trajectory.tum``     the primary estimate (``T_world_cam`` of the left camera); the
                                                 primary is the learned one for ``both``;
``trajectory.classical.kitti.txt`` / ``.tum``    the classical estimate when ``both`` ran;
``trajectory.mcap``                              Foxglove view of the primary estimate (+ ground truth);
``report.json``                                  :class:`api_schemas.jobs.JobReport` (written last);
``report.html``                                  self-contained report with embedded plots;
``top_view.png``, ``errors_vs_length.png``, ``errors_vs_speed.png``   plots (the error plots need ground truth);
``params.json``                                  the :class:`~api_schemas.jobs.JobParams` of the job;
``model_config.json``                            per estimator run, its configuration (learned: the checkpoint's);
``depth.zip``                                    learned depth per frame (``outputs.depth``; see :class:`DepthArchive`);
``finetuned.ckpt``                               the fine-tuned model the learned estimate used (``finetune.enabled``).

A rerun into the same ``out_dir`` replaces these files and removes those of them the new run does not
produce, so the folder always describes one run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import json
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from api_schemas.jobs import (
    EstimatorRun,
    FinetuneSummary,
    JobParams,
    JobReport,
    JobSummary,
    SequenceReport,
)
from model.atomic import atomic_move, atomic_write_bytes, atomic_write_text
from model.errors import InputError
from model.estimator import EstimateResult, check_cancel
from model.sequence import StereoFrame, StereoSequence
from model.trajectory import Trajectory

PipelineProgress = Callable[[str, int, "int | None"], None]
"""``progress(stage, done, total_or_None)``."""

STAGES = ("opening", "finetuning", "classical", "learned", "evaluating", "writing")

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[2] / "model" / "assets" / "default.ckpt"
"""The packaged learned model that the checkpoint name ``default`` refers to."""

FINETUNED_ARTIFACT = "finetuned.ckpt"
"""The fine-tuned checkpoint's artifact name (a fine-tuning job's adapted model)."""

ARTIFACT_NAMES = (
    "trajectory.kitti.txt", "trajectory.tum", "trajectory.classical.kitti.txt", "trajectory.classical.tum",
    "trajectory.mcap", "report.json", "report.html", "top_view.png", "errors_vs_length.png",
    "errors_vs_speed.png", "params.json", "model_config.json", "depth.zip", FINETUNED_ARTIFACT,
)
"""Every file name the pipeline may write into ``out_dir`` (a rerun removes those it did not write)."""

PLOT_TITLES = {
    "top_view.png": "Trajectory, top view (x-z plane)",
    "errors_vs_length.png": "Errors per segment length",
    "errors_vs_speed.png": "Errors per speed",
}


def default_checkpoint_resolver(name: str) -> Path:
    """Map a checkpoint name to a file: ``default`` -> the packaged model, an existing file path -> itself.

    Raises InputError for anything else, and for ``default`` when no packaged model ships with this install.
    """
    if name == "default":
        if DEFAULT_CHECKPOINT.is_file():
            return DEFAULT_CHECKPOINT
        raise InputError(
            f"the learned estimator needs a checkpoint, and no default model is installed ({DEFAULT_CHECKPOINT}); "
            "pass a checkpoint file or use estimator 'classical'", code="no_checkpoint")
    path = Path(name).expanduser()
    if path.is_file():
        return path
    raise InputError(f"unknown checkpoint {name!r}", code="unknown_checkpoint")


# --------------------------------------------------------------------------------------------- opening


def _mcap_options(params: JobParams, with_window: bool) -> dict[str, Any]:
    """Keyword options for ``open_mcap`` from the job's MCAP parameters (and time window when asked)."""
    m = params.mcap
    options: dict[str, Any] = {
        "left_topic": m.left_topic,
        "right_topic": m.right_topic,
        "left_info_topic": m.left_info_topic,
        "right_info_topic": m.right_info_topic,
        "ground_truth_topic": m.ground_truth_topic,
        "gt_frames": m.ground_truth_frames,
        "pair_tolerance_s": m.pair_tolerance_s,
    }
    if with_window:
        options.update(start_s=params.start_s, end_s=params.end_s)
    return options


def _time_window(sequence: StereoSequence, start_s: float | None, end_s: float | None) -> StereoSequence:
    """A lazy view keeping frames with ``start_s <= t - t_first < end_s`` (seconds from the first frame)."""
    if start_s is None and end_s is None:
        return sequence
    source = sequence.open_frames

    def open_frames() -> Iterator[StereoFrame]:
        t_first = None
        for frame in source():
            if t_first is None:
                t_first = frame.timestamp_s
            elapsed = frame.timestamp_s - t_first
            if start_s is not None and elapsed < start_s:
                continue
            if end_s is not None and elapsed >= end_s:
                return
            yield frame

    return dataclasses.replace(sequence, open_frames=open_frames, length=None,
                               info={**sequence.info, "start_s": start_s, "end_s": end_s})


def open_job_sequence(input_path: Path, params: JobParams, work_dir: Path) -> StereoSequence:
    """Open the job's input with its stride, window, frame limit, calibration and MCAP options applied.

    The time window counts from the first frame of the input; ``max_frames`` counts frames inside it.
    """
    from model.data import is_mcap, open_sequence
    from model.sequence import subsample_sequence

    input_path = Path(input_path)
    calibration = _calibration_override(input_path, params, work_dir)
    if input_path.is_file() and is_mcap(input_path):  # the MCAP reader seeks to the window itself
        # and, without the index pass, pairs while the first estimator's iteration decodes: one pass
        return open_sequence(input_path, calibration=calibration, stride=params.stride,
                             max_frames=params.max_frames, work_dir=work_dir,
                             mcap_options={**_mcap_options(params, with_window=True), "index_pass": False})
    windowed = params.start_s is not None or params.end_s is not None
    sequence = open_sequence(input_path, sequence_id=params.sequence_id, calibration=calibration,
                             stride=1 if windowed else params.stride,
                             max_frames=None if windowed else params.max_frames, work_dir=work_dir,
                             mcap_options=_mcap_options(params, with_window=False))
    if windowed:
        sequence = subsample_sequence(_time_window(sequence, params.start_s, params.end_s),
                                      params.stride, params.max_frames)
    return sequence


def _calibration_override(input_path: Path, params: JobParams, work_dir: Path):
    """The user's calibration as a StereoCalibration, or None when the job gives none.

    Without ``width``/``height`` in the override the image size is the input's: the input is opened once
    with its own calibration to learn it (an input that carries no calibration then needs the size given).
    """
    if params.calibration is None:
        return None
    from model.camera import StereoCalibration
    from model.data import open_sequence

    c = params.calibration
    width, height = c.width, c.height
    if width is None or height is None:
        try:
            own = open_sequence(input_path, sequence_id=params.sequence_id, max_frames=2, work_dir=work_dir,
                                mcap_options=_mcap_options(params, with_window=False))
        except InputError as exc:
            raise InputError(f"{exc} -- to use the given calibration on this input, also give its image "
                             "width and height", code=exc.code) from None
        width, height = own.calibration.width, own.calibration.height
    return StereoCalibration(fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy, baseline_m=c.baseline_m, width=width, height=height)


# ---------------------------------------------------------------------------------------------- estimating


class DepthArchive:
    """``depth.zip``: the learned DepthNet's depth of every left image, streamed in as frames are estimated.

    Entries: ``depth/NNNNNN.png`` per source frame index, 16-bit PNG of ``round(depth_m * 256)`` (0 = no
    depth; the KITTI depth convention, at most 255.99 m), at the network's input size; ``depth/info.json``
    says so (``{"scale": 256, "unit": "m", "width", "height"}``).
    """

    SCALE = 256.0

    def __init__(self, path: Path) -> None:
        import zipfile

        self.path = path
        self.size: tuple[int, int] | None = None
        self._zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED)  # PNG is compressed already

    def __call__(self, frame_index: int, depth_m: Any) -> None:
        """Add one depth map ``(H,W)`` float metres."""
        import cv2
        import numpy as np

        depth = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        encoded = np.clip(np.rint(depth * self.SCALE), 0, 65535).astype(np.uint16)
        ok, png = cv2.imencode(".png", encoded)
        if not ok:
            raise RuntimeError(f"PNG encoding of the depth of frame {frame_index} failed")
        self._zip.writestr(f"depth/{int(frame_index):06d}.png", png.tobytes())
        self.size = (int(encoded.shape[1]), int(encoded.shape[0]))

    def close(self) -> None:
        if self.size is not None:
            width, height = self.size
            self._zip.writestr("depth/info.json", json.dumps({"scale": self.SCALE, "unit": "m", "width": width,
                                                              "height": height, "zero": "no depth"}))
        self._zip.close()


def _run_estimator(name: str, sequence: StereoSequence, params: JobParams, checkpoint: Path | None,
                   progress: PipelineProgress, should_cancel: Callable[[], bool],
                   depth_sink: DepthArchive | None = None) -> tuple[EstimateResult, dict]:
    """Run one estimator; returns its result and its configuration (for model_config.json)."""
    if name == "classical":
        from model.classical import ClassicalStereoVO

        estimator = ClassicalStereoVO()
        config = _jsonable(estimator.config)
    else:
        from model.checkpoint import load_checkpoint_config
        from model.inference import LearnedEstimator

        refine = params.refine if params.refine is not None else params.finetune.enabled
        estimator = LearnedEstimator(checkpoint, device=params.device, with_depth=depth_sink is not None,
                                     depth_sink=depth_sink, refine=refine)
        config = {"checkpoint": Path(checkpoint).name, "config": _jsonable(load_checkpoint_config(checkpoint)),
                  "refine": refine}
    progress(name, 0, sequence.length)
    result = estimator.estimate(sequence, progress=lambda done, total: progress(name, done, total),
                                should_cancel=should_cancel)
    if "checkpoint" in result.info:  # the file's name only: where the service keeps it is not the user's business
        result.info["checkpoint"] = Path(str(result.info["checkpoint"])).name
    if len(result.trajectory) < 2:
        raise InputError(f"the input has {len(result.trajectory)} usable stereo frame(s); at least 2 are needed",
                         code="too_few_frames")
    progress(name, len(result.trajectory), len(result.trajectory))
    return result, config


def _run_finetune(sequence: StereoSequence, checkpoint: Path, params: JobParams, work_dir: Path,
                  progress: PipelineProgress, should_cancel: Callable[[], bool]) -> tuple[Path, dict]:
    """Fine-tune the learned model on the job's frames through ``model.training.finetune.finetune``.

    The hook is called as ``finetune(checkpoint_path, sequence, params.finetune, out_dir=..., device=...,
    progress=progress(done, total), should_cancel=...)`` and returns the new checkpoint's path, or a tuple
    ``(path, info dict)``. Progress is stage ``finetuning`` in steps; it ends at the steps done (fewer than
    asked when the fine-tuning time limit stopped it).
    """
    try:
        module = importlib.import_module("model.training.finetune")
    except ModuleNotFoundError as exc:
        if exc.name not in ("model.training.finetune", "model.training"):
            raise
        module = None
    hook = getattr(module, "finetune", None)
    if hook is None:
        raise InputError("fine-tuning is not available in this version", code="finetune_unavailable")
    progress("finetuning", 0, params.finetune.steps)
    result = hook(checkpoint, sequence, params.finetune, out_dir=work_dir / "finetune", device=params.device,
                  progress=lambda done, total: progress("finetuning", done, total), should_cancel=should_cancel)
    path, info = result if isinstance(result, tuple) else (result, {})
    done = int(info.get("steps_done", params.finetune.steps))
    progress("finetuning", done, done)
    return Path(path), {"checkpoint": Path(path).name, **_jsonable(info)}


def _finetune_summary(info: Mapping[str, Any], params: JobParams) -> FinetuneSummary:
    """The summary's ``finetune`` block; ``checkpoint`` is ``finetune.save_as``, the name the service registers
    the adapted model under for the job's tenant (None outside the service unless the user gave one)."""
    snippets = info.get("snippets")
    return FinetuneSummary(
        checkpoint=params.finetune.save_as,
        steps=int(info.get("steps", params.finetune.steps)),
        steps_done=int(info.get("steps_done", params.finetune.steps)),
        stopped_by=str(info.get("stopped_by", "steps")),
        frames_used=int(info.get("frames_used", 0)),
        snippets=len(snippets) if isinstance(snippets, list) else int(snippets or 0),
        seconds=float(info.get("seconds", 0.0)),
        loss_first=info.get("loss_first"),
        loss_last=info.get("loss_last"),
    )


# --------------------------------------------------------------------------------------------- evaluating


def _evaluate(ground_truth: Trajectory, estimates: Mapping[str, Trajectory], alignment: str,
              warnings: list[str]) -> dict[str, Any] | None:
    """One EvaluationReport per estimate, on the frames ground truth covers; None when it covers none."""
    import numpy as np

    from model.evaluation import evaluate

    reports = {}
    for name, trajectory in estimates.items():
        common = np.intersect1d(trajectory.frame_indices, ground_truth.frame_indices)
        if len(common) < 2:
            warnings.append(f"ground truth covers {len(common)} of the {len(trajectory)} estimated frames: "
                            f"{name} not evaluated")
            continue
        if len(common) < len(trajectory):
            warnings.append(f"ground truth lacks {len(trajectory) - len(common)} of the {len(trajectory)} "
                            f"estimated frames; {name} is evaluated on the other {len(common)}")
            trajectory = trajectory.select(common)
        reports[name] = evaluate(ground_truth, trajectory, alignment, name=name)
    return reports or None


def _ground_truth_span(ground_truth: Trajectory, first: int, last: int) -> Trajectory | None:
    """Ground truth from source frame ``first`` to ``last`` (inclusive), or None when fewer than 2 poses."""
    keep = (ground_truth.frame_indices >= first) & (ground_truth.frame_indices <= last)
    if keep.sum() < 2:
        return None
    return ground_truth.select(ground_truth.frame_indices[keep])


# ------------------------------------------------------------------------------------------------ writing


def _jsonable(value: Any) -> Any:
    """Dataclasses, pydantic models, numpy values, paths and containers -> plain JSON values."""
    import numpy as np

    if hasattr(value, "model_dump"):
        return value.model_dump(mode="json")
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _jsonable(dataclasses.asdict(value))
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)


def _in_ground_truth_world(ground_truth: Trajectory | None, estimates: Mapping[str, Trajectory],
                           alignment: str) -> dict[str, Trajectory]:
    """Estimates mapped into ground truth's world frame for display (top view, MCAP), with the job's alignment.

    Each estimate (``T_world_cam`` starting at the identity) is re-expressed so that it starts at ground
    truth's pose of its first frame (``T_gtworld_cam``), then aligned as the evaluation aligns it. Without
    ground truth covering the estimate, it is returned unchanged.
    """
    import numpy as np

    from model.evaluation import aligned_in_ground_truth_frame

    if ground_truth is None or len(ground_truth) < 2:
        return dict(estimates)
    shown = {}
    for name, trajectory in estimates.items():
        common = np.intersect1d(trajectory.frame_indices, ground_truth.frame_indices)
        if len(common) < 2 or common[0] != trajectory.frame_indices[0]:
            shown[name] = trajectory
            continue
        T_gtfirst_cam = aligned_in_ground_truth_frame(ground_truth, trajectory.select(common), alignment)
        shown[name] = Trajectory(ground_truth.T_world_cam[0] @ T_gtfirst_cam.T_world_cam, T_gtfirst_cam.timestamps_s,
                                 T_gtfirst_cam.frame_indices)
    return shown


def _render_plots(plot_dir: Path, ground_truth: Trajectory | None, shown: Mapping[str, Trajectory],
                  evaluation: Mapping[str, Any] | None) -> dict[str, bytes]:
    """Render the plots into ``plot_dir``; returns file name -> PNG bytes.

    ``shown`` are the estimates in ground truth's world frame (see :func:`_in_ground_truth_world`).
    """
    from model import plots

    plot_dir.mkdir(parents=True, exist_ok=True)
    made = {}
    plots.plot_top_view(plot_dir / "top_view.png", ground_truth, dict(shown))
    made["top_view.png"] = (plot_dir / "top_view.png").read_bytes()
    if evaluation:
        plots.plot_errors_vs_length(plot_dir / "errors_vs_length.png", dict(evaluation))
        plots.plot_errors_vs_speed(plot_dir / "errors_vs_speed.png", dict(evaluation))
        made["errors_vs_length.png"] = (plot_dir / "errors_vs_length.png").read_bytes()
        made["errors_vs_speed.png"] = (plot_dir / "errors_vs_speed.png").read_bytes()
    return made


def _write_mcap(path: Path, trajectory: Trajectory, ground_truth: Trajectory | None) -> None:
    """``trajectory.mcap`` (written atomically by the writer): the estimate and, when known, ground truth.

    The writer moves the estimate rigidly onto ground truth's pose at their first common frame, so the two
    start together in the log's ``map`` frame; no alignment is applied.
    """
    from model.data.mcap_writer import write_trajectory_mcap

    write_trajectory_mcap(path, trajectory, ground_truth=ground_truth)


def _remove_stale(out_dir: Path, written: list[str]) -> None:
    """Delete pipeline artifacts a previous run left that this run did not write, and orphaned temp files."""
    for name in ARTIFACT_NAMES:
        if name not in written:
            (out_dir / name).unlink(missing_ok=True)
        for tmp in out_dir.glob(f".{name}.*.tmp"):
            tmp.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------------ the job


@contextlib.contextmanager
def _scratch(work_dir: Path | None) -> Iterator[Path]:
    if work_dir is not None:
        work_dir = Path(work_dir)
        work_dir.mkdir(parents=True, exist_ok=True)
        yield work_dir
    else:
        with tempfile.TemporaryDirectory(prefix="tgvo-job-") as tmp:
            yield Path(tmp)


def _cancel_check(should_cancel: Callable[[], bool] | None, time_limit_s: float | None,
                  started: float) -> Callable[[], bool]:
    """``should_cancel`` that also fails the job (InputError ``time_limit``) once ``time_limit_s`` is spent."""

    def check() -> bool:
        if time_limit_s is not None and time.monotonic() - started > time_limit_s:
            raise InputError(f"the job ran past its time limit of {time_limit_s:g} s", code="time_limit")
        return bool(should_cancel is not None and should_cancel())

    return check


def run_pipeline(input_path: Path, out_dir: Path, params: JobParams, *, work_dir: Path | None = None,
                 progress: PipelineProgress | None = None, should_cancel: Callable[[], bool] | None = None,
                 resolve_checkpoint: Callable[[str], Path] | None = None) -> JobSummary:
    """Run one job: open ``input_path``, estimate, evaluate, and write the artifacts into ``out_dir``.

    Args:
        input_path: a KITTI layout, a folder layout, an archive (.zip, .tar, .tar.gz) or an .mcap log.
        out_dir: where the artifacts go (created; files this pipeline owns are replaced, see module docstring).
        params: the job's parameters.
        work_dir: scratch space (archive extraction, fine-tuning); a temporary folder when None. It must
            outlive nothing: the pipeline is done with it when it returns.
        progress: ``progress(stage, done, total_or_None)``, stages as in :data:`STAGES`.
        should_cancel: polled between stages and every few frames; True raises CancelledError.
        resolve_checkpoint: checkpoint name -> file (the service knows tenants' checkpoints);
            :func:`default_checkpoint_resolver` when None.

    Returns:
        the job's :class:`~api_schemas.jobs.JobSummary` (also the ``summary`` of ``report.json``).

    Raises:
        InputError: the input or the parameters are unusable (message says why), or the time limit passed.
        CancelledError: ``should_cancel()`` returned True.
    """
    started = time.monotonic()
    report = progress or (lambda stage, done, total: None)
    cancel = _cancel_check(should_cancel, params.time_limit_s, started)
    resolve = resolve_checkpoint or default_checkpoint_resolver
    out_dir = Path(out_dir)
    names = ["classical", "learned"] if params.estimator == "both" else [params.estimator]
    warnings: list[str] = []

    with _scratch(work_dir) as scratch:
        checkpoint = resolve(params.checkpoint) if "learned" in names else None
        if checkpoint is not None and not Path(checkpoint).is_file():
            raise InputError(f"checkpoint {params.checkpoint!r} resolves to {checkpoint}, which does not exist",
                             code="no_checkpoint")

        report("opening", 0, None)
        sequence = open_job_sequence(Path(input_path), params, scratch)
        report("opening", 1, 1)
        check_cancel(cancel)

        finetune_info = None
        finetuned = None
        if params.finetune.enabled:  # the estimators below then run the adapted weights
            checkpoint, finetune_info = _run_finetune(sequence, checkpoint, params, scratch, report, cancel)
            finetuned = checkpoint
            check_cancel(cancel)

        results: dict[str, EstimateResult] = {}
        configs: dict[str, Any] = {}
        depth = DepthArchive(scratch / "depth.zip") if params.outputs.depth and "learned" in names else None
        if params.outputs.depth and depth is None:
            warnings.append("depth maps come from the learned estimator; none written for estimator 'classical'")
        for name in names:
            try:
                results[name], configs[name] = _run_estimator(name, sequence, params, checkpoint, report, cancel,
                                                              depth if name == "learned" else None)
            finally:
                if depth is not None and name == "learned":
                    depth.close()
            check_cancel(cancel)

        primary = "learned" if "learned" in names else names[0]
        estimates = {name: results[name].trajectory for name in names}
        primary_traj = estimates[primary]

        report("evaluating", 0, len(names))
        ground_truth = sequence.ground_truth
        gt_span = None
        evaluation = None
        if ground_truth is not None and len(ground_truth) >= 2:
            gt_span = _ground_truth_span(ground_truth, int(primary_traj.frame_indices[0]),
                                         int(primary_traj.frame_indices[-1]))
            evaluation = _evaluate(ground_truth, estimates, params.alignment, warnings)
        disagreement = None
        if params.estimator == "both":
            from model.disagreement import compare_trajectories

            disagreement = compare_trajectories(estimates["learned"], estimates["classical"],
                                                params.disagreement_threshold, names=("learned", "classical"))
        report("evaluating", len(names), len(names))
        check_cancel(cancel)

        written = _artifact_names(params, names, evaluation is not None, depth is not None, finetuned is not None)
        summary = JobSummary(
            sequence=sequence.name,
            frames=len(primary_traj),
            pairs=len(primary_traj) - 1,
            estimators=names,
            primary_estimator=primary,
            path_length_m=primary_traj.path_length_m(),
            path_lengths_m={name: traj.path_length_m() for name, traj in estimates.items()},
            gt_path_length_m=None if gt_span is None else gt_span.path_length_m(),
            duration_s=float(primary_traj.timestamps_s[-1] - primary_traj.timestamps_s[0]),
            processing_s=0.0,
            evaluation=evaluation,
            disagreement=None if disagreement is None else disagreement.summary(),
            finetune=None if finetune_info is None else _finetune_summary(finetune_info, params),
            artifacts=written,
            warnings=warnings,
        )
        job_report = JobReport(
            summary=summary,
            params=params,
            sequence=SequenceReport(
                name=sequence.name,
                frames=len(primary_traj),
                first_index=int(primary_traj.frame_indices[0]),
                last_index=int(primary_traj.frame_indices[-1]),
                calibration=_jsonable(sequence.calibration.to_dict()),
                has_ground_truth=ground_truth is not None,
                info=_jsonable(sequence.info),
            ),
            estimators={name: EstimatorRun(info=_jsonable(results[name].info), frames=_jsonable(results[name].frames))
                        for name in names},
            disagreement_frames=None if disagreement is None else disagreement.rows(),
            finetune=finetune_info,
        )
        _write_artifacts(out_dir, scratch, job_report, estimates, primary, gt_span or ground_truth, configs,
                         report, cancel, started, finetuned)
        _remove_stale(out_dir, written)
    return job_report.summary


def _artifact_names(params: JobParams, names: list[str], evaluated: bool, depth: bool,
                    finetuned: bool = False) -> list[str]:
    """The files this run writes, in writing order (report.json last)."""
    out = ["params.json", "model_config.json", "trajectory.kitti.txt", "trajectory.tum"]
    if len(names) > 1:
        out += ["trajectory.classical.kitti.txt", "trajectory.classical.tum"]
    if depth:
        out.append("depth.zip")
    if finetuned:
        out.append(FINETUNED_ARTIFACT)
    if params.outputs.mcap:
        out.append("trajectory.mcap")
    if params.outputs.plots:
        out.append("top_view.png")
        if evaluated:
            out += ["errors_vs_length.png", "errors_vs_speed.png"]
    if params.outputs.html:
        out.append("report.html")
    out.append("report.json")
    return out


def _write_artifacts(out_dir: Path, scratch: Path, job_report: JobReport, estimates: Mapping[str, Trajectory],
                     primary: str, ground_truth: Trajectory | None, configs: Mapping[str, Any],
                     progress: PipelineProgress, should_cancel: Callable[[], bool], started: float,
                     finetuned: Path | None = None) -> None:
    """Write every artifact named in ``job_report.summary.artifacts`` into ``out_dir``, atomically each
    (``finetuned`` is the fine-tuned checkpoint, moved in as ``finetuned.ckpt``)."""
    from model.trajectory import write_kitti, write_tum
    from services.report_html import render_report_html

    out_dir.mkdir(parents=True, exist_ok=True)
    names = job_report.summary.artifacts
    params = job_report.params
    evaluation = job_report.summary.evaluation
    total = len(names)
    progress("writing", 0, total)

    shown = _in_ground_truth_world(ground_truth, estimates, params.alignment)
    images: dict[str, bytes] = {}
    if params.outputs.plots or params.outputs.html:
        images = _render_plots(scratch / "plots", ground_truth, shown, evaluation)
    for done, name in enumerate(names):
        check_cancel(should_cancel)
        path = out_dir / name
        if name in ("report.html", "report.json") and not job_report.summary.processing_s:
            job_report.summary.processing_s = time.monotonic() - started  # the reports carry one figure
        if name == "params.json":
            atomic_write_text(path, params.model_dump_json(indent=2) + "\n")
        elif name == "model_config.json":
            atomic_write_text(path, json.dumps({"primary_estimator": primary, **configs}, indent=2) + "\n")
        elif name == "trajectory.kitti.txt":
            write_kitti(estimates[primary], path)
        elif name == "trajectory.tum":
            write_tum(estimates[primary], path)
        elif name == "trajectory.classical.kitti.txt":
            write_kitti(estimates["classical"], path)
        elif name == "trajectory.classical.tum":
            write_tum(estimates["classical"], path)
        elif name == "trajectory.mcap":
            _write_mcap(path, estimates[primary], ground_truth)
        elif name == "depth.zip":
            atomic_move(scratch / "depth.zip", path)
        elif name == FINETUNED_ARTIFACT:
            atomic_move(finetuned, path)
        elif name in PLOT_TITLES:
            atomic_write_bytes(path, images[name])
        elif name == "report.html":
            titled = {PLOT_TITLES[k]: v for k, v in images.items()}
            atomic_write_text(path, render_report_html(job_report, titled))
        elif name == "report.json":
            atomic_write_text(path, job_report.model_dump_json(indent=1) + "\n")
        progress("writing", done + 1, total)
