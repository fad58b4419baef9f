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
    # image_key is the SDK's own business: it sends images it sent before by their key (reuse_images)
    assert params | {"image_key"} == _properties("SolveRequest")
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


def test_pose_conveniences():
    import numpy as np

    from viik.robot.geometry import pose_matrix

    ros = Pose.from_xyzw((0.4, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0))      # x, y, z, w: 180 deg about x
    assert ros.orientation == (0.0, 1.0, 0.0, 0.0)
    assert Pose.from_wxyz((0.4, 0.0, 0.4), (0.0, 1.0, 0.0, 0.0)) == ros
    T = pose_matrix([0.3, -0.2, 0.5], [0.2, 0.5, -0.1, 0.8])
    p = Pose.from_matrix(T)
    np.testing.assert_allclose(pose_matrix(p.position, p.orientation), T, atol=1e-12)
    flipped = pose_matrix([0, 0, 0], [0.0, 0.0, 0.0, 1.0])                 # 180 deg about z
    np.testing.assert_allclose(pose_matrix(*(lambda q: (q.position, q.orientation))(Pose.from_matrix(flipped))),
                               flipped, atol=1e-12)


def test_collision_free_needs_a_scene_and_checks_both_tolerances():
    base = {"configurations": [[0.0] * 7, [0.1] * 7, [0.2] * 7], "self_collision_score": [0, 0, 0],
            "env_collision_score": [-1, -1, -1], "self_collision": [False, False, False],
            "position_error_m": [1e-4, 1e-4, 2e-3], "angular_error_rad": [1e-4, 0.02, 1e-4],
            "valid": [True, False, False], "status": "partial", "requested": 3, "found": 1}
    res = PoseResult.model_validate({**base, "env_collision": [False, False, False]})
    assert res.collision_free() == [[0.0] * 7]                              # 2nd: 1.1 deg off; 3rd: 2 mm off
    assert res.as_array().shape == (3, 7) and res.valid_configurations() == [[0.0] * 7]
    # The service's verdict counts: a configuration it marked invalid (say, inside a joint-limit
    # margin) is not returned even when its errors and collision flags look fine.
    within = PoseResult.model_validate({**base, "env_collision": [False] * 3, "valid": [False, False, False],
                                        "found": 0})
    assert within.collision_free() == []
    with pytest.raises(ValueError, match="needs a scene"):
        PoseResult.model_validate({**base, "env_collision": None}).collision_free()
    # a goals-only response (fields=[]): its valid goals, and clear errors for what it lacks
    goals_only = PoseResult.model_validate({k: base[k] for k in ("configurations", "valid", "status", "requested",
                                                                 "found")})
    assert goals_only.valid_configurations() == [[0.0] * 7]
    with pytest.raises(ValueError, match="valid_configurations"):
        goals_only.collision_free()
    with pytest.raises(ValueError, match="in fields"):
        goals_only.predicted_free()
