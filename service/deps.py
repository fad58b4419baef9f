"""Dependencies (``Depends``) of the routes: settings, the engine, the bearer check, parsed inputs.

The app keeps its settings, engine and metrics on ``app.state``; routes reach them only
through these functions, so a test can build an app around any engine.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import secrets
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass

import numpy as np
from fastapi import Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from viik.inference import Engine, ImageCode
from viik.inference.prepared_scene import PreparedScene
from viik.robot.geometry import pose_matrices
from viik.scenes.scene import SCENE_CACHE_KEY_PREFIX, Scene, load_scene
from viik.service.errors import ServiceError, validation_detail
from viik.service.images import ImageError, cache_key, decode_base64_views, decode_views
from viik.service.schemas import SolveOptions, SolveRequest
from viik.service.settings import Settings
from viik.vision.rig import CameraRig, RigError

__all__ = ["get_settings", "get_engine", "ready_engine", "get_metrics", "require_api_key", "solve_input", "SolveInput",
           "bearer", "Gate"]

#: ``Authorization: Bearer <key>``; declared in openapi.json as the ``HTTPBearer`` scheme.
bearer = HTTPBearer(auto_error=False, description="the service's API key (VIIK_API_KEY), when one is set")


#: JSON bodies up to this size are parsed on the event loop (a millisecond at most).
INLINE_PARSE_BYTES = 128 * 1024


# The dependencies are ``async def``: FastAPI runs a plain ``def`` dependency in its thread
# pool, and these only read the app's state. Measured on /v1/solve (uvicorn, loopback, median
# of 15 1000-goal requests): the sync API-key check and its settings dependency, two thread
# hops in a row, took 1.0 ms between FastAPI starting the dependencies and the body's parse.


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_metrics(request: Request):
    return request.app.state.metrics


class Gate:
    """Admission control for solve requests.

    At most ``in_flight + queue`` solve requests are inside the service at once, counted from
    before their body is read; one more is shed at once with 503 and ``Retry-After`` (so a
    shed request costs no parsing). Of the admitted, ``in_flight`` compute at a time and at
    most two parse at a time: CPU work in threads holds the GIL, and fewer of them keep the
    event loop, and with it the health probes, responsive."""

    def __init__(self, in_flight: int, queue: int) -> None:
        self.in_flight, self.queue = in_flight, queue
        self.inside = 0
        self._compute: asyncio.Semaphore | None = None
        self._parse: asyncio.Semaphore | None = None

    def enter(self) -> None:
        if self.inside >= self.in_flight + self.queue:
            raise ServiceError(503, "overloaded", [("", f"{self.inside} solve requests in the service (at most "
                                                        f"{self.in_flight} computing, {self.queue} waiting); retry "
                                                        "after the Retry-After seconds")], {"Retry-After": "1"})
        self.inside += 1

    def leave(self) -> None:
        self.inside -= 1

    def _semaphores(self) -> tuple[asyncio.Semaphore, asyncio.Semaphore]:
        # Created lazily, inside the running event loop.
        if self._compute is None:
            self._compute, self._parse = asyncio.Semaphore(self.in_flight), asyncio.Semaphore(2)
        return self._compute, self._parse

    @contextlib.asynccontextmanager
    async def admit(self):
        """Wait for a compute slot."""
        compute, _ = self._semaphores()
        async with compute:
            yield

    @contextlib.asynccontextmanager
    async def parsing(self):
        _, parse = self._semaphores()
        async with parse:
            yield


def get_engine(request: Request) -> Engine:
    """The loaded, warmed-up engine; 503 while the model is loading."""
    engine = request.app.state.engine
    if engine is None or not engine.ready:
        raise ServiceError(503, "not_ready", [("model", "model is loading")], {"Retry-After": "1"})
    return engine


async def ready_engine(request: Request) -> Engine:
    """:func:`get_engine` as a dependency (on the event loop)."""
    return get_engine(request)


async def require_api_key(request: Request, credentials: HTTPAuthorizationCredentials | None = Security(bearer)) -> None:
    """401 unless the request carries the configured key (no key configured: open)."""
    settings = get_settings(request)
    if not settings.api_key:
        return
    given = credentials.credentials if credentials is not None else ""
    if not secrets.compare_digest(given.encode(), settings.api_key.encode()):
        raise ServiceError(401, "unauthorized", [("Authorization", "missing or wrong bearer token")],
                           {"WWW-Authenticate": "Bearer"})


@dataclass
class SolveInput:
    """A parsed ``POST /solve``: options, the images (or a thunk on a cache hit), their cache key,
    and the request's deadline (a ``time.monotonic()`` instant)."""

    options: SolveOptions
    images: object
    key: str
    decode_s: float
    scene: Scene | PreparedScene | None
    targets: list[np.ndarray]
    deadline: float = 0.0
    seed_configuration: np.ndarray | None = None
    #: The image code itself, taken from the cache when the request named its images by image_key.
    code: ImageCode | None = None
    #: The cameras of the images: the request's rig, else the server's default.
    rig: CameraRig | None = None


