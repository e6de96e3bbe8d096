"""Writing synthetic scenarios to disk: the KITTI odometry layout (plus depth and flow), folders, MCAP.

KITTI layout written by :func:`write_kitti_layout`::

    OUT/sequences/NN/image_2/000000.png ...  left colour images (8-bit RGB PNG)
    OUT/sequences/NN/image_3/000000.png ...  right colour images
    OUT/sequences/NN/depth_2/000000.png ...  left depth, uint16 PNG, metres * 256, 0 = sky / beyond 255.99 m
    OUT/sequences/NN/flow_2/000000.png ...   (optional) flow from frame i to i+1 in the KITTI flow format:
                                             uint16 RGB = (u * 64 + 2^15, v * 64 + 2^15, valid)
    OUT/sequences/NN/calib.txt               P0..P3 (3x4, as KITTI writes them: P1/P3 carry -fx*baseline), Tr
    OUT/sequences/NN/times.txt               one timestamp per frame (s)
    OUT/sequences/NN/synthetic.json          how it was generated (preset, seed, stops, stationary frames)
    OUT/poses/NN.txt                         ground truth T_world_cam of the left camera (KITTI poses)

Frames can be rendered by worker processes (``workers``, see :mod:`model.synthetic.parallel`); the output
does not depend on the number of workers: the same recipe gives byte-identical files (PNG encoding is
deterministic and nothing records the wall clock).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from model.atomic import atomic_write_bytes, atomic_write_text
from model.errors import InputError
from model.sequence import StereoFrame
from model.synthetic.parallel import iter_frames_parallel, map_frames, parallel_sequence, worker_scenario
from model.trajectory import write_kitti

FORMATS = ("kitti", "folder", "mcap")

# A plausible velodyne -> camera-0 transform (lidar x forward, y left, z up; 27 cm behind, 8 cm above).
_TR_VELO_CAM = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]])

DEPTH_SCALE = 256.0
FLOW_SCALE = 64.0


# ------------------------------------------------------------------------------------------ PNG encodings


def encode_png(image: np.ndarray) -> bytes:
    """Lossless PNG bytes of an RGB uint8 ``(H,W,3)``, a gray uint16 ``(H,W)`` or a uint16 ``(H,W,3)`` image.

    Colour images are given as RGB; they are stored as RGB in the file (cv2 expects BGR order).
    """
    import cv2

    if image.ndim == 3:
        image = np.ascontiguousarray(image[:, :, ::-1])
    ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def depth_to_png16(depth_m: np.ndarray) -> np.ndarray:
    """Metric depth ``(H,W)`` -> uint16 KITTI depth (metres * 256, 0 = invalid, sky or beyond 255.99 m)."""
    d = np.asarray(depth_m, dtype=np.float64) * DEPTH_SCALE
    valid = np.isfinite(d) & (d > 0) & (d < 65535.5)
    return np.where(valid, np.round(d), 0).astype(np.uint16)


def flow_to_png16(flow_px: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Flow ``(H,W,2)`` pixels + validity -> uint16 ``(H,W,3)`` RGB ``(u*64 + 2^15, v*64 + 2^15, valid)``.

    Flow beyond the format's +-512 px range is marked invalid.
    """
    f = np.asarray(flow_px, dtype=np.float64) * FLOW_SCALE + 32768.0
    ok = np.asarray(valid, dtype=bool) & np.all((f >= 0) & (f <= 65535), axis=-1)
    out = np.zeros(flow_px.shape[:2] + (3,), dtype=np.uint16)
    out[..., 0] = np.where(ok, np.round(f[..., 0]), 32768)
    out[..., 1] = np.where(ok, np.round(f[..., 1]), 32768)
    out[..., 2] = ok
    return out


