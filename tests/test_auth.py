"""Bearer tokens and tenants: 401 without a valid token, another tenant's job is 404, tokens stored hashed."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from services.cli import build_app
from services.tokens import TokenStore, hash_token
from tests.service_helpers import wait_job
from tests.service_inputs import folder_sequence


def test_missing_or_wrong_token_is_401(api):
    anonymous = api.client()
    for method, path in (("get", "/v1/jobs"), ("post", "/v1/jobs"), ("get", "/v1/jobs/" + "0" * 32),
                         ("post", "/v1/batches"), ("get", "/v1/batches/" + "0" * 32)):
        response = getattr(anonymous, method)(path)
        assert response.status_code == 401, (path, response.text)
        assert response.headers["www-authenticate"] == "Bearer"
        assert response.json()["error"]["code"] == "unauthorized"
    wrong = api.client(token="tgvo_not-a-real-token")
    assert wrong.get("/v1/jobs").status_code == 401
    basic = api.client()
    assert basic.get("/v1/jobs", headers={"Authorization": "Basic dXNlcjpwYXNz"}).status_code == 401
    assert basic.get("/v1/jobs", headers={"Authorization": "Bearer "}).status_code == 401
    # health and metrics stay open for orchestrators and scrapers
    assert anonymous.get("/healthz").status_code == 200
    assert anonymous.get("/metrics").status_code == 200


def test_a_tenant_sees_only_its_own_jobs(api, thread_worker, input_root):
    alice, bob = api.client(tenant="alice"), api.client(tenant="bob")
    folder = folder_sequence(input_root / "auth-seq", frames=4)
    job = alice.post("/v1/jobs", json={"input_uri": str(folder), "params": {"outputs": {"mcap": False}}}).json()
    assert job["tenant"] == "alice"
    done = wait_job(alice, job["id"])
    assert done["status"] == "succeeded"
    for method, path in (("get", f"/v1/jobs/{job['id']}"), ("post", f"/v1/jobs/{job['id']}/cancel"),
                         ("get", f"/v1/jobs/{job['id']}/artifacts"),
                         ("get", f"/v1/jobs/{job['id']}/artifacts/report.json")):
        response = getattr(bob, method)(path)
        assert response.status_code == 404, (path, response.text)
    # indistinguishable from a job that does not exist
    assert bob.get(f"/v1/jobs/{job['id']}").json()["error"] == {"code": "not_found", "message": f"no job {job['id']!r}"}
    assert [j["id"] for j in alice.get("/v1/jobs").json()["items"]] == [job["id"]]
    assert bob.get("/v1/jobs").json()["total"] == 0
    assert alice.get(f"/v1/jobs/{job['id']}/artifacts/report.json").status_code == 200
    batch = alice.post("/v1/batches", json={"input_uris": [str(folder)], "params": {"outputs": {"mcap": False}}})
    assert batch.status_code == 202
    assert bob.get(f"/v1/batches/{batch.json()['id']}").status_code == 404
    assert alice.get(f"/v1/batches/{batch.json()['id']}").status_code == 200


def test_token_create_prints_a_token_and_stores_only_its_hash(tmp_path):
    runner = CliRunner()
    result = runner.invoke(build_app(), ["token", "create", "--tenant", "carol", "--data-dir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    token = result.stdout.strip().splitlines()[0]
    assert token.startswith("tgvo_") and len(token) > 30
    stored = (tmp_path / "auth" / "tokens.json").read_text()
    assert token not in stored and hash_token(token) in stored
    assert json.loads(stored)["tokens"][0]["tenant"] == "carol"
    store = TokenStore(tmp_path)
    assert store.tenant_for(token) == "carol" and store.tenant_for(token + "x") is None
    second = runner.invoke(build_app(), ["token", "create", "--tenant", "carol", "--data-dir", str(tmp_path)])
    assert second.stdout.strip().splitlines()[0] != token and len(store.list()) == 2
    bad = runner.invoke(build_app(), ["token", "create", "--tenant", "../evil", "--data-dir", str(tmp_path)])
    assert bad.exit_code == 2 and "invalid tenant" in bad.output
    listed = runner.invoke(build_app(), ["token", "list", "--data-dir", str(tmp_path)])
    assert listed.exit_code == 0 and listed.stdout.count("carol") == 2 and token not in listed.stdout


def test_revoked_token_stops_working_without_restarting_the_api(api):
    store = TokenStore(api.settings.resolved_data_dir)
    token, entry = store.create("dave")
    client = api.client(token=token)
    assert client.get("/v1/jobs").status_code == 200
    assert store.revoke(entry.token_id)
    assert client.get("/v1/jobs").status_code == 401


def test_auth_can_be_switched_off(api):
    open_client = api.client(auth_enabled=False)
    response = open_client.get("/v1/jobs")
    assert response.status_code == 200
    created = open_client.post("/v1/jobs", files={"file": ("x.mcap", b"\x89MCAP0\r\n" + b"\0" * 64, "a/b")})
    assert created.status_code == 202 and created.json()["tenant"] == api.settings.public_tenant
