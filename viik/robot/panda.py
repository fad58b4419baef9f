""":data:`PANDA` is the Franka Emika Panda from ``viik/assets/panda.urdf`` (the manufacturer's
published parameters; meshes from rtb-data, MIT licence):

* TCP ``panda_hand_tcp``: 103.4 mm along the hand's z axis, between the fingertips, the
  frame a planner targets for grasps. ``panda_hand`` is ``panda_link8`` (the flange, 107 mm
  past joint 7) turned -45 deg about z.
* The fingers are rigid at ``FINGER_OPENING_M`` per finger (fully open, 80 mm between the
  finger pads), so the arm has exactly seven actuated joints.

Example:
    >>> PANDA.dof, PANDA.tcp_link
    (7, 'panda_hand_tcp')
    >>> PANDA.tcp_transform(PANDA.ready[None]).shape
    (1, 4, 4)
    >>> [PANDA.link_names[i] for i in PANDA.tcp_rigid_links][:2]
    ['panda_link7', 'panda_hand']
"""

from __future__ import annotations

from pathlib import Path

from viik.robot.description import Robot
from viik.robot.urdf_geometry import LinkGeometry

__all__ = ["PANDA", "FINGER_OPENING_M", "JOINT_LOWER", "JOINT_UPPER", "LINK_NAMES", "READY", "URDF_PATH", "robot_by_name"]

ASSETS = Path(__file__).parents[1] / "assets"
URDF_PATH = ASSETS / "panda.urdf"

FINGER_OPENING_M = 0.04
_PANDA_MESHES = {
    "panda_link0": "link0.stl", "panda_link1": "link1.stl", "panda_link2": "link2.stl", "panda_link3": "link3.stl",
    "panda_link4": "link4.stl", "panda_link5": "link5.stl", "panda_link6": "link6.stl", "panda_link7": "link7.stl",
    "panda_hand": "hand.stl", "panda_leftfinger": "finger.stl", "panda_rightfinger": "finger.stl",
}
#: Link index pairs checked for self-collision: every pair except adjacent links and those that
#: collide in every or in no sampled configuration (MoveIt's setup-assistant rule). Produced by
#: ``viik.collision.compute_allowed_collisions(n=5000, seed=0)`` and frozen so that labels do not
#: change when sampling would; ``tests/test_collision.py`` re-derives it on fewer samples.
_PANDA_SELF_PAIRS = (
    (0, 5), (0, 6), (0, 7), (0, 8), (0, 9), (0, 10),
    (1, 5), (1, 6), (1, 7), (1, 8), (1, 9), (1, 10),
    (2, 5), (2, 6), (2, 7), (2, 8), (2, 9), (2, 10),
    (5, 8), (5, 9), (5, 10),
)

PANDA = Robot.from_urdf(
    URDF_PATH, tcp_link="panda_hand_tcp", name="franka_panda",
    link_names=tuple(_PANDA_MESHES),
    geometry={link: LinkGeometry("mesh", path=f"package://rtbdata/meshes/FRANKA-EMIKA/Panda/{f}")
              for link, f in _PANDA_MESHES.items()},
    self_collision_pairs=_PANDA_SELF_PAIRS, static_links=("panda_link0",),
    ready=(0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785),
    closed_form_ik="viik.ik.analytic_ik:nearest_analytic_solution",
    reachability_test="viik.ik.analytic_ik:reachable",
    closed_form_sampler="viik.ik.analytic_ik:uniform_solutions",
    sphere_model_path=ASSETS / "panda_spheres.json", scoring_sphere_model_path=ASSETS / "panda_spheres_scoring.json",
    wrist_table_path=ASSETS / "wrist_clearance.npz",
    description=f"panda_hand + 0.1034 m along its z axis; fingers fixed at {FINGER_OPENING_M} m each",
)

_ROBOTS = {PANDA.name: PANDA}


def robot_by_name(name: str) -> Robot:
    """A robot description this package ships, by its model-card name."""
    if name not in _ROBOTS:
        raise KeyError(f"unknown robot {name!r}; known: {', '.join(_ROBOTS)} (or ship its URDF with the model)")
    return _ROBOTS[name]


#: The Panda's link names, joint limits and ready pose, for the code that is the Panda's own
#: (its closed form, its wrist table, the scene builder's checks).
LINK_NAMES = PANDA.link_names
JOINT_LOWER = PANDA.lower
JOINT_UPPER = PANDA.upper
READY = PANDA.ready
