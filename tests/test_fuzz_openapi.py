"""Property-based fuzzing of the API from its own OpenAPI document (schemathesis): no input gives a 5xx."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance, status_code_conformance


@pytest.fixture
def fuzz_target(isolated_settings):
    from services.api.app import create_app
    from services.tokens import TokenStore

    app_settings = isolated_settings.model_copy(update={"auth_enabled": True, "max_upload_bytes": 256 * 1024})
    token, _ = TokenStore(app_settings.resolved_data_dir).create("fuzzer")
    return schemathesis.openapi.from_asgi("/openapi.json", create_app(app_settings)), token


@pytest.fixture
def fuzz_schema(fuzz_target):
    return fuzz_target[0]


@pytest.fixture
def fuzz_token(fuzz_target):
    return fuzz_target[1]


# /readyz answers 503 by design here (no worker runs); readiness is tested in test_api_jobs.py
schema = schemathesis.pytest.from_fixture("fuzz_schema").exclude(path="/readyz")


@schema.parametrize()
@settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_request_makes_the_api_fail(case, fuzz_token):
    case.call_and_validate(headers={"Authorization": f"Bearer {fuzz_token}"},
                           checks=[not_a_server_error, status_code_conformance, response_schema_conformance])
