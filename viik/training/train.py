"""Training of VisionFlow by maximum likelihood, resumable and time-boxed.

One image set per step (as in the ViIK paper): a scene is drawn, one of its image sets,
and B labelled configurations of that scene; the loss is the mean NLL per dimension of
their PaddingFlow targets. The loop (schedule, clipping, NaN policy, atomic checkpoints,
time box, processes) is :mod:`viik.training.loop`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from viik.robot import PANDA, pose_errors
from viik.robot.torch_kinematics import kinematics
from viik.sampler.dequantize import build_targets, split_samples
from viik.sampler.model import ModelConfig, VisionFlow, count_parameters
from viik.training.dataset import TrainingData, load_dataset
from viik.training.loop import LoopConfig, Shard, run_training, start_distributed

__all__ = ["TrainConfig", "train", "load_checkpoint", "CheckpointError", "FlowTask"]


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, or of another architecture; the message names it."""


@dataclass(kw_only=True)
class TrainConfig(LoopConfig):
    data: str
    total_steps: int = 200_000
    #: configurations per step (the global batch: with N processes, each takes batch / N)
    batch: int = 1024
    val_fraction: float = 0.01
    model: dict = field(default_factory=dict)


def load_checkpoint(path: Path, map_location: str = "cpu") -> tuple[VisionFlow, dict]:
    """Model and raw checkpoint dict; raises CheckpointError naming the file on any mismatch."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
        config = ModelConfig(**ckpt["model_config"])
    except Exception as exc:
        raise CheckpointError(f"{path}: not a viik checkpoint ({exc})") from None
    model = VisionFlow(config)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not fit the architecture it names ({str(exc)[:300]})") from None
    return model, ckpt


class FlowTask:
    """VisionFlow's part of :func:`viik.training.loop.run_training`: per scene, rows
    ``[0, n_val)`` are held out for validation; each step draws one image set and ``batch``
    training rows of one scene."""

    def __init__(self, cfg: TrainConfig, data: TrainingData, model_config: ModelConfig) -> None:
        self.cfg, self.data, self.config = cfg, data, model_config
        self.n_val = [max(1, int(len(q) * cfg.val_fraction)) for q in data.q]

    def batch(self, rng: np.random.Generator, gen: torch.Generator, shard: Shard):
        data = self.data
        s = int(rng.integers(len(data.q)))
        rows = rng.integers(self.n_val[s], len(data.q[s]), self.cfg.batch)
        k = int(rng.integers(len(data.images[s])))
        q = torch.from_numpy(data.q[s][rows])
        x = build_targets(q, torch.from_numpy(data.self_flag[s][rows]), torch.from_numpy(data.env_flag[s][rows]),
                          self.config.flag_noise, self.config.pad_noise, gen, robot=PANDA)
        eps = torch.randn((len(q), self.config.latent_dim), generator=gen)
        pose = torch.from_numpy(data.pose[s][rows])
        return torch.from_numpy(data.images[s][k:k + 1]), shard.take(x), shard.take(pose), shard.take(eps)

    def loss(self, model: VisionFlow, batch) -> torch.Tensor:
        device = next(model.parameters()).device
        images, x, pose, eps = (t.to(device) for t in batch)
        return -model.log_prob(x, model.image_feature(images), pose, eps).mean() / x.shape[1]

    def validate(self, model: VisionFlow, step: int) -> dict:
        # The same noise at every validation: the figures differ by the model alone.
        return _validate(model, self, torch.Generator().manual_seed(self.cfg.seed * 1_000_003))

    def checkpoint_extra(self) -> dict:
        data = self.data
        return {"dataset": {"path": str(self.cfg.data), "scenes": data.scene_names,
                            "configurations": int(sum(len(q) for q in data.q)),
                            "image_sets": int(sum(len(i) for i in data.images))},
                "rig": data.rig.to_json()}


def _validate(model: VisionFlow, task: FlowTask, gen: torch.Generator) -> dict:
    """Held-out NLL and the raw TCP error of one sample per held-out pose (all scenes)."""
    model.eval()
    kin = kinematics(PANDA, torch.float32)
    data = task.data
    nll, pos_err, ang_err = [], [], []
    with torch.no_grad():
        for s in range(len(data.q)):
            rows = np.arange(min(256, task.n_val[s]))
            images = torch.from_numpy(data.images[s][:1])
            q = torch.from_numpy(data.q[s][rows])
            pose = torch.from_numpy(data.pose[s][rows])
            h = model.image_feature(images)
            x = build_targets(q, torch.from_numpy(data.self_flag[s][rows]),
                              torch.from_numpy(data.env_flag[s][rows]),
                              model.config.flag_noise, model.config.pad_noise, gen, robot=PANDA)
            eps = torch.randn((len(rows), model.config.latent_dim), generator=gen)
            nll.append(-model.log_prob(x, h, pose, eps).mean().item() / x.shape[1])
            z = torch.randn((len(rows), x.shape[1]), generator=gen)
            q_hat = PANDA.denormalize(split_samples(model.sample(h, pose, z, eps))[0])
            T_hat, T = kin.tcp_transform(q_hat), kin.tcp_transform(q)
            pos_err.append((T_hat[:, :3, 3] - T[:, :3, 3]).norm(dim=-1))
            ang_err.append(torch.from_numpy(pose_errors(T_hat.double().numpy(), T.double().numpy())[1]))
    model.train()
    p, a = torch.cat(pos_err), torch.cat(ang_err)
    return {"val_nll": float(np.mean(nll)), "val_pos_mm_mean": float(p.mean() * 1000),
            "val_pos_mm_median": float(p.median() * 1000), "val_ang_deg_mean": float(torch.rad2deg(a).mean())}


def train(cfg: TrainConfig, log=print) -> dict:
    """Train (or resume) into ``cfg.out``; returns the final summary. Under ``torchrun`` the
    processes share each step (:mod:`viik.training.loop`)."""
    shard = start_distributed(cfg.device)
    say = log if shard.rank == 0 else (lambda *_: None)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    data = load_dataset(Path(cfg.data))
    if ckpt_path.exists():
        model, ckpt = load_checkpoint(ckpt_path)
        say(f"resuming {ckpt_path} at step {ckpt['step']} ({ckpt['wall_seconds'] / 60:.1f} min trained)")
    else:
        model_config = ModelConfig(**cfg.model)
        if model_config.views != len(data.rig.views) or model_config.image_size != data.rig.height:
            model_config = ModelConfig(**{**cfg.model, "views": len(data.rig.views), "image_size": data.rig.height})
        torch.manual_seed(cfg.seed)
        model, ckpt = VisionFlow(model_config), None
    say(f"model: {count_parameters(model.flow) / 1e6:.3f} M flow parameters, "
        f"{count_parameters(model) / 1e6:.3f} M total; {sum(len(q) for q in data.q)} configurations, "
        f"{len(data.q)} scenes")
    return run_training(cfg, FlowTask(cfg, data, model.config), model, ckpt_path, ckpt, log, shard)
