"""The one training loop: the flow, the scene field and the conditioning each configure it.

A trainer supplies a :class:`Task` (how to draw one step's batch, its loss, a validation and
what else its checkpoint holds) and a model; the loop does the rest, the same way for all:

* **schedule**: AdamW, linear warm-up then cosine decay (:mod:`viik.training.schedule`) over
  ``total_steps``, times ``lr_scale`` (halved by the NaN policy);
* **NaN policy**: a step whose loss or gradient norm is not finite is skipped; after
  ``nan_patience`` in a row the last checkpoint is reloaded at half the learning rate;
* **clipping**: the gradient norm to ``clip`` (Pascanu et al., 2013);
* **checkpoints**: model, optimiser, step, wall time, RNG states, history, written atomically
  every ``checkpoint_minutes`` and at the end, so a killed run resumes at its last one with
  the same random stream; optionally a snapshot at every validation;
* **time box**: stops after ``minutes`` of wall time or at ``total_steps``;
* **distributed data parallel** (torch's DDP, Li et al., VLDB 2020): under ``torchrun`` with
  N processes every process draws the same global batch from the same random stream and
  computes the loss of its 1/N of it; DDP averages the gradients, so a step is the
  single-process step on the whole batch (equal parts: the mean of the means is the
  mean). Process 0 validates, logs and writes checkpoints; stopping, checkpointing and
  skipping a step are decided together, so no process waits for another forever. ``gloo``
  on CPUs, ``nccl`` on GPUs.

Example:
    >>> Shard(rank=1, world=2).take(torch.arange(6)).tolist()
    [3, 4, 5]
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.distributed as dist

from viik.files import atomic_write
from viik.training.schedule import warmup_cosine

__all__ = ["LoopConfig", "Task", "Shard", "run_training", "start_distributed", "save_checkpoint"]


@dataclass(kw_only=True)
class LoopConfig:
    """What every trainer's configuration holds (each subclass adds its own and may change a
    default)."""

    out: str
    minutes: float = 60.0
    total_steps: int = 10_000
    lr: float = 5e-4
    min_lr: float = 1e-5
    weight_decay: float = 1e-5
    warmup_steps: int = 500
    clip: float = 1.0
    seed: int = 0
    #: torch threads of each process (with N processes on one machine: cores / N)
    threads: int = 2
    device: str = "cpu"
    validate_every: int = 1000
    checkpoint_minutes: float = 3.0
    log_every: int = 100
    #: non-finite steps in a row after which the last checkpoint is reloaded at half the rate
    nan_patience: int = 5
    #: also keep the checkpoint of every validation as <checkpoint>-<step>.pt
    keep_snapshots: bool = False


@dataclass(frozen=True)
class Shard:
    """This process's part of a global batch: rows ``[rank k, (rank + 1) k)`` of ``N k``."""

    rank: int = 0
    world: int = 1

    def take(self, x: torch.Tensor) -> torch.Tensor:
        n = len(x)
        if n % self.world:
            raise ValueError(f"a global batch of {n} does not split into {self.world} equal parts")
        k = n // self.world
        return x[self.rank * k:(self.rank + 1) * k]


class Task(Protocol):
    """One trainer's part of the loop."""

    def batch(self, rng: np.random.Generator, gen: torch.Generator, shard: Shard) -> Any:
        """Draw the step's global batch from ``rng``/``gen`` (the same in every process) and
        return this process's part of it."""

    def loss(self, model: torch.nn.Module, batch: Any) -> torch.Tensor:
        """The mean loss of ``batch`` (a scalar with a gradient)."""

    def validate(self, model: torch.nn.Module, step: int) -> dict:
        """Held-out metrics (process 0 only: it must not draw from the shared random stream)."""

    def checkpoint_extra(self) -> dict:
        """What the checkpoint holds beyond the loop's own entries."""


def save_checkpoint(path: Path, payload: dict) -> None:
    """torch.save through a temporary file and a rename: a killed run never leaves half a checkpoint."""
    atomic_write(path, lambda tmp: torch.save(payload, tmp))


def start_distributed(device: str = "cpu") -> Shard:
    """Join the process group ``torchrun`` describes (``WORLD_SIZE`` > 1) and return this
    process's :class:`Shard`; one process alone: ``Shard(0, 1)``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Shard()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return Shard(dist.get_rank(), dist.get_world_size())


def _device(cfg: LoopConfig) -> str:
    # one GPU per process under torchrun
    if cfg.device == "cuda" and "LOCAL_RANK" in os.environ:
        return f"cuda:{int(os.environ['LOCAL_RANK'])}"
    return cfg.device


class _LossModule(torch.nn.Module):
    """``forward(batch) = task.loss(model, batch)``: DDP needs the step to go through one
    module's forward, and the flow's loss is not its model's forward."""

    def __init__(self, model: torch.nn.Module, task: Task) -> None:
        super().__init__()
        self.model, self.task = model, task

    def forward(self, batch):
        return self.task.loss(self.model, batch)


def _agree(flags: list[float], shard: Shard) -> list[float]:
    """The largest of each flag over all processes (one small all-reduce)."""
    if shard.world == 1:
        return flags
    t = torch.tensor(flags, dtype=torch.float64)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return t.tolist()


