"""viik: vision inverse kinematics for the Franka Panda (the ViIK method).

Modules, one concept each: robot (kinematics), collision (FCL), scenes (format and
built-ins), render (MuJoCo views), dataset, encoder, flow, dequantize, model, train,
analytic_ik, refine, evaluate, cli.
"""

import os

# pytorch-kinematics imports MuJoCo, and MuJoCo picks its OpenGL back end when first
# imported: choose headless EGL before any submodule can import it.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

__version__ = "0.1.0"
