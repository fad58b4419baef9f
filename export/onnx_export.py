"""Export the two halves of VisionFlow to ONNX.

* ``encoder.onnx``: for the "field" pathway, images (S, V, 3, H, W) uint8 at the field's
  working resolution, intrinsics (S, V, 3, 3) at that resolution and T_camera_base
  (S, V, 4, 4) (OpenGL axes, :mod:`viik.vision.rig`), any number of views V -> image_feature
  (S, F), distance_grid (S, X, Y, Z) (the scene field on its grid, :mod:`viik.vision.scene_field`)
  and view_count (S, X, Y, Z) (how many views see each node); the flow's scene code is
  computed from the grid. Runs once per image set; the service caches the outputs by a hash
  of the image bytes and the rig.
* ``sampler.onnx``: image_feature (1, F), pose (B, 7) [x, y, z, qw, qx, qy, qz],
  z (B, 10), eps (B, L) -> configurations (B, 7) radians, self_collision_score (B,),
  env_collision_score (B,). The noise comes in as inputs so that the service owns the
  seed and the temperature, and the parity check can feed torch and ONNX the same noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from viik.robot import Robot, robot_by_name
from viik.sampler.dequantize import flow_dim, split_samples
from viik.sampler.model import VisionFlow

__all__ = ["ENCODER_FILE", "SAMPLER_FILE", "OPSET", "export_model", "parity_check", "SamplerGraph", "FieldEncoderGraph"]

ENCODER_FILE = "encoder.onnx"
SAMPLER_FILE = "sampler.onnx"
OPSET = 17


class SamplerGraph(nn.Module):
    """The generative direction with joint de-normalisation, as one graph."""

    def __init__(self, model: VisionFlow, robot: Robot | None = None) -> None:
        super().__init__()
        self.model = model
        self.robot = robot or robot_by_name(model.config.robot)

    def forward(self, image_feature, pose, z, eps):
        x = self.model.sample(image_feature, pose, z, eps)
        q_norm, self_score, env_score = split_samples(x)
        return self.robot.denormalize(q_norm), self_score, env_score


class FieldEncoderGraph(nn.Module):
    """Images -> (image_feature, distance_grid): the scene field on its grid, then the scene code."""

    def __init__(self, field, model: VisionFlow, spec) -> None:
        super().__init__()
        self.field, self.model, self.spec = field, model, spec

    def forward(self, images, intrinsics, T_camera_base):
        grid, count = self.field.grid(images, intrinsics, T_camera_base, self.spec)
        return self.model.image_feature(grid), grid, count


def _encoder_graph(model: VisionFlow, field, spec):
    if model.config.pathway == "field":
        if field is None or spec is None:
            raise ValueError("a 'field' model exports with its scene field and grid spec")
        return FieldEncoderGraph(field.eval().cpu(), model, spec), ["image_feature", "distance_grid", "view_count"]
    return model.encoder, ["image_feature"]


def _encoder_inputs(model: VisionFlow, field, images: np.ndarray) -> tuple[torch.Tensor, ...]:
    """The encoder's inputs for (S, V, 3, H, W) images: with a field, the default rig's calibration too."""
    if field is None:
        return (torch.from_numpy(images),)
    from viik.vision.rig import DEFAULT_RIG

    K, T = DEFAULT_RIG.resampled(images.shape[-1], images.shape[-2]).arrays()
    s = images.shape[0]
    return (torch.from_numpy(images), torch.from_numpy(np.repeat(K[None], s, 0)),
            torch.from_numpy(np.repeat(T[None], s, 0)))


def _example_inputs(model: VisionFlow, batch: int = 3):
    c = model.config
    images = torch.zeros((1, c.views, 3, c.image_size, c.image_size), dtype=torch.uint8)
    pose = torch.tensor([[0.4, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]]).repeat(batch, 1)
    z = torch.randn(batch, flow_dim(c.dof), generator=torch.Generator().manual_seed(0))
    eps = torch.randn(batch, c.latent_dim, generator=torch.Generator().manual_seed(1))
    return images, pose, z, eps


def export_model(model: VisionFlow, out_dir: Path, field=None, spec=None) -> dict[str, Path]:
    """Write encoder.onnx and sampler.onnx (opset 17, dynamic batch) into ``out_dir``.

    A "field" model needs its scene field and grid spec: they become part of encoder.onnx.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model = model.eval().cpu()
    images, pose, z, eps = _example_inputs(model)
    encoder, outputs = _encoder_graph(model, field, spec)
    inputs = _encoder_inputs(model, field, images.numpy())
    names = ["images", "intrinsics", "T_camera_base"][:len(inputs)]
    axes = {"images": {0: "sets", 1: "views"}, "intrinsics": {0: "sets", 1: "views"},
            "T_camera_base": {0: "sets", 1: "views"}} if field is not None else {"images": {0: "sets"}}
    with torch.no_grad():
        h = encoder(*inputs)
        h = h[0] if isinstance(h, tuple) else h
        torch.onnx.export(encoder, inputs, out_dir / ENCODER_FILE, input_names=names, output_names=outputs,
                          dynamic_axes={**{n: axes[n] for n in names}, **{o: {0: "sets"} for o in outputs}},
                          opset_version=OPSET, dynamo=False)
        torch.onnx.export(SamplerGraph(model), (h, pose, z, eps), out_dir / SAMPLER_FILE,
                          input_names=["image_feature", "pose", "z", "eps"],
                          output_names=["configurations", "self_collision_score", "env_collision_score"],
                          dynamic_axes={"pose": {0: "batch"}, "z": {0: "batch"}, "eps": {0: "batch"},
                                        "configurations": {0: "batch"}, "self_collision_score": {0: "batch"},
                                        "env_collision_score": {0: "batch"}},
                          opset_version=OPSET, dynamo=False)
    return {"encoder": out_dir / ENCODER_FILE, "sampler": out_dir / SAMPLER_FILE}


