"""The one exception type: it carries the server's status, error code and field messages."""

from __future__ import annotations


class ViikError(Exception):
    """An error response from the service (or a transport failure, status 0)."""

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
        try:
            body = response.json()
            return cls(response.status_code, body.get("error", "error"), body.get("detail"),
                       response.headers.get("x-request-id"))
        except ValueError:
            return cls(response.status_code, response.text[:200] or "error", None, response.headers.get("x-request-id"))
