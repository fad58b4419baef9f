"""The API's routers: solve, health, model. :mod:`viik.service.app` mounts them under ``/v1``
and again at the original unversioned paths (aliases)."""

from viik.service.routers import health, model, solve

__all__ = ["health", "model", "solve"]