def _reject_duplicate_keys(pairs: list[tuple[str, object]]) -> dict:
    seen = set()
    for key, _ in pairs:
        if key in seen:
            raise ServiceError(422, "invalid_request", [(key, "appears twice in one JSON object")])
        seen.add(key)
    return dict(pairs)


#: An array of numbers with no array inside it. It holds no object key; a match holds no
#: quote, so it never crosses a string's boundary (inside a string it only changes the text,
#: and no field name of a request has brackets in it); and no bracket inside the class keeps
#: the scan linear in the body's length whatever it holds.
_NUMBER_ARRAY = re.compile(rb"\[[0-9eE.+\-\s,]*\]")
#: Passes of it: a mesh's faces and vertices are arrays of arrays of numbers (two).
_NUMBER_ARRAY_PASSES = 3


def _check_duplicates(body: bytes | str, where: tuple = ()) -> None:
    """422 on a JSON object with a repeated key (parsers would silently keep the last one).
    Arrays of numbers (innermost first, a few levels) are each read as one 0 first: they hold
    no keys, and parsing them into Python lists was most of the cost (a 4.5 MB mesh scene:
    122-186 ms, against about 10 ms for the substitutions and 0.2 ms for the rest)."""
    if isinstance(body, str):
        body = body.encode("utf-8", "surrogatepass")
    for _ in range(_NUMBER_ARRAY_PASSES):
        body, replaced = _NUMBER_ARRAY.subn(b"0", body)
        if not replaced:
            break
    try:
        json.loads(body, object_pairs_hook=_reject_duplicate_keys)
    except ServiceError as exc:
        exc.detail = [(".".join(where + (f,)), m) for f, m in exc.detail]
        raise
    except (ValueError, RecursionError):
        pass   # not JSON at all, or nested past the parser's depth: the model's parser says so


def _budget(options: SolveOptions, settings: Settings) -> None:
    work = len(options.poses) * options.num_solutions
    if work > settings.max_request_solutions:
        raise ServiceError(422, "over_budget", [("num_solutions", (
            f"{len(options.poses)} poses x {options.num_solutions} solutions = {work} is over this server's budget "
            f"of {settings.max_request_solutions} per request (VIIK_MAX_REQUEST_SOLUTIONS); split the request"))])
    if options.deadline_ms is not None and options.deadline_ms > settings.max_deadline_ms:
        raise ServiceError(422, "invalid_request", [("deadline_ms", (
            f"{options.deadline_ms} ms is over this server's maximum of {settings.max_deadline_ms} ms "
            "(VIIK_MAX_DEADLINE_MS)"))])


async def _read_body(request: Request, limit: int, timeout_s: float) -> bytes:
    """The whole body, at most ``limit`` bytes, each chunk within ``timeout_s`` (a client that
    stops sending, or announces more than it sends, gets a 408 instead of holding a worker)."""
    chunks, size = [], 0
    stream = request.stream()
    while True:
        try:
            chunk = await asyncio.wait_for(stream.__anext__(), timeout_s)
        except StopAsyncIteration:
            break
        except TimeoutError:
            raise ServiceError(408, "body_timeout", [("body", f"no data for {timeout_s:g} s; send the whole body "
                                                              "(VIIK_BODY_TIMEOUT_S)")]) from None
        except ClientDisconnect:
            raise ServiceError(400, "client_disconnected", [("body", "the client left before sending the body")]) \
                from None
        size += len(chunk)
        if size > limit:
            raise ServiceError(413, "body_too_large", [("body", f"over the limit of {limit} bytes")])
        chunks.append(chunk)
    body = b"".join(chunks)
    request._body = body  # Starlette's form() and body() read this cached copy
    return body


