"""The viik inference service: FastAPI + onnxruntime (``create_app``)."""

from service.app import create_app
from service.settings import Settings

__all__ = ["create_app", "Settings"]
