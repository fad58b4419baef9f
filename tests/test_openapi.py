"""openapi.json at the repository root is what the app generates (regenerate: make openapi)."""

from viik.service.openapi import DEFAULT_PATH, openapi_document


def test_committed_openapi_is_current():
    assert DEFAULT_PATH.read_text() == openapi_document(), "openapi.json is stale: run `make openapi`"


def test_solve_documents_both_content_types():
    import json

    spec = json.loads(openapi_document())
    content = spec["paths"]["/v1/solve"]["post"]["requestBody"]["content"]
    assert {"application/json", "multipart/form-data"} <= set(content)
    assert "SolveRequest" in spec["components"]["schemas"]
