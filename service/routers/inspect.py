"""``POST /v1/inspect``: what viik sees of an image set, as a picture and the data behind it."""

from __future__ import annotations

import base64
import time

import orjson
from fastapi import APIRouter, Request
from fastapi.responses import Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from viik.inference.inspect import inspect_images
from viik.robot.geometry import pose_matrices
from viik.scenes import load_scene
from viik.service.deps import decode_request_images, get_engine, get_settings, read_body, request_rig
from viik.service.errors import ServiceError, validation_detail
from viik.service.schemas import ErrorResponse, InspectRequest, InspectResponse

router = APIRouter(tags=["inspect"])
_ERRORS = {status: {"model": ErrorResponse} for status in (400, 401, 408, 413, 415, 422, 503)}


@router.post("/inspect", summary="a picture of what the model sees in the images", response_model=InspectResponse,
             responses={**_ERRORS, 200: {"content": {"image/png": {}}, "description": "JSON, or the PNG alone "
                                                                                       "with Accept: image/png"}},
             openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                 "schema": {"$ref": "#/components/schemas/InspectRequest"}}}}})
async def inspect(request: Request) -> Response:
    started = time.perf_counter()
    engine, settings = get_engine(request), get_settings(request)
    gate = request.app.state.gate
    gate.enter()           # admitted before the body is read (503 when the queue is full), as a solve is
    try:
        return await _inspect(request, engine, settings, gate, started)
    finally:
        gate.leave()


async def _inspect(request: Request, engine, settings, gate, started: float) -> Response:
    content_type = request.headers.get("content-type", "")
    if content_type and not content_type.startswith("application/json"):
        raise ServiceError(415, "unsupported_media_type", [("Content-Type", f"{content_type!r}; send application/json")])
    body = await read_body(request, settings.max_body_bytes, settings.body_timeout_s)
    try:
        options = InspectRequest.model_validate_json(body)
    except ValidationError as exc:
        if any(e["type"] == "json_invalid" for e in exc.errors()):
            raise ServiceError(400, "invalid_json", [("body", exc.errors()[0]["msg"])]) from None
        raise ServiceError(422, "invalid_request", validation_detail(exc)) from None
    if options.joint_state is not None and len(options.joint_state) != engine.robot.dof:
        raise ServiceError(422, "invalid_request", [("joint_state", f"{len(options.joint_state)} values; the robot "
                                                                     f"has {engine.robot.dof} joints")])
    rig = request_rig(options, engine)
    images, key, decode_s = await decode_request_images(engine, options.images, rig)
    scene = options.scene if options.scene is not None else (load_scene(options.scene_id) if options.scene_id else None)
    target = None if options.pose is None else next(iter(pose_matrices([options.pose])))
    async with gate.admit():
        t0 = time.perf_counter()
        code, hit = await run_in_threadpool(engine.encode, images, key, rig)
        t1 = time.perf_counter()
        result = await run_in_threadpool(inspect_images, engine, code, rig, images, options.joint_state, target,
                                         scene, options.goals, options.seed)
        t2 = time.perf_counter()
    if "image/png" in request.headers.get("accept", ""):
        return Response(result.png(), media_type="image/png")
    payload = {"model": engine.model_id, "picture_png": base64.b64encode(result.png()).decode(), **result.to_json(),
               "image_key": key, "timings_ms": {"decode": round(1000 * decode_s, 3), "encode": round(1000 * (t1 - t0), 3),
                                                "inspect": round(1000 * (t2 - t1), 3),
                                                "total": round(1000 * (time.perf_counter() - started), 3)}}
    InspectResponse.model_validate(payload)
    return Response(orjson.dumps(payload), media_type="application/json")
