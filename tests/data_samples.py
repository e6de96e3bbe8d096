"""Small real stereo data on disk for the reader, archive and open_sequence tests.

Images are random smoothed textures (not mocks: real PNG/JPEG files written with cv2). Sizes are tiny so
every test stays fast.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from model.camera import StereoCalibration
from model.geometry import euler_to_matrix, make_transform
from model.sequence import StereoFrame, StereoSequence
from model.trajectory import Trajectory

HEIGHT, WIDTH = 24, 40


def textured_image(rng: np.random.Generator, height: int = HEIGHT, width: int = WIDTH) -> np.ndarray:
    """Random smooth RGB texture ``(H,W,3)`` uint8."""
    noise = rng.random((height, width, 3)).astype(np.float32)
    blurred = cv2.GaussianBlur(noise, (0, 0), 1.0)
    blurred = (blurred - blurred.min()) / max(float(np.ptp(blurred)), 1e-6)
    return (blurred * 255).astype(np.uint8)


def ground_truth_poses(n: int) -> np.ndarray:
    """``(n,4,4)`` T_world_cam: forward motion along z with a slow yaw."""
    return np.stack([make_transform(euler_to_matrix(np.array([0.0, 0.01 * i, 0.0])), np.array([0.1 * i, 0.0, 1.0 * i]))
                     for i in range(n)])


def memory_sequence(n: int = 5, seed: int = 0, height: int = HEIGHT, width: int = WIDTH,
                    timestamps: np.ndarray | None = None) -> tuple[StereoSequence, list[StereoFrame]]:
    """An in-memory sequence (frames kept in a list) with calibration and ground truth, plus the frames."""
    rng = np.random.default_rng(seed)
    stamps = np.arange(n) * 0.1 + 1000.25 if timestamps is None else timestamps
    frames = [StereoFrame(i, float(stamps[i]), textured_image(rng, height, width), textured_image(rng, height, width))
              for i in range(n)]
    calibration = StereoCalibration(fx=50.0, fy=51.0, cx=width / 2 - 0.5, cy=height / 2 + 0.25, baseline_m=0.3,
                                    width=width, height=height)
    gt = Trajectory(ground_truth_poses(n), stamps, np.arange(n))
    sequence = StereoSequence(calibration, lambda: iter(frames), length=n, ground_truth=gt, name="memory")
    return sequence, frames


def write_image(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB image with cv2 (extension picks PNG or JPEG)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])), path


KITTI_FX, KITTI_CX, KITTI_CY = 60.0, 19.5, 11.5
KITTI_P2_TX = 3.6  # the colour camera sits 3.6/60 = 6 cm left of camera 0, as on the real rig
KITTI_BASELINE_COLOUR = 0.54


def kitti_calib_text(fx: float = KITTI_FX) -> str:
    """A calib.txt in KITTI's format: P0 (reference), P1 gray right, P2/P3 colour, Tr."""
    def row(tx: float) -> str:
        P = np.array([[fx, 0, KITTI_CX, tx], [0, fx, KITTI_CY, 0], [0, 0, 1, 0]], dtype=float)
        return " ".join(f"{v:.12e}" for v in P.reshape(-1))

    tr = " ".join(f"{v:.12e}" for v in np.eye(4)[:3].reshape(-1))
    return (f"P0: {row(0.0)}\nP1: {row(-fx * 0.5)}\nP2: {row(KITTI_P2_TX)}\n"
            f"P3: {row(KITTI_P2_TX - fx * KITTI_BASELINE_COLOUR)}\nTr: {tr}\n")


def write_kitti_layout(root: Path, sequence: str = "00", n: int = 4, seed: int = 0, colour: bool = True,
                       gray: bool = False, times: bool = True, poses: bool = True, ext: str = ".png") -> dict:
    """Write ``root/sequences/<sequence>/...`` and ``root/poses/<sequence>.txt``; returns what was written."""
    rng = np.random.default_rng(seed)
    seq_dir = root / "sequences" / sequence
    seq_dir.mkdir(parents=True, exist_ok=True)
    written: dict = {"seq_dir": seq_dir, "left": [], "right": [], "gray_left": []}
    for i in range(n):
        if colour:
            left, right = textured_image(rng), textured_image(rng)
            write_image(seq_dir / "image_2" / f"{i:06d}{ext}", left)
            write_image(seq_dir / "image_3" / f"{i:06d}{ext}", right)
            written["left"].append(left)
            written["right"].append(right)
        if gray:
            g_left, g_right = textured_image(rng)[:, :, 0], textured_image(rng)[:, :, 0]
            for folder, img in (("image_0", g_left), ("image_1", g_right)):
                (seq_dir / folder).mkdir(exist_ok=True)
                assert cv2.imwrite(str(seq_dir / folder / f"{i:06d}{ext}"), img)
            written["gray_left"].append(g_left)
    (seq_dir / "calib.txt").write_text(kitti_calib_text())
    stamps = np.arange(n) * 0.1037 + 0.5
    written["times"] = stamps
    if times:
        (seq_dir / "times.txt").write_text("".join(f"{t:.6e}\n" for t in stamps))
    if poses:
        (root / "poses").mkdir(exist_ok=True)
        T = ground_truth_poses(n)
        (root / "poses" / f"{sequence}.txt").write_text(
            "".join(" ".join(f"{v:.9e}" for v in M[:3].reshape(-1)) + "\n" for M in T))
        written["poses"] = T
    return written


def tree(root: Path) -> set[str]:
    """Every path below ``root`` (relative, as strings)."""
    return {str(p.relative_to(root)) for p in root.rglob("*")}
