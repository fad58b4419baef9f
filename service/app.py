"""The FastAPI application: ``create_app(settings)``.

The routers (:mod:`viik.service.routers`) are mounted under ``/v1`` and again at the
original unversioned paths (``/solve``, ``/healthz``, ``/readyz``), which stay as aliases.
Routes are thin: they take their inputs from dependencies (:mod:`viik.service.deps`), call
the engine of :mod:`viik.inference`, and return bodies checked against their
``response_model``. Every error is a JSON body ``{"error": ..., "detail": [{"field": ...,
"message": ...}]}`` with a 4xx status that says what was wrong; the engine's own failures
are 500 with the request id.
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import os
import signal
import sys
import time
import uuid
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from prometheus_client import CollectorRegistry, Counter, Histogram, Info
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers, MutableHeaders
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.gzip import GZipMiddleware

from viik import __version__
from viik.inference import Engine
from viik.service.deps import Gate, require_api_key
from viik.service.errors import ServiceError, error_response, validation_detail
from viik.service.routers import health, inspect, model, solve
from viik.service.schemas import InspectRequest, SolveRequest
from viik.service.settings import Settings, unknown_variables

__all__ = ["create_app", "API_PREFIX"]

API_PREFIX = "/v1"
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
        self.providers = Info("viik_onnxruntime", "The onnxruntime execution providers in use", registry=self.registry)


class RequestContext:
    """Pure ASGI middleware: request id, Host and Content-Length checks, metrics, access log.

    Pure ASGI rather than ``@app.middleware("http")``: that wrapper hides the client's
    disconnect from the routes, which must see it to stop abandoned work."""

    def __init__(self, app, settings: Settings, metrics: _Metrics) -> None:
        self.app, self.settings, self.metrics = app, settings, metrics

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        request_id = headers.get("x-request-id") or uuid.uuid4().hex
        if len(request_id) > 128 or not request_id.isprintable():
            request_id = uuid.uuid4().hex
        state = scope.setdefault("state", {})
        started = time.perf_counter()
        state.update(request_id=request_id, timings=None, started=started, started_monotonic=time.monotonic())
        status = {"code": 500, "sent": False}

        async def send_with_id(message) -> None:
            if message["type"] == "http.response.start":
                status["code"], status["sent"] = message["status"], True
                MutableHeaders(scope=message)["X-Request-ID"] = request_id
            await send(message)

        try:
            rejection = self._reject(headers)
            if rejection is not None:
                await rejection(scope, receive, send_with_id)
            else:
                await self.app(scope, receive, send_with_id)
        except Exception:  # last resort: a bug, not bad input
            logging.getLogger("viik").exception("unhandled error")
            if not status["sent"]:
                await error_response(500, "internal_error", [("", f"unexpected error; request id {request_id}")])(
                    scope, receive, send_with_id)
        finally:
            elapsed = time.perf_counter() - started
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            self.metrics.requests.labels(route, str(status["code"])).inc()
            self.metrics.latency.labels(route).observe(elapsed)
            if self.settings.log_requests:
                access_log.info(json.dumps({"request_id": request_id, "method": scope["method"],
                                            "path": scope["path"][:200], "status": status["code"],
                                            "ms": round(elapsed * 1000, 2), "timings_ms": state.get("timings")}))

    def _reject(self, headers: Headers):
        settings = self.settings
        host = headers.get("host", "")
        if not settings.host_allowed(host):
            return error_response(400, "bad_host", [("Host", f"{host[:100]!r} is not an allowed host "
                                                              "(VIIK_ALLOWED_HOSTS)")])
        length = headers.get("content-length")
        if length is not None and "transfer-encoding" in headers:
            # RFC 9112 6.1: a message with both is ambiguous framing (request smuggling); reject
            # it and close the connection rather than pick one of the two.
            return error_response(400, "ambiguous_framing", [(
                "Transfer-Encoding", "sent with Content-Length; send one of the two (RFC 9112 6.1)")],
                {"Connection": "close"})
        if length is not None:
            if not length.isdigit():
                return error_response(400, "bad_request", [("Content-Length", "not a number")])
            if int(length) > settings.max_body_bytes:
                return error_response(413, "body_too_large", [("body", f"{length} bytes is over the limit of "
                                                                       f"{settings.max_body_bytes} bytes")])
        return None


class RemoteGZip:
    """Starlette's GZip (level 1) for clients on another host. On loopback the bytes cost
    nothing to move and compressing them only adds latency (measured: +5 ms p50 on a raw
    1000-solution request), so loopback clients get identity unless ``loopback``."""

    LOOPBACK = ("127.", "::1", "::ffff:127.")

    def __init__(self, app, minimum_size: int, loopback: bool = False) -> None:
        self.app, self.loopback = app, loopback
        self.gzip = GZipMiddleware(app, minimum_size=minimum_size, compresslevel=1)

    async def __call__(self, scope, receive, send) -> None:
        client = scope.get("client") or ("",)
        local = str(client[0]).startswith(self.LOOPBACK) or client[0] == "localhost"
        await (self.app if local and not self.loopback else self.gzip)(scope, receive, send)


DOCS_ASSETS = "/docs-assets"


def _offline_docs(app: FastAPI) -> None:
    """Swagger UI at /docs and ReDoc at /redoc from packaged assets (fastapi-offline's copies of
    swagger-ui and redoc), so the pages work with no internet: FastAPI's defaults load a CDN."""
    import importlib.resources

    from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
    from fastapi.staticfiles import StaticFiles

    assets = Path(str(importlib.resources.files("fastapi_offline") / "static"))
    app.mount(DOCS_ASSETS, StaticFiles(directory=assets), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui():
        return get_swagger_ui_html(openapi_url=app.openapi_url, title=f"{app.title} — API",
                                   swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
                                   swagger_favicon_url=f"{DOCS_ASSETS}/favicon.png")

    @app.get("/redoc", include_in_schema=False)
    async def redoc():
        return get_redoc_html(openapi_url=app.openapi_url, title=f"{app.title} — API",
                              redoc_js_url=f"{DOCS_ASSETS}/redoc.standalone.js",
                              redoc_favicon_url=f"{DOCS_ASSETS}/favicon.png", with_google_fonts=False)


#: The inspector page's files (service/ui), served by the service itself: no CDN, works offline.
UI_FILES = {"index.html": "text/html; charset=utf-8", "app.js": "text/javascript; charset=utf-8",
            "style.css": "text/css; charset=utf-8"}


def _inspector_page(app: FastAPI) -> None:
    """``GET /ui``: the inspector page. Static and public like /docs (it holds no data); every
    API call it makes carries the key the user types, under the same rules as any client."""
    ui = Path(__file__).parent / "ui"

    def serve(name: str) -> Response:
        return Response((ui / name).read_bytes(), media_type=UI_FILES[name], headers={"Cache-Control": "no-cache"})

    @app.get("/ui", include_in_schema=False)
    async def page():
        return serve("index.html")

    @app.get("/ui/{name}", include_in_schema=False)
    async def asset(name: str):
        if name not in UI_FILES:
            raise StarletteHTTPException(404)
        return serve(name)


async def _load_engine(app: FastAPI, settings: Settings) -> None:
    """Load (unless given) and warm up the engine; a failure is logged, kept for /readyz and
    stops the server (``viik serve`` then exits with status 1)."""
    try:
        engine = app.state.engine
        if engine is None:
            engine = await run_in_threadpool(
                Engine, settings.model_dir, settings.threads, settings.cache_size, settings.max_rounds,
                settings.check_processes, settings.cache_bytes, settings.pin_check_workers, settings.provider_list)
        app.state.metrics.providers.info({"providers": ",".join(getattr(engine, "providers", []))})
        if settings.rig is not None:
            engine.use_default_rig(settings.rig)
        if not engine.ready:
            await run_in_threadpool(engine.warm_up)
        # Everything loaded so far (the model, onnxruntime, numba's compiled kernels, the
        # framework) lives as long as the process: frozen out of the collector's sight, so a
        # full collection during a request no longer walks it (one of it took 13-62 ms here).
        gc.collect()
        gc.freeze()
        app.state.engine = engine
        logging.getLogger("viik").info("model %s ready", engine.model_id)
    except Exception as exc:  # any failure to load is fatal, with its reason
        app.state.load_error = f"{type(exc).__name__}: {exc}"
        logging.getLogger("viik").error("error: the model did not load: %s", app.state.load_error)
        stop = getattr(app.state, "stop_server", None)   # set by `viik serve`; else as a SIGTERM would
        stop() if stop is not None else os.kill(os.getpid(), signal.SIGTERM)


def create_app(settings: Settings | None = None, engine: Engine | None = None) -> FastAPI:
    """The service for one model. ``engine`` may be passed in (tests); otherwise it is
    loaded from ``settings.model_dir`` at start-up and warmed up before /readyz says ready."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        for name in unknown_variables():
            logging.getLogger("viik").warning("%s names no setting and is ignored (misspelt?)", name)
        # The model loads in the background: the port is open at once and /readyz answers 503
        # until the engine is loaded and warmed up (orchestrators see "starting", not "down").
        loading = asyncio.create_task(_load_engine(app, settings))
        yield
        if not loading.done():
            loading.cancel()
        # Shutdown (after the drain): stop the check workers while this process can still wait.
        if app.state.engine is not None:
            await run_in_threadpool(app.state.engine.checks.close)

    app = FastAPI(title="viik", version=__version__, lifespan=lifespan, redirect_slashes=False, docs_url=None,
                  redoc_url=None,
                  description="Vision inverse kinematics for the Franka Panda: many diverse IK solutions with "
                              "predicted collision scores from multi-view images, refined and verified on request.")
    app.state.settings = settings
    app.state.engine = engine
    app.state.load_error = None
    app.state.draining = False          # set on SIGTERM by DrainingServer: /readyz then says 503
    app.state.metrics = metrics = _Metrics()
    app.state.gate = Gate(settings.max_in_flight, settings.max_queue)

    secured = [Depends(require_api_key)]
    for prefix, in_schema in ((API_PREFIX, True), ("", False)):
        app.include_router(health.router, prefix=prefix, include_in_schema=in_schema)
        app.include_router(solve.router, prefix=prefix, dependencies=secured, include_in_schema=in_schema)
    app.include_router(model.router, prefix=API_PREFIX, dependencies=secured)
    app.include_router(inspect.router, prefix=API_PREFIX, dependencies=secured)
    app.include_router(model.metrics_router, dependencies=secured)

    if settings.log_requests and not access_log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        access_log.addHandler(handler)
        access_log.setLevel(logging.INFO)
        access_log.propagate = False

    if settings.gzip_min_bytes:
        # Level 1: a 1000-solution body (140 KB) shrinks to 60 KB in about 1 ms; level 9 takes 20 ms.
        app.add_middleware(RemoteGZip, minimum_size=settings.gzip_min_bytes, loopback=settings.gzip_loopback)
    app.add_middleware(RequestContext, settings=settings, metrics=metrics)
    _offline_docs(app)
    _inspector_page(app)

    @app.exception_handler(ServiceError)
    async def on_service_error(request: Request, exc: ServiceError):
        return error_response(exc.status, exc.error, exc.detail, exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def on_http_error(request: Request, exc: StarletteHTTPException):
        codes = {404: "not_found", 405: "method_not_allowed"}
        detail = {404: ("path", f"no route {request.url.path[:200]!r}; the API is under /v1 (see /openapi.json)"),
                  405: ("method", f"{request.method} is not allowed on {request.url.path[:200]!r}")}
        item = detail.get(exc.status_code, ("", str(exc.detail)[:200]))
        return error_response(exc.status_code, codes.get(exc.status_code, "http_error"), [item],
                              getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def on_validation(request: Request, exc: RequestValidationError):
        return error_response(422, "invalid_request", validation_detail(exc))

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
            inspect_schema = InspectRequest.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, definition in inspect_schema.pop("$defs", {}).items():
                components.setdefault(name, definition)
            components["InspectRequest"] = inspect_schema
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi
    return app
