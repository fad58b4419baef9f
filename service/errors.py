"""The service's one error shape: ``{"error": ..., "detail": [{"field": ..., "message": ...}]}``.

Every 4xx and 5xx the service sends has this body; ``error`` is a stable code, ``detail``
names each offending field.
"""

from __future__ import annotations

from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError

__all__ = ["ServiceError", "error_response", "validation_detail"]


class ServiceError(Exception):
    """Raised anywhere in a request (a route, a dependency) to answer with an error body."""

    def __init__(self, status: int, error: str, detail: list[tuple[str, str]], headers: dict | None = None) -> None:
        super().__init__(f"{status} {error}")
        self.status, self.error, self.detail, self.headers = status, error, detail, headers


def error_response(status: int, error: str, detail: list[tuple[str, str]], headers: dict | None = None) -> JSONResponse:
    body = {"error": error, "detail": [{"field": f, "message": m} for f, m in detail]}
    return JSONResponse(body, status_code=status, headers=headers)


def validation_detail(exc: ValidationError | RequestValidationError, prefix: tuple = ()) -> list[tuple[str, str]]:
    """(field, message) per pydantic error, the field as a dotted path without ``body``."""
    out = []
    for e in exc.errors():
        loc = [str(p) for p in prefix + tuple(e.get("loc", ())) if p not in ("body",)]
        out.append((".".join(loc) or "body", e.get("msg", "invalid")))
    return out
