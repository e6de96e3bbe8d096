"""The MCAP ingest benchmark behind ``tgvo bench ingest``.

Figures, for a raw (rgb8, zstd chunks), a JPEG (zstd chunks) and a raw log with uncompressed chunks
(``raw_uncompressed``), all of the same textured frames:

* ``pairs_per_s`` / ``mb_per_s``: stereo pairs and log megabytes per second through a job's ingest,
  :func:`open_mcap` with ``index_pass=False`` and a full iteration of the sequence (opening included; the
  iteration pairs while it decodes, one pass over the log);
* ``index_pass_pairs_per_s``: the same through :func:`open_mcap`'s default, which counts the pairs at open
  (the pass ``tgvo inspect`` needs) and then iterates; ``iterate_pairs_per_s`` counts an iteration alone
  of a sequence whose pairs are known;
* ``bare_pairs_per_s``: a bare ``mcap`` reader iterating the same two image topics and decoding their ROS 2
  messages (``iter_decoded_messages`` with the ROS 2 decoder factory), no pixel conversion;
* ``ratio_vs_bare_reader``: a job's ingest over the bare reader (``ratio_vs_bare_reader_index_pass``: the
  default open and iteration over it; ``ratio_vs_bare_reader_iteration``: the iteration alone over it); for
  JPEG, where decoding the pictures dominates, also ``ratio_vs_bare_reader_and_imdecode`` against the bare
  reader followed by ``cv2.imdecode``;
* ``rss_ratio_10x``: peak RSS of a child process that opens a log 10x longer than another as a job does and
  iterates it, over the peak for the short one (each log in its own process; its ``VmHWM``).

Timings are the best of ``repeats`` interleaved runs, wall clock (``cpu_ratio_vs_bare_reader`` compares the
process CPU times instead, which shared machines disturb less), on whatever else the machine is doing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from model.camera import StereoCalibration
from model.sequence import StereoFrame, StereoSequence

# The child reads its peak RSS from /proc (VmHWM belongs to the new process image; ru_maxrss would carry the
# parent's peak over the fork and exec) and falls back to ru_maxrss elsewhere.
_RSS_CHILD = """
import json, resource, sys
def peak_kb():
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
import cv2
from model.data.mcap_reader import open_mcap
before = peak_kb()
sequence = open_mcap(sys.argv[1], index_pass=False)
frames = sum(1 for _ in sequence)
print(json.dumps({"frames": frames, "peak_kb": peak_kb(), "after_imports_kb": before}))
"""


def textured_sequence(frames: int, width: int, height: int, seed: int = 0, disparity_px: int = 8) -> StereoSequence:
    """A stereo sequence of smooth multi-scale noise (compresses like camera images, unlike white noise).

    Frames are crops of one texture sliding 3 px per frame; the right view is the same crop shifted by
    ``disparity_px``. Frames are made on the fly; only the texture is held.
    """
    import cv2

    rng = np.random.default_rng(seed)
    travel = 3 * frames
    tex_w, tex_h = width + travel + disparity_px + 1, height
    texture = np.zeros((tex_h, tex_w, 3), np.float32)
    for cells, weight in ((6, 1.0), (24, 0.7), (96, 0.4), (384, 0.2)):
        coarse = rng.random((max(2, tex_h * cells // tex_w), cells, 3)).astype(np.float32)
        texture += weight * cv2.resize(coarse, (tex_w, tex_h), interpolation=cv2.INTER_CUBIC)
    texture -= texture.min()
    texture = (texture * (235.0 / texture.max()) + 10).astype(np.uint8)
    calibration = StereoCalibration(fx=0.8 * width, fy=0.8 * width, cx=width / 2, cy=height / 2, baseline_m=0.5,
                                    width=width, height=height)

    def open_frames():
        for i in range(frames):
            x = 3 * i + disparity_px
            left = np.ascontiguousarray(texture[:, x:x + width])
            right = np.ascontiguousarray(texture[:, x - disparity_px:x - disparity_px + width])
            yield StereoFrame(i, i / 10.0, left, right)

    return StereoSequence(calibration, open_frames, frames, None, "textured")


def _timed(fn) -> tuple[float, float, Any]:
    """``(wall s, CPU s of this process, result)`` of one call."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = fn()
    return time.perf_counter() - wall, time.process_time() - cpu, result


