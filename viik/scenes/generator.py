"""The scene generators: the five built-in families (table, bookshelf, bin, cage, kitchen) at
three clutter levels, and the randomised workcells training and evaluation draw from
(primitives, meshes, composite machines, textures, each from its seed)."""

from __future__ import annotations

import math

import numpy as np

from viik.scenes.scene import FAMILIES, ClutterLevel, Scene, builtin_scene_ids, load_scene

__all__ = ["generate_scene", "default_training_scenes", "unseen_test_scenes", "generate_workcell", "workcell_scenes",
           "WORKCELL_TRAIN_SEEDS", "WORKCELL_TEST_SEEDS"]


_COLOURS = {
    "table": [0.55, 0.42, 0.3],
    "wood": [0.7, 0.55, 0.35],
    "wall": [0.85, 0.85, 0.8],
    "metal": [0.45, 0.47, 0.5],
    "bin": [0.2, 0.35, 0.7],
}
_N_ITEMS = {"low": 3, "medium": 6, "high": 10}


def _quat_z(yaw: float) -> dict:
    return {"w": math.cos(yaw / 2), "x": 0.0, "y": 0.0, "z": math.sin(yaw / 2)}


def _box(name, centre, size, colour, yaw=0.0) -> dict:
    return {"type": "box", "name": name, "position": list(map(float, centre)), "size": list(map(float, size)),
            "orientation": _quat_z(yaw), "color": colour}


def _mount_table() -> dict:
    # The robot stands on a 1.8 x 1.8 m table whose top is z = 0, 0.6 m from its back edge.
    return _box("table", (0.3, 0.0, -0.025), (1.8, 1.8, 0.05), _COLOURS["table"])


def _random_item(rng: np.random.Generator, name: str, x: tuple, y: tuple, z_base: float) -> dict:
    """A small object resting on the plane z = z_base within the given x/y ranges."""
    colour = [float(c) for c in rng.uniform(0.15, 0.95, 3)]
    kind = rng.choice(["box", "cylinder", "sphere", "capsule"], p=[0.45, 0.3, 0.15, 0.1])
    px, py = rng.uniform(*x), rng.uniform(*y)
    if kind == "box":
        size = rng.uniform([0.06, 0.06, 0.06], [0.25, 0.25, 0.35])
        return _box(name, (px, py, z_base + size[2] / 2), size, colour, rng.uniform(0, math.pi))
    if kind == "sphere":
        r = rng.uniform(0.04, 0.12)
        return {"type": "sphere", "name": name, "position": [px, py, z_base + r], "radius": r, "color": colour}
    r, length = rng.uniform(0.03, 0.09), rng.uniform(0.1, 0.4)
    if kind == "capsule":
        return {"type": "capsule", "name": name, "position": [px, py, z_base + length / 2 + r], "radius": r,
                "length": length, "color": colour}
    return {"type": "cylinder", "name": name, "position": [px, py, z_base + length / 2], "radius": r,
            "length": length, "color": colour}


def _table_family(rng, clutter) -> list[dict]:
    n = {"low": 6, "medium": 10, "high": 16}[clutter]
    return [_random_item(rng, f"item{i}", (-0.45, 0.8), (-0.75, 0.75), 0.0) for i in range(n)]


def _bookshelf_family(rng, clutter) -> list[dict]:
    d, width, height = rng.uniform(0.4, 0.55), rng.uniform(1.0, 1.4), rng.uniform(1.1, 1.4)
    depth, t = 0.3, 0.02
    yaw = rng.uniform(-0.3, 0.3)
    c, s = math.cos(yaw), math.sin(yaw)

    def place(local_x, local_y, z):
        return (d * c + local_x * c - local_y * s, d * s + local_x * s + local_y * c, z)

    wood = _COLOURS["wood"]
    parts = [
        _box("back", place(depth, 0, height / 2), (t, width, height), wood, yaw),
        _box("side_left", place(depth / 2, width / 2, height / 2), (depth, t, height), wood, yaw),
        _box("side_right", place(depth / 2, -width / 2, height / 2), (depth, t, height), wood, yaw),
    ]
    n_boards = int(rng.integers(3, 5))
    levels = np.linspace(0.0, height, n_boards + 1)[1:]
    for i, z in enumerate(levels):
        parts.append(_box(f"board{i}", place(depth / 2, 0, z), (depth, width, t), wood, yaw))
    for i in range(_N_ITEMS[clutter]):
        z = float(rng.choice(np.concatenate([[0.0], levels[:-1]]))) + t / 2
        lx, ly = rng.uniform(0.05, depth - 0.05), rng.uniform(-width / 2 + 0.08, width / 2 - 0.08)
        item = _random_item(rng, f"book{i}", (0, 0), (0, 0), z)
        item["position"][:2] = list(place(lx, ly, 0)[:2])
        parts.append(item)
    return parts


