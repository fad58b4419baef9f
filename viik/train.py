"""Training of VisionFlow by maximum likelihood, resumable and time-boxed.

One image set per step (as in the ViIK paper): a scene is drawn, one of its image sets,
and B labelled configurations of that scene; the loss is the mean NLL per dimension of
their PaddingFlow targets. AdamW, linear warm-up then cosine decay over ``total_steps``,
gradient-norm clipping, and a NaN guard that skips a non-finite step and, after several in
a row, reloads the last checkpoint at half the learning rate. A checkpoint (model,
optimiser, step, RNG states, wall time) is written atomically every few minutes and at the
end, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from viik.dataset import TrainingData, load_dataset
from viik.dequantize import build_targets, split_samples
from viik.files import atomic_write
from viik.model import ModelConfig, VisionFlow, count_parameters
from viik.robot import denormalize_joints, panda, pose_errors
from viik.schedule import warmup_cosine

__all__ = ["TrainConfig", "train", "load_checkpoint", "save_checkpoint", "CheckpointError"]


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, or of another architecture; the message names it."""


@dataclass
class TrainConfig:
    data: str
    out: str
    minutes: float = 60.0
    total_steps: int = 200_000
    batch: int = 1024
    lr: float = 5e-4
    min_lr: float = 1e-5
    weight_decay: float = 1e-5
    warmup_steps: int = 500
    clip: float = 1.0
    seed: int = 0
    threads: int = 2
    device: str = "cpu"
    validate_every: int = 1000
    checkpoint_minutes: float = 3.0
    val_fraction: float = 0.01
    model: dict = field(default_factory=dict)


