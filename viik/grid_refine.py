"""The grid refiner: a small 3D U-Net that corrects the scene field's distance grid.

The scene field (:mod:`viik.scene_field`) predicts each point's distance from the pixels it
projects to, one point at a time. Near obstacle surfaces, where a link sphere's score is
decided, its error is what limits image-only collision checking (about 18 mm mean absolute
error within 6 cm of a surface, against 2 mm for the exact distance sampled on the same
5 cm grid). A convolutional network over the whole grid sees the predicted shape around
each node and can learn what a workcell's distance field looks like (flat faces, a unit
gradient away from them, the table's plane):

    d_ref = clip( d + s U([d / T, x, y, z]), -T, T )

with d the field's grid, T its truncation, (x, y, z) the nodes' normalised coordinates
(the cameras are fixed, so the field's errors depend on where a node is), s = 0.05 m and U
a U-Net (Ronneberger et al., 2015) with two down-sampling stages. Supervision is the exact
truncated signed distance on the grid's nodes (:mod:`viik.sdf`) with the field's weighted
L1, w = 1 + 3 [ |d| < 0.1 m ]. The field stays frozen: training needs only its grids,
computed once per image set (:func:`build_refine_data`), and random crops of them, to which
smooth noise is added (the field is better on the workcells it learnt from than on new ones).

The flow keeps reading the field's own grid (it was conditioned on it); only the scores
use the refined one. Both come out of ``encoder.onnx`` (:mod:`viik.export.onnx_export`).

Example:
    >>> refiner = GridRefiner(GridRefinerConfig(width=4))
    >>> grid = torch.full((1, 43, 43, 31), 0.15)
    >>> refiner(grid).shape
    torch.Size([1, 43, 43, 31])
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from viik.files import atomic_write
from viik.grid import GridSpec, grid_points
from viik.schedule import warmup_cosine

__all__ = ["GridRefinerConfig", "GridRefiner", "build_refine_data", "load_refine_data", "RefineData",
           "RefineTrainConfig", "train_grid_refiner", "load_refiner_checkpoint", "refine_validation"]

#: Scale of the residual (metres): the network's output of order one is a few centimetres.
RESIDUAL_SCALE = 0.05


@dataclass(frozen=True)
class GridRefinerConfig:
    width: int = 16               # channels at full resolution (then 2x and 3x)
    truncation: float = 0.15      # the field's, metres

    def to_dict(self) -> dict:
        return asdict(self)


def _conv(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(c_in, c_out, 3, stride=stride, padding=1),
                         nn.GroupNorm(max(1, c_out // 8), c_out), nn.SiLU())


class GridRefiner(nn.Module):
    """(S, X, Y, Z) predicted distances (metres) -> (S, X, Y, Z) refined distances.

    The grid is padded (edge values) to a multiple of 4 on every axis for the two
    down-sampling stages and cropped back; the node coordinates are normalised over the
    padded grid, so a crop used in training must pass its own coordinates (``coords``).
    """

    def __init__(self, config: GridRefinerConfig = GridRefinerConfig()) -> None:
        super().__init__()
        self.config = config
        w = config.width
        self.enc1 = nn.Sequential(_conv(4, w), _conv(w, w))
        self.enc2 = nn.Sequential(_conv(w, 2 * w, stride=2), _conv(2 * w, 2 * w))
        self.enc3 = nn.Sequential(_conv(2 * w, 3 * w, stride=2), _conv(3 * w, 3 * w))
        self.up3 = nn.ConvTranspose3d(3 * w, 2 * w, 2, stride=2)
        self.dec2 = _conv(4 * w, 2 * w)
        self.up2 = nn.ConvTranspose3d(2 * w, w, 2, stride=2)
        self.dec1 = _conv(2 * w, w)
        self.head = nn.Conv3d(w, 1, 1)
        nn.init.zeros_(self.head.weight)     # starts as the identity: d_ref = d
        nn.init.zeros_(self.head.bias)

    @staticmethod
    def coordinates(shape: tuple[int, int, int]) -> torch.Tensor:
        """(3, X, Y, Z) node coordinates in [-1, 1] of a grid of ``shape``."""
        axes = [torch.linspace(-1.0, 1.0, n) for n in shape]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"))

    def residual(self, grid: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """U's output (S, X, Y, Z) on grids whose sides are multiples of 4, coords (3, X, Y, Z)."""
        # Broadcast rather than expand(len(grid)): the ONNX graph keeps a dynamic batch.
        x = torch.cat([grid[:, None] / self.config.truncation, torch.zeros_like(grid)[:, None] + coords[None]], 1)
        e1 = self.enc1(x)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(torch.cat([self.up3(e3), e2], 1))
        d1 = self.dec1(torch.cat([self.up2(d2), e1], 1))
        return self.head(d1)[:, 0]

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        s, nx, ny, nz = grid.shape
        pad = [(-n) % 4 for n in (nx, ny, nz)]
        # F.pad's order is last axis first; replicate needs (N, C, ...) input.
        padded = nn.functional.pad(grid[:, None], (0, pad[2], 0, pad[1], 0, pad[0]), mode="replicate")[:, 0]
        coords = self.coordinates(tuple(padded.shape[1:])).to(grid)
        out = padded + RESIDUAL_SCALE * self.residual(padded, coords)
        T = self.config.truncation
        return out[:, :nx, :ny, :nz].clamp(-T, T)


