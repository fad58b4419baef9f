"""Liveness and readiness probes: never authenticated, never in the inference thread pool."""

from __future__ import annotations

from fastapi import APIRouter, Request

from viik.service.errors import error_response
from viik.service.schemas import ErrorResponse, Health, Readiness

router = APIRouter(tags=["health"])


# async: a probe must answer while every worker thread is busy with inference.
@router.get("/healthz", summary="liveness", response_model=Health)
async def healthz() -> Health:
    return Health(status="alive")


@router.get("/readyz", summary="model loaded and warmed up", response_model=Readiness,
            responses={503: {"model": ErrorResponse}})
async def readyz(request: Request):
    engine = request.app.state.engine
    if request.app.state.draining:
        # SIGTERM with VIIK_DRAIN_S: still serving, but balancers should send no new requests.
        return error_response(503, "draining", [("model", "the server is shutting down")])
    if engine is None or not engine.ready:
        error = request.app.state.load_error
        if error:
            return error_response(503, "model_failed", [("model", f"the model did not load: {error}")])
        return error_response(503, "not_ready", [("model", "model is loading")], {"Retry-After": "1"})
    return Readiness(status="ready", model=engine.model_id)


# HEAD answers as GET does, without a body (load balancers probe with it); not a second operation in the schema.
router.add_api_route("/healthz", healthz, methods=["HEAD"], include_in_schema=False)
router.add_api_route("/readyz", readyz, methods=["HEAD"], include_in_schema=False)
