"""The FastAPI application: ``create_app(settings)``.

Routes are thin: they parse, call :class:`service.engine.Engine`, and encode. Every error
is a JSON body ``{"error": ..., "detail": [{"field": ..., "message": ...}]}`` with a 4xx
status that says what was wrong; the engine's own failures are 500 with the request id.
"""

from __future__ import annotations

import json
import logging
import secrets
import sys
import time
import uuid
from contextlib import asynccontextmanager

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram, generate_latest
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from service.engine import Engine, pose_matrix
from service.images import ImageError, cache_key, decode_base64_views, decode_views
from service.schemas import ErrorResponse, SolveOptions, SolveRequest, SolveResponse
from service.settings import Settings
from viik.scenes import load_scene

__all__ = ["create_app"]

access_log = logging.getLogger("viik.access")


class _Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("viik_requests_total", "Requests by route and status", ["route", "status"],
                                registry=self.registry)
        self.latency = Histogram("viik_request_seconds", "Request latency", ["route"], registry=self.registry,
                                 buckets=(0.005, 0.01, 0.02, 0.04, 0.06, 0.1, 0.2, 0.4, 1, 2, 5))
        self.cache_hits = Counter("viik_image_cache_hits_total", "Image-feature cache hits", registry=self.registry)
        self.cache_misses = Counter("viik_image_cache_misses_total", "Image-feature cache misses",
                                    registry=self.registry)
        self.solutions = Counter("viik_solutions_total", "Configurations returned", registry=self.registry)


def _error(status: int, error: str, detail: list[tuple[str, str]], headers: dict | None = None) -> JSONResponse:
    body = {"error": error, "detail": [{"field": f, "message": m} for f, m in detail]}
    return JSONResponse(body, status_code=status, headers=headers)


def _validation_detail(exc: ValidationError | RequestValidationError, prefix: tuple = ()) -> list[tuple[str, str]]:
    out = []
    for e in exc.errors():
        loc = [str(p) for p in prefix + tuple(e.get("loc", ())) if p not in ("body",)]
        out.append((".".join(loc) or "body", e.get("msg", "invalid")))
    return out


class _BadRequest(Exception):
    def __init__(self, status: int, error: str, detail: list[tuple[str, str]]) -> None:
        self.status, self.error, self.detail = status, error, detail


_REQUEST_BODY_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/SolveRequest"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {"request": {"type": "string", "description": "SolveOptions as JSON"}},
                    "additionalProperties": {"type": "string", "format": "binary",
                                             "description": "one PNG/JPEG file part per view, named by the view"},
                    "required": ["request"],
                }
            },
        },
    }
}


