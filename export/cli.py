"""``viik export``: a training checkpoint -> a servable model directory."""

from __future__ import annotations

import json
from pathlib import Path

from export.model_card import write_model_card
from export.onnx_export import export_model, parity_check
from viik.model import count_parameters
from viik.train import load_checkpoint

__all__ = ["export_checkpoint", "PARITY_TOLERANCE"]

PARITY_TOLERANCE = 1e-4


def export_checkpoint(checkpoint: Path, out: Path, model_id: str | None = None,
                      evaluation: str | None = None, temperature: float = 1.0) -> dict:
    """Export, check parity (max abs diff <= 1e-4, else raise) and write model.json."""
    model, ckpt = load_checkpoint(checkpoint)
    files = export_model(model, out)
    parity = parity_check(model, out)
    worst = max(parity.values())
    if worst > PARITY_TOLERANCE:
        raise RuntimeError(f"ONNX parity check failed: max abs diff {worst:.2e} > {PARITY_TOLERANCE}")
    history = ckpt.get("history", [])
    cfg = ckpt.get("train_config", {})
    training = {
        "steps": ckpt["step"],
        "wall_minutes": round(ckpt["wall_seconds"] / 60, 1),
        "batch": cfg.get("batch"),
        "learning_rate": cfg.get("lr"),
        "schedule": f"warm-up then cosine over {cfg.get('total_steps')} steps",
        "hardware": "2-core CPU (no GPU)" if cfg.get("device", "cpu") == "cpu" else cfg.get("device"),
        "dataset": ckpt.get("dataset", {}),
        "flow_parameters": count_parameters(model.flow),
        "total_parameters": count_parameters(model),
        "last_validation": history[-1] if history else None,
    }
    eval_summary = json.loads(Path(evaluation).read_text()).get("summary") if evaluation else None
    return write_model_card(out, model_id or Path(out).name, files, model.config.to_dict(), ckpt["rig"], training,
                            eval_summary, parity, temperature)
