"""The models shipped with viik, installed as package data (``viik.shipped_models``).

Each subdirectory is one exported model: ``model.json`` and its ONNX files. A wheel carries
those files only; the training checkpoints beside them stay in the repository.
"""

from pathlib import Path

#: The default model: what ``viik serve`` serves unless ``VIIK_MODEL_DIR`` names another.
DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "viik-panda-default"
