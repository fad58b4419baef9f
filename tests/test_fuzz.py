"""Schemathesis against the live app: generated requests from openapi.json never get a 5xx,
and every response matches the documented schema (status, content type, body).

Two of schemathesis' checks are left out, for reasons the schema cannot express: a
schema-valid body can still be rejected (images must be PNG/JPEG at the rig's resolution, a
quaternion must not be zero), and a schema-invalid one accepted where the service is more
lenient than JSON Schema (extra whitespace, number forms).

Operations are driven by hypothesis directly (schemathesis' own pytest plugin does not load
under this pytest), a bounded number of examples each.
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

from viik.service import Settings, create_app

EXAMPLES = 30
CHECKS = [schemathesis.checks.not_a_server_error, schemathesis.checks.status_code_conformance,
          schemathesis.checks.content_type_conformance, schemathesis.checks.response_schema_conformance]


@pytest.fixture(scope="module")
def api_schema(engine):
    app = create_app(Settings(model_dir=engine.model_dir, threads=1, log_requests=False, allowed_hosts="*"),
                     engine=engine)
    return schemathesis.openapi.from_asgi("/openapi.json", app)


def _operations(schema):
    return [result.ok() for result in schema.get_all_operations()]


def test_every_operation_is_fuzzed(api_schema):
    paths = {(op.method.upper(), op.path) for op in _operations(api_schema)}
    assert {("POST", "/v1/solve"), ("GET", "/v1/model"), ("GET", "/v1/healthz"), ("GET", "/metrics")} <= paths


@pytest.mark.parametrize("path", ["/v1/solve", "/v1/model", "/v1/healthz", "/v1/readyz", "/metrics"])
def test_no_server_errors_and_responses_match_the_schema(api_schema, path):
    ops = [op for op in _operations(api_schema) if op.path == path]
    assert ops
    for op in ops:
        @given(case=op.as_strategy())
        @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        def run(case):
            case.call_and_validate(checks=CHECKS)

        run()
