"""Workcell scenes: a versioned JSON format, the built-in benchmark scenes, a generator.

A scene is a list of obstacles in the robot base frame (metres). Primitives carry their
size: ``box.size`` is the full extent [x, y, z]; ``cylinder`` and ``capsule`` have a
``radius`` and a ``length`` along their local z axis (for the capsule, the length of the
cylindrical part between the two hemispheres); ``sphere`` has a ``radius``. Triangle meshes
come inline, as ``vertices`` + ``faces`` or as base64 ``data`` in STL or OBJ ``format``;
scenes never name files, so a scene received over the network cannot read the disk.

Every built-in scene has the robot standing on a table whose top is the plane z = 0.
"""

from __future__ import annotations

import base64
import binascii
import functools
import hashlib
import io
import json
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from viik.robot.geometry import Finite, Orientation, pose_matrix

__all__ = [
    "Orientation",
    "Texture",
    "Box",
    "Sphere",
    "Cylinder",
    "Capsule",
    "Mesh",
    "Obstacle",
    "Scene",
    "FAMILIES",
    "BUILTIN_SCENES",
    "load_scene",
    "builtin_scene_ids",
    "scene_hash",
    "scene_json",
    "scene_cache_key",
]

SCENE_FORMAT_VERSION = 1
DATA_DIR = Path(__file__).parents[1] / "scenes_data"
FAMILIES = ("table", "bookshelf", "bin", "cage", "kitchen")
ClutterLevel = Literal["low", "medium", "high"]

#: Every length and coordinate of a scene is bounded: a workcell is metres, not light years,
#: and bounded numbers keep every derived quantity (corners, distances, FCL) finite.
MAX_EXTENT_M = 100.0
MAX_MESH_VERTICES = 100_000
MAX_MESH_FACES = 200_000
MAX_SCENE_FACES = 500_000

Positive = Annotated[float, Field(gt=0, le=MAX_EXTENT_M, allow_inf_nan=False)]
Coordinate = Annotated[float, Field(ge=-MAX_EXTENT_M, le=MAX_EXTENT_M, allow_inf_nan=False)]
Vec3 = tuple[Coordinate, Coordinate, Coordinate]
Colour = Annotated[list[Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]], Field(min_length=3, max_length=4)]


class ShapeOrientation(Orientation):
    """A shape's orientation: :class:`viik.robot.geometry.Orientation` whose fields default to the identity."""

    w: Finite = 1.0
    x: Finite = 0.0
    y: Finite = 0.0
    z: Finite = 0.0


class Texture(BaseModel):
    """A procedural surface texture, as MuJoCo's built-in textures make them: ``checker``
    (two colours in squares), ``gradient`` (``color`` to ``color2``), ``noise`` (``color``
    with a fraction ``density`` of random ``color2`` texels) or ``grid`` (``color`` with
    ``color2`` lines). ``repeat`` is how many times the pattern repeats per metre of surface.
    Rendering only: collision checking sees the shape, never its surface."""

    model_config = ConfigDict(extra="forbid")
    builtin: Literal["checker", "gradient", "noise", "grid"]
    color2: Colour = Field(default_factory=lambda: [0.2, 0.2, 0.2])
    repeat: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = 4.0
    density: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.3


