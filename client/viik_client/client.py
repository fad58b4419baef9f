"""``Client`` (sync) and ``AsyncClient`` over httpx, with timeouts by default."""

from __future__ import annotations

from collections.abc import Sequence

import httpx

from viik_client.errors import ViikError
from viik_client.models import ModelCard, Pose, SolveResult, encode_images

DEFAULT_TIMEOUT = httpx.Timeout(30.0, connect=5.0)


def _body(images: dict[str, bytes], poses: Sequence[Pose], num_solutions: int, collision_free_only: bool,
          refine: bool, verify: bool, scene: dict | None, scene_id: str | None, seed: int | None) -> dict:
    body = {"images": encode_images(images), "poses": [p.to_json() for p in poses], "num_solutions": num_solutions,
            "collision_free_only": collision_free_only, "refine": refine, "verify": verify}
    if scene is not None:
        body["scene"] = scene
    if scene_id is not None:
        body["scene_id"] = scene_id
    if seed is not None:
        body["seed"] = seed
    return body


def _headers(api_key: str | None) -> dict:
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


def _check(response: httpx.Response) -> httpx.Response:
    if response.status_code >= 400:
        raise ViikError.from_response(response)
    return response


class Client:
    """Synchronous client. Use as a context manager or call ``close()``."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None,
                 timeout: httpx.Timeout | float = DEFAULT_TIMEOUT, transport: httpx.BaseTransport | None = None):
        self._http = httpx.Client(base_url=base_url, headers=_headers(api_key), timeout=timeout, transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _request(self, method: str, path: str, **kwargs) -> httpx.Response:
        try:
            return _check(self._http.request(method, path, **kwargs))
        except httpx.TransportError as exc:
            raise ViikError(0, f"transport error: {exc}") from exc

    def solve(self, images: dict[str, bytes], poses: Sequence[Pose], num_solutions: int = 1000,
              collision_free_only: bool = False, refine: bool = False, verify: bool = False,
              scene: dict | None = None, scene_id: str | None = None, seed: int | None = None) -> SolveResult:
        """POST /solve. ``images``: PNG/JPEG bytes per view name of the model's rig."""
        body = _body(images, poses, num_solutions, collision_free_only, refine, verify, scene, scene_id, seed)
        return SolveResult.model_validate_json(self._request("POST", "/solve", json=body).content)

    def model(self) -> ModelCard:
        return ModelCard.model_validate_json(self._request("GET", "/v1/model").content)

    def healthy(self) -> bool:
        try:
            return self._http.get("/healthz").status_code == 200
        except httpx.TransportError:
            return False

    def ready(self) -> bool:
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False


class AsyncClient:
    """Asynchronous client with the same methods as :class:`Client`."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None,
                 timeout: httpx.Timeout | float = DEFAULT_TIMEOUT, transport: httpx.AsyncBaseTransport | None = None):
        self._http = httpx.AsyncClient(base_url=base_url, headers=_headers(api_key), timeout=timeout,
                                       transport=transport)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _request(self, method: str, path: str, **kwargs) -> httpx.Response:
        try:
            return _check(await self._http.request(method, path, **kwargs))
        except httpx.TransportError as exc:
            raise ViikError(0, f"transport error: {exc}") from exc

    async def solve(self, images: dict[str, bytes], poses: Sequence[Pose], num_solutions: int = 1000,
                    collision_free_only: bool = False, refine: bool = False, verify: bool = False,
                    scene: dict | None = None, scene_id: str | None = None, seed: int | None = None) -> SolveResult:
        body = _body(images, poses, num_solutions, collision_free_only, refine, verify, scene, scene_id, seed)
        return SolveResult.model_validate_json((await self._request("POST", "/solve", json=body)).content)

    async def model(self) -> ModelCard:
        return ModelCard.model_validate_json((await self._request("GET", "/v1/model")).content)

    async def healthy(self) -> bool:
        try:
            return (await self._http.get("/healthz")).status_code == 200
        except httpx.TransportError:
            return False

    async def ready(self) -> bool:
        try:
            return (await self._http.get("/readyz")).status_code == 200
        except httpx.TransportError:
            return False
