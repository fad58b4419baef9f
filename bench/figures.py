"""README picture: where the model's samples go, predicted-free vs colliding, in one view.

Left: the TCP of 1000 raw samples for one target, green where the model predicts free
(both scores < 0), red where it predicts a collision. Right: the elbow (joint 4) of the
same samples after refinement, green where FCL verifies them free, red where not; the
spread of elbows is the null-space diversity the planner gets.

Run: ``python -m bench.figures [--model DIR] [--scene env-3]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

OUT = Path(__file__).resolve().parent.parent / "docs"


def project(points: np.ndarray, T_base_camera: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of base-frame points (N, 3) for an OpenGL-convention camera."""
    R, t = T_base_camera[:3, :3], T_base_camera[:3, 3]
    pc = (points - t) @ R
    depth = -pc[:, 2]
    return np.stack([K[0, 2] + K[0, 0] * pc[:, 0] / depth, K[1, 2] - K[1, 1] * pc[:, 1] / depth], axis=1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", default=None)
    parser.add_argument("--scene", default="env-3")
    parser.add_argument("--view", default="left")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--out", default=str(OUT / "samples-env-3.png"))
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from viik.collision import free_configurations
    from viik.ik.refine import refine_samples
    from viik.inference.engine import Engine
    from viik.inference.verify import verify_configurations
    from viik.robot import PANDA
    from viik.scenes import load_scene
    from viik.shipped_models import DEFAULT_MODEL_DIR
    from viik.vision.render import SceneRenderer, stack_views

    torch.set_num_threads(2)
    scene = load_scene(args.scene)
    engine = Engine(Path(args.model) if args.model else DEFAULT_MODEL_DIR, threads=2, cache_size=2)
    rng = np.random.default_rng(args.seed)
    q_goal = free_configurations(scene, 1, rng, accept=lambda q, T: T[:, 2, 3] > 0.15, robot=PANDA)
    T = PANDA.tcp_transform(q_goal)[0]
    renderer = SceneRenderer(scene, engine.rig, robot=PANDA)
    home = PANDA.ready
    views = renderer.render(home)
    renderer.close()
    h, _ = engine.encode(stack_views(views, engine.rig), "figure")
    q, s_self, s_env = engine.sample(h, T, 1000, rng)
    refined = refine_samples(q, T, robot=PANDA)
    verified = verify_configurations(refined.q, T, scene, robot=PANDA)
    tcp = PANDA.tcp_transform(q)[:, :3, 3]
    elbow = PANDA.link_transforms(refined.q)[:, 4, :3, 3]
    view = next(v for v in engine.rig.views if v.name == args.view)
    K, E = view.intrinsics, view.extrinsics
    predicted_free = (s_self < 0) & (s_env < 0)
    verified_free = ~verified.self_collision & ~verified.env_collision & refined.converged
    fig, axes = plt.subplots(1, 2, figsize=(10, 5.2), dpi=110)
    panels = [(tcp, predicted_free, f"raw samples: TCP ({predicted_free.mean():.0%} predicted free)"),
              (elbow, verified_free, f"refined: elbow ({verified_free.mean():.0%} verified free)")]
    for ax, (points, free, title) in zip(axes, panels):
        ax.imshow(views[args.view], extent=(0, engine.rig.width, engine.rig.height, 0))
        px = project(points, E, K)
        ax.scatter(*px[~free].T, s=3, c="#e0301e", alpha=0.6, label="colliding")
        ax.scatter(*px[free].T, s=3, c="#2ca02c", alpha=0.6, label="free")
        target = project(T[None, :3, 3], E, K)[0]
        ax.scatter(*target, s=60, marker="*", c="yellow", edgecolors="black", label="target")
        ax.set_xlim(0, engine.rig.width)
        ax.set_ylim(engine.rig.height, 0)
        ax.set_title(title, fontsize=10)
        ax.axis("off")
    axes[0].legend(loc="lower left", fontsize=8, markerscale=1.5)
    fig.suptitle(f"{engine.model_id} on {args.scene} ({args.view} view): 1000 samples for one target", fontsize=11)
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
