"""The SDK's wire types are the service's: a field on one side only fails here.

Compared against the committed ``openapi.json`` (itself checked against the app by
``test_openapi.py``), so SDK, spec and service cannot drift apart silently.
"""

import inspect
import json

import httpx
import pytest
from viik_client import AsyncClient, Client, ModelCard, Pose, PoseResult, SolveResult, Timings, ViikError, __version__

from tests.conftest import REPO

SPEC = json.loads((REPO / "openapi.json").read_text())
SCHEMAS = SPEC["components"]["schemas"]


def _properties(name: str) -> set[str]:
    return set(SCHEMAS[name]["properties"])


@pytest.mark.parametrize(("sdk", "component"), [(PoseResult, "PoseResult"), (Timings, "Timings"),
                                                (SolveResult, "SolveResponse")])
def test_response_models_have_the_service_fields(sdk, component):
    assert set(sdk.model_fields) == _properties(component)
    required = set(SCHEMAS[component].get("required", []))
    assert {n for n, f in sdk.model_fields.items() if f.is_required()} <= required


def test_model_card_fields_exist_on_the_service():
    assert set(ModelCard.model_fields) <= _properties("ModelCard")


def test_solve_parameters_are_the_request_fields():
    params = set(inspect.signature(Client.solve).parameters) - {"self"}
    assert params == _properties("SolveRequest")
    assert inspect.signature(Client.solve).parameters.keys() == inspect.signature(AsyncClient.solve).parameters.keys()


def test_pose_serialises_to_the_wire_pose():
    body = Pose((0.4, 0.0, 0.4), (0.0, 1.0, 0.0, 0.0)).to_json()
    assert set(body) == _properties("Pose") and set(body["orientation"]) == _properties("Orientation")


@pytest.mark.parametrize("bad", [((0.4, 0.0), (1, 0, 0, 0)), ((0.4, 0.0, float("nan")), (1, 0, 0, 0)),
                                 ((0.4, 0.0, 0.4), (1, 0, 0)), ((0.4, 0.0, 0.4), (0, 0, 0, 0))])
def test_pose_is_validated(bad):
    with pytest.raises(ValueError, match="Pose"):
        Pose(*bad)


def _client(status: int, body: bytes, content_type: str) -> Client:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(status, content=body, headers={"content-type": content_type})

    return Client("http://viik.invalid", transport=httpx.MockTransport(handler))


@pytest.mark.parametrize(("status", "body", "kind", "error"), [
    (404, b'{"detail": "Not Found"}', "application/json", "http_404"),            # a wrong URL (FastAPI's 404)
    (502, b"<html><body>Bad Gateway</body></html>", "text/html", "http_502"),   # a proxy's page
    (500, b"[1, 2]", "application/json", "http_500"),                           # JSON, not an object
    (422, b'{"error": "invalid_request", "detail": [{"field": "poses", "message": "bad"}]}', "application/json",
     "invalid_request"),
])
def test_any_error_body_raises_viik_error(status, body, kind, error):
    with _client(status, body, kind) as client, pytest.raises(ViikError) as info:
        client.model()
    assert info.value.status == status and info.value.error == error


def test_a_non_viik_success_body_raises_viik_error():
    with _client(200, b"<html>hello</html>", "text/html") as client, pytest.raises(ViikError, match="unexpected"):
        client.model()
    with _client(200, b'{"status": "ok"}', "application/json") as client, pytest.raises(ViikError):
        client.solve({}, [Pose((0.4, 0.0, 0.4), (0.0, 1.0, 0.0, 0.0))])


def test_sdk_is_typed_and_versioned():
    import viik_client

    assert (REPO / "client" / "viik_client" / "py.typed").exists()
    assert __version__ == viik_client.__version__ and __version__.count(".") == 2
