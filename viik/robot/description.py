"""The robot description: one :class:`Robot` carries everything robot-specific.

A robot is read from its URDF: the actuated joints on the path from the root to the TCP
link, in chain order, with their limits; the links that carry geometry (URDF
``<collision>`` elements, or a mesh map given beside the URDF), the pairs of them checked
for self-collision (all but adjacent and allowed pairs, as MoveIt's SRDF does), the links
bolted to the world (not checked against the environment), a ready pose, and optionally a
closed-form IK solver and precomputed collision assets (sphere models, a wrist table).
Kinematics (:mod:`viik.robot.chain`, numpy), collision (:mod:`viik.collision`), rendering, the
flow's dimensions (``dof``), the model card and the engine all take a ``Robot``.

The Franka Emika Panda is :data:`viik.robot.panda.PANDA`.
"""

from __future__ import annotations

import functools
import importlib
import math
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from viik.robot.chain import UrdfChain
from viik.robot.urdf_geometry import LazyMeshes, LinkGeometry, collision_geometry, resolve_uri

__all__ = ["Robot"]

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
            if link.get("name") not in geometry and (g := collision_geometry(link, base)) is not None:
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
    def _meshes(self) -> LazyMeshes:
        return LazyMeshes(self.geometry)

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