def request_rig(options: SolveOptions, engine: Engine) -> CameraRig:
    """The request's rig, checked (422 ``invalid_rig`` naming the field), else the engine's default."""
    if options.rig is None:
        return engine.rig
    try:
        return engine.accept_rig(options.rig)
    except RigError as exc:
        raise ServiceError(422, "invalid_rig", [(exc.field, exc.message)]) from None


async def _decode(engine: Engine, decoder, payload, rig: CameraRig) -> tuple[object, str, float]:
    """(images or a thunk, cache key, seconds). On a cache hit the pixels are not decoded:
    the same bytes were decoded and validated when the feature was cached."""
    t0 = time.perf_counter()
    try:
        key = cache_key(payload, rig, base64_encoded=decoder is decode_base64_views)
        if engine.has_feature(key):
            # Decoded only if the entry is evicted before the encoder looks it up.
            return (lambda: decoder(payload, rig)), key, time.perf_counter() - t0
        images = await run_in_threadpool(decoder, payload, rig)
    except ImageError as exc:
        raise ServiceError(422, "invalid_image", [(exc.field, exc.message)]) from None
    return images, key, time.perf_counter() - t0


async def read_body(request: Request, limit: int, timeout_s: float) -> bytes:
    """The whole request body within the server's size and time limits (413, 408)."""
    return await _read_body(request, limit, timeout_s)


async def decode_request_images(engine: Engine, images: dict[str, str], rig: CameraRig) -> tuple[list, str, float]:
    """(decoded views in rig order, the image set's cache key, seconds): base64 views, always
    decoded (a caller that draws them needs the pixels, cached or not); 422 naming the view."""
    t0 = time.perf_counter()
    try:
        key = cache_key(images, rig, base64_encoded=True)
        decoded = await run_in_threadpool(decode_base64_views, images, rig)
    except ImageError as exc:
        raise ServiceError(422, "invalid_image", [(exc.field, exc.message)]) from None
    return decoded, key, time.perf_counter() - t0


async def solve_input(request: Request) -> AsyncIterator[SolveInput]:
    """Parse a solve request: JSON (base64 views) or multipart (a ``request`` part and one file per view).

    The engine (503 while loading), the settings and the admission gate (:class:`Gate`,
    entered before the body is read, left when the request is done) are taken here rather
    than as dependencies of their own: each dependency costs FastAPI's resolver time on every
    request."""
    engine, settings = get_engine(request), get_settings(request)
    gate = request.app.state.gate
    gate.enter()
    try:
        yield await _solve_input(request, engine, settings, gate)
    finally:
        gate.leave()


async def _solve_input(request: Request, engine: Engine, settings: Settings, gate: Gate) -> SolveInput:
    content_type = request.headers.get("content-type", "")
    limit = settings.max_body_bytes
    if content_type.startswith("multipart/form-data"):
        await _read_body(request, limit, settings.body_timeout_s)  # the size limit on chunked uploads too
        async with gate.parsing():
            options, images, key, seconds, rig = await _parse_multipart(request, engine, settings)
    else:
        if content_type and not content_type.startswith("application/json"):
            raise ServiceError(415, "unsupported_media_type",
                               [("Content-Type", f"{content_type!r}; send application/json or multipart/form-data")])
        body = await _read_body(request, limit, settings.body_timeout_s)
        async with gate.parsing():
            # Parsing and validating a large body takes milliseconds: off the event loop. A small
            # one (a request with the images' cache hit, 56 KB: about 0.5 ms) is parsed here:
            # the two thread switches would cost as much, more after an idle spell.
            if len(body) <= INLINE_PARSE_BYTES:
                options = _parse_json_request(body)
            else:
                options = await run_in_threadpool(_parse_json_request, body)
            _budget(options, settings)
            rig = request_rig(options, engine)
            if options.image_key is None:
                images, key, seconds = await _decode(engine, decode_base64_views, options.images, rig)
    code = None
    if options.image_key is not None:
        images, key, seconds, code = None, options.image_key, 0.0, _cached_code(engine, options.image_key)
    if options.scene_key is not None:
        scene = _cached_scene(engine, options.scene_key)
    else:
        scene = options.scene if options.scene is not None else (load_scene(options.scene_id) if options.scene_id else
                                                                 None)
    if options.env_margin_m is not None and not engine.has_scene_field:
        raise ServiceError(422, "invalid_request", [("env_margin_m", (
            f"model {engine.model_id} has no scene field: its environment scores are the flow's flag outputs, "
            "which have no margin to set"))])
    deadline_ms = options.deadline_ms or settings.default_deadline_ms
    return SolveInput(options, images, key, seconds, scene, list(pose_matrices(options.poses)),
                      request.state.started_monotonic + deadline_ms / 1000, _seed_configuration(options, engine), code,
                      rig)


