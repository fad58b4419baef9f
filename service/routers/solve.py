"""``POST /solve``: many IK solutions per target pose from the workcell's images."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import orjson
from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from viik.inference import Engine
from viik.inference.solutions import PROPOSALS
from viik.inference.solve_options import SolveOptions
from viik.scenes.scene import SCENE_CACHE_KEY_PREFIX
from viik.service.deps import SolveInput, solve_input
from viik.service.schemas import ErrorResponse, SolveResponse

router = APIRouter(tags=["solve"])

REQUEST_BODY_DOC = {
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
_ERRORS = {status: {"model": ErrorResponse} for status in (400, 401, 409, 413, 415, 422, 503)}
#: Responses of up to this many solutions are encoded on the event loop.
INLINE_RESPONSE_SOLUTIONS = 2000


def _result(s, options) -> dict:
    """One pose's result as the response's fields, the per-solution ones as C-ordered numpy
    arrays (encoded by orjson directly, which takes no other layout; :func:`_encode`)."""
    # 1e-7 rad / 1e-6 score resolution: far below the refinement tolerance, and the shorter
    # numbers make encoding and parsing 1000 x 7 floats markedly cheaper.
    def rounded(values, digits: int) -> np.ndarray:
        return np.ascontiguousarray(np.round(np.asarray(values, float), digits))

    def flags(values) -> np.ndarray:
        return np.ascontiguousarray(values, dtype=bool)

    wants = options.wants
    item = {
        "configurations": rounded(s.configurations, 7),
        "valid": flags(s.valid),
        "status": s.status,
        "requested": int(s.requested),
        "found": int(s.found),
    }
    # Only what the request asked for (``fields``; default all) is built and encoded.
    if wants("self_collision_score"):
        item["self_collision_score"] = rounded(s.self_score, 6)
    if wants("env_collision_score"):
        item["env_collision_score"] = rounded(s.env_score, 6)
    if wants("env_collision_probability"):
        item["env_collision_probability"] = rounded(s.env_probability, 6)
    if wants("flow_env_collision_score"):
        item["flow_env_collision_score"] = rounded(s.flow_env_score, 6)
    if wants("self_collision"):
        item["self_collision"] = flags(s.self_collision)
    if wants("target_env_score"):
        item["target_env_score"] = None if s.target_env_score is None else round(float(s.target_env_score), 6)
    if wants("best_env_score"):
        item["best_env_score"] = None if s.best_env_score is None else round(float(s.best_env_score), 6)
    if s.position_error_m is not None:
        if wants("position_error_m"):
            item["position_error_m"] = rounded(s.position_error_m, 9)
        if wants("angular_error_rad"):
            item["angular_error_rad"] = rounded(s.angular_error_rad, 9)
    if s.proposal is not None and wants("proposal"):
        item["proposal"] = [PROPOSALS[k] for k in s.proposal.tolist()]
    if s.distance_to_seed is not None and wants("distance_to_seed"):
        item["distance_to_seed"] = rounded(s.distance_to_seed, 7)
    if wants("unobserved_fraction"):
        fraction = getattr(s, "unobserved_fraction", None)
        item["unobserved_fraction"] = None if fraction is None else rounded(fraction, 4)
    if options.verify and wants("env_collision"):
        item["env_collision"] = None if s.env_collision is None else flags(s.env_collision)
    return item


@router.post("/solve", summary="IK solutions for target poses from the workcell's images",
             response_model=SolveResponse, openapi_extra=REQUEST_BODY_DOC, responses=_ERRORS)
async def solve(request: Request, inputs: SolveInput = Depends(solve_input)) -> Response:
    # The engine (ready: solve_input checked) and the metrics read directly, not as dependencies.
    engine: Engine = request.app.state.engine
    metrics = request.app.state.metrics
    started = request.state.started
    options = inputs.options
    async with request.app.state.gate.admit():
        cancel = threading.Event()
        watcher = asyncio.create_task(_watch_disconnect(request, cancel))
        try:
            t0 = time.perf_counter()
            # A cache hit (or the code an image_key named, held since the parse) needs no thread hop.
            code = inputs.code if inputs.code is not None else engine.cached_code(inputs.key)
            hit = code is not None
            if not hit:
                code, hit = await run_in_threadpool(engine.encode, inputs.images, inputs.key, inputs.rig)
            t_encode = time.perf_counter() - t0
            (metrics.cache_hits if hit else metrics.cache_misses).inc()
            scene, (solutions, timings) = await run_in_threadpool(_solve, engine, code, inputs, cancel)
        finally:
            watcher.cancel()
    metrics.solutions.inc(sum(len(s.configurations) for s in solutions))
    timing = {"decode": inputs.decode_s * 1000, "encode": t_encode * 1000, **timings}
    # The results are built, checked against the declared schema (extra fields forbidden) and
    # encoded: here for up to INLINE_RESPONSE_SOLUTIONS (1000 solutions: about 0.5 ms, less than
    # two thread switches), off the event loop beyond (a 64-pose response is megabytes).
    scene_key = None if scene is None else scene.key.removeprefix(SCENE_CACHE_KEY_PREFIX)
    if sum(len(s.configurations) for s in solutions) <= INLINE_RESPONSE_SOLUTIONS:
        encoded, timing = _respond(solutions, options, engine.model_id, timing, started, hit, inputs.key, scene_key)
    else:
        encoded, timing = await run_in_threadpool(_respond, solutions, options, engine.model_id, timing, started,
                                                  hit, inputs.key, scene_key)
    request.state.timings = timing
    return Response(encoded, media_type="application/json")


def _solve(engine: Engine, code, inputs: SolveInput, cancel: threading.Event):
    """(the prepared scene, kept for a later scene_key, or None; the engine's answer), in one thread hop."""
    options = inputs.options
    scene = engine.scenes.prepare(inputs.scene)
    if options.unobserved == "free":
        code = engine.trusting_unobserved(code)
    asked = SolveOptions(
        n=options.num_solutions, refine=options.refine, verify=options.verify, scene=scene, seed=options.seed,
        collision_free_only=options.collision_free_only, temperature=options.temperature, deadline=inputs.deadline,
        cancel=cancel, joint_limit_margin=options.joint_limit_margin, seed_configuration=inputs.seed_configuration,
        scores=options.wants("env_collision_score") or options.wants("env_collision_probability"),
        target_scores=options.wants("target_env_score"), env_margin=options.env_margin_m)
    solutions, timings = engine.solve(code, inputs.targets, asked)
    if options.wants("unobserved_fraction"):
        for s in solutions:
            s.unobserved_fraction = engine.unobserved_fraction(code, s.configurations)
    return scene, (solutions, timings)


def _respond(solutions, options, model_id: str, timing: dict, started: float, hit: bool,
             image_key: str, scene_key: str | None) -> tuple[bytes, dict]:
    results = [_result(s, options) for s in solutions]
    timing["total"] = (time.perf_counter() - started) * 1000
    timing = {k: round(v, 3) for k, v in timing.items()}
    payload = {"model": model_id, "results": results, "timings_ms": timing, "image_cache_hit": hit,
               "image_key": image_key, "scene_key": scene_key}
    return _encode(payload), timing


def _encode(payload: dict) -> bytes:
    """The response body. Checked against the declared schema (extra fields forbidden) on a
    copy cut to one solution per array, which checks every field's name and type, then
    encoded whole by orjson, numpy arrays included (a fifth of the time of building Python
    lists for pydantic: about 0.5 ms against 3 ms for 1000 solutions)."""
    SolveResponse.model_validate(_cut(payload))
    return orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)


def _cut(value):
    if isinstance(value, np.ndarray):
        return value[:1].tolist()
    if isinstance(value, dict):
        return {k: _cut(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_cut(v) for v in value[:1]] if value and not isinstance(value[0], dict) else [_cut(v) for v in value]
    return value


async def _watch_disconnect(request: Request, cancel: threading.Event) -> None:
    """Set ``cancel`` when the client goes away: the engine stops at its next batch boundary."""
    while not cancel.is_set():
        if await request.is_disconnected():
            cancel.set()
            return
        await asyncio.sleep(0.1)
