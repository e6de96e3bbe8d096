"""Training data: sequences resized once into frame stores, and random windows drawn from them.

A :class:`StereoSequence` streams; training needs random access. :class:`FrameStore` reads a sequence
once, resizes every stereo pair to the network input size and keeps the frames as uint8 ``(n,2,H,W,3)``,
in memory or in a memory-mapped file under ``cache_dir`` (reused by later runs: KITTI 00-08 at the ``cpu``
preset's 96x320 is ~4 GB). :class:`WindowSampler` draws windows of consecutive frames and applies the
photometric and mirror augmentation of :class:`~model.training.config.DataConfig`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from model.atomic import atomic_write_text
from model.camera import StereoCalibration, parse_image_size
from model.errors import InputError
from model.mirror import MIRROR_X, mirrored_intrinsics, mirrored_motion_from_left
from model.sequence import StereoSequence
from model.training.config import DataConfig
from model.training.objective import Batch
from model.training.pose_hints import POSE_HINTS_VERSION, sequence_pose_hints
from model.training.stereo_hints import HINTS_VERSION, sequence_hints


def resize_rgb(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(H,W,3)`` uint8 -> ``(height,width,3)`` uint8 (area interpolation when shrinking)."""
    if image.shape[1] == width and image.shape[0] == height:
        return image
    shrink = width < image.shape[1]
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


@dataclass
class FrameStore:
    """One sequence at the network size.

    Attributes:
        name: the sequence's name.
        frames: ``(n,2,H,W,3)`` uint8, ``[:,0]`` left and ``[:,1]`` right (array or memmap).
        calibration: the rig scaled to ``W x H``.
        frame_indices: ``(n,)`` source frame numbers.
        T_gt: ``(n-1,4,4)`` ground-truth ``T_t_t1`` between consecutive stored frames, or ``None``.
        hints: ``(n,2,H,W)`` float16 stereo hints of the left and right views
            (:mod:`model.training.stereo_hints`, width-normalised disparity, NaN: none), or ``None``.
        pose_hints: ``(n-1,4,4)`` the classical estimator's ``T_t_t1`` between consecutive stored frames
            (:mod:`model.training.pose_hints`, metres, NaN: none), or ``None``.
        cache_prefix: the path, less its suffix, of the store's cache files (None: not cached); other
            per-sequence caches add their own suffix to it.
    """

    name: str
    frames: np.ndarray
    calibration: StereoCalibration
    frame_indices: np.ndarray
    T_gt: np.ndarray | None
    hints: np.ndarray | None = None
    pose_hints: np.ndarray | None = None
    cache_prefix: Path | None = None

    def __len__(self) -> int:
        return len(self.frames)

    @classmethod
    def from_sequence(cls, sequence: StereoSequence, height: int, width: int, cache_dir: str | Path | None = None,
                      on_frame: Callable[[], None] | None = None, with_hints: bool = False,
                      with_pose_hints: bool = False) -> "FrameStore":
        """Read ``sequence`` once (or reuse its cache under ``cache_dir``) at ``height x width``; ``with_hints``
        also matches every pair at the source resolution for its stereo hints, ``with_pose_hints`` runs the
        classical estimator over it for its pose hints (each a second pass, also cached)."""
        cached = None
        if cache_dir is not None:
            Path(cache_dir).mkdir(parents=True, exist_ok=True)
            cached = Path(cache_dir) / _cache_key(sequence, height, width)
        store = cls._frames_of(sequence, height, width, cached, on_frame)
        store.cache_prefix = cached
        if with_hints:
            store.hints = _hints_of(sequence, store, cached)
        if with_pose_hints:
            store.pose_hints = _pose_hints_of(sequence, store, cached)
        return store

    @classmethod
    def _frames_of(cls, sequence: StereoSequence, height: int, width: int, cached: Path | None,
                   on_frame: Callable[[], None] | None) -> "FrameStore":
        """The frames from the cache files named ``cached`` plus a suffix (written first if missing; None: no
        cache)."""
        calibration = sequence.calibration.scaled_to(width, height)
        data_path = meta_path = None
        if cached is not None:
            data_path, meta_path = cached.with_name(cached.name + ".u8"), cached.with_name(cached.name + ".json")
            if data_path.is_file() and meta_path.is_file():
                meta = json.loads(meta_path.read_text())
                frames = np.memmap(data_path, np.uint8, "r", shape=tuple(meta["shape"]))
                return cls(sequence.name, frames, calibration, np.asarray(meta["frame_indices"]),
                           relative_ground_truth(sequence, np.asarray(meta["frame_indices"])))
        frames, indices = _read_frames(sequence, height, width, data_path, on_frame)
        if meta_path is not None:
            atomic_write_text(meta_path, json.dumps({"shape": list(frames.shape), "frame_indices": indices.tolist(),
                                                     "name": sequence.name}))
        return cls(sequence.name, frames, calibration, indices, relative_ground_truth(sequence, indices))


