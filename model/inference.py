"""The learned estimator: F2FPE's pose path over a stereo sequence, integrated into a trajectory.

:class:`LearnedEstimator` implements :class:`model.estimator.Estimator` (``name = "learned"``). Per the
seed paper, inference runs only the pair pose network (F2FPE, or the Baseline variant a checkpoint was
trained as): IFG -> Feature Encoder -> Pose Estimator on each consecutive pair of left images, resized to
the network input size; DepthNet, the Final Flow Generator and TAPE are not built unless depth is asked for
(``with_depth``). Pairs are batched; each predicted ``T_t_t1`` (frame t+1 -> frame t) is integrated by
:meth:`Trajectory.from_relative`. When :mod:`model.stationary` judges the vehicle stationary, the step is
held at the identity (``hold_stationary``, on by default), which the paper names as its failure case on
KITTI 07; when it judges that the camera only rotated (a stopping car pitching on its suspension), the
step keeps the network's rotation and its translation is zeroed. A "stationary" verdict right after a
"moving" one, or after one that this check overruled while the steps shrink, stands only where the network's
own step is shorter than 5 mm (:func:`model.stationary.confirm_motion`): a slow last step before a stop
barely moves the image, but the network sees it. Each verdict is read with its neighbours
(:func:`model.stationary.settle_with_neighbours`): a lone "moving" inside a stop is held, and a "rotating"
between moving ones, a slow step, is integrated as moving. So each pair is integrated once the next two
frames have been read.

With ``refine`` (beyond the paper, off by default) each network step's length is refined by direct photometric
alignment of the pair with DepthNet's depth of its second frame (:mod:`model.pose_refinement`, ``length``
mode: the network's rotation and direction of travel are kept). The step length then follows DepthNet's
metric depth, which is right on the rig the model was trained or fine-tuned on and wrong on another: the
service turns it on by default only for jobs that fine-tune first. With ``mirror_average`` (beyond the paper, off
by default) each step is the mean of the network's reading of the pair and of the mirrored pair, the flipped
right images (:mod:`model.mirror`).

Loaded networks are cached per process, keyed by (checkpoint path, its mtime, device, parts), so a worker
reuses a model across jobs and picks up a replaced checkpoint file.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from model.checkpoint import load_framework
from model.errors import InputError
from model.estimator import CancelFn, EstimateResult, ProgressFn, check_cancel
from model.geometry import average_motions, pose_vector_to_matrix, project_to_rotation, rotation_angle
from model.mirror import left_motion_from_mirrored, mirrored_intrinsics
from model.networks.depth_net import disparity_to_depth
from model.networks.framework import VOFramework
from model.pose_refinement import RefinementConfig, refine_relative_poses, rgb_to_gray
from model.sequence import StereoSequence
from model.stationary import NEIGHBOUR_FLAGS, CameraMotion, StationaryConfig, StationaryDetector, confirm_motion, \
    hold_step, neighbour_flag_counts, settle_with_neighbours
from model.training.config import TrainConfig
from model.training.data import resize_rgb
from model.training.trainer import resolve_device
from model.trajectory import Trajectory

DepthSink = Callable[[int, np.ndarray], None]
"""``sink(frame_index, depth)`` receives each left image's depth ``(H,W)`` float32 metres (network size)."""

_CACHE_SIZE = 4
_cache: OrderedDict[tuple, tuple[VOFramework, TrainConfig]] = OrderedDict()
_cache_lock = threading.Lock()


def load_cached(checkpoint_path: str | Path, device: torch.device,
                parts: tuple[str, ...]) -> tuple[VOFramework, TrainConfig]:
    """The framework parts of a checkpoint on ``device``, from the process-wide cache when it is current."""
    path = Path(checkpoint_path).resolve()
    if not path.is_file():
        raise InputError(f"{checkpoint_path}: checkpoint file not found", code="not_found")
    key = (str(path), path.stat().st_mtime_ns, str(device), parts)
    with _cache_lock:
        if key in _cache:
            _cache.move_to_end(key)
            return _cache[key]
        net, config, _ = load_framework(path, parts, device)
        net.requires_grad_(False)
        _cache[key] = (net, config)
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
        return net, config


