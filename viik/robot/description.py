"""The robot description: one :class:`Robot` carries everything robot-specific.

A robot is read from its URDF: the actuated joints on the path from the root to the TCP
link, in chain order, with their limits; the links that carry geometry (URDF
``<collision>`` elements, or a mesh map given beside the URDF), the pairs of them checked
for self-collision (all but adjacent and allowed pairs, as MoveIt's SRDF does), the links
bolted to the world (not checked against the environment), a ready pose, and optionally a
closed-form IK solver and precomputed collision assets (sphere models, a wrist table).
Kinematics (:mod:`viik.robot.chain`, numpy), collision (:mod:`viik.collision`), rendering, the
flow's dimensions (``dof``), the model card and the engine all take a ``Robot``.

:data:`PANDA` is the Franka Emika Panda from ``viik/assets/panda.urdf`` (the manufacturer's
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

import functools
import importlib
import math
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from viik.robot.chain import UrdfChain, parse_origin
from viik.robot.geometry import Pose, matrix_to_quaternion, pose_errors, quaternion_to_matrix

__all__ = [
    "Robot",
    "LinkGeometry",
    "PANDA",
    "robot_by_name",
    "JOINT_NAMES",
    "LINK_NAMES",
    "TCP_LINK",
    "FINGER_OPENING_M",
    "JOINT_LOWER",
    "JOINT_UPPER",
    "READY",
    "Pose",
    "normalize_joints",
    "denormalize_joints",
    "sample_configurations",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "pose_errors",
]

ASSETS = Path(__file__).parents[1] / "assets"
URDF_PATH = ASSETS / "panda.urdf"


def resolve_uri(uri: str, base: Path | None) -> Path:
    """A URDF mesh reference as a file path: ``package://<python package>/<path>`` is looked
    up in the installed Python package of that name (rtb-data installs ``rtbdata``); a
    relative path is relative to the URDF's directory."""
    if uri.startswith("package://"):
        package, _, rest = uri[len("package://"):].partition("/")
        spec = importlib.util.find_spec(package)
        if spec is None or not spec.submodule_search_locations:
            raise FileNotFoundError(f"{uri}: no installed Python package {package!r}")
        return Path(list(spec.submodule_search_locations)[0]) / rest
    if uri.startswith("file://"):
        uri = uri[len("file://"):]
    path = Path(uri)
    return path if path.is_absolute() or base is None else base / path


@dataclass(frozen=True, eq=False)
class LinkGeometry:
    """A link's collision geometry in its link frame: a mesh file or a URDF primitive.

    ``kind`` is ``mesh`` (``path``, ``scale``), ``box`` (``size``: 3 edge lengths),
    ``cylinder`` (``size``: radius, length along z) or ``sphere`` (``size``: radius);
    ``origin`` (4, 4) places it in the link frame.
    """

    kind: str
    path: str | None = None
    size: tuple[float, ...] = ()
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: np.ndarray = field(default_factory=lambda: np.eye(4))
    base: Path | None = None

    def mesh(self):
        """The geometry as a trimesh in the link frame (metres)."""
        import trimesh

        if self.kind == "mesh":
            mesh = trimesh.load(resolve_uri(self.path, self.base), force="mesh")
            mesh.apply_scale(self.scale)
        elif self.kind == "box":
            mesh = trimesh.creation.box(extents=self.size)
        elif self.kind == "cylinder":
            mesh = trimesh.creation.cylinder(radius=self.size[0], height=self.size[1], sections=32)
        elif self.kind == "sphere":
            mesh = trimesh.creation.icosphere(subdivisions=2, radius=self.size[0])
        else:
            raise ValueError(f"unsupported link geometry {self.kind!r}")
        if not np.allclose(self.origin, np.eye(4)):
            mesh.apply_transform(self.origin)
        return mesh


def _collision_geometry(link: ET.Element, base: Path | None) -> LinkGeometry | None:
    col = link.find("collision")
    if col is None or col.find("geometry") is None:
        return None
    geom = col.find("geometry")[0]
    origin = parse_origin(col.find("origin"))
    if geom.tag == "mesh":
        scale = tuple(map(float, geom.get("scale", "1 1 1").split()))
        return LinkGeometry("mesh", path=geom.get("filename"), scale=scale, origin=origin, base=base)
    if geom.tag == "box":
        return LinkGeometry("box", size=tuple(map(float, geom.get("size").split())), origin=origin)
    if geom.tag == "cylinder":
        return LinkGeometry("cylinder", size=(float(geom.get("radius")), float(geom.get("length"))), origin=origin)
    if geom.tag == "sphere":
        return LinkGeometry("sphere", size=(float(geom.get("radius")),), origin=origin)
    raise ValueError(f"link {link.get('name')!r}: collision geometry <{geom.tag}> is not supported")