def _hints_of(sequence: StereoSequence, store: FrameStore, cached: Path | None) -> np.ndarray:
    """The stereo hints of ``store``'s frames, ``(n,2,H,W)`` float16, from (and to) the cache file named
    ``cached`` plus a suffix when given."""
    height, width = store.frames.shape[2:4]
    path = None if cached is None else cached.with_name(f"{cached.name}-hints-v{HINTS_VERSION}.npy")
    hints = cached_array(path, lambda: sequence_hints(sequence, width, height))
    if hints.shape != (len(store), 2, height, width):
        raise InputError(f"sequence {sequence.name!r}: {hints.shape[0]} stereo hints for {len(store)} frames")
    return hints


def _pose_hints_of(sequence: StereoSequence, store: FrameStore, cached: Path | None) -> np.ndarray:
    """The pose hints of ``store``'s consecutive frames, ``(n-1,4,4)`` float64, from (and to) the cache file
    named ``cached`` plus a suffix when given."""
    path = None if cached is None else cached.with_name(f"{cached.name}-posehints-v{POSE_HINTS_VERSION}.npy")
    hints = cached_array(path, lambda: sequence_pose_hints(sequence, store.frame_indices))
    if hints.shape != (len(store) - 1, 4, 4):
        raise InputError(f"sequence {sequence.name!r}: {hints.shape[0]} pose hints for {len(store)} frames")
    return hints


def cached_array(path: Path | None, compute: Callable[[], np.ndarray]) -> np.ndarray:
    """The array saved at ``path`` (memory-mapped), or ``compute()``'s, then saved there atomically (``path``
    None: no cache)."""
    if path is not None and path.is_file():
        return np.load(path, mmap_mode="r")
    array = compute()
    if path is not None:
        tmp = path.with_suffix(".partial")
        with open(tmp, "wb") as f:
            np.save(f, array)
        tmp.replace(path)
    return array


def _cache_key(sequence: StereoSequence, height: int, width: int) -> str:
    """The cache name of ``sequence`` at ``width x height``. Names, lengths and rigs repeat across drives (every
    KITTI-format folder's sequence 00 of one rig), so the key also hashes the first stereo pair's pixels and the
    ground truth."""
    content = hashlib.sha1()
    first = next(iter(sequence), None)
    if first is not None:
        content.update(np.ascontiguousarray(first.left).tobytes())
        content.update(np.ascontiguousarray(first.right).tobytes())
    if sequence.ground_truth is not None:
        content.update(np.ascontiguousarray(sequence.ground_truth.T_world_cam).tobytes())
    ident = json.dumps([sequence.name, sequence.length, sequence.calibration.to_dict(), height, width,
                        content.hexdigest()], sort_keys=True)
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in (sequence.name or "sequence"))[:40]
    return f"{safe}-{width}x{height}-{hashlib.sha1(ident.encode()).hexdigest()[:12]}"


def _read_frames(sequence: StereoSequence, height: int, width: int, data_path: Path | None,
                 on_frame: Callable[[], None] | None) -> tuple[np.ndarray, np.ndarray]:
    """Stream the sequence into a uint8 ``(n,2,H,W,3)`` array (a memmap at ``data_path`` when given)."""
    if data_path is not None and sequence.length is not None:
        tmp = data_path.with_suffix(".partial")
        frames = np.memmap(tmp, np.uint8, "w+", shape=(sequence.length, 2, height, width, 3))
        indices = []
        for i, frame in enumerate(sequence):
            if i >= sequence.length:
                raise InputError(f"sequence {sequence.name!r} yields more frames than its length {sequence.length}")
            frames[i, 0] = resize_rgb(frame.left, width, height)
            frames[i, 1] = resize_rgb(frame.right, width, height)
            indices.append(frame.index)
            if on_frame:
                on_frame()
        frames.flush()
        n = len(indices)
        del frames
        tmp.replace(data_path)
        return np.memmap(data_path, np.uint8, "r", shape=(n, 2, height, width, 3))[:n], np.asarray(indices)
    pairs, indices = [], []
    for frame in sequence:
        pairs.append(np.stack([resize_rgb(frame.left, width, height), resize_rgb(frame.right, width, height)]))
        indices.append(frame.index)
        if on_frame:
            on_frame()
    if not pairs:
        raise InputError(f"sequence {sequence.name!r} has no frames", code="empty_sequence")
    return np.stack(pairs), np.asarray(indices)


def relative_ground_truth(sequence: StereoSequence, indices: np.ndarray) -> np.ndarray | None:
    """``(n-1,4,4)`` ground-truth ``T_t_t1`` between the given consecutive frames, or None when the sequence
    has no ground truth or it misses one of them."""
    if sequence.ground_truth is None:
        return None
    try:
        return sequence.ground_truth.select(indices).relative_motions()
    except KeyError:  # ground truth does not cover every frame: use none rather than a partial one
        return None