def _bare_reader(path: Path, topics: list[str], imdecode: bool = False) -> int:
    """Messages of ``topics`` through ``iter_decoded_messages`` (ROS 2 decoder); ``imdecode`` also decodes
    each compressed image with ``cv2.imdecode``."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    if imdecode:
        import cv2
    count = 0
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for item in reader.iter_decoded_messages(topics=topics):
            if imdecode:
                cv2.imdecode(np.frombuffer(item.decoded_message.data, np.uint8), cv2.IMREAD_COLOR)
            count += 1
    return count


def _throughput(path: Path, topics: list[str], width: int, height: int, repeats: int,
                compressed: bool = False) -> dict[str, Any]:
    """Throughput figures of one log; the contenders run interleaved and each keeps its best run."""
    from model.data.mcap_reader import open_mcap

    sequence = open_mcap(path)
    contenders = {
        "ours": lambda: sum(1 for _ in open_mcap(path, index_pass=False)),
        "index_pass": lambda: sum(1 for _ in open_mcap(path)),
        "iterate": lambda: sum(1 for _ in sequence),
        "bare": lambda: _bare_reader(path, topics) // 2,
    }
    if compressed:
        contenders["bare_imdecode"] = lambda: _bare_reader(path, topics, imdecode=True) // 2
    wall = {name: float("inf") for name in contenders}
    cpu = dict(wall)
    pairs = {}
    for _ in range(max(1, repeats)):
        for name, fn in contenders.items():
            w, c, pairs[name] = _timed(fn)
            wall[name], cpu[name] = min(wall[name], w), min(cpu[name], c)
    n = pairs["ours"]
    size_mb = path.stat().st_size / 1e6
    out = {
        "pairs": n,
        "log_mb": round(size_mb, 2),
        "pairs_per_s": n / wall["ours"],
        "index_pass_pairs_per_s": pairs["index_pass"] / wall["index_pass"],
        "iterate_pairs_per_s": n / wall["iterate"],
        "mb_per_s": size_mb / wall["ours"],
        "decoded_mb_per_s": n * 2 * width * height * 3 / 1e6 / wall["ours"],
        "bare_pairs_per_s": pairs["bare"] / wall["bare"],
        "ratio_vs_bare_reader": (n / wall["ours"]) / (pairs["bare"] / wall["bare"]),
        "ratio_vs_bare_reader_index_pass": (pairs["index_pass"] / wall["index_pass"]) / (pairs["bare"] / wall["bare"]),
        "ratio_vs_bare_reader_iteration": (n / wall["iterate"]) / (pairs["bare"] / wall["bare"]),
        "cpu_ratio_vs_bare_reader": cpu["bare"] / cpu["ours"],
    }
    if compressed:
        out["bare_imdecode_pairs_per_s"] = pairs["bare_imdecode"] / wall["bare_imdecode"]
        out["ratio_vs_bare_reader_and_imdecode"] = wall["bare_imdecode"] / wall["ours"]
    return out


def _peak_rss(path: Path) -> dict[str, Any]:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    done = subprocess.run([sys.executable, "-c", _RSS_CHILD, str(path)], capture_output=True, text=True, env=env,
                          timeout=1800, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def run_ingest_benchmark(frames: int = 60, width: int = 640, height: int = 480, rss_frames: int = 30,
                         repeats: int = 3, work_dir: str | os.PathLike | None = None,
                         progress: bool = False) -> dict[str, Any]:
    """Write the benchmark logs, time them and measure RSS; returns the figures (module docstring)."""
    from model.data.mcap_writer import write_stereo_mcap

    with tempfile.TemporaryDirectory(prefix="tgvo-ingest-", dir=work_dir) as tmp:
        folder = Path(tmp)
        steps = ["raw", "jpeg", "raw_uncompressed", "rss"]
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(steps), desc="bench ingest", unit="step")
        result: dict[str, Any] = {"frames": frames, "image_size": [width, height], "repeats": repeats,
                                  "cpu_count": os.cpu_count()}
        for name, encoding, compression in (("raw", "raw", "zstd"), ("jpeg", "jpeg", "zstd"),
                                            ("raw_uncompressed", "raw", "none")):
            path = folder / f"{name}.mcap"
            write_stereo_mcap(path, textured_sequence(frames, width, height), encoding=encoding,
                              compression=compression, ground_truth_as=None, jpeg_quality=90)
            suffix = "image_raw" if encoding == "raw" else "image_raw/compressed"
            result[name] = _throughput(path, [f"/stereo/left/{suffix}", f"/stereo/right/{suffix}"], width,
                                       height, repeats, compressed=encoding != "raw")
            path.unlink()
            if bar is not None:
                bar.update()
        short, long = folder / "rss_short.mcap", folder / "rss_long.mcap"
        write_stereo_mcap(short, textured_sequence(rss_frames, width, height), ground_truth_as=None)
        write_stereo_mcap(long, textured_sequence(10 * rss_frames, width, height), ground_truth_as=None)
        rss_short, rss_long = _peak_rss(short), _peak_rss(long)
        if bar is not None:
            bar.update()
            bar.close()
        result["rss"] = {
            "short": {**rss_short, "log_mb": round(short.stat().st_size / 1e6, 1)},
            "long": {**rss_long, "log_mb": round(long.stat().st_size / 1e6, 1)},
        }
        result["rss_ratio_10x"] = rss_long["peak_kb"] / rss_short["peak_kb"]
    return result