def _cached_scene(engine: Engine, key: str) -> PreparedScene:
    """The prepared scene cached under ``key`` (a response's scene_key); 409 when this server has none."""
    scene = engine.scenes.get(SCENE_CACHE_KEY_PREFIX + key)
    if scene is None:
        raise ServiceError(409, "scene_key_unknown", [("scene_key", (
            "this server has no scene under this key (evicted from its cache, or never sent to it); send the "
            "scene again"))])
    return scene


def _cached_code(engine: Engine, key: str) -> ImageCode:
    """The image code cached under ``key`` (held by the request from here on, whatever the cache
    evicts meanwhile); 409 when this server has none: the client sends the images again."""
    code = engine.cached_code(key)
    if code is None:
        raise ServiceError(409, "image_key_unknown", [("image_key", (
            "this server has no images under this key (evicted from its cache, or never sent to it); send the "
            "images again"))])
    return code


def _seed_configuration(options: SolveOptions, engine: Engine) -> np.ndarray | None:
    """The seed as an array of the robot's dof; 422 naming the field when it does not fit the robot."""
    if options.seed_configuration is None:
        return None
    q = np.asarray(options.seed_configuration, float)
    robot = engine.robot
    if q.shape != (robot.dof,):
        raise ServiceError(422, "invalid_request", [("seed_configuration", (
            f"has {len(q)} joint values; the {robot.name} has {robot.dof} joints"))])
    outside = np.flatnonzero((q < robot.lower - 1e-6) | (q > robot.upper + 1e-6))
    if len(outside):
        j = int(outside[0])
        raise ServiceError(422, "invalid_request", [(f"seed_configuration.{j}", (
            f"{q[j]:.4f} rad is outside joint {j + 1}'s limits [{robot.lower[j]:.4f}, {robot.upper[j]:.4f}]"))])
    return q


async def _parse_multipart(request: Request, engine: Engine, settings: Settings):
    limit = settings.max_body_bytes
    try:
        form = await request.form(max_files=64, max_fields=64, max_part_size=limit)
    except Exception as exc:
        raise ServiceError(400, "bad_multipart", [("body", f"unreadable multipart body: {exc}")]) from None
    if "request" not in form:
        raise ServiceError(422, "invalid_request", [("request", "missing the 'request' part (JSON options)")])
    names = [name for name, _ in form.multi_items()]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ServiceError(422, "invalid_request", [(n, "part appears more than once") for n in repeated])
    raw_options = form["request"]
    text = raw_options if isinstance(raw_options, str) else (await raw_options.read()).decode("utf-8", "replace")
    _check_duplicates(text, ("request",))
    try:
        options = SolveOptions.model_validate_json(text)
    except ValidationError as exc:
        raise ServiceError(422, "invalid_request", validation_detail(exc, ("request",))) from None
    _budget(options, settings)
    rig = request_rig(options, engine)
    files = {}
    for name, value in form.multi_items():
        if name == "request":
            continue
        files[name] = value.encode() if isinstance(value, str) else await value.read()
    if options.image_key is not None:
        if files:
            raise ServiceError(422, "invalid_request", [("image_key", (
                f"give either image parts or image_key, not both (parts: {', '.join(sorted(files))[:200]})"))])
        return options, None, options.image_key, 0.0, rig
    images, key, seconds = await _decode(engine, decode_views, files, rig)
    return options, images, key, seconds, rig


def _parse_json_request(body: bytes) -> SolveRequest:
    _check_duplicates(body)
    try:
        return SolveRequest.model_validate_json(body)
    except ValidationError as exc:
        kinds = {e["type"] for e in exc.errors()}
        if "json_invalid" in kinds:
            raise ServiceError(400, "invalid_json", [("body", exc.errors()[0]["msg"])]) from None
        raise ServiceError(422, "invalid_request", validation_detail(exc)) from None
