"""torch -> ONNX export of a trained VisionFlow, parity checks, and the model card."""

from viik.export.onnx_export import ENCODER_FILE, SAMPLER_FILE, export_model, parity_check
from viik.inference.model_card import load_model_card, write_model_card

__all__ = ["export_model", "parity_check", "write_model_card", "load_model_card", "ENCODER_FILE", "SAMPLER_FILE"]