class _Shape(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str | None = None
    position: Vec3 = (0.0, 0.0, 0.0)
    orientation: ShapeOrientation = Field(default_factory=ShapeOrientation)
    color: Colour = Field(default_factory=lambda: [0.6, 0.6, 0.6])
    # Left out of the JSON when absent, so that untextured scenes keep their text and keys.
    texture: Texture | None = Field(None, exclude_if=lambda v: v is None)

    def transform(self) -> np.ndarray:
        """4x4 pose of the shape's frame in the base frame."""
        return pose_matrix(self.position, self.orientation.as_wxyz())


class Box(_Shape):
    type: Literal["box"] = "box"
    size: tuple[Positive, Positive, Positive]


class Sphere(_Shape):
    type: Literal["sphere"] = "sphere"
    radius: Positive


class Cylinder(_Shape):
    type: Literal["cylinder"] = "cylinder"
    radius: Positive
    length: Positive


class Capsule(_Shape):
    type: Literal["capsule"] = "capsule"
    radius: Positive
    length: Positive


class Mesh(_Shape):
    """A triangle mesh: ``vertices`` + ``faces``, or base64 ``data`` of an STL/OBJ file."""

    type: Literal["mesh"] = "mesh"
    vertices: list[Vec3] | None = Field(None, max_length=MAX_MESH_VERTICES)
    faces: list[tuple[int, int, int]] | None = Field(None, max_length=MAX_MESH_FACES)
    data: str | None = None
    format: Literal["stl", "obj"] | None = None
    scale: Positive = 1.0

    @model_validator(mode="after")
    def _check_geometry(self) -> Mesh:
        inline = self.vertices is not None or self.faces is not None
        encoded = self.data is not None or self.format is not None
        if inline == encoded:
            raise ValueError("mesh needs either vertices + faces or data + format")
        if inline:
            if not self.vertices or len(self.vertices) < 3:
                raise ValueError("mesh vertices: at least 3 needed")
            if not self.faces:
                raise ValueError("mesh faces: at least one face needed")
            n = len(self.vertices)
            bad = [f for f in self.faces if min(f) < 0 or max(f) >= n]
            if bad:
                raise ValueError(f"mesh faces: index out of range 0..{n - 1} in face {list(bad[0])}")
        else:
            if self.data is None or self.format is None:
                raise ValueError("mesh with data needs both data and format")
            self.triangles()  # decode now so that a bad file fails validation
        vertices, _ = self.triangles()
        if np.abs(vertices).max() > MAX_EXTENT_M:
            raise ValueError(f"mesh vertices (scaled by {self.scale}) reach {np.abs(vertices).max():.3g} m, beyond the "
                             f"{MAX_EXTENT_M:g} m a scene may extend")
        return self

    def triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (V, 3) float64 in the shape frame (scaled) and faces (F, 3) int64."""
        if self.vertices is not None:
            return np.asarray(self.vertices, float) * self.scale, np.asarray(self.faces, np.int64)
        return _decode_mesh(self.data, self.format, self.scale)


@functools.lru_cache(maxsize=8)
def _decode_mesh(data: str, fmt: str, scale: float) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ValueError(f"mesh data is not valid base64: {exc}") from None
    try:
        mesh = trimesh.load(io.BytesIO(raw), file_type=fmt, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise ValueError(f"mesh data is not a readable {fmt.upper()} file: {exc}") from None
    vertices, faces = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
    if len(faces) == 0:
        raise ValueError(f"mesh data ({fmt.upper()}) has no faces")
    if len(faces) > MAX_MESH_FACES or len(vertices) > 3 * MAX_MESH_FACES:
        raise ValueError(f"mesh data has {len(faces)} faces; at most {MAX_MESH_FACES} per mesh")
    if not np.isfinite(vertices).all():
        raise ValueError("mesh data has non-finite vertices")
    return vertices * scale, faces


Obstacle = Annotated[Box | Sphere | Cylinder | Capsule | Mesh, Field(discriminator="type")]


class Scene(BaseModel):
    """A workcell: obstacles in the robot base frame."""

    model_config = ConfigDict(extra="forbid")
    version: Literal[1] = SCENE_FORMAT_VERSION
    name: str = "scene"
    family: str | None = None
    clutter: ClutterLevel | None = None
    obstacles: list[Obstacle] = Field(default_factory=list, max_length=1000)

    @model_validator(mode="after")
    def _bounded(self) -> Scene:
        faces = sum(len(o.triangles()[1]) for o in self.obstacles if isinstance(o, Mesh))
        if faces > MAX_SCENE_FACES:
            raise ValueError(f"scene meshes have {faces} faces in all; at most {MAX_SCENE_FACES}")
        return self

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not v or len(v) > 200:
            raise ValueError("name must have 1 to 200 characters")
        return v


def scene_hash(scene: Scene) -> str:
    """sha256 of the scene's canonical JSON: names a scene in manifests."""
    text = json.dumps(scene.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


#: :func:`scene_cache_key`'s keys are this prefix and a sha256 hex digest (the service's
#: ``scene_key`` is the digest alone).
SCENE_CACHE_KEY_PREFIX = "j"


def scene_json(scene: Scene) -> str:
    """The scene's JSON as pydantic writes it (``scene.model_dump_json()``, the same text):
    dumped to Python and written by orjson where it is installed (the service's extra), about
    2.7x faster on a mesh (3 meshes of 82 000 faces: 231 -> 86 ms), since the mesh's numbers
    are the bulk.

    Example:
        >>> scene = load_scene("env-1")
        >>> scene_json(scene) == scene.model_dump_json()
        True
    """
    try:
        import orjson
    except ImportError:
        return scene.model_dump_json()
    return orjson.dumps(scene.model_dump()).decode()


def scene_cache_key(scene: Scene, dumped: str | None = None) -> str:
    """A key for caches within one process and version (the collision checkers): sha256 of the
    scene's JSON as pydantic writes it (fields in the model's order), a third of
    :func:`scene_hash`'s cost (about 0.1 ms for a workcell against 0.26 ms), which every map-mode
    request pays. ``dumped``: :func:`scene_json` where the caller has it.

    Example:
        >>> a, b = load_scene("env-1"), load_scene("env-2")
        >>> scene_cache_key(a) == scene_cache_key(load_scene("env-1")) != scene_cache_key(b)
        True
    """
    return SCENE_CACHE_KEY_PREFIX + hashlib.sha256((scene_json(scene) if dumped is None else dumped).encode()
                                                   ).hexdigest()


# ---------------------------------------------------------------------------------------
# Built-in scenes (made by the generator, viik.scenes.generator, and frozen as JSON).

#: env-N -> (family, clutter, generator seed). The JSON under scenes_data/ is the truth;
#: this table says how it was made (``viik scenes regenerate``).
BUILTIN_SCENES: dict[str, tuple[str, ClutterLevel, int]] = {
    "env-1": ("table", "medium", 101),
    "env-2": ("bookshelf", "low", 102),
    "env-3": ("bin", "medium", 103),
    "env-4": ("kitchen", "medium", 104),
    "env-5": ("cage", "high", 105),
    "env-6": ("table", "low", 106),
    "env-7": ("bookshelf", "low", 107),
    "env-8": ("bin", "low", 108),
    "env-9": ("cage", "low", 109),
    "env-10": ("kitchen", "low", 110),
}


def builtin_scene_ids() -> list[str]:
    return list(BUILTIN_SCENES)


@functools.lru_cache(maxsize=32)
def _load_builtin(scene_id: str) -> str:
    return (DATA_DIR / f"{scene_id}.json").read_text()


def load_scene(scene_id_or_path: str) -> Scene:
    """A built-in scene by id (``env-3``) or a scene JSON file by path."""
    if scene_id_or_path in BUILTIN_SCENES:
        return Scene.model_validate_json(_load_builtin(scene_id_or_path))
    path = Path(scene_id_or_path)
    if not path.suffix == ".json" or not path.is_file():
        raise ValueError(
            f"unknown scene {scene_id_or_path!r}: not a built-in id ({', '.join(BUILTIN_SCENES)}) "
            "nor an existing .json file"
        )
    return Scene.model_validate_json(path.read_text())
