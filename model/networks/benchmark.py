"""Compute and speed of the learned networks per preset (``tgvo bench model``).

* ``machine_gemm_gflops``: fp32 ``torch.matmul`` throughput of this machine, measured in the same run.
* per preset: parameters per network; the **pose path** (what inference runs: IFG + FE + PE on a pair)
  GFLOP per pair, pairs per second and achieved GFLOP/s; the **training forward** (DepthNet on every
  frame, the pair network both ways with the FFG, TAPE, every loss) GFLOP per window, windows per second
  and achieved GFLOP/s.

FLOPs are counted by ``torch.utils.flop_counter.FlopCounterMode``: convolutions, transposed convolutions
and matrix products (2 FLOPs per multiply-add); elementwise work (losses, warps, activations) is not
counted. The ``dis`` IFG runs in OpenCV, outside torch, and counts as 0 GFLOP.
"""

from __future__ import annotations

import time
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from model.networks.framework import VOFramework
from model.training.config import preset
from model.training.objective import Batch, framework_losses

FLOP_NOTE = ("FLOPs from torch.utils.flop_counter.FlopCounterMode (convolutions and matrix products, 2 per "
             "multiply-add; elementwise work not counted); the dis IFG (OpenCV) counts as 0 GFLOP")


def gemm_gflops(n: int = 1024, min_seconds: float = 1.0, device: str | torch.device = "cpu") -> float:
    """Measured fp32 matmul throughput of ``n x n`` matrices, GFLOP/s."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    a @ b
    reps, start = 0, time.perf_counter()
    while True:
        a @ b
        reps += 1
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return 2.0 * n**3 * reps / elapsed / 1e9


def count_gflop(fn) -> float:
    """GFLOP that ``fn()`` performs in torch operators the counter knows."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def _rate(fn, min_seconds: float, min_reps: int, sync) -> float:
    """Calls of ``fn`` per second (after one warm-up call)."""
    fn()
    sync()
    reps, start = 0, time.perf_counter()
    while True:
        fn()
        sync()
        reps += 1
        elapsed = time.perf_counter() - start
        if reps >= min_reps and elapsed >= min_seconds:
            return reps / elapsed


def _example_batch(cfg, batch_size: int, device) -> Batch:
    h, w, n = cfg.model.height, cfg.model.width, cfg.data.window
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[0.58 * w * 2.0, 0.0, w / 2], [0.0, 0.58 * w * 2.0, h / 2], [0.0, 0.0, 1.0]])
    return Batch(left=torch.rand(batch_size, n, 3, h, w, generator=g),
                 right=torch.rand(batch_size, n, 3, h, w, generator=g),
                 K=K.expand(batch_size, 3, 3).clone(), baseline_m=torch.full((batch_size,), 0.54)).to(device)


def bench_preset(name: str, pose_batch: int = 8, train_batch: int = 1, min_seconds: float = 2.0,
                 device: str | torch.device = "cpu") -> dict[str, Any]:
    """Parameters, FLOPs and throughput of preset ``name`` on ``device`` (fp32, random inputs)."""
    device = torch.device(device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    cfg = preset(name)
    torch.manual_seed(0)
    net = VOFramework(cfg.model).to(device)
    h, w = cfg.model.height, cfg.model.width
    batch = _example_batch(cfg, max(pose_batch, train_batch), device)
    img0, img1 = batch.left[:pose_batch, 0], batch.left[:pose_batch, 1]
    K = batch.K[:pose_batch]

    net.eval()

    @torch.no_grad()
    def pose_path():
        return net.pose_net(img0, img1, K, need_flow=False).pose

    pose_gflop = count_gflop(pose_path) / pose_batch
    pose_pairs_per_s = _rate(pose_path, min_seconds, 2, sync) * pose_batch

    net.train()
    train_batch_data = Batch(batch.left[:train_batch], batch.right[:train_batch], batch.K[:train_batch],
                             batch.baseline_m[:train_batch])

    def train_forward():
        return framework_losses(net, train_batch_data, cfg.loss, "full").total

    train_gflop = count_gflop(train_forward) / train_batch
    train_windows_per_s = _rate(train_forward, min_seconds, 1, sync) * train_batch
    return {
        "input_size": [h, w],
        "ablation": cfg.model.ablation,
        "tape": cfg.model.tape,
        "ifg": cfg.model.ifg.kind,
        "params": net.parameter_counts(),
        "params_total": sum(p.numel() for p in net.parameters()),
        "pose_batch": pose_batch,
        "pose_gflop_per_pair": pose_gflop,
        "pose_pairs_per_s": pose_pairs_per_s,
        "achieved_gflops": pose_gflop * pose_pairs_per_s,
        "train_window": cfg.data.window,
        "train_forward_batch": train_batch,
        "train_forward_gflop_per_window": train_gflop,
        "train_forward_windows_per_s": train_windows_per_s,
        "train_forward_achieved_gflops": train_gflop * train_windows_per_s,
    }


def bench_model(presets: tuple[str, ...] = ("cpu", "paper"), device: str | torch.device = "cpu",
                pose_batch: int = 8, train_batch: int = 1, min_seconds: float = 2.0) -> dict[str, Any]:
    """The ``tgvo bench model`` report: machine GEMM rate and :func:`bench_preset` per preset."""
    device = torch.device(device)
    return {
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
        "machine_gemm_gflops": gemm_gflops(device=device),
        "note": FLOP_NOTE,
        "presets": {name: bench_preset(name, pose_batch, train_batch, min_seconds, device) for name in presets},
    }
