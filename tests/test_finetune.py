"""Fine-tuning: snippet selection, ``finetune`` (weights, checkpoint, steps, time limit, cancellation, progress),
``tgvo finetune``, ``tgvo bench finetune``, and fine-tuning jobs on a real Redis with a real Celery worker
(artifact, tenant checkpoint, progress, cancellation)."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from api_schemas.jobs import FinetuneParams, JobInput, JobParams, JobReport
from model.checkpoint import CheckpointMismatchError, read_checkpoint, save_checkpoint
from model.errors import CancelledError, InputError
from model.inference import LearnedEstimator
from model.networks.framework import VOFramework
from model.sequence import StereoSequence
from model.training.config import DataConfig, TrainConfig
from model.training.finetune import FINETUNED_NAME, FinetuneOptions, file_sha256, finetune, select_snippets
from services.cli import build_app
from services.store import JobRecord, utc_now
from services.worker.tasks import job_run_params
from tests import plane_scene as ps
from tests.service_helpers import RecordWatcher, wait_job, wait_record
from tests.service_inputs import folder_sequence
from tests.test_networks import tiny_model_config

H, W = 64, 160


def write_tiny_checkpoint(path, tape: bool = True, parts=("depth", "pose", "tape"), seed: int = 0):
    """An untrained tiny framework (DIS IFG, TAPE unless ``tape=False``), batches of 2 windows of 3 frames."""
    config = TrainConfig(preset="test", model=tiny_model_config(H, W, tape=tape), data=DataConfig(batch_size=2))
    torch.manual_seed(seed)
    save_checkpoint(path, VOFramework(config.model, parts), config, step=7, info={"sequences": ["kitti-like"]})
    return path


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    return write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.ckpt")


@pytest.fixture(scope="module")
def plane():
    """12 frames towards a textured plane, with ground truth, rendered once and kept in memory."""
    rendered = ps.sequence(frames=12, width=W, height=H)
    frames = list(rendered)
    return StereoSequence(rendered.calibration, lambda: iter(frames), len(frames), rendered.ground_truth, "plane")


# ------------------------------------------------------------------------------------------ snippets


@pytest.mark.parametrize("n, fraction, snippet_frames", [(400, 0.2, 10), (1000, 0.2, 10), (123, 0.3, 7),
                                                          (50, 0.5, 10)])
def test_snippets_cover_the_fraction_as_evenly_spread_runs(n, fraction, snippet_frames):
    snippets = select_snippets(n, fraction, snippet_frames)
    budget = math.ceil(fraction * n)
    assert sum(len(s) for s in snippets) == budget
    assert len(snippets) == budget // snippet_frames
    assert all(len(s) >= snippet_frames for s in snippets)
    assert max(len(s) for s in snippets) - min(len(s) for s in snippets) <= 1
    assert all(a.stop < b.start for a, b in zip(snippets, snippets[1:]))  # disjoint, increasing, not touching
    gaps = [snippets[0].start] + [b.start - a.stop for a, b in zip(snippets, snippets[1:])] + [n - snippets[-1].stop]
    assert max(gaps) - min(gaps) <= 1  # spread evenly over the whole sequence, ends included
    assert snippets[0].start > 0 and snippets[-1].stop < n


def test_snippet_edge_cases():
    assert select_snippets(400, 1.0) == [range(0, 400)]
    assert select_snippets(7, 1.0, snippet_frames=3) == [range(0, 7)]
    almost = select_snippets(100, 0.95)  # gaps of zero merge neighbours
    assert sum(len(s) for s in almost) == 95 and all(a.stop < b.start for a, b in zip(almost, almost[1:]))
    assert select_snippets(5, 0.2) == [range(1, 4)]  # never less than one window of 3 frames
    assert select_snippets(3, 0.01) == [range(0, 3)]
    assert select_snippets(400, 0.01) == [range(198, 202)]  # one snippet: the whole budget, centred
    with pytest.raises(InputError, match="at least 3 frames .* has 2"):
        select_snippets(2, 0.2)
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(InputError, match=r"fraction must be in \(0, 1\]"):
            select_snippets(100, bad)
    with pytest.raises(InputError, match="training window"):
        select_snippets(100, 0.2, snippet_frames=2)


# ------------------------------------------------------------------------------------------ finetune


def test_finetune_adapts_every_part_and_writes_a_loadable_checkpoint(tiny_checkpoint, plane, tmp_path):
    calls = []
    path, info = finetune(tiny_checkpoint, plane, FinetuneOptions(fraction=0.5, steps=3), out_dir=tmp_path,
                          device="cpu", progress=lambda done, total: calls.append((done, total)), seed=1)
    assert path == tmp_path / FINETUNED_NAME and path.is_file()
    assert calls == [(0, 3), (1, 3), (2, 3), (3, 3)]
    assert info["steps_done"] == 3 and info["stopped_by"] == "steps" and info["frames_used"] == 6
    assert [s["positions"] for s in info["snippets"]] == [[3, 9]]  # 6 frames < 2 snippets of 10: one, centred
    assert info["loss_first"] > 0 and info["loss_last"] > 0 and info["seconds_per_100_steps"] > 0
    assert info["source_checkpoint"] == "tiny.ckpt" and info["source_sha256"] == file_sha256(tiny_checkpoint)
    assert info["translation_error_m_first"] >= 0  # the plane has ground truth: logged, not trained on
    # recorded; the saved config is the source's
    assert info["loss_overrides"] == {"rigid_flow": 0.0, "stereo_hints": 0.0, "pose_depth_from_hints": False,
                                      "pose_hinted_pixels_only": False, "pose_hints": 0.0}

    source, tuned = read_checkpoint(tiny_checkpoint), read_checkpoint(path)
    assert tuned["config"] == source["config"] and tuned["step"] == 7 + 3
    block = tuned["info"]["finetune"]
    assert block["source_sha256"] == info["source_sha256"] and block["steps_done"] == 3
    assert block["snippets"] == info["snippets"] and tuned["info"]["source_info"]["sequences"] == ["kitti-like"]
    for part in ("depth_net.", "pose_net.", "tape."):
        keys = [k for k in source["state_dict"] if k.startswith(part) and source["state_dict"][k].is_floating_point()]
        assert keys and any(not torch.equal(source["state_dict"][k], tuned["state_dict"][k]) for k in keys), part
    result = LearnedEstimator(path, device="cpu").estimate(plane)
    assert len(result.trajectory) == 12 and result.info["checkpoint"] == str(path)


def test_depth_stage_first_then_the_pose_stage_with_depthnet_fixed(tiny_checkpoint, plane, tmp_path):
    """2 DepthNet steps then 2 pose steps (A) against the same 2 DepthNet steps then 1 pose step (B): DepthNet
    ends identical (it learns in stage 1 only, BatchNorm statistics included), the pose network does not."""
    a, info_a = finetune(tiny_checkpoint, plane, FinetuneOptions(0.5, 4, depth_fraction=0.5), out_dir=tmp_path / "a",
                         device="cpu", seed=2)
    b, info_b = finetune(tiny_checkpoint, plane, FinetuneOptions(0.5, 3, depth_fraction=2 / 3),
                         out_dir=tmp_path / "b", device="cpu", seed=2)
    assert (info_a["depth_steps"], info_a["depth_steps_done"], info_a["steps_done"]) == (2, 2, 4)
    assert (info_b["depth_steps"], info_b["steps_done"]) == (2, 3)
    assert info_a["depth_loss_first"] > 0 and info_a["loss_first"] > info_a["depth_loss_last"]  # stereo < full
    source, sa, sb = (read_checkpoint(p)["state_dict"] for p in (tiny_checkpoint, a, b))
    depth_keys = [k for k in sa if k.startswith("depth_net.")]
    assert any(not torch.equal(sa[k], source[k]) for k in depth_keys if sa[k].is_floating_point())
    for key in depth_keys:
        torch.testing.assert_close(sa[key], sb[key], rtol=0, atol=0, msg=key)
    pose_keys = [k for k in sa if k.startswith("pose_net.") and sa[k].is_floating_point()]
    assert any(not torch.equal(sa[k], sb[k]) for k in pose_keys)
    # without the DepthNet stage every part learns from the first step on, DepthNet included
    c, info_c = finetune(tiny_checkpoint, plane, FinetuneOptions(0.5, 2, depth_fraction=0.0), out_dir=tmp_path / "c",
                         device="cpu", seed=2)
    assert info_c["depth_steps_done"] == 0 and info_c["depth_loss_first"] is None
    one, _ = finetune(tiny_checkpoint, plane, FinetuneOptions(0.5, 1, depth_fraction=0.0), out_dir=tmp_path / "d",
                      device="cpu", seed=2)
    sc, s1 = read_checkpoint(c)["state_dict"], read_checkpoint(one)["state_dict"]
    assert any(not torch.equal(sc[k], s1[k]) for k in depth_keys if sc[k].is_floating_point())


def test_option_defaults_agree_across_the_api_the_cli_and_the_model():
    import typer

    from model.training import finetune as ft

    app = typer.main.get_command(build_app())
    for command in (app.commands["finetune"], app.commands["bench"].commands["finetune"]):
        defaults = {p.name: p.default for p in command.params}
        assert defaults["fraction"] == ft.DEFAULT_FRACTION, command.name
        assert defaults["depth_fraction"] == pytest.approx(ft.DEFAULT_DEPTH_FRACTION, abs=1e-12), command.name
        assert defaults["steps"] == ft.DEFAULT_STEPS == FinetuneOptions().steps, command.name
    api = FinetuneParams()
    assert (api.fraction, api.steps) == (ft.DEFAULT_FRACTION, FinetuneOptions().steps)
    assert api.depth_fraction == pytest.approx(ft.DEFAULT_DEPTH_FRACTION, abs=1e-12)


def test_finetune_is_seeded(tiny_checkpoint, plane, tmp_path):
    a, _ = finetune(tiny_checkpoint, [plane], FinetuneOptions(0.5, 1), out_dir=tmp_path / "a", device="cpu", seed=4)
    b, _ = finetune(tiny_checkpoint, [plane], FinetuneOptions(0.5, 1), out_dir=tmp_path / "b", device="cpu", seed=4)
    sa, sb = read_checkpoint(a)["state_dict"], read_checkpoint(b)["state_dict"]
    for key in sa:
        torch.testing.assert_close(sa[key], sb[key], msg=key)


def test_time_limit_stops_early_and_says_so(tiny_checkpoint, plane, tmp_path):
    path, info = finetune(tiny_checkpoint, plane, FinetuneOptions(0.5, 50, time_limit_s=1e-3), out_dir=tmp_path,
                          device="cpu")
    assert info["stopped_by"] == "time_limit" and info["steps_done"] < 50
    assert read_checkpoint(path)["info"]["finetune"]["stopped_by"] == "time_limit"


def test_cancellation_raises_the_cancel_error_and_writes_nothing(tiny_checkpoint, plane, tmp_path):
    steps_seen = []

    def should_cancel() -> bool:
        return len(steps_seen) >= 2

    with pytest.raises(CancelledError):
        finetune(tiny_checkpoint, plane, FinetuneOptions(0.5, 20), out_dir=tmp_path, device="cpu",
                 progress=lambda done, total: steps_seen.append(done), should_cancel=should_cancel)
    assert steps_seen == [0, 1]
    assert not (tmp_path / FINETUNED_NAME).exists()


def test_bad_inputs_are_input_errors(tiny_checkpoint, plane, tmp_path):
    short = StereoSequence(plane.calibration, lambda: iter(list(plane)[:2]), 2, None, "two")
    with pytest.raises(InputError, match="at least 3 frames"):
        finetune(tiny_checkpoint, short, FinetuneOptions(), out_dir=tmp_path, device="cpu")
    with pytest.raises(InputError, match="fraction"):
        finetune(tiny_checkpoint, plane, FinetuneOptions(fraction=0.0), out_dir=tmp_path, device="cpu")
    with pytest.raises(InputError, match="steps"):
        finetune(tiny_checkpoint, plane, FinetuneParams(enabled=True).model_copy(update={"steps": 0}),
                 out_dir=tmp_path, device="cpu")
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(InputError, match=r"depth_fraction must be in \[0, 1\)"):
            finetune(tiny_checkpoint, plane, FinetuneOptions(depth_fraction=bad), out_dir=tmp_path, device="cpu")
    with pytest.raises(ValueError, match="depth_fraction"):
        FinetuneParams(enabled=True, depth_fraction=1.0)
    pose_only = write_tiny_checkpoint(tmp_path / "pose-only.ckpt", parts=("pose",))
    with pytest.raises(CheckpointMismatchError, match="fine-tuning needs every part.*missing keys: depth_net"):
        finetune(pose_only, plane, FinetuneOptions(), out_dir=tmp_path, device="cpu")
    assert not (tmp_path / FINETUNED_NAME).exists()


# ------------------------------------------------------------------------------------------ CLI


def test_finetune_cli(tiny_checkpoint, tmp_path):
    from model.data.folder import write_folder_sequence

    data = write_folder_sequence(ps.sequence(frames=8, width=W, height=H), tmp_path / "plane")
    runner = CliRunner()
    out = tmp_path / "out"
    result = runner.invoke(build_app(), ["finetune", "--checkpoint", str(tiny_checkpoint), "--data", str(data),
                                         "--fraction", "0.5", "--steps", "2", "--out", str(out), "--seed", "3",
                                         "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    printed = json.loads(result.stdout)
    assert printed["checkpoint"] == str(out / FINETUNED_NAME) and (out / FINETUNED_NAME).is_file()
    assert printed["info"]["steps_done"] == 2 and printed["info"]["seed"] == 3
    for args, message in ((["--data", str(data), "--fraction", "1.5"], "fraction must be in (0, 1]"),
                          (["--data", str(tmp_path / "missing")], "missing"),
                          (["--data", str(data), "--steps", "0"], "steps must be an integer >= 1")):
        bad = runner.invoke(build_app(), ["finetune", "--checkpoint", str(tiny_checkpoint), "--out",
                                          str(tmp_path / "bad"), "-q", *args])
        assert bad.exit_code == 2 and "error:" in bad.output and message in bad.output, bad.output
        assert not (tmp_path / "bad" / FINETUNED_NAME).exists()


def test_bench_finetune_writes_every_key(tiny_checkpoint, tmp_path):
    out = tmp_path / "bench.json"
    result = CliRunner().invoke(build_app(), [
        "bench", "finetune", "--json", str(out), "--checkpoint", str(tiny_checkpoint), "--seeds", "5",
        "--frames", "8", "--size", "64x160", "--steps", "2", "--fraction", "0.5", "--stops", "none",
        "--device", "cpu", "--cache-dir", str(tmp_path / "cache"), "--no-progress"])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    for key in ("scale_error_before", "scale_error_after", "abs_scale_error_before", "abs_scale_error_after",
                "t_err_before", "t_err_after", "r_err_before", "r_err_after", "seconds_per_100_steps", "options",
                "per_sequence", "rig"):
        assert key in report, key
    assert report["options"]["steps"] == 2 and report["options"]["seeds"] == [5]
    assert report["rig"]["baseline_m"] == pytest.approx(0.12)  # the malaga-like rig
    (row,) = report["per_sequence"]
    assert row["finetune"]["steps_done"] == 2 and row["snippets"] == [[2, 6]]
    assert row["before"]["scale_error"] == pytest.approx(report["scale_error_before"])
    assert row["after"]["path_length_m"] > 0 and row["after"]["gt_path_length_m"] > 0
    assert row["after"] == row["after_refined"] and row["after_refined"]["refine"]  # --refine is the default
    assert not row["after_network_only"]["refine"] and row["before_refined"]["refine"]
    for stage in ("before_refined", "after_network_only", "after_refined"):
        assert report[f"scale_error_{stage}"] == pytest.approx(row[stage]["scale_error"])
    assert report["seconds_per_100_steps"] > 0
    assert len(list((tmp_path / "cache").iterdir())) == 1  # rendered once, into the cache


# ------------------------------------------------------------------------------------------ the service


def _record(params: dict, record_id: str = "0" * 32) -> JobRecord:
    return JobRecord(id=record_id, status="queued", created_at=utc_now(), params=JobParams(**params),
                     input=JobInput(kind="uri", name="x"), tenant="t", input_path="x")


def test_service_bounds_and_names_fine_tuning(service_settings):
    settings = service_settings.model_copy(update={"finetune_time_limit_s": 100.0})
    base = {"estimator": "learned", "finetune": {"enabled": True}}
    plain = job_run_params(settings, _record(base, "ab" * 16))
    assert plain.finetune.time_limit_s == 100.0 and plain.finetune.save_as == f"job-{'ab' * 16}"
    lower = job_run_params(settings, _record({**base, "finetune": {"enabled": True, "time_limit_s": 5}}))
    assert lower.finetune.time_limit_s == 5.0
    higher = job_run_params(settings, _record({**base, "finetune": {"enabled": True, "time_limit_s": 5000,
                                                                     "save_as": "mine.ckpt"}}))
    assert higher.finetune.time_limit_s == 100.0 and higher.finetune.save_as == "mine"
    assert job_run_params(settings, _record({})) == JobParams()
    for bad in ("default", "../x", "a/b", "", ".ckpt"):
        with pytest.raises(ValueError):
            FinetuneParams(enabled=True, save_as=bad)
    with pytest.raises(ValueError, match="needs finetune.enabled"):
        FinetuneParams(save_as="mine")


def _tenant_checkpoint(settings, tenant: str, name: str, source):
    target = settings.resolved_data_dir / "checkpoints" / tenant / f"{name}.ckpt"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(source.read_bytes())
    return target


NO_EXTRAS = {"mcap": False, "html": False, "plots": False}
JOB_TIMEOUT_S = 280  # an upper bound for a loaded machine (the jobs take seconds); under the jobs' 300 s limit


def test_finetune_job_end_to_end_and_its_checkpoint_serves_only_its_tenant(api, thread_worker, service_settings,
                                                                           input_root, tiny_checkpoint):
    _tenant_checkpoint(service_settings, "tuner", "base", tiny_checkpoint)
    folder = folder_sequence(input_root / "ft-wall", frames=8, size=(H, W))
    client = api.client(tenant="tuner")
    params = {"estimator": "learned", "checkpoint": "base", "device": "cpu", "outputs": NO_EXTRAS,
              "finetune": {"enabled": True, "fraction": 0.5, "steps": 2, "save_as": "wall-tuned"}}
    job = client.post("/v1/jobs", json={"input_uri": str(folder), "params": params}).json()
    with RecordWatcher(service_settings.resolved_data_dir, job["id"]) as watcher:
        final = wait_job(client, job["id"], timeout=JOB_TIMEOUT_S)
        seen = watcher.join()
    assert final["status"] == "succeeded", final["error"]
    steps = [done for status, stage, done in seen if stage == "finetuning"]
    assert steps and steps[-1] == 2 and steps == sorted(steps)
    stages = [stage for _, stage, _ in seen]
    assert stages.index("finetuning") < stages.index("learned")  # fine-tune first, then infer with the result
    summary = final["summary"]["finetune"]
    assert summary["checkpoint"] == "wall-tuned" and summary["steps_done"] == 2 and summary["frames_used"] == 4
    assert "finetuned.ckpt" in {a["name"] for a in final["artifacts"]}

    download = client.get(f"/v1/jobs/{job['id']}/artifacts/finetuned.ckpt")
    assert download.status_code == 200
    payload = torch.load(io.BytesIO(download.content), map_location="cpu", weights_only=True)
    block = payload["info"]["finetune"]
    assert block["steps_done"] == 2 and block["source_checkpoint"] == "base.ckpt"
    report = JobReport.model_validate_json(client.get(f"/v1/jobs/{job['id']}/artifacts/report.json").content)
    assert report.estimators["learned"].info["checkpoint"] == "finetuned.ckpt"
    registered = service_settings.resolved_data_dir / "checkpoints" / "tuner" / "wall-tuned.ckpt"
    assert registered.read_bytes() == download.content

    later = client.post("/v1/jobs", json={"input_uri": str(folder), "params": {
        "estimator": "learned", "checkpoint": "wall-tuned", "device": "cpu", "outputs": NO_EXTRAS}}).json()
    later = wait_job(client, later["id"], timeout=JOB_TIMEOUT_S)
    assert later["status"] == "succeeded", later["error"]
    later_report = client.get(f"/v1/jobs/{later['id']}/artifacts/report.json").json()
    assert later_report["estimators"]["learned"]["info"]["checkpoint"] == "wall-tuned.ckpt"

    stranger = api.client(tenant="stranger")
    theirs = stranger.post("/v1/jobs", json={"input_uri": str(folder), "params": {
        "estimator": "learned", "checkpoint": "wall-tuned", "device": "cpu", "outputs": NO_EXTRAS}}).json()
    theirs = wait_job(stranger, theirs["id"], timeout=JOB_TIMEOUT_S)
    assert theirs["status"] == "failed" and theirs["error"]["code"] == "unknown_checkpoint"
    assert "'wall-tuned'" in theirs["error"]["message"]


def test_finetune_job_cancelled_while_fine_tuning(api, thread_worker, service_settings, input_root,
                                                  tiny_checkpoint):
    _tenant_checkpoint(service_settings, "ft-canceller", "base", tiny_checkpoint)
    folder = folder_sequence(input_root / "ft-cancel", frames=12, size=(H, W))
    client = api.client(tenant="ft-canceller")
    params = {"estimator": "learned", "checkpoint": "base", "device": "cpu", "outputs": NO_EXTRAS,
              "finetune": {"enabled": True, "fraction": 0.5, "steps": 5000}}
    job = client.post("/v1/jobs", json={"input_uri": str(folder), "params": params}).json()
    data_dir = service_settings.resolved_data_dir
    running = wait_record(data_dir, job["id"], lambda r: r["status"] in ("failed", "cancelled", "succeeded") or (
        r["progress"]["stage"] == "finetuning" and r["progress"]["done"] >= 1), timeout=JOB_TIMEOUT_S)
    assert running["status"] == "running", running
    assert running["progress"]["total"] == 5000
    assert client.post(f"/v1/jobs/{job['id']}/cancel").status_code == 202
    final = wait_job(client, job["id"], timeout=JOB_TIMEOUT_S)
    assert final["status"] == "cancelled" and final["artifacts"] == [] and final["summary"] is None
    assert final["progress"]["done"] < 5000
    assert not (data_dir / "checkpoints" / "ft-canceller" / f"job-{job['id']}.ckpt").exists()
    assert sorted(p.name for p in (data_dir / "checkpoints" / "ft-canceller").iterdir()) == ["base.ckpt"]


def test_finetune_in_the_pipeline_runs_before_inference_and_is_an_artifact(tiny_checkpoint, tmp_path):
    from services.worker.pipeline import run_pipeline

    folder = folder_sequence(tmp_path / "wall", frames=10, size=(H, W))
    params = JobParams(estimator="both", checkpoint=str(tiny_checkpoint), device="cpu", outputs=NO_EXTRAS,
                       finetune={"enabled": True, "fraction": 0.5, "steps": 50, "time_limit_s": 1e-3})
    stages = []
    summary = run_pipeline(folder, tmp_path / "out", params, progress=lambda s, d, t: stages.append((s, d, t)))
    assert "finetuned.ckpt" in summary.artifacts and (tmp_path / "out" / "finetuned.ckpt").is_file()
    assert summary.finetune.stopped_by == "time_limit" and summary.finetune.checkpoint is None
    finetuning = [(d, t) for s, d, t in stages if s == "finetuning"]
    assert finetuning[-1] == (summary.finetune.steps_done,) * 2  # ends at the steps done, not the steps asked
    order = [s for i, (s, _, _) in enumerate(stages) if i == 0 or stages[i - 1][0] != s]
    assert order == ["opening", "finetuning", "classical", "learned", "evaluating", "writing"]
    config = json.loads((tmp_path / "out" / "model_config.json").read_text())
    assert config["learned"]["checkpoint"] == "finetuned.ckpt"
    assert config["learned"]["refine"] is True  # after fine-tuning, DepthNet knows the rig: refinement is on
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert (report["finetune"]["source_checkpoint"], report["finetune"]["checkpoint"]) == ("tiny.ckpt",
                                                                                           "finetuned.ckpt")
    assert report["estimators"]["learned"]["info"]["refine"] is True
    assert np.isfinite(summary.path_lengths_m["learned"])