def _bin_family(rng, clutter) -> list[dict]:
    cx, cy = rng.uniform(0.45, 0.55), rng.uniform(-0.15, 0.15)
    lx, ly, h, t = rng.uniform(0.35, 0.45), rng.uniform(0.5, 0.7), rng.uniform(0.25, 0.4), 0.015
    colour = _COLOURS["bin"]
    parts = [
        _box("bin_wall_front", (cx - lx / 2, cy, h / 2), (t, ly, h), colour),
        _box("bin_wall_back", (cx + lx / 2, cy, h / 2), (t, ly, h), colour),
        _box("bin_wall_left", (cx, cy + ly / 2, h / 2), (lx, t, h), colour),
        _box("bin_wall_right", (cx, cy - ly / 2, h / 2), (lx, t, h), colour),
    ]
    for i in range(_N_ITEMS[clutter]):
        parts.append(_random_item(rng, f"part{i}", (cx - lx / 2 + 0.06, cx + lx / 2 - 0.06),
                                  (cy - ly / 2 + 0.06, cy + ly / 2 - 0.06), 0.0))
    if clutter != "low":
        side = 1 if cy < 0 else -1
        parts.append(_box("tote", (rng.uniform(0.3, 0.5), side * rng.uniform(0.45, 0.6), 0.1), (0.3, 0.25, 0.2),
                          [0.8, 0.3, 0.2]))
    return parts


