"""Conditioning a trained flow on the scene field: warm start, then maximum likelihood.

The shipped flow was trained with a constant image feature h0 (its MBConv encoder never
learned), so it models p(x | p) averaged over workcells. Here its encoder is replaced by
:class:`viik.sampler.model.SceneCode` over the scene field's distance grid, initialised to give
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
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from viik.robot import PANDA
from viik.sampler.dequantize import build_targets
from viik.sampler.model import ModelConfig, VisionFlow
from viik.training.field_data import FIELD_BOX, load_field_data
from viik.training.loop import LoopConfig, Shard, run_training, start_distributed
from viik.training.train import load_checkpoint
from viik.training.train_field import GRID_STEP, load_field_checkpoint, split_image_sets, true_rig
from viik.vision.rig import DEFAULT_RIG
from viik.vision.scene_field import GridSpec, grid_points

__all__ = ["FinetuneConfig", "condition_on_field", "blank_grid"]


@dataclass(kw_only=True)
class FinetuneConfig(LoopConfig):
    flow_checkpoint: str
    field_checkpoint: str
    data: str
    minutes: float = 30.0
    total_steps: int = 6000
    #: configurations per step (the global batch: with N processes, each takes batch / N)
    batch: int = 512
    lr: float = 3e-4
    warmup_steps: int = 200
    validate_every: int = 500
    val_scenes: int = 40
    sets_per_scene: int = 1           # image sets per scene used (0: all)
    free_weight: float = 1.0          # draw collision-free configurations this many times as often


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
                          model.config.flag_noise, model.config.pad_noise, gen, robot=PANDA)
        eps = torch.randn((len(rows), model.config.latent_dim), generator=gen)
        h = model.image_feature(torch.from_numpy(grids[i:i + 1].astype(np.float32)))
        own.append(-model.log_prob(x, h, pose, eps).mean().item() / x.shape[1])
        empty.append(-model.log_prob(x, model.image_feature(blank), pose, eps).mean().item() / x.shape[1])
    model.train()
    return {"val_nll": float(np.mean(own)), "val_nll_blank_grid": float(np.mean(empty))}


class ConditionTask:
    """The conditioning's part of :func:`viik.training.loop.run_training`: one image set per
    step, its grid, and ``batch`` configurations of its scene (free ones ``free_weight`` times
    as likely)."""

    def __init__(self, cfg: FinetuneConfig, data, grids: np.ndarray, train_sets: np.ndarray, val_sets: np.ndarray,
                 model_config: ModelConfig) -> None:
        self.cfg, self.data, self.grids, self.config = cfg, data, grids, model_config
        self.train_sets, self.val_sets = train_sets, val_sets
        self.rows_of = {int(s): np.flatnonzero(data.label_scene == s) for s in np.unique(data.label_scene)}
        # Tilting the training distribution towards this scene's free configurations makes the
        # flow's proposals themselves avoid its obstacles (the flags keep saying which collide).
        free = ~(data.self_flag | data.env_flag)
        self.p_of = {s: np.where(free[r], cfg.free_weight, 1.0) / np.where(free[r], cfg.free_weight, 1.0).sum()
                     for s, r in self.rows_of.items()}

    def batch(self, rng: np.random.Generator, gen: torch.Generator, shard: Shard):
        data = self.data
        i = int(rng.choice(self.train_sets))
        scene = int(data.image_scene[i])
        rows = rng.choice(self.rows_of[scene], self.cfg.batch, p=self.p_of[scene])
        q, pose = torch.from_numpy(data.q[rows]), torch.from_numpy(data.pose[rows])
        x = build_targets(q, torch.from_numpy(data.self_flag[rows]), torch.from_numpy(data.env_flag[rows]),
                          self.config.flag_noise, self.config.pad_noise, gen, robot=PANDA)
        eps = torch.randn((len(rows), self.config.latent_dim), generator=gen)
        grid = torch.from_numpy(self.grids[i:i + 1].astype(np.float32))
        return grid, shard.take(x), shard.take(pose), shard.take(eps)

    def loss(self, model: VisionFlow, batch) -> torch.Tensor:
        grid, x, pose, eps = batch
        return -model.log_prob(x, model.image_feature(grid), pose, eps).mean() / x.shape[1]

    def validate(self, model: VisionFlow, step: int) -> dict:
        # The same noise at every validation: the figures differ by the model alone.
        gen = torch.Generator().manual_seed(self.cfg.seed * 31)
        return _validate(model, self.data, self.grids, self.val_sets, gen)

    def checkpoint_extra(self) -> dict:
        data = self.data
        return {"rig": DEFAULT_RIG.to_json(),
                "dataset": {"path": self.cfg.data, "scenes": len(data.scenes), "image_sets": int(len(data.images)),
                            "configurations": int(len(data.q))}}


def condition_on_field(cfg: FinetuneConfig, log=print) -> dict:
    """Fine-tune (or resume) into ``cfg.out``/checkpoint.pt, a checkpoint :mod:`viik.training.train` can load."""
    shard = start_distributed(cfg.device)
    say = log if shard.rank == 0 else (lambda *_: None)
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
    wanted = np.concatenate([train_sets, val_sets])
    if shard.rank == 0:                 # one process computes the grids; the others read them
        grids = _grids(Path(cfg.field_checkpoint), data, out / "grids.npy", log, wanted)
    if shard.world > 1:
        torch.distributed.barrier()
    if shard.rank != 0:
        grids = np.asarray(np.load(out / "grids.npy", mmap_mode="r"))
    if ckpt_path.exists():
        model, ckpt = load_checkpoint(ckpt_path)
        say(f"resuming {ckpt_path} at step {ckpt['step']}")
    else:
        model, base = _warm_start(Path(cfg.flow_checkpoint))
        ckpt = {"step": 0, "wall_seconds": 0.0, "optimiser": None,
                "history": [{"warm_start_from": str(cfg.flow_checkpoint), "base_steps": base.get("step"),
                             "base_pathway": base.get("model_config", {}).get("pathway")}]}
    task = ConditionTask(cfg, data, grids, train_sets, val_sets, model.config)
    if ckpt["step"] == 0 and shard.rank == 0:
        ckpt["history"].append({"step": 0, **task.validate(model, 0)})
        say(json.dumps(ckpt["history"][-1]))
    return run_training(cfg, task, model, ckpt_path, ckpt, log, shard)
