"""TAPE as an estimator: the training-only pose network run on a sequence, for the accuracy table.

The seed paper infers with F2FPE alone (:mod:`model.inference`) and reports TAPE's own poses beside it
(they are worse: TAPE reads depth and flow that are themselves estimated from the images F2FPE sees).
:class:`TapeEstimator` reproduces that row. The sequence is cut into consecutive windows of the checkpoint's
training window length ``n`` (``config.data.window``), each window sharing its first frame with the previous
window's last, so every pair ``(t, t+1)`` is predicted exactly once; a last, shorter remainder is predicted
inside the full window that ends at the last frame. For each window DepthNet gives the left inverse depths,
the pair network gives the forward flows (the Final Flow Generator's finest flow, or the IFG's when there is
no FFG) and TAPE maps the DF-Groups (and, for a TAPE that refines the pair network's poses, those poses) to
the window's ``T_t_t1``; the steps are integrated like F2FPE's.
Stationary frames are held at the identity as in :class:`~model.inference.LearnedEstimator`.
"""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.errors import InputError
from model.estimator import CancelFn, EstimateResult, ProgressFn, check_cancel
from model.geometry import pose_vector_to_matrix, rotation_angle
from model.inference import load_cached
from model.networks.framework import flow_scale_px
from model.networks.tape import make_df_groups
from model.sequence import StereoSequence
from model.stationary import NEIGHBOUR_FLAGS, CameraMotion, StationaryDetector, hold_step, neighbour_flag_counts, \
    settle_with_neighbours
from model.training.data import resize_rgb
from model.training.trainer import resolve_device
from model.trajectory import Trajectory


class TapeEstimator:
    """Poses from TAPE over windows of a trained checkpoint (which must have been trained with TAPE).

    Args:
        checkpoint_path: a ``.ckpt`` with DepthNet, the pair network and TAPE.
        device: ``auto`` (CUDA when available), ``cpu``, ``cuda``...
        hold_stationary: hold the pose where :class:`model.stationary.StationaryDetector` says the camera
            stands still, and the position where it says the camera only rotated.
    """

    name = "tape"

    def __init__(self, checkpoint_path: str | Path, device: str = "auto", hold_stationary: bool = True) -> None:
        self.checkpoint_path = Path(checkpoint_path)
        self.device = resolve_device(device)
        self.hold_stationary = hold_stationary

    def estimate(self, sequence: StereoSequence, progress: ProgressFn | None = None,
                 should_cancel: CancelFn | None = None) -> EstimateResult:
        """Estimate ``T_world_cam`` of every frame (first at the identity); see the module docstring."""
        check_cancel(should_cancel)
        net, config = load_cached(self.checkpoint_path, self.device, ("depth", "pose", "tape"))
        if net.tape is None:
            raise InputError(f"{self.checkpoint_path.name}: this checkpoint was trained without TAPE",
                             code="no_tape")
        window = config.data.window
        h, w = config.model.height, config.model.width
        K = torch.tensor(sequence.calibration.scaled_to(w, h).K, dtype=torch.float32, device=self.device)
        detector = None
        if self.hold_stationary:
            detector = StationaryDetector(K=sequence.calibration.K)
        images: list[torch.Tensor] = []  # frames since the last predicted window's last frame (inclusive)
        recent: deque[torch.Tensor] = deque(maxlen=window)  # the last `window` frames
        motions: list[CameraMotion] = []
        indices: list[int] = []
        stamps: list[float] = []
        vectors: list[np.ndarray] = []  # one T_t_t1 vector per pair, in order
        started = time.perf_counter()
        for frame in sequence:
            left = resize_rgb(frame.left, w, h)
            images.append(torch.from_numpy(np.ascontiguousarray(left)).permute(2, 0, 1).float().div_(255.0))
            recent.append(images[-1])
            motions.append(detector.update_motion(frame.left) if detector is not None else CameraMotion.MOVING)
            indices.append(int(frame.index))
            stamps.append(float(frame.timestamp_s))
            if len(images) == window:  # a full window of new pairs is waiting
                vectors.extend(self._window_poses(net, images, K))
                del images[: len(images) - 1]  # keep the shared frame only
                check_cancel(should_cancel)
                if progress is not None:
                    progress(len(indices), sequence.length)
        if not indices:
            raise InputError(f"sequence {sequence.name!r} has no frames", code="empty_sequence")
        remaining = len(indices) - 1 - len(vectors)
        if remaining > 0:  # predicted inside the last full window (or all frames, when fewer)
            vectors.extend(self._window_poses(net, list(recent), K)[-remaining:])
        frames: list[dict[str, Any]] = [{"index": indices[0], "stationary": False}]
        steps = []
        pair_motions = motions[1:]  # the detector's verdict on each pair
        held: list[CameraMotion] = []  # the verdicts integrated so far
        for k, vector in enumerate(vectors):
            motion = settle_with_neighbours(pair_motions[k], held[-2:], pair_motions[k + 1:k + 3])
            held.append(motion)
            T = hold_step(pose_vector_to_matrix(vector), motion)
            steps.append(T)
            frames.append({"index": indices[k + 1], "stationary": motion is CameraMotion.STATIONARY,
                           "motion": motion.value,
                           "translation_m": float(np.linalg.norm(T[:3, 3])),
                           "rotation_deg": float(np.degrees(rotation_angle(T[:3, :3]))),
                           "raw_pose": [float(v) for v in vector]})
            if motion is not pair_motions[k]:
                frames[-1].update({"image_motion": pair_motions[k].value, NEIGHBOUR_FLAGS[pair_motions[k]]: True})
        relative = np.stack(steps) if steps else np.empty((0, 4, 4))
        trajectory = Trajectory.from_relative(relative, np.asarray(stamps), np.asarray(indices))
        if progress is not None:
            progress(len(indices), sequence.length)
        info = {"name": self.name, "checkpoint": str(self.checkpoint_path), "device": str(self.device),
                "preset": config.preset, "window": window, "pairs": len(steps),
                "hold_stationary": self.hold_stationary,
                "stationary_frames": int(sum(f["stationary"] for f in frames)),
                **neighbour_flag_counts(frames),
                "elapsed_s": time.perf_counter() - started}
        return EstimateResult(trajectory=trajectory, frames=frames, info=info)

    @torch.no_grad()
    def _window_poses(self, net, images: list[torch.Tensor], K: torch.Tensor) -> list[np.ndarray]:
        """TAPE's ``T_t_t1`` vectors ``[(6,)] * (n-1)`` for one window of ``n`` left images ``(3,H,W)``."""
        x = torch.stack(images).to(self.device)
        n = len(images)
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.device.type == "cuda"):
            disparity = net.depth_net(x)[0][:, :1].float()
            out = net.pose_net(x[:-1], x[1:], K.expand(n - 1, 3, 3), need_flow=True)
            flow = (out.flows[0] if out.flows is not None else out.initial_flow).float()
            groups = make_df_groups(disparity[None], flow[None], net.config.depth.max_disp,
                                    flow_scale_px(net.config))
            pair_poses = out.pose[None].float() if net.tape.refines_pair_poses else None
            poses = net.tape(groups, K.reshape(1, 3, 3), pair_poses)[0].float()
        return list(poses.cpu().numpy().astype(np.float64))
