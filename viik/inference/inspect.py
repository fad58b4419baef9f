"""The inspector: what viik sees, drawn over the user's own images.

For one image set and its rig, per view: the image; the robot's outline at a given joint
state, projected through the view's calibration (a calibration error shows as an offset
between the outline and the robot in the image); the predicted obstacle surface (grid nodes
within a few centimetres of the field's zero level) coloured by distance to the camera;
space fewer than two views see, shaded; and, with a target, a handful of returned goals
(green: predicted free, red: predicted colliding; with a scene a ring at the hand where FCL
finds the goal free, a cross where it collides). Below, a top-down and a side map of the
predicted occupancy, against the exact one when a scene is given.

The calibration number: for each view, the mean image-gradient magnitude on the projected
outline of the robot (the union of its links' convex hulls) divided by its mean on the same
outline shifted by 6 pixels (of a 320-pixel-wide view) in eight directions:

    agreement_v = mean_{p in O} |grad I|(p) / mean_s mean_{p in O + s} |grad I|(p)

About 1 means the outline sits on no more edges than anywhere near it (the calibration, or
the joint state, is off); clearly above 1 means it follows the robot's silhouette. The
overall number is the median over the views.

Example:
    >>> colour_by_depth(np.array([1.0, 2.0]), 1.0, 2.0).shape
    (2, 3)
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np

from viik.inference.solve_options import SolveOptions
from viik.vision.grid import grid_points
from viik.vision.photometric import resample
from viik.vision.rig import CameraRig, CameraView

__all__ = ["Inspection", "inspect_images", "colour_by_depth", "DISPLAY_WIDTH"]

#: Width (pixels) each view is drawn at; the calibration number's shift is 6 of these.
DISPLAY_WIDTH = 320
_SHIFTS = [(6, 0), (-6, 0), (0, 6), (0, -6), (4, 4), (-4, 4), (4, -4), (-4, -4)]
#: Grid nodes whose predicted distance is within this band (m) are drawn as the obstacle surface.
_SURFACE_BAND = (-0.03, 0.025)
#: The surface and the maps show what stands above the table's top (z = 0), not the table.
_ABOVE_TABLE_M = 0.02


@dataclass
class Inspection:
    """The picture (H, W, 3) uint8 and the data behind it."""

    picture: np.ndarray
    views: list[dict] = field(default_factory=list)
    goals: list[dict] = field(default_factory=list)
    calibration_agreement: float | None = None
    unobserved_share: float = 0.0
    occupancy: dict | None = None

    def png(self) -> bytes:
        from PIL import Image

        buffer = io.BytesIO()
        Image.fromarray(self.picture).save(buffer, format="PNG", optimize=False, compress_level=1)
        return buffer.getvalue()

    def to_json(self) -> dict:
        return {"views": self.views, "goals": self.goals, "calibration_agreement": self.calibration_agreement,
                "unobserved_share": self.unobserved_share, "occupancy": self.occupancy}


def colour_by_depth(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """(N,) depths -> (N, 3) uint8 colours from yellow (near) through orange to purple (far)."""
    t = np.clip((np.asarray(depth, float) - near) / max(far - near, 1e-6), 0, 1)[:, None]
    stops = np.array([[255, 230, 60], [240, 120, 40], [150, 40, 160]], float)
    low = stops[0] + (stops[1] - stops[0]) * np.clip(2 * t, 0, 1)
    return np.where(t < 0.5, low, stops[1] + (stops[2] - stops[1]) * np.clip(2 * t - 1, 0, 1)).astype(np.uint8)


def _stamp(mask: np.ndarray, u: np.ndarray, v: np.ndarray, radius: int) -> None:
    h, w = mask.shape
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            x, y = u + dx, v + dy
            ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            mask[y[ok], x[ok]] = True


def _hull_points(robot) -> list[np.ndarray]:
    """Per link, the vertices of its collision mesh's convex hull (link frame): its silhouette
    from any side is the hull of their projections (up to the link's concavities)."""
    points = []
    for i in range(len(robot.link_names)):
        mesh = robot.link_mesh(i)
        points.append(np.asarray(mesh.convex_hull.vertices if len(mesh.vertices) > 64 else mesh.vertices))
    return points


_HULLS: dict[int, tuple] = {}


def _silhouette(view: CameraView, robot, q: np.ndarray) -> np.ndarray:
    """(H, W) bool: the robot at ``q`` drawn as the union of its links' projected hulls."""
    from PIL import Image, ImageDraw
    from scipy.spatial import ConvexHull, QhullError

    held = _HULLS.get(id(robot))
    if held is None or held[0] is not robot:
        held = _HULLS[id(robot)] = (robot, _hull_points(robot))
    transforms = robot.link_transforms(np.asarray(q, float)[None])[0]
    canvas = Image.new("1", (view.width, view.height), 0)
    draw = ImageDraw.Draw(canvas)
    for T, local in zip(transforms, held[1]):
        world = local @ T[:3, :3].T + T[:3, 3]
        uv, depth = view.project(world)
        if (depth <= 0.05).any() or len(uv) < 3:
            continue
        try:
            hull = uv[ConvexHull(uv).vertices]
        except QhullError:
            continue
        draw.polygon([tuple(p) for p in hull], fill=1)
    return np.asarray(canvas, bool)


def _outline(mask: np.ndarray) -> np.ndarray:
    inner = mask.copy()
    inner[1:] &= mask[:-1]
    inner[:-1] &= mask[1:]
    inner[:, 1:] &= mask[:, :-1]
    inner[:, :-1] &= mask[:, 1:]
    return mask & ~inner


def _edges(image: np.ndarray) -> np.ndarray:
    grey = image.astype(np.float64).mean(axis=2)
    gx = np.zeros_like(grey)
    gy = np.zeros_like(grey)
    gx[:, 1:-1] = grey[:, 2:] - grey[:, :-2]
    gy[1:-1] = grey[2:] - grey[:-2]
    return np.hypot(gx, gy)


def _agreement(edges: np.ndarray, outline: np.ndarray) -> float | None:
    ys, xs = np.nonzero(outline)
    if len(xs) < 20:
        return None
    h, w = edges.shape

    def mean_at(dx: int, dy: int) -> float:
        x, y = xs + dx, ys + dy
        ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        return float(edges[y[ok], x[ok]].mean()) if ok.any() else 0.0

    shifted = np.mean([mean_at(dx, dy) for dx, dy in _SHIFTS])
    return float(mean_at(0, 0) / max(shifted, 1e-6))


def _draw_polyline(image: np.ndarray, points: np.ndarray, colour) -> None:
    from PIL import Image, ImageDraw

    pil = Image.fromarray(image)
    ImageDraw.Draw(pil).line([tuple(p) for p in points], fill=tuple(colour), width=2)
    image[:] = np.asarray(pil)


def _view_panel(engine, code, view: CameraView, image: np.ndarray, nodes: np.ndarray, robot_spheres, goals) -> tuple:
    """(panel (H, W, 3), data) of one view drawn at DISPLAY_WIDTH."""
    scale = DISPLAY_WIDTH / view.width
    display = view.resampled(DISPLAY_WIDTH, max(1, round(view.height * scale)))
    panel = resample(np.ascontiguousarray(image), display.width, display.height).copy()
    edges = _edges(panel)
    grid = code.predicted_grid if code.predicted_grid is not None else code.grid
    step = engine.field_spec.step
    uv, depth = display.project(nodes)
    inside = (depth > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < display.width) & (uv[:, 1] >= 0) & \
        (uv[:, 1] < display.height)
    data: dict = {"name": view.name, "width": view.width, "height": view.height}
    if code.observed is not None:
        hidden = inside & ~code.observed.reshape(-1)
        mask = np.zeros(panel.shape[:2], bool)
        if hidden.any():
            radius = int(np.clip(np.median(display.intrinsics[0, 0] * step / 2 / depth[hidden]), 1, 8))
            _stamp(mask, uv[hidden, 0].astype(int), uv[hidden, 1].astype(int), radius)
        panel[mask] = (0.45 * panel[mask] + 0.55 * np.array([90, 90, 110])).astype(np.uint8)
        data["unobserved_pixels"] = float(mask.mean())
    d = grid.reshape(-1)
    # the table top (z = 0) is in every workcell: left out, so the obstacles on it stand out
    surface = inside & (d > _SURFACE_BAND[0]) & (d < _SURFACE_BAND[1]) & (nodes[:, 2] > _ABOVE_TABLE_M)
    if surface.any():
        order = np.argsort(-depth[surface])             # far first: the near ones are drawn over them
        u = uv[surface, 0][order].astype(int)
        v = uv[surface, 1][order].astype(int)
        colours = colour_by_depth(depth[surface][order], float(depth[surface].min()), float(depth[surface].max()))
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                x, y = np.clip(u + dx, 0, display.width - 1), np.clip(v + dy, 0, display.height - 1)
                panel[y, x] = colours
    data["surface_nodes"] = int(surface.sum())
    if robot_spheres is not None:
        silhouette = _outline(_silhouette(display, engine.robot, robot_spheres))
        data["calibration_agreement"] = _agreement(edges, silhouette)
        panel[silhouette] = (0, 230, 255)
    for goal in goals:
        points, _ = display.project(goal["frames"])
        colour = (60, 220, 60) if goal["predicted_free"] else (235, 50, 50)
        _draw_polyline(panel, points, colour)
        u, v = np.round(points[-1]).astype(int)
        if goal.get("env_collision") is not None:
            from PIL import Image, ImageDraw

            pil = Image.fromarray(panel)
            draw = ImageDraw.Draw(pil)
            if goal["env_collision"]:
                draw.line([(u - 5, v - 5), (u + 5, v + 5)], fill=(255, 255, 255), width=2)
                draw.line([(u - 5, v + 5), (u + 5, v - 5)], fill=(255, 255, 255), width=2)
            else:
                draw.ellipse([u - 5, v - 5, u + 5, v + 5], outline=(255, 255, 255), width=2)
            panel[:] = np.asarray(pil)
    _label(panel, f"{view.name}" + (f"  agreement {data['calibration_agreement']:.2f}"
                                    if data.get("calibration_agreement") is not None else ""))
    return panel, data


def _label(panel: np.ndarray, text: str) -> None:
    from PIL import Image, ImageDraw

    pil = Image.fromarray(panel)
    draw = ImageDraw.Draw(pil)
    draw.rectangle([0, 0, 7 * len(text) + 6, 14], fill=(0, 0, 0))
    draw.text((3, 2), text, fill=(255, 255, 255))
    panel[:] = np.asarray(pil)


def _maps(engine, code, scene) -> tuple[np.ndarray, dict]:
    """Top-down (x right... as seen from above) and side maps of predicted against exact occupancy."""
    spec = engine.field_spec
    grid = code.predicted_grid if code.predicted_grid is not None else code.grid
    above = spec.lo[2] + spec.step * np.arange(spec.shape[2]) > _ABOVE_TABLE_M
    predicted = (grid < 0) & above
    exact = None if scene is None else _exact_occupancy(scene, grid_points(spec)).reshape(spec.shape) & above
    panels, data = [], {}
    for name, axis in (("top", 2), ("side", 1)):
        p = predicted.any(axis=axis)
        rgb = np.full(p.shape + (3,), 30, np.uint8)
        if code.observed is not None:
            rgb[~(code.observed & above).any(axis=axis)] = (70, 70, 90)
        if exact is None:
            rgb[p] = (240, 160, 40)
        else:
            e = exact.any(axis=axis)
            rgb[p & e], rgb[p & ~e], rgb[~p & e] = (235, 235, 235), (235, 60, 60), (60, 110, 240)
            data[name] = {"iou": float((p & e).sum() / max((p | e).sum(), 1))}
        # rows: +y (top map) or +z (side map) upwards; columns: +x to the right
        image = np.ascontiguousarray(np.flipud(rgb.transpose(1, 0, 2)))
        image = np.repeat(np.repeat(image, 5, axis=0), 5, axis=1)
        _label(image, f"{name}: " + ("predicted" if exact is None else "both / predicted only / exact only"))
        panels.append(image)
    height = max(p.shape[0] for p in panels)
    row = np.concatenate([np.pad(p, ((0, height - p.shape[0]), (0, 8), (0, 0))) for p in panels], axis=1)
    return row, data


def _exact_occupancy(scene, nodes: np.ndarray) -> np.ndarray:
    """(N,) bool: inside some obstacle of ``scene`` (primitives in one compiled loop, meshes exactly)."""
    from viik.collision.sdf import PrimitiveTable, obstacle_distance

    table = PrimitiveTable.from_scene(scene)
    inside = np.zeros(len(nodes), bool)
    for o, obstacle in enumerate(scene.obstacles):
        if table.primitive[o]:
            inside |= table.distances(nodes, np.full(len(nodes), o)) < 0
        else:
            inside |= obstacle_distance(obstacle, nodes) < 0
    return inside


def _grid_layout(panels: list[np.ndarray], columns: int) -> np.ndarray:
    rows = []
    for i in range(0, len(panels), columns):
        part = panels[i:i + columns]
        height = max(p.shape[0] for p in part)
        part = [np.pad(p, ((0, height - p.shape[0]), (0, 4), (0, 0))) for p in part]
        width = columns * (DISPLAY_WIDTH + 4)
        row = np.concatenate(part, axis=1)
        rows.append(np.pad(row, ((0, 4), (0, width - row.shape[1]), (0, 0))))
    return np.concatenate(rows, axis=0)


def inspect_images(engine, code, rig: CameraRig, images: list[np.ndarray], joint_state: np.ndarray | None = None,
                   target: np.ndarray | None = None, scene=None, goals: int = 6, seed: int = 0) -> Inspection:
    """Draw the inspection of one encoded image set (module docstring).

    ``images``: (3, H, W) uint8 per view in rig order (as the service decodes them);
    ``joint_state`` (dof,) the robot as it stands in the images; ``target`` a (4, 4) TCP pose
    whose returned goals are drawn; ``scene`` (a :class:`viik.scenes.Scene`) adds the exact
    verdict of each goal and the exact occupancy."""
    robot = engine.robot
    robot_spheres = None if joint_state is None else np.asarray(joint_state, float)
    drawn: list[dict] = []
    if target is not None:
        prepared = engine.scenes.prepare(scene) if scene is not None else None
        (solution,), _ = engine.solve(code, [target], SolveOptions(n=200, refine=True, verify=scene is not None,
                                                                   scene=prepared, seed=seed))
        predicted_free = (solution.env_score < 0) & ~solution.self_collision
        order = np.concatenate([np.flatnonzero(predicted_free)[:(goals + 1) // 2],
                                np.flatnonzero(~predicted_free)[:goals // 2]])
        frames = robot.frames(solution.configurations[order])[:, :, :3, 3]
        for k, i in enumerate(order):
            drawn.append({"configuration": solution.configurations[i].round(6).tolist(),
                          "env_collision_score": float(solution.env_score[i]),
                          "predicted_free": bool(predicted_free[i]),
                          "self_collision": bool(solution.self_collision[i]),
                          "env_collision": None if solution.env_collision is None else bool(solution.env_collision[i]),
                          "valid": bool(solution.valid[i]), "frames": frames[k]})
    nodes = grid_points(engine.field_spec)
    panels, views = [], []
    for view, image in zip(rig.views, images):
        panel, data = _view_panel(engine, code, view, np.asarray(image).transpose(1, 2, 0), nodes, robot_spheres,
                                  drawn)
        panels.append(panel)
        views.append(data)
    maps, occupancy = _maps(engine, code, scene)
    picture = _grid_layout(panels, min(3, len(panels)))
    width = max(picture.shape[1], maps.shape[1])
    picture = np.concatenate([np.pad(picture, ((0, 0), (0, width - picture.shape[1]), (0, 0))),
                              np.pad(maps, ((0, 0), (0, width - maps.shape[1]), (0, 0)))], axis=0)
    agreements = [v["calibration_agreement"] for v in views if v.get("calibration_agreement") is not None]
    for goal in drawn:
        goal.pop("frames")
    return Inspection(picture, views, drawn, float(np.median(agreements)) if agreements else None,
                      float(1 - code.observed.mean()) if code.observed is not None else 0.0, occupancy)