def read_depth_png(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI depth PNG as float32 metres (0 = invalid)."""
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
        raise InputError(f"{path}: not a 16-bit single-channel depth PNG", code="bad_depth")
    return raw.astype(np.float32) / DEPTH_SCALE


def read_flow_png(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI flow PNG: ``(flow (H,W,2) float32 pixels, valid (H,W) bool)``."""
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 3 or raw.shape[2] != 3:
        raise InputError(f"{path}: not a 16-bit 3-channel KITTI flow PNG", code="bad_flow")
    rgb = raw[:, :, ::-1].astype(np.float32)
    flow = (rgb[..., :2] - 32768.0) / FLOW_SCALE
    return flow, rgb[..., 2] > 0


def kitti_calib_text(calibration) -> str:
    """``calib.txt`` content: P0..P3 (P0 = P2 left, P1 = P3 right with ``-fx * baseline``) and Tr."""
    P_left, P_right = calibration.projection_matrices()
    lines = []
    for name, P in (("P0", P_left), ("P1", P_right), ("P2", P_left), ("P3", P_right), ("Tr", _TR_VELO_CAM)):
        lines.append(f"{name}: " + " ".join(f"{v:.12e}" for v in P.reshape(-1)))
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------ frame files


def _render_encoded(args: tuple[int, bool]) -> dict:
    """Worker task: the PNG files of frame ``index``."""
    index, flow = args
    return encode_frame(worker_scenario(), index, flow)


def encode_frame(scenario, index: int, flow: bool) -> dict:
    """PNG bytes of frame ``index``: ``{"left", "right", "depth"[, "flow"]}`` (flow only with a next frame)."""
    view = scenario.render(index, with_flow=flow)
    out = {"left": encode_png(view.left), "right": encode_png(view.right),
           "depth": encode_png(depth_to_png16(view.depth_m))}
    if flow and view.flow_px is not None:
        out["flow"] = encode_png(flow_to_png16(view.flow_px, view.flow_valid))
    return out


# ------------------------------------------------------------------------------------------------ writers


def write_kitti_layout(scenario, out_dir: str | os.PathLike, sequence_id: str = "00", flow: bool = False,
                       workers: int = 1, progress: Callable[[int, int], None] | None = None) -> Path:
    """Write ``scenario`` in the KITTI odometry layout under ``out_dir`` (see module doc); returns the sequence dir.

    ``flow`` adds ``flow_2/`` for frames 0..N-2 (flow from frame i to i+1). ``progress(done, total)`` is
    called after every frame.
    """
    if not sequence_id or not sequence_id.isalnum():
        raise InputError(f"sequence id must be letters/digits like '00', got {sequence_id!r}", code="bad_sequence_id")
    root = Path(out_dir)
    seq_dir = root / "sequences" / sequence_id
    folders = {"left": seq_dir / "image_2", "right": seq_dir / "image_3", "depth": seq_dir / "depth_2",
               "flow": seq_dir / "flow_2"}
    for key, folder in folders.items():
        if key != "flow" or flow:
            folder.mkdir(parents=True, exist_ok=True)
    n = scenario.frames
    if workers > 1:
        results = map_frames(scenario.recipe, workers, _render_encoded, [(i, flow) for i in range(n)])
        _write_frames(results, folders, n, progress)
    else:
        _write_frames((encode_frame(scenario, i, flow) for i in range(n)), folders, n, progress)
    atomic_write_text(seq_dir / "calib.txt", kitti_calib_text(scenario.calibration))
    atomic_write_text(seq_dir / "times.txt", "".join(f"{t:.6e}\n" for t in scenario.ground_truth.timestamps_s))
    atomic_write_text(seq_dir / "synthetic.json", json.dumps(scenario.sequence().info, indent=2, sort_keys=True) + "\n")
    (root / "poses").mkdir(parents=True, exist_ok=True)
    write_kitti(scenario.ground_truth, root / "poses" / f"{sequence_id}.txt", with_index=False)
    return seq_dir


def _write_frames(results, folders: dict, n: int, progress) -> None:
    for i, files in enumerate(results):
        name = f"{i:06d}.png"
        for key, data in files.items():
            atomic_write_bytes(folders[key] / name, data)
        if progress is not None:
            progress(i + 1, n)


def write_scenario(scenario, out_dir: str | os.PathLike, fmt: str = "kitti", *, sequence_id: str = "00",
                   flow: bool = False, workers: int = 1, progress: Callable[[int, int], None] | None = None) -> Path:
    """Write ``scenario`` as ``fmt``: ``kitti`` (:func:`write_kitti_layout`), ``folder`` (the plain folder
    layout of :func:`model.data.folder.write_folder_sequence`) or ``mcap`` (``OUT/<name>.mcap`` via
    :func:`model.data.mcap_writer.write_stereo_mcap`, ROS 2 raw images + camera info + ground-truth pose).
    Returns the written folder or file."""
    if fmt not in FORMATS:
        raise InputError(f"unknown output format {fmt!r} (choose from {', '.join(FORMATS)})", code="bad_format")
    if fmt == "kitti":
        return write_kitti_layout(scenario, out_dir, sequence_id, flow, workers, progress)
    seq = parallel_sequence(scenario, workers)
    if fmt == "folder":
        from model.data.folder import write_folder_sequence

        out = write_folder_sequence(seq, out_dir, progress=progress)
        atomic_write_text(Path(out) / "synthetic.json", json.dumps(seq.info, indent=2, sort_keys=True) + "\n")
        return Path(out)
    from model.data.mcap_writer import write_stereo_mcap

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{seq.name}.mcap"
    n = scenario.frames

    def frames_with_progress() -> Iterator[StereoFrame]:
        for i, frame in enumerate(iter_frames_parallel(scenario, workers)):
            yield frame
            if progress is not None:
                progress(i + 1, n)

    seq.open_frames = frames_with_progress
    write_stereo_mcap(path, seq)
    return path
