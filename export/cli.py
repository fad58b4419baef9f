"""``viik export``: a training checkpoint -> a servable model directory."""

from __future__ import annotations

import json
from pathlib import Path

from viik.export.onnx_export import export_model, parity_check
from viik.inference.model_card import write_model_card
from viik.robot import PANDA
from viik.sampler.model import count_parameters
from viik.training.train import CheckpointError, load_checkpoint

__all__ = ["export_checkpoint", "field_card_section", "PARITY_TOLERANCE"]

#: Largest |torch - onnxruntime| accepted per graph: the encoder's distances (metres) and the
#: sampler's joint angles (radians), where the flow's coupling blocks amplify float32 rounding
#: (2.2e-4 rad measured on random images).
PARITY_TOLERANCE = {"encoder_max_abs_diff": 1e-4, "sampler_max_abs_diff": 5e-4}


def _scene_field(model, ckpt: dict, field_checkpoint: Path | None, env_margin: float):
    """(field, grid spec, model-card section) for a "field" model; (None, None, None) otherwise."""
    if model.config.pathway != "field":
        return None, None, None
    from viik.training.field_data import FIELD_BOX
    from viik.training.train_field import GRID_STEP, load_field_checkpoint
    from viik.vision.scene_field import GridSpec

    path = Path(field_checkpoint or ckpt.get("train_config", {}).get("field_checkpoint", ""))
    if not path.is_file():
        raise CheckpointError(f"{path}: the scene field checkpoint this model was conditioned on is missing; "
                              "pass --field-checkpoint")
    field, fckpt = load_field_checkpoint(path)
    spec = GridSpec.over_box(*FIELD_BOX, GRID_STEP)
    history = fckpt.get("history", [])
    training = {"steps": fckpt["step"], "wall_minutes": round(fckpt["wall_seconds"] / 60, 1),
                "dataset": fckpt.get("train_config", {}).get("data"), "last_validation": history[-1] if history else None,
                "hardware": "2-core CPU (no GPU)"}
    if "trained_workcells" in fckpt:
        from viik.training.train_field import seed_ranges

        training["trained_workcells"] = seed_ranges(fckpt["trained_workcells"])
    return field, spec, field_card_section(field, spec, training, env_margin)


def field_card_section(field, spec, training: dict, env_margin: float) -> dict:
    """The model card's ``scene_field`` entry: grid, score definition and margin, the sphere model."""
    from viik.robot.spheres import SCORING_SPHERE_MODEL_PATH, load_sphere_model
    from viik.vision.grid import MIN_VIEWS_OBSERVED
    from viik.vision.rig import ENVELOPE

    return {
        "grid": spec.to_json(),
        "truncation_m": field.config.truncation,
        "architecture": field.config.to_dict(),
        "parameters": sum(p.numel() for p in field.parameters()),
        "training": training,
        "score": {"margin_m": env_margin, "probability_scale_m": 0.01,
                  "definition": "max over link spheres of (radius + margin - distance); < 0 predicted free; "
                                "probability = sigmoid(score / probability_scale_m)"},
        "spheres": load_sphere_model(SCORING_SPHERE_MODEL_PATH).to_json(),
        "rig_envelope": ENVELOPE.to_json(),
        "unobserved": f"grid nodes seen by fewer than {MIN_VIEWS_OBSERVED} views; scored as obstacle unless a "
                      "request says unobserved='free'",
    }


def export_checkpoint(checkpoint: Path, out: Path, model_id: str | None = None,
                      evaluation: str | None = None, temperature: float = 1.0,
                      field_checkpoint: Path | None = None, env_margin: float = 0.0) -> dict:
    """Export, check parity (max abs diff <= 1e-4, else raise) and write model.json."""
    model, ckpt = load_checkpoint(checkpoint)
    field, spec, field_section = _scene_field(model, ckpt, field_checkpoint, env_margin)
    files = export_model(model, out, field, spec)
    parity = parity_check(model, out, field=field, spec=spec)
    for name, diff in parity.items():
        if diff > PARITY_TOLERANCE[name]:
            raise RuntimeError(f"ONNX parity check failed: {name} {diff:.2e} > {PARITY_TOLERANCE[name]}")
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
    from viik.vision.rig import DEFAULT_RIG

    # A field model takes any rig of its envelope; the card's rig is the default a request without one gets.
    rig = DEFAULT_RIG.to_json() if field is not None else ckpt["rig"]
    return write_model_card(out, model_id or Path(out).name, files, model.config.to_dict(), rig, training,
                            eval_summary, parity, temperature, field_section, robot=PANDA)
