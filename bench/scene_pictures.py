"""README pictures: the four views of every built-in scene (docs/scenes/env-N.png).

Run: ``make docs`` or ``python -m bench.scene_pictures``.
"""

from __future__ import annotations

from pathlib import Path

from PIL import Image

from viik.robot import PANDA

OUT = Path(__file__).resolve().parent.parent / "docs" / "scenes"


def main() -> int:
    from viik.collision.free_state import free_configuration
    from viik.scenes import builtin_scene_ids, load_scene
    from viik.vision.render import contact_sheet, render_views

    OUT.mkdir(parents=True, exist_ok=True)
    for sid in builtin_scene_ids():
        scene = load_scene(sid)
        # the ready pose, or the nearest free state where it collides (env-5), as `viik scenes show` draws it
        sheet = contact_sheet(render_views(scene, free_configuration(scene, robot=PANDA), robot=PANDA))
        Image.fromarray(sheet).save(OUT / f"{sid}.png", optimize=True)
        print(f"wrote {OUT / sid}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