def mirror_window(frames: np.ndarray, K: np.ndarray, T_gt: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A window of stereo frames as the mirror image of its world (``x -> -x``) seen through the same rig.

    Args:
        frames: ``(n,2,H,W,3)`` uint8, ``[:,0]`` left and ``[:,1]`` right.
        K: ``(3,3)`` intrinsics, pixels (pixel centres at integers).
        T_gt: ``(n-1,4,4)`` ground-truth ``T_t_t1`` or ``None``.

    Returns:
        ``frames'`` (each image flipped horizontally, the flipped right image is the new left one: the
        mirrored rig's left camera sits where the right one was), ``K'`` (``cx' = W - 1 - cx``) and
        ``T' = M T M`` with ``M = diag(-1, 1, 1, 1)`` (yaw, roll and x translation change sign).
    """
    mirrored = np.ascontiguousarray(frames[:, ::-1, :, ::-1])
    return mirrored, mirrored_intrinsics(K, frames.shape[3]), None if T_gt is None else MIRROR_X @ T_gt @ MIRROR_X


def shift_window(frames: np.ndarray, K: np.ndarray, hints: np.ndarray | None, shift_px: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A window's images moved ``shift_px`` whole pixels to the right (negative: left), as the same rig with its
    principal point moved by as much (``DataConfig.mirror_keeps_cx``, ``DataConfig.shift_px``).

    Args:
        frames: ``(n,2,H,W,3)`` uint8 stereo frames.
        K: ``(3,3)`` intrinsics, pixels.
        hints: ``(n,2,H,W)`` stereo hints (width-normalised, NaN: none) or ``None``.
        shift_px: pixels; the columns that come in repeat the image's edge column and get no hint.

    Returns ``(frames', K' with cx + shift_px, hints')``; disparities do not change, both views moving alike.
    """
    width = frames.shape[3]
    if shift_px == 0:
        return frames, K, hints
    if abs(shift_px) >= width:
        raise ValueError(f"a shift of {shift_px} px leaves nothing of a {width}-pixel image")
    source = np.arange(width) - shift_px
    columns = np.clip(source, 0, width - 1)
    K_shifted = np.array(K, dtype=np.float64, copy=True)
    K_shifted[0, 2] += shift_px
    if hints is not None:
        hints = np.where((source >= 0) & (source < width), hints[..., columns], np.nan).astype(hints.dtype)
    return np.ascontiguousarray(frames[:, :, :, columns]), K_shifted, hints


def mirror_hints(hints: np.ndarray) -> np.ndarray:
    """The stereo hints ``(n,2,H,W)`` of a window mirrored by :func:`mirror_window`: each view's hint flipped
    horizontally, the right view's becoming the left one's (disparities stay positive)."""
    return np.ascontiguousarray(hints[:, ::-1, :, ::-1])


class WindowSampler:
    """Random windows of ``config.window`` consecutive stored frames from a list of frame stores.

    ``sample(batch_size) -> Batch`` on the CPU (float images in [0,1], augmented). Its generator state is
    :attr:`rng`, saved in checkpoints for an exact resume.
    """

    def __init__(self, stores: Sequence[FrameStore], config: DataConfig, seed: int = 0) -> None:
        self.stores = list(stores)
        self.config = config
        self.windows = [(s, start) for s, store in enumerate(self.stores)
                        for start in range(len(store) - config.window + 1)]
        if not self.windows:
            raise InputError(f"no training window of {config.window} frames: the sequences are too short",
                             code="too_few_frames")
        self.rng = np.random.default_rng(seed)
        self.has_ground_truth = all(store.T_gt is not None for store in self.stores)
        self.has_hints = all(store.hints is not None for store in self.stores)
        self.has_pose_hints = all(store.pose_hints is not None for store in self.stores)

    def sample(self, batch_size: int) -> Batch:
        cfg = self.config
        picks = self.rng.integers(0, len(self.windows), size=batch_size)
        images, Ks, baselines, gts, hints, pose_hints = [], [], [], [], [], []
        for pick in picks:
            s, start = self.windows[pick]
            store = self.stores[s]
            images.append(np.asarray(store.frames[start:start + cfg.window]))
            if self.has_hints:
                hints.append(np.asarray(store.hints[start:start + cfg.window]))
            Ks.append(store.calibration.K)
            baselines.append(store.calibration.baseline_m)
            if self.has_ground_truth:
                gts.append(store.T_gt[start:start + cfg.window - 1])
            if self.has_pose_hints:
                pose_hints.append(np.asarray(store.pose_hints[start:start + cfg.window - 1]))
        shifts = np.zeros(batch_size, dtype=int)
        if cfg.mirror_prob > 0:
            for i in np.flatnonzero(self.rng.random(batch_size) < cfg.mirror_prob):
                rig_cx = Ks[i][0, 2]
                images[i], Ks[i], T_gt = mirror_window(images[i], Ks[i], gts[i] if gts else None)
                if cfg.mirror_keeps_cx:  # cx' = W - 1 - cx: moved back by the nearest whole pixel
                    shifts[i] = int(np.rint(rig_cx - Ks[i][0, 2]))
                if gts:
                    gts[i] = T_gt
                if hints:
                    hints[i] = mirror_hints(hints[i])
                if pose_hints:
                    pose_hints[i] = mirrored_motion_from_left(pose_hints[i], baselines[i])
        if cfg.shift_px > 0:
            shifts += self.rng.integers(-cfg.shift_px, cfg.shift_px + 1, size=batch_size)
        for i in np.flatnonzero(shifts):
            images[i], Ks[i], shifted_hints = shift_window(images[i], Ks[i], hints[i] if hints else None,
                                                           int(shifts[i]))
            if hints:
                hints[i] = shifted_hints
        x = torch.from_numpy(np.stack(images)).permute(0, 1, 2, 5, 3, 4).float() / 255.0  # (B,n,2,3,H,W)
        x = self.augment(x)
        return Batch(
            left=x[:, :, 0].contiguous(), right=x[:, :, 1].contiguous(),
            K=torch.from_numpy(np.stack(Ks)).float(),
            baseline_m=torch.tensor(baselines, dtype=torch.float32),
            T_gt=torch.from_numpy(np.stack(gts)).float() if self.has_ground_truth else None,
            hints=torch.from_numpy(np.stack(hints)).float() if self.has_hints else None,
            pose_hints=torch.from_numpy(np.stack(pose_hints)).float() if self.has_pose_hints else None,
        )

    def augment(self, x: torch.Tensor) -> torch.Tensor:
        """Brightness, gamma and colour shifts, one draw per window for all its images: ``(B,...,3,H,W)``."""
        cfg = self.config
        b = x.shape[0]
        if cfg.augment_prob <= 0:
            return x
        apply = self.rng.random(b) < cfg.augment_prob
        gamma = np.where(apply, self.rng.uniform(*cfg.gamma, b), 1.0)
        brightness = np.where(apply, self.rng.uniform(*cfg.brightness, b), 1.0)
        colour = np.where(apply[:, None], self.rng.uniform(*cfg.colour, (b, 3)), 1.0)
        shape = (b,) + (1,) * (x.ndim - 4) + (3, 1, 1)
        gain = torch.from_numpy(brightness[:, None] * colour).float().reshape(shape)
        gamma_t = torch.from_numpy(gamma).float().reshape((b,) + (1,) * (x.ndim - 1))
        return (x.clamp_min(0) ** gamma_t * gain).clamp(0.0, 1.0)


SYNTHETIC_PREFIX = "synthetic:"


def open_training_sequences(specs: Sequence[str], sequence_ids: Sequence[str] = (),
                            work_dir: str | Path | None = None) -> list[StereoSequence]:
    """Open training inputs: paths for :func:`model.data.open_sequence` or synthetic specs.

    ``sequence_ids`` (e.g. KITTI ``00`` .. ``08``) are opened under every path that is a dataset root. A
    synthetic spec is ``synthetic:PRESET[:frames=N][:seed=S][:size=HxW]`` and renders
    :func:`model.synthetic.make_sequence` (default 200 frames, seed 0, the preset's size).
    """
    sequences = []
    for spec in specs:
        spec = str(spec)
        if spec.startswith(SYNTHETIC_PREFIX):
            sequences.append(_synthetic_sequence(spec))
            continue
        from model.data import open_sequence

        for sequence_id in (list(sequence_ids) or [None]):
            sequences.append(open_sequence(spec, sequence_id=sequence_id, work_dir=work_dir))
    if not sequences:
        raise InputError("no training data given", code="no_data")
    return sequences


def _synthetic_sequence(spec: str) -> StereoSequence:
    from model.synthetic import make_sequence

    parts = spec[len(SYNTHETIC_PREFIX):].split(":")
    options: dict = {"preset": parts[0] or "kitti-like", "frames": 200, "seed": 0, "size": None}
    for part in parts[1:]:
        key, _, value = part.partition("=")
        try:
            if key in ("frames", "seed"):
                options[key] = int(value)
            elif key == "size":
                options["size"] = parse_image_size(value)
            else:
                raise ValueError(key)
        except ValueError:
            raise InputError(f"bad synthetic spec {spec!r}: use synthetic:PRESET[:frames=N][:seed=S][:size=HxW]",
                             code="bad_option") from None
    return make_sequence(**options)
