"""README picture: what the scene field sees in workcells it was never trained on.

For each held-out workcell: the four camera views, then top-down and side projections of
the obstacles, exact (from the scene) and predicted (the shipped model's distance grid
from the images alone): a grid column is drawn where any node along it is within 2 cm of
an obstacle, above the table.

Run: ``python -m bench.field_figure [--model DIR] [--out docs/scene-field.png]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from viik.robot import PANDA


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from viik.collision.sdf import scene_distance
    from viik.evaluation.protocol import held_out_workcells
    from viik.inference.engine import Engine
    from viik.vision.render import render_views, stack_views
    from viik.vision.scene_field import grid_points

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", default="models/viik-panda-default")
    parser.add_argument("--out", default="docs/scene-field.png")
    parser.add_argument("--scenes", type=int, default=3)
    args = parser.parse_args(argv)
    engine = Engine(Path(args.model), threads=2, cache_size=0)
    spec = engine.field_spec
    nodes = grid_points(spec)
    above = (nodes[:, 2] > 0.02).reshape(spec.shape)
    scenes = held_out_workcells(12)[:: max(1, 12 // args.scenes)][: args.scenes]
    fig, axes = plt.subplots(len(scenes), 8, figsize=(20, 2.7 * len(scenes)))
    q_robot = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    extent_top = (spec.lo[1] + (spec.shape[1] - 1) * spec.step, spec.lo[1], spec.lo[0] + (spec.shape[0] - 1) * spec.step,
                  spec.lo[0])
    for row, scene in enumerate(scenes):
        views = render_views(scene, q_robot, engine.rig, seed=3, robot=PANDA)
        grid = engine.encode_images(stack_views(views, engine.rig)).grid
        exact = scene_distance(scene, nodes).reshape(spec.shape)
        for col, name in enumerate(engine.rig.names):
            axes[row, col].imshow(views[name])
            axes[row, col].set_title(f"{scene.name}: {name}" if col == 0 else name, fontsize=8)
        for col, (title, field) in enumerate((("exact", exact), ("from the images", grid))):
            occupied = (field < 0.02) & above
            top = occupied.any(axis=2)              # (x, y): looking down
            side = occupied.any(axis=1).T[::-1]      # (z, x): looking along y
            axes[row, 4 + 2 * col].imshow(top, cmap="Greys", extent=extent_top)
            axes[row, 4 + 2 * col].set_title(f"{title}, top (x down, y left)", fontsize=8)
            axes[row, 5 + 2 * col].imshow(side, cmap="Greys", aspect="auto")
            axes[row, 5 + 2 * col].set_title(f"{title}, side (z up, x right)", fontsize=8)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