@dataclass(frozen=True, eq=False)
class Robot:
    """Everything robot-specific, read from a URDF (see the module docstring).

    Link indices (``self_collision_pairs``, ``static_links``, sphere models) index
    ``link_names``. ``closed_form_ik`` names ``module:function`` with the signature of
    :func:`viik.ik.analytic_ik.nearest_analytic_solution`; without one, refinement is
    Levenberg-Marquardt alone. ``reachability_test`` names a test ``f(T) -> bool`` that
    proves a pose unreachable (:func:`viik.ik.analytic_ik.reachable`); ``closed_form_sampler``
    one that draws exact solutions uniformly over a pose's solution set
    (:func:`viik.ik.analytic_ik.uniform_solutions`).
    """

    name: str
    urdf: str
    tcp_link: str
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    link_names: tuple[str, ...]
    geometry: dict[str, LinkGeometry]
    self_collision_pairs: tuple[tuple[int, int], ...]
    static_links: tuple[int, ...]
    ready: np.ndarray
    closed_form_ik: str | None = None
    reachability_test: str | None = None
    closed_form_sampler: str | None = None
    sphere_model_path: Path | None = None
    scoring_sphere_model_path: Path | None = None
    wrist_table_path: Path | None = None
    urdf_path: Path | None = None
    description: str = ""

    # -- construction ----------------------------------------------------------------
    @classmethod
    def from_urdf(cls, urdf: str | Path, tcp_link: str, name: str | None = None,
                  link_names: Sequence[str] | None = None, geometry: dict[str, LinkGeometry] | None = None,
                  allowed_collisions: Sequence[tuple[str, str]] = (),
                  self_collision_pairs: Sequence[tuple[int, int]] | None = None,
                  static_links: Sequence[str] | None = None, ready: Sequence[float] | None = None,
                  **extra) -> Robot:
        """Read a robot from a URDF file (or its text).

        Joint names and limits are those of the revolute joints from the root to
        ``tcp_link``; every other actuated joint must be absent (fixed). ``link_names``
        default to the links with ``<collision>`` geometry, in URDF order; ``geometry``
        overrides or supplies it. Self-collision pairs are all pairs of those links except
        adjacent ones (one joint apart, counting fixed joints through links without
        geometry) and ``allowed_collisions``. ``static_links`` default to the root link if it
        has geometry. ``ready`` defaults to the joint-range midpoints.
        """
        path = None
        if isinstance(urdf, Path) or (isinstance(urdf, str) and not urdf.lstrip().startswith("<")):
            path = Path(urdf)
            text = path.read_text()
        else:
            text = urdf
        base = path.parent if path is not None else None
        tree = ET.fromstring(text)
        chain = UrdfChain.from_string(text)
        joints = {j.get("name"): j for j in tree.iter("joint")}
        on_path = chain.joints_to(tcp_link)
        actuated = [j for j in on_path if j in chain.actuated]
        if actuated != list(chain.actuated):
            off = [j for j in chain.actuated if j not in actuated]
            raise ValueError(f"actuated joints {off} are not on the path to {tcp_link!r}; make them fixed")
        lower, upper = [], []
        for j in actuated:
            limit = joints[j].find("limit")
            if joints[j].get("type") == "continuous" or limit is None:
                lower.append(-math.pi)
                upper.append(math.pi)
            else:
                lower.append(float(limit.get("lower")))
                upper.append(float(limit.get("upper")))
        geometry = dict(geometry or {})
        for link in tree.iter("link"):
            if link.get("name") not in geometry and (g := _collision_geometry(link, base)) is not None:
                geometry[link.get("name")] = g
        if link_names is None:
            link_names = [lk.get("name") for lk in tree.iter("link") if lk.get("name") in geometry]
        link_names = tuple(link_names)
        missing = [lk for lk in link_names if lk not in geometry]
        if missing:
            raise ValueError(f"links {missing} have no collision geometry")
        if self_collision_pairs is None:
            adjacent = chain.adjacent_pairs(link_names)
            allowed = {frozenset(p) for p in allowed_collisions}
            self_collision_pairs = [(i, j) for i in range(len(link_names)) for j in range(i + 1, len(link_names))
                                    if frozenset((link_names[i], link_names[j])) not in adjacent | allowed]
        if static_links is None:
            static_links = [chain.root] if chain.root in link_names else []
        lo, hi = np.array(lower), np.array(upper)
        ready_q = np.asarray(ready, float) if ready is not None else (lo + hi) / 2
        if ready_q.shape != lo.shape or (ready_q < lo).any() or (ready_q > hi).any():
            raise ValueError(f"ready pose {ready_q.tolist()} is not {len(lo)} joint angles within the limits")
        return cls(name=name or tree.get("name", "robot"), urdf=text, tcp_link=tcp_link, joint_names=tuple(actuated),
                   lower=lo, upper=hi, link_names=link_names, geometry=geometry,
                   self_collision_pairs=tuple(map(tuple, self_collision_pairs)),
                   static_links=tuple(link_names.index(s) for s in static_links), ready=ready_q, urdf_path=path,
                   **extra)

    def with_limits(self, lower: Sequence[float], upper: Sequence[float]) -> Robot:
        """The same robot with (tighter) joint limits, e.g. those a model was trained with."""
        lo, hi = np.asarray(lower, float), np.asarray(upper, float)
        if lo.shape != self.lower.shape or hi.shape != self.upper.shape or (lo >= hi).any():
            raise ValueError(f"{self.name}: limits must be {self.dof} pairs with lower < upper")
        if (lo < self.lower - 1e-9).any() or (hi > self.upper + 1e-9).any():
            raise ValueError(f"{self.name}: limits {lo.tolist()} .. {hi.tolist()} exceed the URDF's")
        return replace(self, lower=lo, upper=hi, ready=np.clip(self.ready, lo, hi))

    # -- kinematics ------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @functools.cached_property
    def chain(self) -> UrdfChain:
        return UrdfChain.from_string(self.urdf)

    def link_transforms(self, q: np.ndarray) -> np.ndarray:
        """(N, L, 4, 4) base-frame transforms of :attr:`link_names` for (N, dof) configurations."""
        return self.chain.link_transforms(np.asarray(q, float), self.link_names)

    def frames(self, q: np.ndarray) -> np.ndarray:
        """(N, L + 1, 4, 4): the links of :attr:`link_names`, then the TCP."""
        return self.chain.link_transforms(np.asarray(q, float), self.link_names + (self.tcp_link,))

    def tcp_transform(self, q: np.ndarray) -> np.ndarray:
        """(N, 4, 4) TCP transforms of (N, dof) configurations."""
        return self.chain.link_transforms(np.asarray(q, float), (self.tcp_link,))[:, 0]

    def tcp_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP transforms (N, 4, 4) and geometric Jacobians (N, 6, dof), rows [v; omega]."""
        return self.chain.jacobian(np.asarray(q, float), self.tcp_link)

    @functools.cached_property
    def tcp_rigid_links(self) -> tuple[int, ...]:
        """Indices of the links rigidly attached to the TCP (after the last actuated joint):
        they have one pose per target, whatever the solution."""
        rigid = set(self.chain.descendants_of_joint(self.joint_names[-1]))
        return tuple(i for i, name in enumerate(self.link_names) if name in rigid)

    @property
    def env_links(self) -> tuple[int, ...]:
        """Links checked against the environment: all but the static ones."""
        return tuple(i for i in range(len(self.link_names)) if i not in self.static_links)

    @property
    def arm_links(self) -> tuple[int, ...]:
        """Environment-checked links that move relative to the TCP."""
        return tuple(i for i in self.env_links if i not in self.tcp_rigid_links)

    def closed_form(self) -> Callable | None:
        """The closed-form IK function, or None."""
        return _resolve(self.closed_form_ik)

    def uniform_solutions(self) -> Callable | None:
        """The closed form's uniform sampler ``f(T, m, rng) -> (m', dof)`` over a pose's
        solution set (:func:`viik.ik.analytic_ik.uniform_solutions`), or None."""
        return _resolve(self.closed_form_sampler)

    def reachability(self) -> Callable | None:
        """The closed form's reachability test ``f(T (4, 4)) -> bool``, or None."""
        return _resolve(self.reachability_test)

    # -- joint space -----------------------------------------------------------------
    def normalize(self, q):
        """Joint angles to [-1, 1] by the limits: 2 (q - lo) / (hi - lo) - 1 (numpy or torch)."""
        lo, hi = _limits_like(self, q)
        return 2 * (q - lo) / (hi - lo) - 1

    def denormalize(self, u):
        """Inverse of :meth:`normalize`."""
        lo, hi = _limits_like(self, u)
        return lo + (u + 1) * (hi - lo) / 2

    def sample_configurations(self, n: int, seed: int | np.random.Generator) -> np.ndarray:
        """(n, dof) configurations drawn uniformly within the joint limits."""
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        return rng.uniform(self.lower, self.upper, size=(n, self.dof))

    def within_limits(self, q: np.ndarray, tolerance: float = 1e-9) -> np.ndarray:
        q = np.asarray(q, float).reshape(-1, self.dof)
        return ((q >= self.lower - tolerance) & (q <= self.upper + tolerance)).all(1)

    # -- geometry --------------------------------------------------------------------
    def link_mesh(self, link: int | str):
        """A link's collision mesh (trimesh) in its link frame; cached per robot."""
        name = self.link_names[link] if isinstance(link, int) else link
        return self._meshes[name]

    @functools.cached_property
    def _meshes(self) -> _LazyMeshes:
        return _LazyMeshes(self.geometry)

    def mesh_file(self, link: int | str) -> Path | None:
        """The mesh file of a link whose geometry is one (renderers load it), else None."""
        g = self.geometry[self.link_names[link] if isinstance(link, int) else link]
        return resolve_uri(g.path, g.base) if g.kind == "mesh" else None

    def sphere_model(self, scoring: bool = False):
        """The link sphere model (:mod:`viik.robot.spheres`): the shipped one, or fitted on first use."""
        from viik.robot.spheres import fit_sphere_model, load_sphere_model

        path = self.scoring_sphere_model_path if scoring else self.sphere_model_path
        if path is not None:
            return load_sphere_model(path)
        return _fitted_spheres(self, scoring, fit_sphere_model)

    def to_json(self) -> dict:
        """What the model card records of the robot."""
        return {"name": self.name, "joint_names": list(self.joint_names), "joint_lower": self.lower.tolist(),
                "joint_upper": self.upper.tolist(), "tcp": {"link": self.tcp_link, "description": self.description},
                "link_names": list(self.link_names), "ready": self.ready.tolist(),
                "closed_form_ik": self.closed_form_ik}


