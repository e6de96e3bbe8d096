"""The container files, checked without a Docker engine: hadolint for the Dockerfiles, the Compose spec's JSON
schema for compose.yaml, and the properties the deployment relies on."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILES = [ROOT / "docker" / "Dockerfile.api", ROOT / "docker" / "Dockerfile.worker"]


def _tool(name: str) -> str:
    found = shutil.which(name) or shutil.which(name, path=str(Path(sys.executable).parent))
    assert found, f"{name} is not installed (pip install -e '.[dev]' brings it)"
    return found


def test_dockerfiles_pass_hadolint():
    result = subprocess.run([_tool("hadolint"), *map(str, DOCKERFILES)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def test_compose_file_matches_the_compose_spec():
    result = subprocess.run([_tool("check-jsonschema"), "--builtin-schema", "vendor.compose-spec",
                             str(ROOT / "compose.yaml")], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr


def test_compose_has_durable_redis_shared_data_and_an_optional_gpu_worker():
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())
    services = compose["services"]
    redis_cmd = " ".join(services["redis"]["command"])
    assert "--appendonly yes" in redis_cmd and "--maxmemory-policy noeviction" in redis_cmd
    for name in ("api", "worker", "worker-gpu"):
        assert "tgvo-data:/data" in services[name]["volumes"], name
        assert services[name]["environment"]["TGVO_REDIS_URL"].startswith("redis://redis:")
        assert services[name]["depends_on"]["redis"]["condition"] == "service_healthy"
        assert "healthcheck" in services[name]
    gpu = services["worker-gpu"]
    assert gpu["profiles"] == ["gpu"]
    device = gpu["deploy"]["resources"]["reservations"]["devices"][0]
    assert device["capabilities"] == ["gpu"]
    assert "--concurrency" in gpu["command"] and gpu["command"][gpu["command"].index("--concurrency") + 1] == "1"


def test_the_api_image_installs_the_slim_api_extra_only():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    api = " ".join(extras["api"]).lower()
    for heavy in ("torch", "opencv", "numpy", "mcap", "matplotlib"):
        assert heavy not in api
    for needed in ("fastapi", "uvicorn", "celery", "redis", "pydantic-settings", "python-multipart", "typer"):
        assert needed in api
    dockerfile = DOCKERFILES[0].read_text()
    assert "--no-deps ." in dockerfile and "optional-dependencies']['api']" in dockerfile
    assert not [line for line in dockerfile.splitlines() if "torch" in line.lower() and not line.startswith("#")]
    worker = DOCKERFILES[1].read_text()
    assert "ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu" in worker
