"""Training of the scene field by direct supervision, resumable and time-boxed.

Each step draws ``sets`` image sets and ``points`` of each one's query points
(:mod:`viik.training.field_data`) and minimises a weighted quantile (pinball) error of the truncated
distance (Koenker & Bassett 1978),

    L = mean_i w_i 2 rho_tau( clip(d(X_i), -T, T) - d_hat(X_i) ),   rho_tau(r) = r (tau - [r < 0]),
    w_i = 1 + 3 [ |d(X_i)| < 0.1 m ]

(the band where a link sphere's radius plus margin decides collision counts more).

Every image set carries its own rig (:mod:`viik.training.field_data`). Each step the network is given
that rig as a user's calibration would give it: every camera pose perturbed by up to
``calibration_m`` / ``calibration_deg`` (the images stay rendered from the true pose), views
of rigs with three or more dropped at random (down to two), and every view's colours
through a random white balance and tone curve (:func:`colour_jitter`). At the
default tau = 0.5 this is the weighted L1 error, and the field predicts the median distance
given the images; at tau < 0.5 it predicts a lower quantile, so that where the images leave
an obstacle's place uncertain (seen by one view only, or against a background of its own
colour) the field says "near" rather than the median's "probably not here", while where they
determine it the quantile and the median agree. The loop, its schedule, checkpoints and
processes are :mod:`viik.training.loop`'s. Validation (held-out workcells: the margin's calibration workcells where
the dataset has them, else the last ``val_scenes`` of its randomised ones) reports the L1
error, occupancy IoU and, on the grid the service would compute, the ROC-AUC of the sphere
score for the scenes' FCL-labelled configurations.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from viik.robot import PANDA
from viik.training.field_data import CALIBRATION_SEEDS, FIELD_BOX, FieldData, load_field_data
from viik.training.loop import LoopConfig, Shard, run_training, start_distributed
from viik.vision.photometric import PHOTOMETRIC
from viik.vision.scene_field import GridSpec, SceneField, SceneFieldConfig, warm_start

__all__ = ["FieldTrainConfig", "train_field", "pinball", "colour_jitter", "given_calibration", "true_rig",
           "load_field_checkpoint", "workcell_seeds", "seed_ranges", "GRID_STEP"]

#: Grid spacing of the service's distance grid (metres).
GRID_STEP = 0.05


@dataclass(kw_only=True)
class FieldTrainConfig(LoopConfig):
    data: str
    total_steps: int = 12_000
    #: image sets per step (the global batch: with N processes, each takes sets / N)
    sets: int = 4
    points: int = 2048
    lr: float = 1.5e-3
    min_lr: float = 3e-5
    weight_decay: float = 1e-4
    warmup_steps: int = 300
    val_scenes: int = 40
    model: dict = field(default_factory=dict)
    #: tau of the pinball loss (module docstring): 0.5 the median (weighted L1), lower is conservative.
    quantile: float = 0.5
    #: calibration error given to the network: each camera moved and turned by up to this much
    calibration_m: float = 0.02
    calibration_deg: float = 1.0
    #: chance that a rig of three or more views loses some (never below two)
    view_dropout: float = 0.3
    #: a field checkpoint whose image trunk a fresh run starts from (the fusion starts anew)
    init_from: str | None = None

    def __post_init__(self) -> None:
        # refused here, before a run loads its dataset, rather than at its first step
        _check_quantile(self.quantile)


def _check_quantile(tau: float) -> None:
    if not 0.0 < tau < 1.0:
        raise ValueError(f"quantile {tau}: must be in (0, 1)")


def pinball(residual: torch.Tensor, tau: float) -> torch.Tensor:
    """2 rho_tau(r) = 2 r (tau - [r < 0]) of residuals r = target - prediction (the module
    docstring's loss, before weighting); |r| at tau = 0.5.

    Example:
        >>> [round(x, 6) for x in pinball(torch.tensor([0.02, -0.02]), 0.25).tolist()]
        [0.01, 0.03]
        >>> bool(torch.equal(pinball(torch.tensor([0.3, -0.1]), 0.5), torch.tensor([0.3, 0.1])))
        True
    """
    _check_quantile(tau)
    return 2 * residual * (tau - (residual < 0).to(residual.dtype))


def load_field_checkpoint(path: Path) -> tuple[SceneField, dict]:
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=False)
    model = SceneField(SceneFieldConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    return model, ckpt


def _uniform_log(low: float, high: float, shape: tuple, gen: torch.Generator) -> torch.Tensor:
    return torch.exp(np.log(low) + (np.log(high) - np.log(low)) * torch.rand(shape, generator=gen))


def colour_jitter(images: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """(S, V, 3, H, W) uint8 -> float in [0, 255]: per view a gain per channel and a gamma,
    drawn log-uniformly in :data:`viik.vision.photometric.PHOTOMETRIC`'s ranges, and an exposure offset,
    ``255 (g_c I / 255)^gamma + o``."""
    s, v = images.shape[:2]
    gain = _uniform_log(*PHOTOMETRIC.gain, (s, v, 3, 1, 1), gen)
    gamma = _uniform_log(*PHOTOMETRIC.gamma, (s, v, 1, 1, 1), gen)
    offset = 10 * (2 * torch.rand((s, v, 1, 1, 1), generator=gen) - 1)
    x = (images.float() / 255 * gain).clamp(0, 1) ** gamma
    return (255 * x + offset).clamp(0, 255)


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) rotation (Rodrigues)."""
    angle = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    k = axis_angle / np.maximum(angle, 1e-12)
    K = np.zeros(axis_angle.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    a = angle[..., None]
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def given_calibration(extrinsics: np.ndarray, rng: np.random.Generator, position_m: float,
                      rotation_deg: float) -> np.ndarray:
    """``T_camera_base`` (..., 4, 4) float32 as a calibration would give it: every camera of the
    true ``T_base_camera`` (..., 4, 4) moved by up to ``position_m`` and turned by up to
    ``rotation_deg`` (directions uniform, magnitudes uniform in the range)."""
    shape = extrinsics.shape[:-2]
    step = rng.normal(size=shape + (3,))
    step *= (position_m * rng.uniform(size=shape + (1,))) / np.linalg.norm(step, axis=-1, keepdims=True)
    axis = rng.normal(size=shape + (3,))
    axis *= np.radians(rotation_deg) * rng.uniform(size=shape + (1,)) / np.linalg.norm(axis, axis=-1, keepdims=True)
    T = extrinsics.astype(np.float64).copy()
    T[..., :3, :3] = _rotation(axis) @ T[..., :3, :3]
    T[..., :3, 3] += step
    return np.linalg.inv(T).astype(np.float32)


def _view_mask(n_views: np.ndarray, rng: np.random.Generator, dropout: float, max_views: int) -> np.ndarray:
    """(S, V) float32: the views of each set that the step uses (some dropped, never below two)."""
    mask = np.zeros((len(n_views), max_views), np.float32)
    for i, n in enumerate(n_views):
        keep = np.arange(n)
        if n > 2 and rng.random() < dropout:
            keep = rng.choice(n, int(rng.integers(2, n)), replace=False)
        mask[i, keep] = 1
    return mask


def workcell_seeds(data: FieldData, sets: np.ndarray) -> list[int]:
    """The generator seeds (``generate_workcell(seed)``) of the randomised workcells that these
    image sets show, sorted; built-in scenes have none."""
    names = {json.loads(data.scenes[int(s)])["name"] for s in np.unique(data.image_scene[sets])}
    return sorted(int(n.removeprefix("workcell-")) for n in names if n.startswith("workcell-"))


def seed_ranges(seeds) -> list[list[int]]:
    """Sorted integers as half-open ``[start, stop)`` runs, the model card's compact form.

    >>> seed_ranges([0, 1, 2, 5, 7, 8])
    [[0, 3], [5, 6], [7, 9]]
    """
    runs: list[list[int]] = []
    for seed in sorted(set(seeds)):
        if runs and runs[-1][1] == seed:
            runs[-1][1] += 1
        else:
            runs.append([seed, seed + 1])
    return runs


def split_image_sets(data: FieldData, val_scenes: int) -> tuple[np.ndarray, np.ndarray]:
    """(training, validation) image-set indices of ``data``: validation holds every image set of
    the calibration workcells (:data:`viik.training.field_data.CALIBRATION_SEEDS`) where the dataset has
    them, else of its last ``val_scenes`` randomised workcells; none with ``val_scenes=0``.
    Training, ``viik field validate`` and fine-tuning hold out the same scenes, and a dataset
    larger than the calibration range (a later training stage) still never trains on it.

    In ``data/field-2000`` (workcells 0-1999) both rules hold out 1960-1999.
    """
    workcells = [i for i, s in enumerate(data.scenes) if '"name":"workcell-' in s]
    if not val_scenes:
        val: set[int] = set()
    else:
        calibration = {f"workcell-{seed}" for seed in CALIBRATION_SEEDS}
        val = {i for i in workcells if json.loads(data.scenes[i])["name"] in calibration}
        if not val:
            val = set(workcells[-val_scenes:])
    is_val = np.array([s in val for s in data.image_scene])
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def true_rig(data: FieldData, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Image set ``i``'s images (1, n, 3, H, W), intrinsics and exact ``T_camera_base``."""
    n = int(data.n_views[i])
    T = np.linalg.inv(data.extrinsics[i, :n].astype(np.float64)).astype(np.float32)
    return (torch.from_numpy(data.images[i:i + 1, :n]), torch.from_numpy(data.intrinsics[i:i + 1, :n]),
            torch.from_numpy(T[None]))


@torch.no_grad()
def validate(model: SceneField, data: FieldData, sets: np.ndarray, max_grids: int = 24) -> dict:
    """L1 (mm), IoU of d < 0 above the table, and the sphere-score AUC on the grid of up to
    ``max_grids`` image sets (spread over ``sets``) for their scenes' labelled configurations, over
    all of them and split by default and random rigs."""
    from viik.metrics import roc_auc
    from viik.vision.env_score import environment_scores

    model.eval()
    l1, inter, union = [], 0, 0
    for i in sets:
        images, K, T = true_rig(data, i)
        pts = torch.from_numpy(data.points[i:i + 1].astype(np.float32))
        d = torch.from_numpy(data.distance[i].astype(np.float32)).clamp(-model.config.truncation, model.config.truncation)
        pred = model(images, K, T, pts)[0][0]
        l1.append((pred - d).abs().mean().item())
        above = pts[0, :, 2] > 0.01
        inter += int(((pred < 0) & (d < 0) & above).sum())
        union += int((((pred < 0) | (d < 0)) & above).sum())
    spec = GridSpec.over_box(*FIELD_BOX, GRID_STEP)
    aucs: dict[str, list[float]] = {"default": [], "random": []}
    for i in sets[np.linspace(0, len(sets) - 1, min(max_grids, len(sets))).astype(int)]:
        scene = int(data.image_scene[i])
        grid = model.grid(*true_rig(data, i), spec)[0][0].numpy()
        rows = data.label_scene == scene
        scores = environment_scores(grid, spec, data.q[rows].astype(np.float64), robot=PANDA)
        aucs["default" if is_default_rig(data, i) else "random"].append(roc_auc(scores, data.env_flag[rows]))
    model.train()

    def mean(values: list[float]) -> float:
        return float(np.nanmean(values)) if values else float("nan")

    return {"val_l1_mm": 1000 * float(np.mean(l1)), "val_iou": inter / max(union, 1),
            "val_auc_uniform": mean(aucs["default"] + aucs["random"]), "val_auc_default_rig": mean(aucs["default"]),
            "val_auc_random_rigs": mean(aucs["random"])}


def is_default_rig(data: FieldData, i: int) -> bool:
    """Whether image set ``i`` was rendered from the default rig (its stored poses are that rig's)."""
    from viik.vision.rig import DEFAULT_RIG

    n = len(DEFAULT_RIG.views)
    return int(data.n_views[i]) == n and np.allclose(data.extrinsics[i, :n],
                                                     np.stack([v.extrinsics for v in DEFAULT_RIG.views]), atol=1e-5)


class FieldTask:
    """The scene field's part of :func:`viik.training.loop.run_training` (module docstring)."""

    def __init__(self, cfg: FieldTrainConfig, data: FieldData, train_sets: np.ndarray, val_sets: np.ndarray,
                 trained: list[int]) -> None:
        self.cfg, self.data, self.train_sets, self.val_sets, self.trained = cfg, data, train_sets, val_sets, trained

    def batch(self, rng: np.random.Generator, gen: torch.Generator, shard: Shard) -> tuple[torch.Tensor, ...]:
        cfg, data = self.cfg, self.data
        sets = rng.choice(self.train_sets, cfg.sets, replace=False)
        rows = rng.integers(0, data.points.shape[1], (cfg.sets, cfg.points))
        images = colour_jitter(torch.from_numpy(data.images[sets]), gen)
        K = torch.from_numpy(data.intrinsics[sets])
        T_cb = torch.from_numpy(given_calibration(data.extrinsics[sets], rng, cfg.calibration_m, cfg.calibration_deg))
        mask = torch.from_numpy(_view_mask(data.n_views[sets], rng, cfg.view_dropout, data.images.shape[1]))
        pts = torch.from_numpy(np.take_along_axis(data.points[sets], rows[..., None], 1).astype(np.float32))
        d = torch.from_numpy(np.take_along_axis(data.distance[sets], rows, 1).astype(np.float32))
        return tuple(shard.take(x) for x in (images, K, T_cb, mask, pts, d))

    def loss(self, model: SceneField, batch: tuple[torch.Tensor, ...]) -> torch.Tensor:
        device = next(model.parameters()).device
        images, K, T_cb, mask, pts, d = (x.to(device) for x in batch)
        pred = model(images, K, T_cb, pts, mask)[0]
        T = model.config.truncation
        weight = 1 + 3 * (d.abs() < 0.1).float()
        return (weight * pinball(d.clamp(-T, T) - pred, self.cfg.quantile)).mean()

    def validate(self, model: SceneField, step: int) -> dict:
        return validate(model.cpu(), self.data, self.val_sets) if len(self.val_sets) else {}

    def checkpoint_extra(self) -> dict:
        return {"trained_workcells": self.trained}


def train_field(cfg: FieldTrainConfig, log=print) -> dict:
    """Train (or resume) the scene field into ``cfg.out``; returns the final summary. Under
    ``torchrun --nproc-per-node N`` the N processes share each step (docs/deploy.md)."""
    shard = start_distributed(cfg.device)
    say = log if shard.rank == 0 else (lambda *_: None)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "field-checkpoint.pt"
    data = load_field_data(Path(cfg.data))
    train_sets, val_sets = split_image_sets(data, cfg.val_scenes)
    say(f"{len(data.images)} image sets ({len(train_sets)} train, {len(val_sets)} validation), "
        f"{len(data.scenes)} scenes")
    if ckpt_path.exists():
        model, ckpt = load_field_checkpoint(ckpt_path)
        say(f"resuming {ckpt_path} at step {ckpt['step']} ({ckpt['wall_seconds'] / 60:.1f} min trained)")
    else:
        torch.manual_seed(cfg.seed)
        model, ckpt = SceneField(SceneFieldConfig(**cfg.model)), None
        if cfg.init_from:
            state = torch.load(cfg.init_from, map_location="cpu", weights_only=False)["model"]
            say(f"image trunk from {cfg.init_from}: {len(warm_start(model, state))} tensors")
    # Which workcells the field has learnt from, over every stage that recorded it: what the
    # margin's calibration (viik.evaluation.evaluate.CALIBRATION_SEEDS) must stay clear of.
    trained = sorted(set(ckpt.get("trained_workcells", []) if ckpt else []) | set(workcell_seeds(data, train_sets)))
    say(f"scene field: {sum(p.numel() for p in model.parameters()) / 1e6:.3f} M parameters")
    task = FieldTask(cfg, data, train_sets, val_sets, trained)
    return run_training(cfg, task, model, ckpt_path, ckpt, log, shard)
