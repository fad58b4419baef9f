"""The viik inference service: FastAPI + onnxruntime (``create_app``)."""

from viik.service.app import create_app
from viik.service.settings import Settings

__all__ = ["create_app", "Settings"]
