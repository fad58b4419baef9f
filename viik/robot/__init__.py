"""The robot: its description (joints, limits, links, meshes, the closed form it has), URDF kinematics,
pose geometry, link spheres and the numba kernels that place them, and the torch kinematics training uses.

The public names of :mod:`viik.robot.description` are importable from here.
"""

from viik.robot.description import *  # noqa: F403  (its __all__)
from viik.robot.description import __all__  # noqa: F401
