"""``tgvo train`` (train the learned model), ``tgvo export`` (its inference copy) and ``tgvo bench model``
(its compute and speed).

``tgvo train --config cpu --data PATH [--data PATH ...] --out DIR`` trains with the named preset and
leaves ``DIR/last.ckpt``, ``DIR/config.json`` and ``DIR/train_log.jsonl``; ``--resume DIR/last.ckpt``
continues a run (its own config is used; ``--steps`` may extend it). ``PATH`` is anything
:func:`model.data.open_sequence` reads (with ``--sequence-id`` for a KITTI dataset root) or a synthetic
spec ``synthetic:PRESET[:frames=N][:seed=S][:size=HxW]``.

Exit codes: 0 on success, 2 when an input or option is unusable (message on stderr, no traceback).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

USAGE_ERROR = 2


def _with_options(cfg, section: str, **options):
    """``cfg`` with the given options (those not None) set in its ``section`` config, validated (ValueError)."""
    update = {k: v for k, v in options.items() if v is not None}
    if not update:
        return cfg
    part = getattr(cfg, section)
    return cfg.model_copy(update={section: type(part).model_validate({**part.model_dump(), **update})})


def _grid(text: str) -> tuple[int, int]:
    """``"ROWSxCOLUMNS"`` -> ``(rows, columns)``, each a whole number of at least 1 (ValueError)."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() and int(p) >= 1 for p in parts):
        raise ValueError(f"--tape-pool-grid takes ROWSxCOLUMNS with whole numbers of at least 1, e.g. 1x3; "
                         f"got {text!r}")
    return int(parts[0]), int(parts[1])