def _resolve(name: str | None) -> Callable | None:
    if name is None:
        return None
    module, _, func = name.partition(":")
    return getattr(importlib.import_module(module), func)


class _LazyMeshes(dict):
    def __init__(self, geometry: dict[str, LinkGeometry]) -> None:
        super().__init__()
        self._geometry = geometry

    def __missing__(self, name: str):
        mesh = self[name] = self._geometry[name].mesh()
        return mesh


_FITTED: dict[tuple[int, bool], object] = {}


def _fitted_spheres(robot: Robot, scoring: bool, fit):
    key = (id(robot), scoring)
    if key not in _FITTED:
        _FITTED[key] = fit(robot, multiplier=2 if scoring else 1, minimax=scoring)
    return _FITTED[key]


def _limits_like(robot: Robot, v):
    """The joint limits as ``v`` is: numpy arrays, or tensors of its dtype and device (built by
    the tensor's own ``new_tensor``: this module never imports torch)."""
    if hasattr(v, "new_tensor"):
        return v.new_tensor(robot.lower), v.new_tensor(robot.upper)
    return robot.lower, robot.upper


# ---------------------------------------------------------------------------------------
# The Franka Emika Panda.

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


# Module-level names of the Panda, kept for the code and users that import them.
JOINT_NAMES = PANDA.joint_names
LINK_NAMES = PANDA.link_names
TCP_LINK = PANDA.tcp_link
JOINT_LOWER = PANDA.lower
JOINT_UPPER = PANDA.upper
READY = PANDA.ready
#: Reach of the TCP from the shoulder (joint 2 axis) at full stretch, for samplers.
SHOULDER_HEIGHT_M = 0.333
MAX_REACH_M = math.hypot(0.0825, 0.316) + math.hypot(0.0825, 0.384) + 0.088 + 0.107 + 0.1034


def normalize_joints(q, robot: Robot = PANDA):
    """:meth:`Robot.normalize` (the Panda by default)."""
    return robot.normalize(q)


def denormalize_joints(u, robot: Robot = PANDA):
    """:meth:`Robot.denormalize` (the Panda by default)."""
    return robot.denormalize(u)


def sample_configurations(n: int, seed: int | np.random.Generator, robot: Robot = PANDA) -> np.ndarray:
    """(n, dof) configurations drawn uniformly within the joint limits."""
    return robot.sample_configurations(n, seed)