def _cage_family(rng, clutter) -> list[dict]:
    half_x, half_y, top = rng.uniform(0.5, 0.6), rng.uniform(0.5, 0.65), rng.uniform(1.0, 1.2)
    metal, r = _COLOURS["metal"], 0.025
    cx = 0.15
    parts = []
    for i, (sx, sy) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)]):
        parts.append({"type": "cylinder", "name": f"post{i}", "position": [cx + sx * half_x, sy * half_y, top / 2],
                      "radius": r, "length": top, "color": metal})
    parts.append(_box("top_front", (cx + half_x, 0, top), (0.05, 2 * half_y, 0.05), metal))
    parts.append(_box("top_back", (cx - half_x, 0, top), (0.05, 2 * half_y, 0.05), metal))
    parts.append(_box("top_left", (cx, half_y, top), (2 * half_x, 0.05, 0.05), metal))
    parts.append(_box("top_right", (cx, -half_y, top), (2 * half_x, 0.05, 0.05), metal))
    n_bars = {"low": 1, "medium": 3, "high": 9}[clutter]
    for i in range(n_bars):
        z = rng.uniform(0.35, 0.9)
        if i % 2 == 0:  # horizontal bars across the front opening: narrow passages
            parts.append({"type": "capsule", "name": f"bar{i}", "position": [cx + half_x, 0.0, z], "radius": 0.02,
                          "length": 2 * half_y, "orientation": {"w": math.cos(math.pi / 4), "x": math.sin(math.pi / 4),
                                                               "y": 0.0, "z": 0.0}, "color": metal})
        else:
            side = rng.choice([-1, 1])
            parts.append({"type": "capsule", "name": f"bar{i}", "position": [cx, side * half_y, z], "radius": 0.02,
                          "length": 2 * half_x, "orientation": {"w": math.cos(math.pi / 4), "x": 0.0,
                                                               "y": math.sin(math.pi / 4), "z": 0.0}, "color": metal})
    if clutter == "high":
        parts.append(_box("fixture", (rng.uniform(0.45, 0.6), rng.uniform(-0.3, 0.3), 0.12), (0.25, 0.2, 0.24),
                          [0.75, 0.6, 0.2]))
        parts.append(_box("overhead_plate", (0.3, 0.0, rng.uniform(0.75, 0.8)), (1.0, 1.2, 0.03), metal))
        parts.append(_box("side_panel", (0.2, rng.choice([-1, 1]) * 0.45, 0.45), (0.6, 0.03, 0.9), metal))
    for i in range(_N_ITEMS[clutter] // 2):
        parts.append(_random_item(rng, f"item{i}", (0.3, 0.65), (-0.45, 0.45), 0.0))
    return parts


def _kitchen_family(rng, clutter) -> list[dict]:
    wall_x = rng.uniform(0.6, 0.75)
    wall = _COLOURS["wall"]
    cab_bottom, cab_depth = rng.uniform(0.65, 0.8), rng.uniform(0.3, 0.4)
    parts = [
        _box("wall", (wall_x + 0.05, 0, 0.75), (0.1, 1.6, 1.5), wall),
        _box("cabinet", (wall_x - cab_depth / 2, 0, cab_bottom + 0.25), (cab_depth, 1.2, 0.5), [0.9, 0.9, 0.9]),
        _box("shelf", (wall_x - 0.12, 0, rng.uniform(0.35, 0.45)), (0.24, 0.9, 0.02), _COLOURS["wood"]),
    ]
    if clutter != "low":
        parts.append(_box("side_cabinet", (0.45, rng.choice([-1, 1]) * 0.62, 0.35), (0.5, 0.3, 0.7), [0.9, 0.9, 0.9]))
    for i in range(_N_ITEMS[clutter] + 1):
        parts.append(_random_item(rng, f"utensil{i}", (0.3, wall_x - 0.1), (-0.5, 0.5), 0.0))
    return parts


_FAMILY_BUILDERS = {
    "table": _table_family,
    "bookshelf": _bookshelf_family,
    "bin": _bin_family,
    "cage": _cage_family,
    "kitchen": _kitchen_family,
}


def generate_scene(family: str, seed: int, clutter: ClutterLevel = "medium", name: str | None = None) -> Scene:
    """A procedurally generated scene of ``family`` (one of :data:`FAMILIES`), seeded.

    Obstacles keep clear of the robot's base (a 0.25 m radius column around the z axis),
    where any obstacle would collide with every configuration.
    """
    if family not in _FAMILY_BUILDERS:
        raise ValueError(f"unknown scene family {family!r}; choose one of {', '.join(FAMILIES)}")
    if clutter not in _N_ITEMS:
        raise ValueError(f"unknown clutter level {clutter!r}; choose low, medium or high")
    rng = np.random.default_rng(seed)
    parts = _FAMILY_BUILDERS[family](rng, clutter) + _surroundings(rng, clutter)
    obstacles = [_mount_table()] + [o for o in parts if _clear_of_base(o)]
    return Scene(name=name or f"{family}-{clutter}-{seed}", family=family, clutter=clutter, obstacles=obstacles)


def _surroundings(rng: np.random.Generator, clutter: ClutterLevel) -> list[dict]:
    """What stands around the robot in any workcell: a back wall, side clutter on the table."""
    parts = [_box("back_wall", (rng.uniform(-0.5, -0.4), 0, 0.6), (0.05, 1.8, 1.2), _COLOURS["wall"])]
    n = {"low": 2, "medium": 4, "high": 10}[clutter]
    for i in range(n):
        side = 1 if i % 2 == 0 else -1
        parts.append(_random_item(rng, f"side{i}", (-0.35, 0.35), tuple(sorted((side * 0.35, side * 0.7))), 0.0))
    return parts


def _clear_of_base(obstacle: dict) -> bool:
    x, y = obstacle["position"][:2]
    return math.hypot(x, y) > 0.25


def default_training_scenes(n_procedural: int = 20) -> list[Scene]:
    """The default model's training scenes: the ten built-ins plus seeded procedural ones
    (families in turn, clutter low/medium/high in turn, seeds 1000 + i)."""
    scenes = [load_scene(s) for s in builtin_scene_ids()]
    clutters: tuple[ClutterLevel, ...] = ("low", "medium", "high")
    for i in range(n_procedural):
        family, clutter = FAMILIES[i % len(FAMILIES)], clutters[(i // len(FAMILIES)) % 3]
        scenes.append(generate_scene(family, 1000 + i, clutter, name=f"proc-{family}-{clutter}-{1000 + i}"))
    return scenes


def unseen_test_scenes() -> list[Scene]:
    """Five procedural scenes, one per family (seeds 9000+), that no training set contains."""
    clutters: tuple[ClutterLevel, ...] = ("medium", "low", "medium", "low", "medium")
    return [generate_scene(f, 9000 + i, c, name=f"unseen-{f}-{9000 + i}")
            for i, (f, c) in enumerate(zip(FAMILIES, clutters))]


# ---------------------------------------------------------------------------------------
# Randomised workcells: the scene field's training and evaluation scenes.

#: Seeds of the scene field's training workcells and of the held-out evaluation ones; the
#: ranges do not overlap, so no evaluation workcell is ever trained on.
WORKCELL_TRAIN_SEEDS = range(0, 100_000)
WORKCELL_TEST_SEEDS = range(900_000, 1_000_000)


def _random_colour(rng: np.random.Generator, base: list[float] | None = None) -> list[float]:
    if base is None or rng.random() < 0.4:
        return [float(c) for c in rng.uniform(0.1, 0.95, 3)]
    return [float(c) for c in np.clip(np.asarray(base) + rng.normal(0, 0.12, 3), 0.05, 1.0)]


def _workcell_extras(rng: np.random.Generator) -> list[dict]:
    """What a real cell adds: walls present, absent or moved; floating and thin parts."""
    parts = []
    wall_colour = _random_colour(rng, _COLOURS["wall"])
    if rng.random() < 0.55:  # back wall, moved and turned
        x, yaw = rng.uniform(-0.75, -0.32), rng.uniform(-0.35, 0.35)
        parts.append(_box("back_wall", (x, rng.uniform(-0.3, 0.3), rng.uniform(0.4, 0.8)),
                          (0.05, rng.uniform(1.0, 1.8), rng.uniform(0.8, 1.6)), wall_colour, yaw))
    for side in (-1, 1):  # side walls, sometimes
        if rng.random() < 0.2:
            parts.append(_box(f"side_wall{side}", (rng.uniform(-0.2, 0.5), side * rng.uniform(0.55, 0.95),
                                                    rng.uniform(0.3, 0.7)),
                              (rng.uniform(0.6, 1.4), 0.04, rng.uniform(0.6, 1.4)), wall_colour, rng.uniform(-0.2, 0.2)))
    for i in range(int(rng.integers(0, 3))):  # floating boxes: no support to infer them from
        r, a = rng.uniform(0.3, 0.8), rng.uniform(-math.pi, math.pi)
        size = rng.uniform(0.05, 0.2, 3)
        parts.append(_box(f"floating{i}", (r * math.cos(a), r * math.sin(a), rng.uniform(0.15, 0.9)), size,
                          _random_colour(rng), rng.uniform(0, math.pi)))
    if rng.random() < 0.3:  # a thin board or beam across part of the cell
        r, a = rng.uniform(0.35, 0.75), rng.uniform(-math.pi, math.pi)
        size = (rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.6), rng.uniform(0.015, 0.03))
        if rng.random() < 0.5:
            size = (size[0], size[2], size[1])  # standing on edge
        parts.append(_box("board", (r * math.cos(a), r * math.sin(a), rng.uniform(0.1, 0.9)), size,
                          _random_colour(rng, _COLOURS["wood"]), rng.uniform(0, math.pi)))
    for i in range(int(rng.integers(0, 6))):  # loose items anywhere on the table
        parts.append(_random_item(rng, f"loose{i}", (-0.8, 1.0), (-0.9, 0.9), 0.0))
    return parts


def generate_workcell(seed: int, name: str | None = None) -> Scene:
    """A randomised workcell: any family and clutter, the surroundings randomised.

    Families as :func:`generate_scene` builds them, then recoloured (each colour perturbed
    or replaced), plus a back wall that is present, absent or moved, side walls, floating
    boxes, thin boards and loose items. The table under the robot is always there (its top
    is z = 0). Seeds in :data:`WORKCELL_TRAIN_SEEDS` train, :data:`WORKCELL_TEST_SEEDS`
    evaluate.

    Example:
        >>> generate_workcell(900_000).name
        'workcell-900000'
    """
    rng = np.random.default_rng([seed, 7])
    family = FAMILIES[int(rng.integers(len(FAMILIES)))] if rng.random() < 0.85 else None
    clutter: ClutterLevel = ("low", "medium", "high")[int(rng.choice(3, p=[0.4, 0.4, 0.2]))]
    parts = _FAMILY_BUILDERS[family](rng, clutter) if family else []
    palette: dict[tuple, list[float]] = {}
    for part in parts:
        key = tuple(part["color"])
        palette.setdefault(key, _random_colour(rng, part["color"]))
        part["color"] = palette[key]
    parts += _workcell_extras(rng)
    table = _mount_table()
    table["color"] = _random_colour(rng, _COLOURS["table"])
    # Shapes beyond primitives and textured surfaces come from a stream of their own, so that
    # the primitives of a seed are the ones it always had.
    extra_rng = np.random.default_rng([seed, 11])
    parts += _unfamiliar_shapes(extra_rng)
    obstacles = [table] + [o for o in parts if _clear_of_base(o) and _clear_of_robot(o)]
    _texture_surfaces(extra_rng, obstacles)
    return Scene(name=name or f"workcell-{seed}", family=family or "open", clutter=clutter, obstacles=obstacles)


def _mesh_dict(name: str, mesh, position, colour) -> dict:
    return {"type": "mesh", "name": name, "position": list(map(float, position)),
            "vertices": np.round(mesh.vertices, 5).tolist(), "faces": mesh.faces.tolist(), "color": colour}


def _random_mesh(rng: np.random.Generator, name: str, position) -> dict:
    """A watertight low-poly mesh: a ring, a lumpy convex blob, a curved sheet or a bent bar."""
    import trimesh

    kind = rng.choice(["ring", "blob", "sheet", "bar"])
    if kind == "ring":
        major = rng.uniform(0.08, 0.25)
        mesh = trimesh.creation.torus(major, rng.uniform(0.015, 0.05), major_sections=24, minor_sections=8)
    elif kind == "blob":
        mesh = trimesh.convex.convex_hull(rng.normal(0, 1, (24, 3)) * rng.uniform(0.04, 0.16, 3))
    elif kind == "sheet":   # a thick cylindrical arc: a curved panel
        radius, height, thick = rng.uniform(0.2, 0.5), rng.uniform(0.2, 0.7), rng.uniform(0.02, 0.05)
        angles = np.linspace(-1, 1, 12) * rng.uniform(0.4, 1.2)
        ring = [(r, z) for r in (radius, radius - thick) for z in (-height / 2, height / 2)]
        vertices = np.array([(r * math.cos(t) - radius, r * math.sin(t), z) for t in angles for r, z in ring])
        faces = []
        for k in range(len(angles) - 1):
            a, b = 4 * k, 4 * k + 4      # corners: 0 outer bottom, 1 outer top, 2 inner bottom, 3 inner top
            for i, j in ((0, 1), (1, 3), (3, 2), (2, 0)):
                faces += [(a + i, b + i, b + j), (a + i, b + j, a + j)]
        last = 4 * (len(angles) - 1)
        faces += [(0, 1, 3), (0, 3, 2), (last, last + 3, last + 1), (last, last + 2, last + 3)]
        mesh = trimesh.Trimesh(vertices, np.array(faces))
        trimesh.repair.fix_normals(mesh)
    else:                   # a bar bent in an L (two boxes that touch, never overlap)
        w = rng.uniform(0.03, 0.08)
        a, b = rng.uniform(0.15, 0.45, 2)
        mesh = trimesh.util.concatenate([trimesh.creation.box((a, w, w), trimesh.transformations.translation_matrix(
            (w / 2 + a / 2, 0, 0))), trimesh.creation.box((w, w, b), trimesh.transformations.translation_matrix((0, 0, b / 2)))])
        mesh = trimesh.convex.convex_hull(mesh.vertices) if rng.random() < 0.3 else mesh
    rotation = trimesh.transformations.random_rotation_matrix(rng.random(3))
    mesh.apply_transform(rotation)
    return _mesh_dict(name, mesh, position, _random_colour(rng))


def _machine(rng: np.random.Generator, name: str) -> list[dict]:
    """Another machine or a piece of furniture beside the robot: a composite of primitives."""
    r, a = rng.uniform(0.55, 0.9), rng.uniform(-math.pi, math.pi)
    x, y, yaw = r * math.cos(a), r * math.sin(a), rng.uniform(-math.pi, math.pi)
    colour = _random_colour(rng, _COLOURS["metal"])
    if rng.random() < 0.5:   # a machine: a cabinet, a column and an arm reaching out
        w, d, h = rng.uniform(0.2, 0.45), rng.uniform(0.2, 0.45), rng.uniform(0.2, 0.6)
        column = rng.uniform(0.3, 0.7)
        reach = rng.uniform(0.15, 0.4)
        c, s = math.cos(yaw), math.sin(yaw)
        return [_box(f"{name}_cabinet", (x, y, h / 2), (w, d, h), colour, yaw),
                {"type": "cylinder", "name": f"{name}_column", "position": [x, y, h + column / 2],
                 "radius": rng.uniform(0.03, 0.07), "length": column, "color": colour},
                _box(f"{name}_arm", (x + c * reach / 2, y + s * reach / 2, h + column), (reach, 0.06, 0.06),
                     _random_colour(rng), yaw)]
    # a stool or a small table: a top on four legs
    size, height = rng.uniform(0.25, 0.55), rng.uniform(0.3, 0.75)
    parts = [_box(f"{name}_top", (x, y, height), (size, size, 0.03), _random_colour(rng, _COLOURS["wood"]), yaw)]
    c, s = math.cos(yaw), math.sin(yaw)
    for i, (u, v) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        lx, ly = 0.4 * size * u, 0.4 * size * v
        parts.append(_box(f"{name}_leg{i}", (x + c * lx - s * ly, y + s * lx + c * ly, height / 2),
                          (0.03, 0.03, height), colour, yaw))
    return parts


def _unfamiliar_shapes(rng: np.random.Generator) -> list[dict]:
    """Meshes and composite machines in about half of the workcells."""
    parts: list[dict] = []
    for i in range(int(rng.choice(4, p=[0.5, 0.3, 0.15, 0.05]))):
        r, a = rng.uniform(0.3, 0.85), rng.uniform(-math.pi, math.pi)
        parts.append(_random_mesh(rng, f"mesh{i}", (r * math.cos(a), r * math.sin(a), rng.uniform(0.05, 0.8))))
    if rng.random() < 0.25:
        parts += _machine(rng, "machine")
    return parts


def _texture_surfaces(rng: np.random.Generator, obstacles: list[dict]) -> None:
    """Procedural textures (:class:`Texture`) on the table, the walls and some obstacles."""
    for o in obstacles:
        name = o.get("name") or ""
        chance = 0.5 if name == "table" or "wall" in name else 0.25
        if rng.random() < chance:
            o["texture"] = {"builtin": str(rng.choice(["checker", "gradient", "noise", "grid"])),
                            "color2": _random_colour(rng, o["color"]), "repeat": float(rng.uniform(1, 12)),
                            "density": float(rng.uniform(0.1, 0.6))}


def _clear_of_robot(obstacle: dict) -> bool:
    # Nothing floats through the column the robot's first links occupy.
    x, y, z = obstacle["position"]
    return math.hypot(x, y) > 0.3 or z < 0.0


def workcell_scenes(seeds: range | list[int]) -> list[Scene]:
    """:func:`generate_workcell` for each seed."""
    return [generate_workcell(int(s)) for s in seeds]
