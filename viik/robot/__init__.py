"""The robot: its description (joints, limits, links, meshes, the closed form it has), URDF kinematics,
pose geometry, link spheres and the numba kernels that place them, and the torch kinematics training uses.

The description, the Panda and the pose helpers are importable from here.
"""

from viik.robot.description import Robot
from viik.robot.geometry import Pose, matrix_to_quaternion, pose_errors, quaternion_to_matrix
from viik.robot.panda import (
    FINGER_OPENING_M,
    JOINT_LOWER,
    JOINT_UPPER,
    LINK_NAMES,
    PANDA,
    READY,
    URDF_PATH,
    robot_by_name,
)
from viik.robot.urdf_geometry import LinkGeometry

__all__ = ["FINGER_OPENING_M", "JOINT_LOWER", "JOINT_UPPER", "LINK_NAMES", "PANDA", "READY", "URDF_PATH", "LinkGeometry",
           "Pose", "Robot", "matrix_to_quaternion", "pose_errors", "quaternion_to_matrix", "robot_by_name"]
