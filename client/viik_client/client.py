"""``Client`` (sync) and ``AsyncClient`` over httpx, sharing one base (httpx's own pattern).

The base builds requests and reads responses; the twins only send them, so the two can
never disagree on a field, a path or an error.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence

import httpx

from viik_client.errors import ViikError
from viik_client.models import ModelCard, Pose, SolveResult, encode_images

__all__ = ["Client", "AsyncClient", "DEFAULT_TIMEOUT", "API_PREFIX", "ROUTE_HEADER"]

DEFAULT_TIMEOUT = httpx.Timeout(30.0, connect=5.0)
API_PREFIX = "/v1"
#: Sent with every solve: a digest of its images and rig, the same whether the images travel
#: or their ``image_key`` does. A balancer that hashes on it (HAProxy's ``balance hdr(...)``,
#: docs/deploy.md) sends a planner's repeated requests to the replica that keeps their images.
ROUTE_HEADER = "X-Viik-Route-Key"
#: Statuses a balancer answers when the replica behind it failed or went away: retried, since
#: a solve computes and stores nothing (the same request, the same answer).
_GATEWAY_STATUSES = (502, 504)
#: Transport failures that happen before a response: a connection refused or dropped by a
#: replica that stopped. Timeouts are not among them (the request may still be computing).
_RETRIED_TRANSPORT = (httpx.ConnectError, httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError)


class _BaseClient:
    """What the sync and async clients share: base URL, auth header, request bodies, parsing."""

    #: Image sets whose server-side key is remembered (each a few hundred bytes).
    IMAGE_KEYS = 16

    def __init__(self, base_url: str, api_key: str | None, retries: int = 2, max_retry_wait_s: float = 5.0,
                 reuse_images: bool = True) -> None:
        self.base_url = base_url
        self._headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.retries, self.max_retry_wait_s = retries, max_retry_wait_s
        self.reuse_images = reuse_images
        self._image_keys: OrderedDict[str, str] = OrderedDict()

    def _solve_plan(self, images: dict[str, bytes], *options, rig: dict | None = None,
                    unobserved: str | None = None) -> tuple[str, dict | None, Callable[[], dict]]:
        """(digest of the images, a body naming them by the server's image_key or None, the
        full body). With ``reuse_images`` the images this client sent before (the same bytes)
        go as the key their response gave: the server neither receives, parses nor hashes
        them again (measured on loopback, a 1000-goal map-mode request: see the README)."""
        digest = hashlib.sha256()
        for name in sorted(images):
            data = images[name]
            digest.update(name.encode() + b"\0" + (data if isinstance(data, bytes) else str(data).encode()) + b"\1")
        # The same images under another calibration are another image set on the server.
        digest.update(json.dumps(rig, sort_keys=True).encode() if rig is not None else b"default rig")
        digest = digest.hexdigest()
        extra = {k: v for k, v in (("rig", rig), ("unobserved", unobserved)) if v is not None}
        key = self._image_keys.get(digest) if self.reuse_images else None
        by_key = None
        if key is not None:
            by_key = {**self._solve_body(None, *options), **extra}
            by_key.pop("rig", None)          # the key names the images with their rig
            by_key["image_key"] = key
        return digest, by_key, lambda: {**self._solve_body(images, *options), **extra}

    @staticmethod
    def _route(digest: str) -> dict[str, str]:
        """The routing header of a solve whose images and rig have ``digest``."""
        return {ROUTE_HEADER: digest[:32]}

    def _remember(self, digest: str, result: SolveResult) -> SolveResult:
        key = getattr(result, "image_key", None)
        if self.reuse_images and isinstance(key, str):
            self._image_keys[digest] = key
            self._image_keys.move_to_end(digest)
            while len(self._image_keys) > self.IMAGE_KEYS:
                self._image_keys.popitem(last=False)
        return result

    def _forgotten(self, digest: str, exc: ViikError) -> bool:
        """Whether ``exc`` says the server no longer has the images (then they are sent again): a
        409 ``image_key_unknown``, or a 422 naming ``image_key`` (a server from before the field,
        now behind the same URL)."""
        older = exc.status == 422 and any(str(d.get("field", "")).startswith("image_key") for d in exc.detail)
        if exc.error != "image_key_unknown" and not older:
            return False
        self._image_keys.pop(digest, None)
        return True

    def _retry_after(self, response: httpx.Response | None, attempt: int) -> float | None:
        """Seconds to wait before retrying, or None to give up: a shed request (503, after its
        Retry-After), a balancer's 502/504 or a dropped connection (``response`` None; after
        0.2 s, doubling), ``retries`` times."""
        if attempt >= self.retries:
            return None
        if response is None or response.status_code in _GATEWAY_STATUSES:
            return min(0.2 * 2 ** attempt, self.max_retry_wait_s)
        if response.status_code != 503:
            return None
        try:
            wait = float(response.headers.get("retry-after", "1"))
        except ValueError:
            wait = 1.0
        return min(max(wait, 0.0), self.max_retry_wait_s)

    @staticmethod
    def _solve_body(images: dict[str, bytes] | None, poses: Sequence[Pose], num_solutions: int,
                    collision_free_only: bool,
                    refine: bool, verify: bool, scene: dict | None, scene_id: str | None, seed: int | None,
                    temperature: float | None, deadline_ms: int | None,
                    seed_configuration: Sequence[float] | None = None, joint_limit_margin: float | None = None,
                    fields: Sequence[str] | None = None, scene_key: str | None = None,
                    env_margin_m: float | None = None) -> dict:
        for i, p in enumerate(poses):
            if not isinstance(p, Pose):
                raise TypeError(f"poses[{i}] is {type(p).__name__}; pass viik_client.Pose objects")
        body = {"poses": [p.to_json() for p in poses], "num_solutions": num_solutions,
                "collision_free_only": collision_free_only, "refine": refine, "verify": verify}
        optional = {"scene": scene, "scene_id": scene_id, "seed": seed, "temperature": temperature,
                    "deadline_ms": deadline_ms, "joint_limit_margin": joint_limit_margin,
                    "seed_configuration": None if seed_configuration is None else [float(v) for v in seed_configuration],
                    "fields": None if fields is None else list(fields),
                    "scene_key": scene_key, "env_margin_m": env_margin_m}
        body.update({k: v for k, v in optional.items() if v is not None})
        if images is not None:
            body["images"] = encode_images(images)
        return body

    @staticmethod
    def _check(response: httpx.Response) -> httpx.Response:
        if response.status_code >= 400:
            raise ViikError.from_response(response)
        return response

    @staticmethod
    def _parse(model, response: httpx.Response):
        try:
            return model.model_validate_json(response.content)
        except ValueError as exc:   # not JSON, or not this model: a wrong URL or an incompatible server
            raise ViikError(response.status_code, "unexpected_response",
                            [{"field": "", "message": f"not a viik {model.__name__}: {str(exc)[:200]}"}],
                            response.headers.get("x-request-id")) from None


class Client(_BaseClient):
    """Synchronous client. Use as a context manager or call ``close()``."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None,
                 timeout: httpx.Timeout | float = DEFAULT_TIMEOUT, transport: httpx.BaseTransport | None = None,
                 retries: int = 2, reuse_images: bool = True):
        super().__init__(base_url, api_key, retries, reuse_images=reuse_images)
        self._http = httpx.Client(base_url=base_url, headers=self._headers, timeout=timeout, transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _request(self, method: str, path: str, **kwargs) -> httpx.Response:
        attempt = 0
        while True:
            try:
                response = self._http.request(method, path, **kwargs)
            except _RETRIED_TRANSPORT as exc:
                response, failure = None, exc
            except httpx.TransportError as exc:
                raise ViikError(0, f"transport error: {exc}") from exc
            wait = self._retry_after(response, attempt)
            if wait is None:
                if response is None:
                    raise ViikError(0, f"transport error: {failure}") from failure
                return self._check(response)
            time.sleep(wait)
            attempt += 1

    def solve(self, images: dict[str, bytes], poses: Sequence[Pose], num_solutions: int = 1000,
              collision_free_only: bool = False, refine: bool = False, verify: bool = False,
              scene: dict | None = None, scene_id: str | None = None, seed: int | None = None,
              temperature: float | None = None, deadline_ms: int | None = None,
              seed_configuration: Sequence[float] | None = None,
              joint_limit_margin: float | None = None, fields: Sequence[str] | None = None,
              scene_key: str | None = None, env_margin_m: float | None = None, rig: dict | None = None,
              unobserved: str | None = None) -> SolveResult:
        """POST /v1/solve. ``images``: PNG/JPEG bytes per view name of the rig, each at its view's
        size. ``rig``: the cameras (the model card's rig format, e.g. :func:`load_rig` of a file
        ``viik rig`` wrote; default the server's). ``unobserved``: ``"free"`` to judge space no
        two views see as the field predicts it instead of as an obstacle. A shed
        request (503) is retried after its Retry-After, ``retries`` times.

        ``seed_configuration``: the robot's current joint state; each result comes back valid
        first, then nearest to it (``distance_to_seed``). ``joint_limit_margin`` (radians):
        only configurations at least that far inside every joint limit are valid. ``fields``:
        the per-result fields wanted besides configurations, valid, status, requested and found
        (default all; ``[]`` for the goals alone: a smaller, faster response). ``scene_key``:
        a previous result's ``scene_key`` in place of ``scene`` (the server keeps recent scenes;
        a large mesh then is neither sent nor parsed again). ``env_margin_m``: the clearance (m)
        the image prediction demands of every link sphere (default the model card's); lower it
        for goals in tight spaces without a scene, at more predicted-free collisions.

        Images this client sent before go by the ``image_key`` their response gave (unless
        ``reuse_images=False``); where the server no longer has them, they are sent again."""
        digest, by_key, full = self._solve_plan(images, poses, num_solutions, collision_free_only, refine, verify,
                                                scene, scene_id, seed, temperature, deadline_ms, seed_configuration,
                                                joint_limit_margin, fields, scene_key, env_margin_m, rig=rig,
                                                unobserved=unobserved)
        if by_key is not None:
            try:
                return self._remember(digest, self._parse(SolveResult, self._request(
                    "POST", f"{API_PREFIX}/solve", json=by_key, headers=self._route(digest))))
            except ViikError as exc:
                if not self._forgotten(digest, exc):
                    raise
        return self._remember(digest, self._parse(SolveResult, self._request("POST", f"{API_PREFIX}/solve",
                                                                             json=full(),
                                                                             headers=self._route(digest))))

    def model(self) -> ModelCard:
        """GET /v1/model: the served model's card."""
        return self._parse(ModelCard, self._request("GET", f"{API_PREFIX}/model"))

    def healthy(self) -> bool:
        try:
            return self._http.get(f"{API_PREFIX}/healthz").status_code == 200
        except httpx.TransportError:
            return False

    def ready(self) -> bool:
        try:
            return self._http.get(f"{API_PREFIX}/readyz").status_code == 200
        except httpx.TransportError:
            return False


class AsyncClient(_BaseClient):
    """Asynchronous client with the same methods as :class:`Client`."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None,
                 timeout: httpx.Timeout | float = DEFAULT_TIMEOUT, transport: httpx.AsyncBaseTransport | None = None,
                 retries: int = 2, reuse_images: bool = True):
        super().__init__(base_url, api_key, retries, reuse_images=reuse_images)
        self._http = httpx.AsyncClient(base_url=base_url, headers=self._headers, timeout=timeout, transport=transport)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _request(self, method: str, path: str, **kwargs) -> httpx.Response:
        attempt = 0
        while True:
            try:
                response = await self._http.request(method, path, **kwargs)
            except _RETRIED_TRANSPORT as exc:
                response, failure = None, exc
            except httpx.TransportError as exc:
                raise ViikError(0, f"transport error: {exc}") from exc
            wait = self._retry_after(response, attempt)
            if wait is None:
                if response is None:
                    raise ViikError(0, f"transport error: {failure}") from failure
                return self._check(response)
            await asyncio.sleep(wait)
            attempt += 1

    async def solve(self, images: dict[str, bytes], poses: Sequence[Pose], num_solutions: int = 1000,
                    collision_free_only: bool = False, refine: bool = False, verify: bool = False,
                    scene: dict | None = None, scene_id: str | None = None, seed: int | None = None,
                    temperature: float | None = None, deadline_ms: int | None = None,
                    seed_configuration: Sequence[float] | None = None,
                    joint_limit_margin: float | None = None, fields: Sequence[str] | None = None,
                    scene_key: str | None = None, env_margin_m: float | None = None, rig: dict | None = None,
                    unobserved: str | None = None) -> SolveResult:
        """POST /v1/solve (see :meth:`Client.solve`)."""
        digest, by_key, full = self._solve_plan(images, poses, num_solutions, collision_free_only, refine, verify,
                                                scene, scene_id, seed, temperature, deadline_ms, seed_configuration,
                                                joint_limit_margin, fields, scene_key, env_margin_m, rig=rig,
                                                unobserved=unobserved)
        if by_key is not None:
            try:
                return self._remember(digest, self._parse(SolveResult, await self._request(
                    "POST", f"{API_PREFIX}/solve", json=by_key, headers=self._route(digest))))
            except ViikError as exc:
                if not self._forgotten(digest, exc):
                    raise
        return self._remember(digest, self._parse(SolveResult, await self._request("POST", f"{API_PREFIX}/solve",
                                                                                   json=full(),
                                                                                   headers=self._route(digest))))

    async def model(self) -> ModelCard:
        return self._parse(ModelCard, await self._request("GET", f"{API_PREFIX}/model"))

    async def healthy(self) -> bool:
        try:
            return (await self._http.get(f"{API_PREFIX}/healthz")).status_code == 200
        except httpx.TransportError:
            return False

    async def ready(self) -> bool:
        try:
            return (await self._http.get(f"{API_PREFIX}/readyz")).status_code == 200
        except httpx.TransportError:
            return False