class _Pair(NamedTuple):
    """A queued frame pair: left images ``(3,h,w)`` in [0,1] at the network size, the stop detector's verdict
    (and whether it saw byte-identical images), and, for mirror averaging only, the horizontally flipped right
    images."""

    img_t: torch.Tensor
    img_t1: torch.Tensor
    motion: CameraMotion
    identical: bool
    mirrored_t: torch.Tensor | None = None
    mirrored_t1: torch.Tensor | None = None


def clear_cache() -> None:
    """Forget every cached network (tests, or to free memory)."""
    with _cache_lock:
        _cache.clear()


class LearnedEstimator:
    """F2FPE-based stereo VO from a trained checkpoint.

    Args:
        checkpoint_path: a ``.ckpt`` written by the trainer (weights + config).
        device: ``auto`` (CUDA when available), ``cpu``, ``cuda``...
        batch_size: frame pairs per network call.
        with_depth: also run DepthNet on every left image; per-frame diagnostics then carry the median depth
            and ``depth_sink`` (if given) receives each depth map.
        hold_stationary: hold the pose when :class:`model.stationary.StationaryDetector` says the camera
            stands still, and the position when it says the camera only rotated; a "stationary" right after a
            "moving" (or after one that check overruled, while the steps shrink) is checked against the
            network's step (:func:`model.stationary.confirm_motion`).
        depth_sink: see :data:`DepthSink`.
        refine: refine each network pose by direct photometric alignment with DepthNet's depth of the pair's
            second frame (:mod:`model.pose_refinement`; beyond the paper, builds DepthNet).
        refinement: the refinement's settings.
        mirror_average: also run the pose network on each mirrored pair (flipped right images) and average
            the two readings (:mod:`model.mirror`; beyond the paper, twice the pose network's time).
        stationary: the stop detector's thresholds (None: :class:`model.stationary.StationaryConfig`'s
            defaults).
    """

    name = "learned"

    def __init__(self, checkpoint_path: str | Path, device: str = "auto", batch_size: int = 8,
                 with_depth: bool = False, hold_stationary: bool = True, depth_sink: DepthSink | None = None,
                 refine: bool = False, refinement: RefinementConfig = RefinementConfig(),
                 mirror_average: bool = False, stationary: StationaryConfig | None = None) -> None:
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        self.checkpoint_path = Path(checkpoint_path)
        self.device = resolve_device(device)
        self.batch_size = batch_size
        self.with_depth = with_depth
        self.hold_stationary = hold_stationary
        self.depth_sink = depth_sink
        self.refine = refine
        self.refinement = refinement
        self.mirror_average = mirror_average
        self.stationary = stationary

    def _model(self) -> tuple[VOFramework, TrainConfig]:
        parts = ("pose", "depth") if self.with_depth or self.refine else ("pose",)
        return load_cached(self.checkpoint_path, self.device, parts)

    def estimate(self, sequence: StereoSequence, progress: ProgressFn | None = None,
                 should_cancel: CancelFn | None = None) -> EstimateResult:
        """Estimate ``T_world_cam`` of every frame (first at the identity); see the class docstring."""
        check_cancel(should_cancel)
        net, config = self._model()
        h, w = config.model.height, config.model.width
        calib = sequence.calibration.scaled_to(w, h)
        K = torch.tensor(calib.K, dtype=torch.float32, device=self.device)
        detector = None
        if self.hold_stationary:
            detector = StationaryDetector(self.stationary, K=sequence.calibration.K)
        total = sequence.length
        indices: list[int] = []
        stamps: list[float] = []
        frames: list[dict[str, Any]] = []
        steps: list[np.ndarray] = []
        pending: list[_Pair] = []
        predicted: list[tuple[_Pair, np.ndarray, np.ndarray, float]] = []  # (pair, vector, T_net, s/pair), undecided
        verdicts: list[CameraMotion] = []  # the detector's verdict on every pair queued so far
        integrated: list[CameraMotion] = []  # the verdicts integrated, for decided pairs
        previous_settled: CameraMotion | None = None  # the last decided pair's verdict read with its neighbours
        depth_queue: list[tuple[int, torch.Tensor]] = []
        prev: torch.Tensor | None = None
        prev_mirrored: torch.Tensor | None = None
        started = time.perf_counter()
        network_s = 0.0
        refined = 0

        def decide(final: bool) -> None:
            """Integrate the predicted pairs whose next verdict is known (all of them when ``final``)."""
            nonlocal previous_settled
            while predicted and (final or len(steps) + 2 < len(verdicts)):
                pair, vector, T_net, seconds = predicted.pop(0)
                k = len(steps)
                settled = settle_with_neighbours(pair.motion, integrated[-2:], verdicts[k + 1:k + 3])
                # confirm_motion overruled the last pair where its integrated verdict is not its settled one;
                # an overruled step is integrated unchanged
                overruled_m = float(np.linalg.norm(steps[-1][:3, 3])) \
                    if integrated and integrated[-1] is not previous_settled else None
                motion = confirm_motion(settled, T_net, previous_settled, identical=pair.identical,
                                        config=self.stationary, previous_overruled_m=overruled_m)
                previous_settled = settled
                integrated.append(motion)
                T = hold_step(T_net, motion)
                steps.append(T)
                frame = frames[len(steps)]
                frame.update(stationary=motion is CameraMotion.STATIONARY, motion=motion.value,
                             time_ms=1000.0 * seconds, translation_m=float(np.linalg.norm(T[:3, 3])),
                             rotation_deg=float(np.degrees(rotation_angle(T[:3, :3]))),
                             raw_pose=[float(v) for v in vector])
                if motion is not pair.motion:
                    frame["image_motion"] = pair.motion.value
                    if settled is not pair.motion:
                        frame[NEIGHBOUR_FLAGS[pair.motion]] = True

        def flush(final: bool = False) -> None:
            nonlocal network_s, refined
            if pending:
                t0 = time.perf_counter()
                poses, steps_T = self._predict(net, pending, K, calib)
                dt = time.perf_counter() - t0
                network_s += dt
                if self.refine:
                    steps_T, accepted = self._refine(net, pending, steps_T, K, calib)
                    refined += int(accepted.sum())
                predicted.extend((pair, vector, T_net, dt / len(pending))
                                 for pair, vector, T_net in zip(pending, poses, steps_T))
                pending.clear()
            decide(final)
            if depth_queue:
                self._depths(net, depth_queue, calib, frames, indices)
                depth_queue.clear()
            check_cancel(should_cancel)
            if progress is not None:
                progress(len(indices), total)

        for frame in sequence:
            img = _network_image(frame.left, w, h)
            mirrored = _network_image(frame.right, w, h).flip(-1) if self.mirror_average else None
            motion = detector.update_motion(frame.left) if detector is not None else CameraMotion.MOVING
            indices.append(int(frame.index))
            stamps.append(float(frame.timestamp_s))
            frames.append({"index": int(frame.index), "stationary": False, "time_ms": 0.0})
            if prev is not None:
                identical = detector is not None and detector.last_evidence is not None \
                    and detector.last_evidence.identical
                pending.append(_Pair(prev, img, motion, identical, prev_mirrored, mirrored))
                verdicts.append(motion)
            if self.with_depth:
                depth_queue.append((len(indices) - 1, img))
            prev, prev_mirrored = img, mirrored
            if len(pending) >= self.batch_size or len(depth_queue) >= self.batch_size:
                flush()
        flush(final=True)
        if not indices:
            raise InputError(f"sequence {sequence.name!r} has no frames", code="empty_sequence")
        relative = np.stack(steps) if steps else np.empty((0, 4, 4))
        trajectory = Trajectory.from_relative(relative, np.asarray(stamps), np.asarray(indices))
        elapsed = time.perf_counter() - started
        info = {
            "name": self.name, "checkpoint": str(self.checkpoint_path), "device": str(self.device),
            "preset": config.preset, "ablation": config.model.ablation, "ifg": config.model.ifg.kind,
            "input_size": [h, w], "batch_size": self.batch_size, "pairs": len(steps),
            "hold_stationary": self.hold_stationary,
            "refine": self.refine, "refined_pairs": refined if self.refine else None,
            "mirror_average": self.mirror_average,
            "stationary_frames": int(sum(f["stationary"] for f in frames)),
            "rotation_only_frames": int(sum(f.get("motion") == CameraMotion.ROTATING.value for f in frames)),
            "overruled_frames": int(sum("image_motion" in f for f in frames)),
            **neighbour_flag_counts(frames),
            "network_pairs_per_s": len(steps) / network_s if network_s > 0 else None,
            "elapsed_s": elapsed,
        }
        return EstimateResult(trajectory=trajectory, frames=frames, info=info)

    def _predict(self, net: VOFramework, pairs: list[_Pair], K: torch.Tensor, calib
                 ) -> tuple[np.ndarray, list[np.ndarray]]:
        """The network's pose vectors ``(P,6)`` of ``T_t_t1`` for the queued pairs (the direct reading) and the
        ``(4,4)`` steps: the direct reading, or with ``mirror_average`` its mean with the mirrored one."""
        vectors = self._pose_vectors(net, [p.img_t for p in pairs], [p.img_t1 for p in pairs], K)
        steps = [pose_vector_to_matrix(vector) for vector in vectors]
        if self.mirror_average:
            K_mirrored = torch.tensor(mirrored_intrinsics(calib.K, calib.width), dtype=torch.float32,
                                      device=self.device)
            mirrored = self._pose_vectors(net, [p.mirrored_t for p in pairs], [p.mirrored_t1 for p in pairs],
                                          K_mirrored)
            steps = [average_motions(T, left_motion_from_mirrored(pose_vector_to_matrix(v), calib.baseline_m))
                     for T, v in zip(steps, mirrored)]
        return vectors, steps

    @torch.no_grad()
    def _pose_vectors(self, net: VOFramework, images_t: list[torch.Tensor], images_t1: list[torch.Tensor],
                      K: torch.Tensor) -> np.ndarray:
        """Pose vectors ``(P,6)`` of ``T_t_t1`` for image pairs ``(3,h,w)`` taken with intrinsics ``K``."""
        img0 = torch.stack(images_t).to(self.device)
        img1 = torch.stack(images_t1).to(self.device)
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.device.type == "cuda"):
            out = net.pose_net(img0, img1, K.expand(len(images_t), 3, 3), need_flow=False)
        return out.pose.float().cpu().numpy().astype(np.float64)

    @torch.no_grad()
    def _refine(self, net: VOFramework, pairs: list[_Pair],
                steps: list[np.ndarray], K: torch.Tensor, calib) -> tuple[list[np.ndarray], np.ndarray]:
        """The queued pairs' ``T_t_t1`` refined by :func:`model.pose_refinement.refine_relative_poses` with
        DepthNet's depth of each second frame; returns the poses and which pairs the refinement changed."""
        img0 = torch.stack([p.img_t for p in pairs]).to(self.device)
        img1 = torch.stack([p.img_t1 for p in pairs]).to(self.device)
        depth = self._metric_depth(net, img1, calib)
        n = len(pairs)
        T0 = torch.from_numpy(np.stack(steps)).float().to(self.device)
        result = refine_relative_poses(rgb_to_gray(img0), rgb_to_gray(img1), depth, K.expand(n, 3, 3), T0,
                                       self.refinement)
        accepted = result.accepted.cpu().numpy()
        out = []
        for T_net, T_refined, ok in zip(steps, result.T_source_target.double().cpu().numpy(), accepted):
            T = T_net.copy()  # fp64: the network's rotation is kept to the last digit in ``length`` mode
            if ok:
                T[:3, 3] = T_refined[:3, 3]
                if self.refinement.mode == "se3":
                    T[:3, :3] = project_to_rotation(T_refined[:3, :3])
            out.append(T)
        return out, accepted

    def _metric_depth(self, net: VOFramework, images: torch.Tensor, calib) -> torch.Tensor:
        """DepthNet's left depth ``(B,1,h,w)`` metres of ``images (B,3,h,w)`` on this device, at ``calib``."""
        disp = net.depth_net(images)[0][:, :1].float()
        n = images.shape[0]
        return disparity_to_depth(disp, torch.full((n,), calib.fx, device=self.device),
                                  torch.full((n,), calib.baseline_m, device=self.device), calib.width)

    @torch.no_grad()
    def _depths(self, net: VOFramework, queue: list[tuple[int, torch.Tensor]], calib, frames: list[dict],
                indices: list[int]) -> None:
        images = torch.stack([img for _, img in queue]).to(self.device)
        depth = self._metric_depth(net, images, calib)[:, 0].cpu().numpy()
        for (pos, _), d in zip(queue, depth):
            frames[pos]["median_depth_m"] = float(np.median(d))
            if self.depth_sink is not None:
                self.depth_sink(indices[pos], d.astype(np.float32))


def _network_image(rgb: np.ndarray, width: int, height: int) -> torch.Tensor:
    """An ``(H,W,3)`` uint8 image -> ``(3,height,width)`` float32 in [0,1] at the network size."""
    small = resize_rgb(rgb, width, height)
    return torch.from_numpy(np.ascontiguousarray(small)).permute(2, 0, 1).float().div_(255.0)