# -- data -------------------------------------------------------------------------------

@dataclass
class RefineData:
    """The field's grids (I, X, Y, Z) per image set and the exact ones (N, X, Y, Z) per scene, float16."""

    predicted: np.ndarray
    exact: np.ndarray
    image_scene: np.ndarray       # (I,) index into ``exact`` and ``scenes``
    scenes: list[str]             # scene JSON
    spec: GridSpec


def build_refine_data(field_data: Path, field_checkpoint: Path, out: Path, spec: GridSpec, threads: int = 2,
                      log=print) -> int:
    """Write ``out/grids-<k>.npz`` for every shard of a scene-field dataset: the frozen field's
    grid of each image set and each scene's exact truncated distance on the same nodes.
    Resumable: finished shards are skipped. Returns the number of shards written."""
    from viik.scenes import Scene
    from viik.sdf import scene_distance
    from viik.train_field import load_field_checkpoint

    torch.set_num_threads(threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    field_model, nodes, written = None, grid_points(spec), 0
    for shard in sorted(Path(field_data).glob("shard-*.npz")):
        target = out / shard.name.replace("shard-", "grids-")
        if target.exists():
            continue
        if field_model is None:       # loaded only when a shard is left to do
            field_model = load_field_checkpoint(field_checkpoint)[0].eval()
        T = field_model.config.truncation
        t0 = time.time()
        with np.load(shard) as z:
            images, image_scene, scenes = z["images"], z["image_scene"], z["scenes"].tolist()
        with torch.no_grad():
            predicted = np.concatenate([field_model.grid(torch.from_numpy(images[i:i + 2]), spec).numpy()
                                        for i in range(0, len(images), 2)])
        exact = np.stack([np.clip(scene_distance(Scene.model_validate_json(s), nodes), -T, T).reshape(spec.shape)
                          for s in scenes])
        arrays = {"predicted": predicted.astype(np.float16), "exact": exact.astype(np.float16),
                  "image_scene": image_scene, "scenes": np.array(scenes), "spec": json.dumps(spec.to_json())}
        atomic_write(target, lambda tmp, a=arrays: np.savez(tmp, **a), suffix=".tmp.npz")
        written += 1
        log(f"{target.name}: {len(images)} image sets, {len(scenes)} scenes, {time.time() - t0:.1f} s")
    return written


def load_refine_data(root: Path) -> RefineData:
    """Every ``grids-*.npz`` under ``root``, in shard order."""
    paths = sorted(Path(root).glob("grids-*.npz"))
    if not paths:
        raise FileNotFoundError(f"{root}: no grids-*.npz; run `viik field refine-data` first")
    predicted, exact, image_scene, scenes, spec = [], [], [], [], None
    for path in paths:
        with np.load(path) as z:
            predicted.append(z["predicted"])
            exact.append(z["exact"])
            image_scene.append(z["image_scene"] + len(scenes))
            scenes.extend(z["scenes"].tolist())
            spec = GridSpec.from_json(json.loads(str(z["spec"])))
    return RefineData(np.concatenate(predicted), np.concatenate(exact), np.concatenate(image_scene), scenes, spec)


def _split(data: RefineData, val_scenes: int) -> tuple[np.ndarray, np.ndarray]:
    # The same held-out workcells as the field's (viik.train_field.split_image_sets).
    workcells = [i for i, s in enumerate(data.scenes) if '"name":"workcell-' in s]
    val = set(workcells[-val_scenes:]) if val_scenes else set()
    is_val = np.array([s in val for s in data.image_scene])
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


# -- training ---------------------------------------------------------------------------

@dataclass
class RefineTrainConfig:
    data: str
    out: str
    minutes: float = 60.0
    total_steps: int = 12_000
    batch: int = 4
    crop: tuple[int, int, int] = (32, 32, 32)
    lr: float = 2e-3
    min_lr: float = 5e-5
    weight_decay: float = 1e-4
    warmup_steps: int = 200
    seed: int = 0
    threads: int = 2
    validate_every: int = 1000
    val_scenes: int = 40
    checkpoint_minutes: float = 3.0
    input_noise: float = 0.01     # largest std (m) of the smooth noise added to the input grids
    model: dict = field(default_factory=dict)


def _smooth_noise(shape: tuple[int, ...], largest: float, gen: torch.Generator) -> torch.Tensor:
    """Noise (S, X, Y, Z) varying over about 20 cm, std uniform in [0, ``largest``] per grid.

    Why: the field's grids of its own training workcells are better than those of new ones
    (it learnt their points), so the refiner also sees grids made worse, as new ones are."""
    s, *side = shape
    coarse = torch.randn((s, 1, *[max(2, n // 4) for n in side]), generator=gen)
    std = largest * torch.rand((s, 1, 1, 1, 1), generator=gen)
    return (std * nn.functional.interpolate(coarse, size=side, mode="trilinear", align_corners=True))[:, 0]


def load_refiner_checkpoint(path: Path) -> tuple[GridRefiner, dict]:
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=False)
    model = GridRefiner(GridRefinerConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    return model, ckpt


def _weighted_l1(pred: torch.Tensor, exact: torch.Tensor) -> torch.Tensor:
    weight = 1 + 3 * (exact.abs() < 0.1).float()
    return (weight * (pred - exact).abs()).mean()


@torch.no_grad()
def refine_validation(model: GridRefiner, data: RefineData, sets: np.ndarray) -> dict:
    """Mean absolute error (mm) of the field's grid and of the refined one against the exact
    grid, over all nodes and over the nodes within 6 cm of a surface (outside it)."""
    model.eval()
    sums = np.zeros(4)
    counts = np.zeros(2)
    for i in range(0, len(sets), 4):
        idx = sets[i:i + 4]
        predicted = torch.from_numpy(data.predicted[idx].astype(np.float32))
        exact = torch.from_numpy(data.exact[data.image_scene[idx]].astype(np.float32))
        refined = model(predicted)
        near = (exact > 0) & (exact < 0.06)
        for k, grid in enumerate((predicted, refined)):
            err = (grid - exact).abs()
            sums[2 * k] += float(err.sum())
            sums[2 * k + 1] += float(err[near].sum())
        counts += [exact.numel(), int(near.sum())]
    model.train()
    return {"field_mae_mm": 1000 * sums[0] / counts[0], "field_near_mae_mm": 1000 * sums[1] / counts[1],
            "refined_mae_mm": 1000 * sums[2] / counts[0], "refined_near_mae_mm": 1000 * sums[3] / counts[1]}


def train_grid_refiner(cfg: RefineTrainConfig, log=print) -> dict:
    """Train (or resume) the refiner into ``cfg.out/refiner-checkpoint.pt``; returns the summary."""
    from viik.train import save_checkpoint

    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "refiner-checkpoint.pt"
    data = load_refine_data(Path(cfg.data))
    train_sets, val_sets = _split(data, cfg.val_scenes)
    log(f"{len(data.predicted)} grids ({len(train_sets)} train, {len(val_sets)} validation)")
    if ckpt_path.exists():
        model, ckpt = load_refiner_checkpoint(ckpt_path)
        step, wall, history = ckpt["step"], ckpt["wall_seconds"], ckpt["history"]
        log(f"resuming {ckpt_path} at step {step} ({wall / 60:.1f} min trained)")
    else:
        torch.manual_seed(cfg.seed)
        model, ckpt, step, wall, history = GridRefiner(GridRefinerConfig(**cfg.model)), None, 0, 0.0, []
    optimiser = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng([cfg.seed, step])
    gen = torch.Generator().manual_seed(cfg.seed * 7919 + step)
    if ckpt is not None:
        optimiser.load_state_dict(ckpt["optimiser"])
        rng.bit_generator.state = ckpt["rng"]["numpy"]
        gen.set_state(ckpt["rng"]["torch"])
    log(f"grid refiner: {sum(p.numel() for p in model.parameters()) / 1e6:.3f} M parameters")

    def checkpoint() -> None:
        save_checkpoint(ckpt_path, {"model": model.state_dict(), "optimiser": optimiser.state_dict(), "step": step,
                                    "wall_seconds": wall, "model_config": model.config.to_dict(),
                                    "train_config": asdict(cfg), "history": history,
                                    "rng": {"numpy": rng.bit_generator.state, "torch": gen.get_state()}})

    # Crops of the padded grid: coordinates are those of the full padded grid, cut the same way.
    shape = data.predicted.shape[1:]
    padded_shape = tuple(n + (-n) % 4 for n in shape)
    coords_full = GridRefiner.coordinates(padded_shape)
    crop = tuple(min(c, n) for c, n in zip(cfg.crop, padded_shape))
    deadline = time.time() + cfg.minutes * 60
    last_ckpt, t_prev, ema = time.time(), time.time(), None
    model.train()
    while step < cfg.total_steps and time.time() < deadline:
        sets = rng.choice(train_sets, cfg.batch, replace=False)
        pred = torch.from_numpy(data.predicted[sets].astype(np.float32))
        exact = torch.from_numpy(data.exact[data.image_scene[sets]].astype(np.float32))
        pad = [(0, p - n) for p, n in zip(padded_shape, shape)]
        pred = torch.from_numpy(np.pad(pred.numpy(), [(0, 0), *pad], mode="edge"))
        exact = torch.from_numpy(np.pad(exact.numpy(), [(0, 0), *pad], mode="edge"))
        o = [int(rng.integers(0, p - c + 1)) for p, c in zip(padded_shape, crop)]
        window = tuple(slice(a, a + c) for a, c in zip(o, crop))
        pred, exact = pred[(slice(None), *window)], exact[(slice(None), *window)]
        coords = coords_full[(slice(None), *window)]
        if cfg.input_noise > 0:
            pred = pred + _smooth_noise(pred.shape, cfg.input_noise, gen)
        for group in optimiser.param_groups:
            group["lr"] = warmup_cosine(step, cfg.lr, cfg.min_lr, cfg.warmup_steps, cfg.total_steps)
        refined = (pred + RESIDUAL_SCALE * model.residual(pred, coords)).clamp(-model.config.truncation,
                                                                              model.config.truncation)
        loss = _weighted_l1(refined, exact)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        step += 1
        now = time.time()
        wall += now - t_prev
        t_prev = now
        ema = loss.item() if ema is None else 0.98 * ema + 0.02 * loss.item()
        if step % 100 == 0:
            log(json.dumps({"step": step, "loss_mm": round(1000 * ema, 2), "wall_min": round(wall / 60, 2)}))
        if step % cfg.validate_every == 0 and len(val_sets):
            metrics = {"step": step, "wall_min": round(wall / 60, 2), "train_loss_mm": 1000 * ema,
                       **refine_validation(model, data, val_sets)}
            history.append(metrics)
            log(json.dumps(metrics))
        if now - last_ckpt > cfg.checkpoint_minutes * 60:
            checkpoint()
            last_ckpt = now
    checkpoint()
    summary = {"step": step, "wall_minutes": wall / 60, "last": history[-1] if history else None}
    log(json.dumps(summary))
    return summary