def parity_check(model: VisionFlow, out_dir: Path, batch: int = 64, seed: int = 0, field=None,
                 spec=None) -> dict[str, float]:
    """Max |torch - onnxruntime| of both graphs on the same random images, poses and noise."""
    import onnxruntime as ort

    from viik.robot.geometry import pose7

    model = model.eval().cpu()
    rng = np.random.default_rng(seed)
    c = model.config
    images = rng.integers(0, 256, (2, c.views, 3, c.image_size, c.image_size), dtype=np.uint8)
    robot = robot_by_name(c.robot)
    pose = pose7(robot.tcp_transform(robot.sample_configurations(batch, rng))).astype(np.float32)
    z = rng.standard_normal((batch, flow_dim(c.dof))).astype(np.float32)
    eps = rng.standard_normal((batch, c.latent_dim)).astype(np.float32)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    enc = ort.InferenceSession(str(Path(out_dir) / ENCODER_FILE), options, providers=["CPUExecutionProvider"])
    smp = ort.InferenceSession(str(Path(out_dir) / SAMPLER_FILE), options, providers=["CPUExecutionProvider"])
    encoder, _ = _encoder_graph(model, field, spec)
    inputs = _encoder_inputs(model, field, images)
    with torch.no_grad():
        enc_torch = encoder(*inputs)
        enc_torch = [t.numpy() for t in (enc_torch if isinstance(enc_torch, tuple) else (enc_torch,))]
        h_torch = enc_torch[0]
        ref = SamplerGraph(model)(torch.from_numpy(h_torch[:1]), torch.from_numpy(pose), torch.from_numpy(z),
                                  torch.from_numpy(eps))
    enc_onnx = enc.run(None, dict(zip(["images", "intrinsics", "T_camera_base"], (t.numpy() for t in inputs))))
    out = smp.run(None, {"image_feature": h_torch[:1], "pose": pose, "z": z, "eps": eps})
    return {
        "encoder_max_abs_diff": float(max(np.abs(o - t).max() for o, t in zip(enc_onnx, enc_torch))),
        "sampler_max_abs_diff": float(max(np.abs(o - r.numpy()).max() for o, r in zip(out, ref))),
    }
