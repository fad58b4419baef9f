"""Conditioning a trained flow on the scene field: warm start, then maximum likelihood.

The shipped flow was trained with a constant image feature h0 (its MBConv encoder never
learned), so it models p(x | p) averaged over workcells. Here its encoder is replaced by
:class:`viik.model.SceneCode` over the scene field's distance grid, initialised to give
exactly h0 (zero weights, bias h0), so training starts from the old model's likelihood
and can only gain by reading the scene. Then ViIK's loss, the NLL of the PaddingFlow
targets of FCL-labelled configurations, one image set per step (as in the paper), with
the image set's grid predicted by the frozen scene field from its images.

With ``free_weight`` > 1 the configurations of each scene are drawn with the free ones
``free_weight`` times as likely: the flow then models p(x | p, I) tilted towards the scene's
free space, so its raw proposals avoid the obstacles the images show (with uniform
configurations only the flags could depend on the scene: q's distribution is the same in
every workcell).

A flow that is already conditioned on a field (pathway "field") continues from its weights
as they are, on this run's field and a schedule of its own: how the shipped flow moved to
the scene field's second stage.

Grids are computed once for every image set of the dataset and stored beside the
checkpoint (``grids.npy``, float16), so a resumed run does not recompute them.
Validation: held-out workcells' NLL with their own grid and with a blank (table-only)
grid; the difference is how much the flow uses the scene.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from viik.dequantize import build_targets
from viik.field_data import FIELD_BOX, load_field_data
from viik.model import ModelConfig, VisionFlow
from viik.rig import DEFAULT_RIG
from viik.scene_field import GridSpec, grid_points
from viik.schedule import warmup_cosine
from viik.train import load_checkpoint, save_checkpoint
from viik.train_field import GRID_STEP, load_field_checkpoint, split_image_sets, true_rig

__all__ = ["FinetuneConfig", "condition_on_field", "blank_grid"]


@dataclass
class FinetuneConfig:
    flow_checkpoint: str
    field_checkpoint: str
    data: str
    out: str
    minutes: float = 30.0
    total_steps: int = 6000
    batch: int = 512
    lr: float = 3e-4
    min_lr: float = 1e-5
    warmup_steps: int = 200
    seed: int = 0
    threads: int = 2
    validate_every: int = 500
    val_scenes: int = 40
    sets_per_scene: int = 1           # image sets per scene used (0: all)
    free_weight: float = 1.0          # draw collision-free configurations this many times as often
    checkpoint_minutes: float = 3.0


def blank_grid(truncation: float = 0.15) -> np.ndarray:
    """The exact distance grid of an empty cell: only the table under the robot (top at z = 0)."""
    spec = GridSpec.over_box(*FIELD_BOX, GRID_STEP)
    z = grid_points(spec)[:, 2]
    return np.clip(z, -truncation, truncation).reshape(spec.shape).astype(np.float32)


def _grids(field_ckpt: Path, data, path: Path, log, only: np.ndarray | None = None) -> np.ndarray:
    """The field's grid of every image set of ``data`` (through its own rig), stored at ``path``."""
    images = data.images
    spec = GridSpec.over_box(*FIELD_BOX, GRID_STEP)
    if path.exists():
        grids = np.load(path, mmap_mode="r+")
    else:
        grids = np.lib.format.open_memmap(path, "w+", np.float16, (len(images), *spec.shape))
        grids[:] = np.nan
    field, _ = load_field_checkpoint(field_ckpt)
    field.eval()
    wanted = range(len(images)) if only is None else only
    todo = [int(i) for i in wanted if not np.isfinite(grids[i, 0, 0, 0])]
    started = time.time()
    with torch.no_grad():
        for n, i in enumerate(todo):
            grids[i] = field.grid(*true_rig(data, i), spec)[0][0].numpy()
            if n % 200 == 199:
                grids.flush()
                log(f"grids {n + 1}/{len(todo)} ({time.time() - started:.0f} s)")
    grids.flush()
    return np.asarray(grids)


def _lr(step: int, cfg: FinetuneConfig) -> float:
    return warmup_cosine(step, cfg.lr, cfg.min_lr, cfg.warmup_steps, cfg.total_steps)


def _warm_start(flow_ckpt: Path) -> tuple[VisionFlow, dict]:
    old, ckpt = load_checkpoint(flow_ckpt)
    c = old.config
    if c.pathway == "field":
        # Already conditioned on a field (an earlier `condition` run): continue from its
        # weights as they are, on this run's field and a schedule of its own.
        return old, ckpt
    with torch.no_grad():
        h0 = old.image_feature(torch.zeros(1, c.views, 3, c.image_size, c.image_size, dtype=torch.uint8))[0]
    spec = GridSpec.over_box(*FIELD_BOX, GRID_STEP)
    config = ModelConfig(**{**c.to_dict(), "pathway": "field", "grid_shape": tuple(spec.shape)})
    model = VisionFlow(config)
    state = {k: v for k, v in old.state_dict().items() if not k.startswith("encoder.")}
    missing, _ = model.load_state_dict(state, strict=False)
    assert all(k.startswith("encoder.") for k in missing), missing
    with torch.no_grad():
        model.encoder.project.weight.zero_()
        model.encoder.project.bias.copy_(h0)
    return model, ckpt


