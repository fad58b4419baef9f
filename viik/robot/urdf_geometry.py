"""Link collision geometry as a URDF gives it: mesh references (``package://`` looked up in
installed Python packages) and primitives, each as a trimesh in its link frame."""

from __future__ import annotations

import importlib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from viik.robot.chain import parse_origin

__all__ = ["LazyMeshes", "LinkGeometry", "collision_geometry", "resolve_uri"]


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


def collision_geometry(link: ET.Element, base: Path | None) -> LinkGeometry | None:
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


class LazyMeshes(dict):
    """Link name -> its trimesh, loaded on first use from the robot's link geometry."""

    def __init__(self, geometry: dict[str, LinkGeometry]) -> None:
        super().__init__()
        self._geometry = geometry

    def __missing__(self, name: str):
        mesh = self[name] = self._geometry[name].mesh()
        return mesh
