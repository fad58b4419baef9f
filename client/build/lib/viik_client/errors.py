"""The one exception type: it carries the server's status, error code and field messages."""

from __future__ import annotations

__all__ = ["ViikError"]


class ViikError(Exception):
    """An error response from the service (or a transport failure, status 0).

    ``error`` is the service's error code (``invalid_request``, ``unauthorized``, ...) or,
    for a body that is not a viik error (a proxy's HTML page, a 404 from a wrong URL),
    ``http_<status>``; ``detail`` lists ``{"field": ..., "message": ...}``.
    """

    def __init__(self, status: int, error: str, detail: list[dict] | None = None, request_id: str | None = None):
        self.status = status
        self.error = error
        self.detail = detail or []
        self.request_id = request_id
        fields = "; ".join(f"{d.get('field')}: {d.get('message')}" for d in self.detail)
        super().__init__(f"{status} {error}" + (f" ({fields})" if fields else "")
                         + (f" [request {request_id}]" if request_id else ""))

    @classmethod
    def from_response(cls, response) -> ViikError:
        """The error of any HTTP response: a viik error body, or whatever else came back."""
        request_id = response.headers.get("x-request-id")
        try:
            body = response.json()
        except ValueError:
            body = None
        if isinstance(body, dict) and isinstance(body.get("error"), str):
            detail = body.get("detail")
            items = [d for d in detail if isinstance(d, dict)] if isinstance(detail, list) else []
            return cls(response.status_code, body["error"], items, request_id)
        # Not the service's error shape: FastAPI's {"detail": "Not Found"}, an HTML page, empty.
        text = response.text.strip()
        message = body.get("detail") if isinstance(body, dict) and isinstance(body.get("detail"), str) else text[:200]
        detail = [{"field": "", "message": message}] if message else []
        return cls(response.status_code, f"http_{response.status_code}", detail, request_id)