def _depth_with_width(depth, width: int) -> dict:
    """``depth`` (a ``DepthNetConfig``) as a dict with encoder base ``width`` and its decoder widths scaled by
    ``width / depth.encoder_width`` (rounded, at least 1)."""
    factor = width / depth.encoder_width
    return {**depth.model_dump(), "encoder_width": width,
            "decoder_widths": tuple(max(1, round(w * factor)) for w in depth.decoder_widths)}


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``tgvo train``, ``tgvo export`` and ``tgvo bench model``."""

    @app.command("train")
    def train(
        config: str = typer.Option("cpu", "--config", help="preset: paper | cpu"),
        data: list[str] = typer.Option(..., "--data", help="training input (repeat for several)"),
        sequence_id: list[str] = typer.Option([], "--sequence-id", help="KITTI sequence under a dataset root "
                                              "(repeat: --sequence-id 00 --sequence-id 01 ...)"),
        steps: Optional[int] = typer.Option(None, "--steps", min=1, help="total steps (default: the preset's)"),
        out: Path = typer.Option(Path("tgvo-train"), "--out", help="output folder"),
        resume: Optional[Path] = typer.Option(None, "--resume", help="continue from this checkpoint"),
        seed: Optional[int] = typer.Option(None, "--seed", help="random seed (default: the preset's, 0)"),
        size: Optional[str] = typer.Option(None, "--size", help="network input HxW, multiples of 32 "
                                           "(default: the preset's, 96x320 for cpu)"),
        ablation: Optional[str] = typer.Option(None, "--ablation",
                                               help="baseline | baseline+ffg | baseline+ifg | f2fpe"),
        tape: Optional[bool] = typer.Option(None, "--tape/--no-tape", help="train with TAPE and l_pc"),
        pose_consistency: Optional[float] = typer.Option(None, "--l-pc", help="weight of the pose consistency"),
        rigid_flow: Optional[float] = typer.Option(None, "--l-rigid", min=0.0,
                                                   help="weight of the rigid-flow term (beyond the paper)"),
        rigid_flow_max_px: Optional[float] = typer.Option(None, "--rigid-max-px",
                                                          help="leave rigid flows longer than this many pixels "
                                                               "out of the rigid-flow term"),
        pose_in_view_only: Optional[bool] = typer.Option(None, "--pose-in-view-only/--pose-all-pixels",
                                                         help="pose syntheses over in-view pixels only"),
        far_disparity_px: Optional[float] = typer.Option(
            None, "--far-disparity-px",
            help="pixels with a smaller DepthNet disparity move by the rotation alone in the pose terms "
                 "(0 turns it off; default: the preset's, 1.5 for cpu)"),
        pose_consistency_gated: Optional[bool] = typer.Option(
            None, "--l-pc-gated/--l-pc-mutual",
            help="per pair, only the pose (TAPE's or F2FPE's) that explains the images worse is pulled by "
                 "l_pc (default: the preset's, mutual)"),
        tape_detach_inputs: Optional[bool] = typer.Option(
            None, "--tape-detach-inputs/--tape-trains-inputs",
            help="TAPE's DF-Groups carry no gradient into DepthNet and F2FPE (default: the preset's)"),
        tape_coordinates: Optional[bool] = typer.Option(
            None, "--tape-coordinates/--tape-no-coordinates",
            help="TAPE's encoder also reads each pixel's normalised camera coordinates (beyond the paper; "
                 "default: the preset's, off)"),
        tape_pool_grid: Optional[str] = typer.Option(
            None, "--tape-pool-grid",
            help="ROWSxCOLUMNS of TAPE's average pooling, e.g. 1x3 (default: the preset's, 1x1, the paper's)"),
        tape_refines_pairs: Optional[bool] = typer.Option(
            None, "--tape-refines-pairs/--tape-own-poses",
            help="TAPE reads F2FPE's poses of the window and predicts a correction to them (beyond the paper; "
                 "default: the preset's, off)"),
        pose_depth_detached: Optional[bool] = typer.Option(
            None, "--pose-depth-detached/--pose-trains-depth",
            help="the pose syntheses carry no gradient into DepthNet, which learns from the stereo terms "
                 "alone (default: the preset's)"),
        stereo_hints: Optional[float] = typer.Option(
            None, "--l-hints", min=0.0,
            help="weight of the stereo-hint term: DepthNet pulled towards SGBM's disparity where that "
                 "synthesises the view better (beyond the paper; 0 turns it off)"),
        pose_depth_from_hints: Optional[bool] = typer.Option(
            None, "--pose-depth-hints/--pose-depth-net",
            help="the pose syntheses read the stereo hint's depth where a pixel has one, DepthNet's elsewhere "
                 "(beyond the paper; default: the preset's)"),
        pose_hinted_pixels_only: Optional[bool] = typer.Option(
            None, "--pose-hinted-only/--pose-unhinted-too",
            help="with --pose-depth-hints, the pose syntheses and the rigid-flow term leave out the pixels that "
                 "have no hint and are nearer than the far field (beyond the paper; default: the preset's)"),
        pose_hints: Optional[float] = typer.Option(
            None, "--l-pose-hints", min=0.0,
            help="weight of the pose-hint term: F2FPE's poses pulled towards the classical stereo VO's "
                 "measurement of each training pair (beyond the paper; 0 turns it off)"),
        pose_hint_rotation_m_per_rad: Optional[float] = typer.Option(
            None, "--pose-hint-rotation-weight",
            help="in the pose-hint term, metres of translation error that a radian of rotation error counts as "
                 "(default: the preset's, 10)"),
        mirror_keeps_cx: Optional[bool] = typer.Option(
            None, "--mirror-keeps-cx/--mirror-moves-cx",
            help="shift mirrored windows by whole pixels so that they keep the rig's cx (beyond the paper; "
                 "default: the preset's)"),
        shift_px: Optional[int] = typer.Option(
            None, "--shift-px", min=0,
            help="shift every window by a random whole number of pixels up to this (default: the preset's, 0)"),
        grad_clip_per_network: Optional[bool] = typer.Option(
            None, "--clip-per-network/--clip-together",
            help="cap each network's gradient norm on its own, not all of them together (beyond the paper; "
                 "default: the preset's, together)"),
        depth_only: bool = typer.Option(False, "--depth-only",
                                        help="train DepthNet alone, on the stereo terms, for every step"),
        depth_width: Optional[int] = typer.Option(
            None, "--depth-width", min=1,
            help="DepthNet's encoder base width; its decoder widths scale with it (default: the preset's, "
                 "16 for cpu)"),
        dis_passes: Optional[int] = typer.Option(None, "--dis-passes", min=1,
                                                 help="DIS IFG passes, the later ones on the residual motion"),
        weight_average: Optional[float] = typer.Option(
            None, "--weight-average",
            help="also keep a moving average of the weights with this decay per step, written to "
                 "OUT/average.ckpt (0.995: about the last 200 steps)"),
        device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
        cache: Optional[Path] = typer.Option(None, "--cache", help="memory-map resized frames here (large data)"),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
    ) -> None:
        """Train DepthNet, F2FPE and TAPE self-supervised on stereo sequences."""
        from tqdm import tqdm

        from model.camera import parse_image_size
        from model.errors import InputError
        from model.training.config import TrainConfig, preset
        from model.training.data import open_training_sequences
        from model.training.trainer import Trainer

        try:
            cfg = preset(config)
            height, width = parse_image_size(size) if size is not None else (None, None)
            cfg = _with_options(cfg, "model", ablation=ablation, tape=tape, height=height, width=width)
            if depth_width is not None:
                cfg = _with_options(cfg, "model", depth=_depth_with_width(cfg.model.depth, depth_width))
            if depth_only:
                cfg = cfg.model_copy(update={"depth_fraction": 1.0})
            tape_net = _with_options(cfg.model, "tape_net", coordinate_channels=tape_coordinates,
                                     refines_pair_poses=tape_refines_pairs,
                                     pool_grid=None if tape_pool_grid is None else _grid(tape_pool_grid)).tape_net
            cfg = _with_options(cfg, "model", tape_net=tape_net.model_dump())
            if dis_passes is not None:
                cfg = _with_options(cfg, "model", ifg={**cfg.model.ifg.model_dump(), "dis_passes": dis_passes})
            if far_disparity_px == 0.0:  # off, as --l-rigid 0 turns its term off
                cfg = cfg.model_copy(update={"loss": cfg.loss.model_copy(update={"far_disparity_px": None})})
                far_disparity_px = None
            cfg = _with_options(cfg, "loss", pose_consistency=pose_consistency, rigid_flow=rigid_flow,
                                rigid_flow_max_px=rigid_flow_max_px, pose_in_view_only=pose_in_view_only,
                                far_disparity_px=far_disparity_px, tape_detach_inputs=tape_detach_inputs,
                                pose_consistency_gated=pose_consistency_gated,
                                pose_depth_detached=pose_depth_detached, stereo_hints=stereo_hints,
                                pose_depth_from_hints=pose_depth_from_hints,
                                pose_hinted_pixels_only=pose_hinted_pixels_only, pose_hints=pose_hints,
                                pose_hint_rotation_m_per_rad=pose_hint_rotation_m_per_rad)
            cfg = _with_options(cfg, "data", mirror_keeps_cx=mirror_keeps_cx, shift_px=shift_px)
            cfg = _with_options(cfg, "optim", grad_clip_per_network=grad_clip_per_network)
            if seed is not None:
                cfg = cfg.model_copy(update={"seed": seed})
            if weight_average is not None:
                cfg = TrainConfig.model_validate({**cfg.model_dump(), "weight_average": weight_average})
            sequences = open_training_sequences(data, sequence_id, work_dir=out / "extract")
        except (InputError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(USAGE_ERROR) from None
        bar = tqdm(total=steps or cfg.steps, desc="training", unit="step", disable=quiet)

        def on_step(done: int, total: int, terms: dict) -> None:
            bar.total = total
            bar.update(done - bar.n)
            bar.set_postfix(loss=f"{terms.get('total', float('nan')):.4f}", refresh=False)

        try:
            result = Trainer(cfg, sequences, out, device=device, cache_dir=cache, on_step=on_step).run(
                resume=resume, steps=steps)
        except InputError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(USAGE_ERROR) from None
        finally:
            bar.close()
        typer.echo(json.dumps({"checkpoint": str(result.checkpoint), "log": str(result.log), "steps": result.steps,
                               "last": result.last_terms}))

    @app.command("export")
    def export(
        checkpoint: Path = typer.Argument(..., help="a training checkpoint (e.g. RUN/last.ckpt)"),
        out: Path = typer.Option(..., "--out", help="where the inference checkpoint goes"),
        note: list[str] = typer.Option([], "--info", help="KEY=VALUE stored in the checkpoint's info (repeat)"),
    ) -> None:
        """Copy a trained checkpoint without its optimiser and RNG state (what jobs load)."""
        from model.checkpoint import export_checkpoint
        from model.errors import InputError

        info = {}
        for item in note:
            key, sep, value = item.partition("=")
            if not sep or not key:
                typer.echo(f"error: --info {item!r} is not KEY=VALUE", err=True)
                raise typer.Exit(USAGE_ERROR)
            info[key] = value
        try:
            written = export_checkpoint(checkpoint, out, info)
        except InputError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(USAGE_ERROR) from None
        typer.echo(json.dumps({"checkpoint": str(out), "bytes": out.stat().st_size, "info": written}))

    @bench.command("model")
    def bench_model_cmd(
        json_out: Path = typer.Option(..., "--json", help="write the results here (JSON)"),
        presets: str = typer.Option("cpu,paper", "--presets", help="comma-separated presets"),
        device: str = typer.Option("cpu", "--device", help="cpu | cuda | auto"),
        pose_batch: int = typer.Option(8, "--pose-batch", min=1, help="pairs per pose-path call"),
        train_batch: int = typer.Option(1, "--train-batch", min=1, help="windows per training forward"),
        seconds: float = typer.Option(2.0, "--seconds", min=0.0, help="minimum timing per measurement"),
    ) -> None:
        """Parameters, GFLOP and throughput of the pose path and the training forward, per preset."""
        from model.atomic import atomic_write_text
        from model.networks.benchmark import bench_model
        from model.training.config import PRESETS
        from model.training.trainer import resolve_device

        names = tuple(p.strip() for p in presets.split(",") if p.strip())
        unknown = [n for n in names if n not in PRESETS]
        if unknown or not names:
            typer.echo(f"error: unknown presets {unknown} (choose from {', '.join(PRESETS)})", err=True)
            raise typer.Exit(USAGE_ERROR)
        report = bench_model(names, resolve_device(device), pose_batch, train_batch, seconds)
        atomic_write_text(json_out, json.dumps(report, indent=2))
        typer.echo(json.dumps(report, indent=2))