def create_app(settings: Settings | None = None, engine: Engine | None = None) -> FastAPI:
    """The service for one model. ``engine`` may be passed in (tests); otherwise it is
    loaded from ``settings.model_dir`` at start-up and warmed up before /readyz says ready."""
    settings = settings or Settings()
    metrics = _Metrics()
    state: dict = {"engine": engine}

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if state["engine"] is None:
            state["engine"] = await run_in_threadpool(
                Engine, settings.model_dir, settings.threads, settings.cache_size, settings.max_rounds)
        if not state["engine"].ready:
            await run_in_threadpool(state["engine"].warm_up)
        yield

    app = FastAPI(title="viik", version="0.1.0", lifespan=lifespan,
                  description="Vision inverse kinematics for the Franka Panda: many diverse IK solutions with "
                              "predicted collision scores from multi-view images, refined and verified on request.")

    if settings.log_requests and not access_log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        access_log.addHandler(handler)
        access_log.setLevel(logging.INFO)
        access_log.propagate = False

    @app.middleware("http")
    async def request_context(request: Request, call_next):
        request_id = request.headers.get("x-request-id") or uuid.uuid4().hex
        if len(request_id) > 128 or not request_id.isprintable():
            request_id = uuid.uuid4().hex
        request.state.request_id = request_id
        request.state.timings = None
        started = time.perf_counter()
        route = request.url.path
        response = await _guarded(request, call_next)
        elapsed = time.perf_counter() - started
        response.headers["X-Request-ID"] = request_id
        metrics.requests.labels(route, str(response.status_code)).inc()
        metrics.latency.labels(route).observe(elapsed)
        if settings.log_requests:
            access_log.info(json.dumps({"request_id": request_id, "method": request.method, "path": route,
                                        "status": response.status_code, "ms": round(elapsed * 1000, 2),
                                        "timings_ms": request.state.timings}))
        return response

    async def _guarded(request: Request, call_next):
        if settings.api_key and request.url.path not in ("/healthz", "/readyz"):
            auth = request.headers.get("authorization", "")
            expected = f"Bearer {settings.api_key}"
            if not secrets.compare_digest(auth.encode(), expected.encode()):
                return _error(401, "unauthorized", [("Authorization", "missing or wrong bearer token")],
                              {"WWW-Authenticate": "Bearer"})
        length = request.headers.get("content-length")
        if length is not None:
            if not length.isdigit():
                return _error(400, "bad_request", [("Content-Length", "not a number")])
            if int(length) > settings.max_body_bytes:
                return _error(413, "body_too_large", [("body", f"{length} bytes is over the limit of "
                                                               f"{settings.max_body_bytes} bytes")])
        try:
            return await call_next(request)
        except Exception:  # last resort: a bug, not bad input
            logging.getLogger("viik").exception("unhandled error")
            return _error(500, "internal_error", [("", f"unexpected error; request id {request.state.request_id}")])

    @app.exception_handler(RequestValidationError)
    async def on_validation(request: Request, exc: RequestValidationError):
        return _error(422, "invalid_request", _validation_detail(exc))

    def get_engine() -> Engine:
        return state["engine"]

    @app.get("/healthz", summary="liveness")
    def healthz() -> dict:
        return {"status": "alive"}

    @app.get("/readyz", summary="model loaded and warmed up", responses={503: {"model": ErrorResponse}})
    def readyz():
        engine = get_engine()
        if engine is None or not engine.ready:
            return _error(503, "not_ready", [("model", "model is loading")])
        return {"status": "ready", "model": engine.model_id}

    @app.get("/v1/model", summary="the model card (model.json)")
    def model_card() -> dict:
        return get_engine().card

    @app.get("/metrics", summary="Prometheus metrics")
    def prometheus() -> Response:
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    async def _read_body(request: Request) -> bytes:
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > settings.max_body_bytes:
                raise _BadRequest(413, "body_too_large", [("body", f"over the limit of {settings.max_body_bytes} bytes")])
            chunks.append(chunk)
        body = b"".join(chunks)
        request._body = body  # Starlette's form() and body() read this cached copy
        return body

    async def _parse(request: Request, engine: Engine):
        content_type = request.headers.get("content-type", "")
        if content_type.startswith("multipart/form-data"):
            await _read_body(request)  # enforce the size limit on chunked uploads too
            try:
                form = await request.form(max_files=64, max_fields=64, max_part_size=settings.max_body_bytes)
            except Exception as exc:
                raise _BadRequest(400, "bad_multipart", [("body", f"unreadable multipart body: {exc}")]) from None
            if "request" not in form:
                raise _BadRequest(422, "invalid_request", [("request", "missing the 'request' part (JSON options)")])
            raw_options = form["request"]
            text = raw_options if isinstance(raw_options, str) else (await raw_options.read()).decode("utf-8", "replace")
            try:
                options = SolveOptions.model_validate_json(text)
            except ValidationError as exc:
                raise _BadRequest(422, "invalid_request", _validation_detail(exc, ("request",))) from None
            files = {}
            for name, value in form.multi_items():
                if name == "request":
                    continue
                files[name] = value.encode() if isinstance(value, str) else await value.read()
            return options, *(await _decode(engine, decode_views, files))
        if content_type and not content_type.startswith("application/json"):
            raise _BadRequest(415, "unsupported_media_type",
                              [("Content-Type", f"{content_type!r}; send application/json or multipart/form-data")])
        body = await _read_body(request)
        try:
            req = SolveRequest.model_validate_json(body)
        except ValidationError as exc:
            kinds = {e["type"] for e in exc.errors()}
            if "json_invalid" in kinds:
                raise _BadRequest(400, "invalid_json", [("body", exc.errors()[0]["msg"])]) from None
            raise _BadRequest(422, "invalid_request", _validation_detail(exc)) from None
        return req, *(await _decode(engine, decode_base64_views, req.images))

    async def _decode(engine: Engine, decoder, payload):
        """(images or a thunk, cache key, seconds). On a cache hit the pixels are not decoded:
        the same bytes were decoded and validated when the feature was cached."""
        t0 = time.perf_counter()
        try:
            key = cache_key(payload, engine.rig, base64_encoded=decoder is decode_base64_views)
            if engine.has_feature(key):
                # Decoded only if the entry is evicted before the encoder looks it up.
                return (lambda: decoder(payload, engine.rig)), key, time.perf_counter() - t0
            images = await run_in_threadpool(decoder, payload, engine.rig)
        except ImageError as exc:
            raise _BadRequest(422, "invalid_image", [(exc.field, exc.message)]) from None
        return images, key, time.perf_counter() - t0

    @app.post("/solve", summary="IK solutions for target poses from the workcell's images",
              response_model=SolveResponse, openapi_extra=_REQUEST_BODY_DOC,
              responses={400: {"model": ErrorResponse}, 401: {"model": ErrorResponse}, 413: {"model": ErrorResponse},
                         415: {"model": ErrorResponse}, 422: {"model": ErrorResponse}, 503: {"model": ErrorResponse}})
    async def solve(request: Request):
        started = time.perf_counter()
        engine = get_engine()
        if engine is None or not engine.ready:
            return _error(503, "not_ready", [("model", "model is loading")])
        try:
            options, images, key, t_decode = await _parse(request, engine)
        except _BadRequest as exc:
            return _error(exc.status, exc.error, exc.detail)
        scene = options.scene if options.scene is not None else (load_scene(options.scene_id) if options.scene_id else None)
        t0 = time.perf_counter()
        code, hit = await run_in_threadpool(engine.encode, images, key)
        t_encode = time.perf_counter() - t0
        (metrics.cache_hits if hit else metrics.cache_misses).inc()
        targets = [pose_matrix(p.position, (p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z))
                   for p in options.poses]
        solutions, timings = await run_in_threadpool(
            engine.solve, code, targets, options.num_solutions, options.refine, options.verify, scene, options.seed,
            options.collision_free_only, options.temperature)
        results = []
        for s in solutions:
            # 1e-7 rad / 1e-6 score resolution: far below the refinement tolerance, and the
            # shorter numbers make encoding and parsing 1000 x 7 floats markedly cheaper.
            item = {
                "configurations": np.round(s.configurations, 7).tolist(),
                "self_collision_score": np.round(s.self_score, 6).tolist(),
                "env_collision_score": np.round(s.env_score, 6).tolist(),
                "env_collision_probability": np.round(s.env_probability, 6).tolist(),
                "flow_env_collision_score": np.round(s.flow_env_score, 6).tolist(),
                "self_collision": s.self_collision.tolist(),
                "target_env_score": None if s.target_env_score is None else round(s.target_env_score, 6),
                "requested": s.requested,
                "found": int(len(s.configurations)),
            }
            if options.refine or options.verify:
                item["position_error_m"] = np.round(s.position_error_m, 9).tolist()
                item["angular_error_rad"] = np.round(s.angular_error_rad, 9).tolist()
            if options.verify:
                item["env_collision"] = None if s.env_collision is None else s.env_collision.tolist()
            metrics.solutions.inc(len(s.configurations))
            results.append(item)
        timing = {"decode": t_decode * 1000, "encode": t_encode * 1000, **timings}
        timing["total"] = (time.perf_counter() - started) * 1000
        timing = {k: round(v, 3) for k, v in timing.items()}
        request.state.timings = timing
        body = {"model": engine.model_id, "results": results, "timings_ms": timing, "image_cache_hit": hit}
        # Plain json.dumps of lists: several times faster than pydantic's encoder for 1000 x 7.
        return Response(json.dumps(body, allow_nan=False, default=_json_default), media_type="application/json")

    def openapi() -> dict:
        # /solve reads its body itself (JSON or multipart), so FastAPI does not see the
        # request model: add SolveRequest and what it references to the components.
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi

            spec = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            schema = SolveRequest.model_json_schema(ref_template="#/components/schemas/{model}")
            components = spec.setdefault("components", {}).setdefault("schemas", {})
            for name, definition in schema.pop("$defs", {}).items():
                components.setdefault(name, definition)
            components["SolveRequest"] = schema
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi
    return app


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