def learning_rate(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to ``lr``, then cosine decay to ``min_lr`` at ``total_steps``."""
    return warmup_cosine(step, cfg.lr, cfg.min_lr, cfg.warmup_steps, cfg.total_steps)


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


def save_checkpoint(path: Path, payload: dict) -> None:
    """torch.save through a temporary file and a rename: a killed run never leaves half a checkpoint."""
    atomic_write(path, lambda tmp: torch.save(payload, tmp))


class _Batches:
    """Draws one-image-set batches from the in-memory dataset, with a held-out split."""

    def __init__(self, data: TrainingData, val_fraction: float, seed: int) -> None:
        self.data = data
        self.rng = np.random.default_rng(seed)
        # Per scene, rows [0, n_val) are held out for validation; training draws from the rest.
        self.n_val = [max(1, int(len(q) * val_fraction)) for q in data.q]

    def draw(self, batch: int, split: str = "train"):
        s = int(self.rng.integers(len(self.data.q)))
        n_val = self.n_val[s]
        n = len(self.data.q[s])
        rows = self.rng.integers(n_val, n, batch) if split == "train" else self.rng.integers(0, n_val, batch)
        k = int(self.rng.integers(len(self.data.images[s])))
        return (torch.from_numpy(self.data.images[s][k : k + 1]), torch.from_numpy(self.data.q[s][rows]),
                torch.from_numpy(self.data.pose[s][rows]), torch.from_numpy(self.data.self_flag[s][rows]),
                torch.from_numpy(self.data.env_flag[s][rows]))


def _validate(model: VisionFlow, batches: _Batches, cfg: TrainConfig, gen: torch.Generator) -> dict:
    """Held-out NLL and the raw TCP error of one sample per held-out pose (all scenes)."""
    model.eval()
    kin = panda(torch.float32)
    nll, pos_err, ang_err = [], [], []
    with torch.no_grad():
        for s in range(len(batches.data.q)):
            rows = np.arange(min(256, batches.n_val[s]))
            images = torch.from_numpy(batches.data.images[s][:1])
            q = torch.from_numpy(batches.data.q[s][rows])
            pose = torch.from_numpy(batches.data.pose[s][rows])
            h = model.image_feature(images)
            x = build_targets(q, torch.from_numpy(batches.data.self_flag[s][rows]),
                              torch.from_numpy(batches.data.env_flag[s][rows]),
                              model.config.flag_noise, model.config.pad_noise, gen)
            eps = torch.randn((len(rows), model.config.latent_dim), generator=gen)
            nll.append(-model.log_prob(x, h, pose, eps).mean().item() / x.shape[1])
            z = torch.randn((len(rows), x.shape[1]), generator=gen)
            q_hat = denormalize_joints(split_samples(model.sample(h, pose, z, eps))[0])
            T_hat, T = kin.tcp_transform(q_hat), kin.tcp_transform(q)
            pos_err.append((T_hat[:, :3, 3] - T[:, :3, 3]).norm(dim=-1))
            ang_err.append(torch.from_numpy(pose_errors(T_hat.double().numpy(), T.double().numpy())[1]))
    model.train()
    p, a = torch.cat(pos_err), torch.cat(ang_err)
    return {"val_nll": float(np.mean(nll)), "val_pos_mm_mean": float(p.mean() * 1000),
            "val_pos_mm_median": float(p.median() * 1000), "val_ang_deg_mean": float(torch.rad2deg(a).mean())}


def train(cfg: TrainConfig, log=print) -> dict:
    """Train (or resume) into ``cfg.out``; returns the final summary."""
    from tqdm import tqdm

    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    data = load_dataset(Path(cfg.data))
    if ckpt_path.exists():
        model, ckpt = load_checkpoint(ckpt_path)
        step, wall = ckpt["step"], ckpt["wall_seconds"]
        history = ckpt.get("history", [])
        log(f"resuming {ckpt_path} at step {step} ({wall / 60:.1f} min trained)")
    else:
        model_config = ModelConfig(**cfg.model)
        if model_config.views != len(data.rig.views) or model_config.image_size != data.rig.height:
            model_config = ModelConfig(**{**cfg.model, "views": len(data.rig.views), "image_size": data.rig.height})
        torch.manual_seed(cfg.seed)
        model, ckpt, step, wall, history = VisionFlow(model_config), None, 0, 0.0, []
    model.to(cfg.device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if ckpt is not None:
        optimiser.load_state_dict(ckpt["optimiser"])
    batches = _Batches(data, cfg.val_fraction, cfg.seed + step)
    gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
    if ckpt is not None and "rng" in ckpt:
        batches.rng.bit_generator.state = ckpt["rng"]["numpy"]
        gen.set_state(ckpt["rng"]["torch"])
    lr_scale = ckpt.get("lr_scale", 1.0) if ckpt else 1.0
    log(f"model: {count_parameters(model.flow) / 1e6:.3f} M flow parameters, "
        f"{count_parameters(model) / 1e6:.3f} M total; {sum(len(q) for q in data.q)} configurations, "
        f"{len(data.q)} scenes")

    def checkpoint():
        save_checkpoint(ckpt_path, {
            "model": model.state_dict(), "optimiser": optimiser.state_dict(), "step": step,
            "wall_seconds": wall, "model_config": model.config.to_dict(), "train_config": asdict(cfg),
            "history": history, "lr_scale": lr_scale, "dataset": {
                "path": str(cfg.data), "scenes": data.scene_names,
                "configurations": int(sum(len(q) for q in data.q)),
                "image_sets": int(sum(len(i) for i in data.images))},
            "rig": data.rig.to_json(),
            "rng": {"numpy": batches.rng.bit_generator.state, "torch": gen.get_state()},
        })

    deadline = time.time() + cfg.minutes * 60
    last_ckpt, t_prev, bad, ema = time.time(), time.time(), 0, None
    bar = tqdm(total=cfg.total_steps, initial=step, desc="training", dynamic_ncols=True, mininterval=5)
    model.train()
    while step < cfg.total_steps and time.time() < deadline:
        images, q, pose, self_flag, env_flag = batches.draw(cfg.batch)
        x = build_targets(q, self_flag, env_flag, model.config.flag_noise, model.config.pad_noise, gen)
        eps = torch.randn((len(q), model.config.latent_dim), generator=gen)
        for group in optimiser.param_groups:
            group["lr"] = learning_rate(step, cfg) * lr_scale
        h = model.image_feature(images.to(cfg.device))
        loss = -model.log_prob(x.to(cfg.device), h, pose.to(cfg.device), eps.to(cfg.device)).mean() / x.shape[1]
        optimiser.zero_grad(set_to_none=True)
        if not torch.isfinite(loss):
            bad += 1
            if bad >= 5 and ckpt_path.exists():
                model, ckpt = load_checkpoint(ckpt_path)
                optimiser = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
                optimiser.load_state_dict(ckpt["optimiser"])
                lr_scale *= 0.5
                log(f"step {step}: {bad} non-finite losses in a row; reloaded the checkpoint, lr scale {lr_scale}")
                bad = 0
            continue
        bad = 0
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
        if not torch.isfinite(grad_norm):
            optimiser.zero_grad(set_to_none=True)
            continue
        optimiser.step()
        step += 1
        now = time.time()
        wall += now - t_prev
        t_prev = now
        ema = loss.item() if ema is None else 0.98 * ema + 0.02 * loss.item()
        bar.update(1)
        if step % 50 == 0:
            bar.set_postfix(loss=f"{ema:.3f}", lr=f"{learning_rate(step, cfg) * lr_scale:.1e}")
        if step % cfg.validate_every == 0:
            metrics = {"step": step, "wall_min": round(wall / 60, 2), "train_nll": ema, **_validate(model, batches, cfg, gen)}
            history.append(metrics)
            log(json.dumps(metrics))
        if now - last_ckpt > cfg.checkpoint_minutes * 60:
            checkpoint()
            last_ckpt = now
    bar.close()
    checkpoint()
    summary = {"step": step, "wall_minutes": wall / 60, "last": history[-1] if history else None}
    log(json.dumps(summary))
    return summary
