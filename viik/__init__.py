"""viik: vision inverse kinematics for the Franka Panda (the ViIK method).

One import root, one package per layer (README, "Layout"): viik.robot, viik.collision,
viik.ik and viik.scenes (numpy and FCL), viik.vision (the rig, the scene field and what it
scores), viik.inference (the runtime: no torch, no MuJoCo), viik.sampler, viik.training and
viik.evaluation (torch), and the web layer viik.service (the repository's service/ folder)
with viik.export (export/). viik.cli imports them all.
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