def _mean(value: float, shard: Shard) -> float:
    if shard.world == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t) / shard.world


def run_training(cfg: LoopConfig, task: Task, model: torch.nn.Module, ckpt_path: Path,
                 resumed: dict | None = None, log: Callable[[str], None] = print,
                 shard: Shard | None = None) -> dict:
    """Train ``model`` on ``task`` from ``resumed`` (a checkpoint this loop wrote, or a dict
    of its ``step``, ``wall_seconds`` and ``history`` only) or from step 0, writing
    ``ckpt_path``; returns ``{"step", "wall_minutes", "last"}`` (the last validation)."""
    shard = shard or start_distributed(cfg.device)
    lead = shard.rank == 0
    say = log if lead else (lambda *_: None)
    torch.set_num_threads(cfg.threads)
    device = _device(cfg)
    model.to(device)
    step = int(resumed["step"]) if resumed else 0
    wall = float(resumed["wall_seconds"]) if resumed else 0.0
    history = list(resumed.get("history", [])) if resumed else []
    lr_scale = float(resumed.get("lr_scale", 1.0)) if resumed else 1.0
    optimiser = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng([cfg.seed, step])
    gen = torch.Generator().manual_seed(cfg.seed * 7919 + step)
    if resumed:
        # a run's first checkpoint-to-be may carry only history (the conditioning's warm start)
        if resumed.get("optimiser") is not None:
            optimiser.load_state_dict(resumed["optimiser"])
        if "rng" in resumed:
            rng.bit_generator.state = resumed["rng"]["numpy"]
            gen.set_state(resumed["rng"]["torch"])
    trained: torch.nn.Module = _LossModule(model, task)
    if shard.world > 1:
        trained = torch.nn.parallel.DistributedDataParallel(
            trained, device_ids=[int(device.split(":")[1])] if device.startswith("cuda:") else None)

    def checkpoint(path: Path = ckpt_path) -> None:
        if lead:
            save_checkpoint(path, {
                "model": model.state_dict(), "optimiser": optimiser.state_dict(), "step": step,
                "wall_seconds": wall, "model_config": model.config.to_dict(), "train_config": asdict(cfg),
                "history": history, "lr_scale": lr_scale,
                "rng": {"numpy": rng.bit_generator.state, "torch": gen.get_state()},
                "processes": shard.world, **task.checkpoint_extra()})

    def lr(at: int) -> float:
        return warmup_cosine(at, cfg.lr, cfg.min_lr, cfg.warmup_steps, cfg.total_steps) * lr_scale

    deadline = time.time() + cfg.minutes * 60
    last_ckpt = t_prev = time.time()
    bad, ema = 0, None
    model.train()
    while True:
        now = time.time()
        stop, due = _agree([float(step >= cfg.total_steps or (lead and now > deadline)),
                            float(lead and now - last_ckpt > cfg.checkpoint_minutes * 60)], shard)
        if stop:
            break
        if due:
            checkpoint()
            last_ckpt = now
        batch = task.batch(rng, gen, shard)
        for group in optimiser.param_groups:
            group["lr"] = lr(step)
        loss = trained(batch)
        optimiser.zero_grad(set_to_none=True)
        (nonfinite,) = _agree([float(not torch.isfinite(loss))], shard)
        if nonfinite:
            bad += 1
            if bad >= cfg.nan_patience and ckpt_path.exists():
                last = torch.load(ckpt_path, map_location=device, weights_only=False)
                model.load_state_dict(last["model"])
                optimiser.load_state_dict(last["optimiser"])
                lr_scale *= 0.5
                say(f"step {step}: {bad} non-finite losses in a row; reloaded the checkpoint, lr scale {lr_scale}")
                bad = 0
            continue
        bad = 0
        loss.backward()
        # DDP has averaged the gradients: every process sees the same norm and decides alike.
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
        if not torch.isfinite(grad_norm):
            optimiser.zero_grad(set_to_none=True)
            continue
        optimiser.step()
        step += 1
        now = time.time()
        wall += now - t_prev
        t_prev = now
        value = _mean(loss.item(), shard)       # the global batch's loss, as one process would see it
        ema = value if ema is None else 0.98 * ema + 0.02 * value
        if step % cfg.log_every == 0:
            say(json.dumps({"step": step, "loss": value, "loss_ema": round(ema, 6), "lr": lr(step),
                            "wall_min": round(wall / 60, 2)}))
        if step % cfg.validate_every == 0 and lead:
            metrics = {"step": step, "wall_min": round(wall / 60, 2), "train_loss": ema,
                       **task.validate(model, step)}
            model.to(device).train()
            history.append(metrics)
            say(json.dumps(metrics))
            if cfg.keep_snapshots:
                checkpoint(ckpt_path.with_name(f"{ckpt_path.stem}-{step}{ckpt_path.suffix}"))
    checkpoint()
    if shard.world > 1:
        dist.barrier()
    summary = {"step": step, "wall_minutes": wall / 60, "last": history[-1] if history else None}
    say(json.dumps(summary))
    return summary