@torch.no_grad()
def _validate(model: VisionFlow, data, grids: np.ndarray, sets: np.ndarray, gen: torch.Generator) -> dict:
    model.eval()
    blank = torch.from_numpy(blank_grid())[None]
    own, empty = [], []
    for i in sets[::2]:
        scene = int(data.image_scene[i])
        rows = np.flatnonzero(data.label_scene == scene)[:512]
        q, pose = torch.from_numpy(data.q[rows]), torch.from_numpy(data.pose[rows])
        x = build_targets(q, torch.from_numpy(data.self_flag[rows]), torch.from_numpy(data.env_flag[rows]),
                          model.config.flag_noise, model.config.pad_noise, gen)
        eps = torch.randn((len(rows), model.config.latent_dim), generator=gen)
        h = model.image_feature(torch.from_numpy(grids[i:i + 1].astype(np.float32)))
        own.append(-model.log_prob(x, h, pose, eps).mean().item() / x.shape[1])
        empty.append(-model.log_prob(x, model.image_feature(blank), pose, eps).mean().item() / x.shape[1])
    model.train()
    return {"val_nll": float(np.mean(own)), "val_nll_blank_grid": float(np.mean(empty))}


def condition_on_field(cfg: FinetuneConfig, log=print) -> dict:
    """Fine-tune (or resume) into ``cfg.out``/checkpoint.pt, a checkpoint :mod:`viik.train` can load."""
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    data = load_field_data(Path(cfg.data))
    train_sets, val_sets = split_image_sets(data, cfg.val_scenes)
    if cfg.sets_per_scene:
        # The flow learns from the scene, not from one view of it: a few image sets per
        # scene are enough, and each grid costs a field evaluation.
        order = np.argsort(data.image_scene, kind="stable")
        rank = np.empty(len(order), int)
        first = np.searchsorted(data.image_scene[order], data.image_scene[order])
        rank[order] = np.arange(len(order)) - first
        chosen = rank < cfg.sets_per_scene
        train_sets, val_sets = train_sets[chosen[train_sets]], val_sets[chosen[val_sets]]
    grids = _grids(Path(cfg.field_checkpoint), data, out / "grids.npy", log,
                   np.concatenate([train_sets, val_sets]))
    if ckpt_path.exists():
        model, ckpt = load_checkpoint(ckpt_path)
        step, wall, history = ckpt["step"], ckpt["wall_seconds"], ckpt["history"]
        log(f"resuming {ckpt_path} at step {step}")
    else:
        model, base = _warm_start(Path(cfg.flow_checkpoint))
        ckpt, step, wall = None, 0, 0.0
        history = [{"warm_start_from": str(cfg.flow_checkpoint), "base_steps": base.get("step"),
                    "base_pathway": base.get("model_config", {}).get("pathway")}]
    optimiser = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-5)
    rng = np.random.default_rng([cfg.seed, step])
    gen = torch.Generator().manual_seed(cfg.seed * 31 + step)
    if ckpt is not None:
        optimiser.load_state_dict(ckpt["optimiser"])
        rng.bit_generator.state = ckpt["rng"]["numpy"]
        gen.set_state(ckpt["rng"]["torch"])
    rows_of = {int(s): np.flatnonzero(data.label_scene == s) for s in np.unique(data.label_scene)}
    # Tilting the training distribution towards this scene's free configurations makes the
    # flow's proposals themselves avoid its obstacles (the flags keep saying which collide).
    free = ~(data.self_flag | data.env_flag)
    p_of = {s: np.where(free[r], cfg.free_weight, 1.0) / np.where(free[r], cfg.free_weight, 1.0).sum()
            for s, r in rows_of.items()}
    if step == 0:
        history.append({"step": 0, **_validate(model, data, grids, val_sets, gen)})
        log(json.dumps(history[-1]))

    def checkpoint() -> None:
        payload = {"model": model.state_dict(), "optimiser": optimiser.state_dict(), "step": step,
                   "wall_seconds": wall, "model_config": model.config.to_dict(), "train_config": asdict(cfg),
                   "history": history, "rig": DEFAULT_RIG.to_json(),
                   "dataset": {"path": cfg.data, "scenes": len(data.scenes), "image_sets": int(len(data.images)),
                               "configurations": int(len(data.q))},
                   "rng": {"numpy": rng.bit_generator.state, "torch": gen.get_state()}}
        save_checkpoint(ckpt_path, payload)

    deadline = time.time() + cfg.minutes * 60
    last_ckpt, t_prev, ema = time.time(), time.time(), None
    model.train()
    while step < cfg.total_steps and time.time() < deadline:
        i = int(rng.choice(train_sets))
        scene = int(data.image_scene[i])
        rows = rng.choice(rows_of[scene], cfg.batch, p=p_of[scene])
        q, pose = torch.from_numpy(data.q[rows]), torch.from_numpy(data.pose[rows])
        x = build_targets(q, torch.from_numpy(data.self_flag[rows]), torch.from_numpy(data.env_flag[rows]),
                          model.config.flag_noise, model.config.pad_noise, gen)
        eps = torch.randn((len(rows), model.config.latent_dim), generator=gen)
        for group in optimiser.param_groups:
            group["lr"] = _lr(step, cfg)
        h = model.image_feature(torch.from_numpy(grids[i:i + 1].astype(np.float32)))
        loss = -model.log_prob(x, h, pose, eps).mean() / x.shape[1]
        optimiser.zero_grad(set_to_none=True)
        if not torch.isfinite(loss):
            continue
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        step += 1
        now = time.time()
        wall += now - t_prev
        t_prev = now
        ema = loss.item() if ema is None else 0.98 * ema + 0.02 * loss.item()
        if step % cfg.validate_every == 0:
            history.append({"step": step, "wall_min": round(wall / 60, 2), "train_nll": ema,
                            **_validate(model, data, grids, val_sets, gen)})
            log(json.dumps(history[-1]))
        if now - last_ckpt > cfg.checkpoint_minutes * 60:
            checkpoint()
            last_ckpt = now
    checkpoint()
    summary = {"step": step, "wall_minutes": wall / 60, "last": history[-1]}
    log(json.dumps(summary))
    return summary
