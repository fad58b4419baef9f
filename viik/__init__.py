"""viik: vision inverse kinematics for the Franka Panda (the ViIK method).

One import root. The core (numpy, no web framework): robot (the Robot description),
chain (URDF FK and Jacobians), geometry, collision (FCL), spheres, sdf, scenes, rig, grid,
env_score, analytic_ik, refine. The runtime: viik.inference (model card, engine, verify).
The web layer: viik.service (the repository's service/ folder). Training and export:
render (MuJoCo), dataset, field_data, scene_field, train_field, encoder, flow, dequantize,
model, train, finetune, torch_kinematics, viik.export (export/). viik.cli imports them all.
"""

import os

# pytorch-kinematics imports MuJoCo, and MuJoCo picks its OpenGL back end when first
# imported: choose headless EGL before any submodule can import it.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

# numba reads NUMBA_CACHE_DIR once, when first imported: make it writable before then (a
# read-only root filesystem otherwise stops every @njit(cache=True) definition).
from viik.numba_cache import choose_cache_dir  # noqa: E402

choose_cache_dir()

__version__ = "0.1.0"
