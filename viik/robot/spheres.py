"""A sphere model of the robot's links, fitted to their meshes, and its world placement.

Each link is covered by a few spheres (cuRobo's Panda model is the reference for what a
good one looks like; ours is fitted to our own meshes). Fitting, per link: Lloyd's k-means
on points sampled from the mesh surface gives the centres; each sphere's radius is the
largest distance to the surface points assigned to it, so every sampled surface point lies
in at least one sphere (a covering, slightly conservative). The model is frozen in
``viik/assets/panda_spheres.json`` (``viik.robot.spheres.fit_sphere_model`` re-derives it) so
that scores do not change when sampling would.

Two users:
- the environment score: a configuration collides when some sphere's centre is closer to
  an obstacle than its radius plus a margin, read from the scene field's distance grid;
- the self-collision broad phase: two links whose spheres do not overlap (plus a safety
  inflation for the gaps between surface samples) cannot collide, so FCL's narrow phase
  runs only for the rest.

Example:
    >>> from viik.robot import PANDA
    >>> model = load_sphere_model()
    >>> centres = model.world_centres(np.zeros((2, 7)), PANDA)     # (2, S, 3)
    >>> centres.shape[1] == len(model.radii)
    True
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from viik.robot.sphere_kernels import place_spheres

if TYPE_CHECKING:       # the robot module asks this one for its sphere model: no import back at run time
    from viik.robot import Robot

__all__ = ["SphereModel", "load_sphere_model", "fit_sphere_model", "SPHERES_PER_LINK", "SPHERE_MODEL_PATH",
           "SCORING_SPHERE_MODEL_PATH", "spheres_for_link"]

SPHERE_MODEL_PATH = Path(__file__).parents[1] / "assets" / "panda_spheres.json"
#: The finer model the environment score uses (twice the spheres, minimax centres: radii about
#: 2 cm smaller on the big links, so fewer false alarms near obstacles); the broad phase keeps
#: the coarse one, whose fewer sphere pairs are cheaper to test.
SCORING_SPHERE_MODEL_PATH = Path(__file__).parents[1] / "assets" / "panda_spheres_scoring.json"

#: Spheres per link of the Panda, in its link order: more where links are long or oddly shaped.
SPHERES_PER_LINK = {
    "panda_link0": 4, "panda_link1": 5, "panda_link2": 5, "panda_link3": 5, "panda_link4": 5,
    "panda_link5": 7, "panda_link6": 5, "panda_link7": 4, "panda_hand": 6,
    "panda_leftfinger": 2, "panda_rightfinger": 2,
}


@dataclass(frozen=True)
class SphereModel:
    """Spheres fixed in link frames: ``link`` (S,) index into ``links``, ``centre`` (S, 3), ``radii`` (S,)."""

    links: tuple[str, ...]
    link: np.ndarray
    centre: np.ndarray
    radii: np.ndarray

    @functools.cached_property
    def _groups(self) -> list[tuple[int, np.ndarray]]:
        return [(int(li), np.flatnonzero(self.link == li)) for li in np.unique(self.link)]

    def world_centres_from_transforms(self, transforms: np.ndarray, links: tuple[int, ...] | None = None) -> np.ndarray:
        """(N, S, 3) sphere centres from (N, L, 4, 4) link transforms in ``links`` order; with
        ``links``, only those links' spheres are placed (the others' rows are left unset)."""
        transforms = np.asarray(transforms, dtype=float)
        if links is None:
            return place_spheres(transforms, self.link, self.centre)
        out = np.empty((len(transforms), len(self.radii), 3))
        idx = self.subset(links)
        out[:, idx] = place_spheres(transforms, self.link[idx], self.centre[idx])
        return out

    def world_centres(self, q: np.ndarray, robot: Robot) -> np.ndarray:
        """(N, S, 3) sphere centres of (N, dof) configurations of ``robot``."""
        return self.world_centres_from_transforms(robot.chain.link_transforms(np.asarray(q, float), self.links))

    def subset(self, links: tuple[int, ...]) -> np.ndarray:
        """Indices of the spheres on the given link indices."""
        return np.flatnonzero(np.isin(self.link, links))

    def to_json(self) -> dict:
        return {"links": list(self.links), "spheres": [
            {"link": self.links[i], "centre": [round(float(v), 5) for v in c], "radius": round(float(r), 5)}
            for i, c, r in zip(self.link, self.centre, self.radii)]}

    @classmethod
    def from_json(cls, data: dict) -> SphereModel:
        links = tuple(data["links"])
        spheres = data["spheres"]
        return cls(links, np.array([links.index(s["link"]) for s in spheres]),
                   np.array([s["centre"] for s in spheres], float), np.array([s["radius"] for s in spheres], float))


@functools.cache
def load_sphere_model(path: Path = SPHERE_MODEL_PATH) -> SphereModel:
    """The frozen sphere model shipped with the package."""
    return SphereModel.from_json(json.loads(Path(path).read_text()))


def _kmeans(points: np.ndarray, k: int, rng: np.random.Generator, iterations: int = 50) -> np.ndarray:
    # k-means++ seeding, then Lloyd iterations.
    centres = [points[rng.integers(len(points))]]
    for _ in range(k - 1):
        d = np.min(np.linalg.norm(points[:, None] - np.array(centres)[None], axis=-1), axis=1) ** 2
        centres.append(points[rng.choice(len(points), p=d / d.sum())])
    centres = np.array(centres)
    for _ in range(iterations):
        assign = np.linalg.norm(points[:, None] - centres[None], axis=-1).argmin(1)
        centres = np.array([points[assign == j].mean(0) if (assign == j).any() else centres[j] for j in range(k)])
    return centres


def _minimax_centre(points: np.ndarray, iterations: int = 200) -> np.ndarray:
    """Approximate centre of the smallest enclosing sphere (Badoiu & Clarkson, 2003): step
    towards the farthest point by 1/(t+1)."""
    x = points.mean(0)
    for t in range(1, iterations):
        far = points[np.linalg.norm(points - x, axis=1).argmax()]
        x = x + (far - x) / (t + 1)
    return x


def spheres_for_link(robot: Robot, name: str) -> int:
    """Spheres for one link: :data:`SPHERES_PER_LINK` for the Panda, else one per 6 cm of the
    mesh's longest extent (2 to 8)."""
    if name in SPHERES_PER_LINK:
        return SPHERES_PER_LINK[name]
    extent = float(np.ptp(robot.link_mesh(name).vertices, axis=0).max())
    return int(np.clip(round(extent / 0.06), 2, 8))


def fit_sphere_model(robot: Robot, samples: int = 4000, seed: int = 0, multiplier: int = 1,
                     minimax: bool = False) -> SphereModel:
    """Fit the covering described in the module docstring to every link's mesh.

    ``multiplier`` scales :func:`spheres_for_link`; ``minimax`` moves each cluster's centre to
    its smallest enclosing sphere's (smaller radii than the cluster mean's).
    """
    import trimesh

    rng = np.random.default_rng(seed)
    link_index, centres, radii = [], [], []
    for li, name in enumerate(robot.link_names):
        mesh = robot.link_mesh(name)
        surface, _ = trimesh.sample.sample_surface(mesh, samples, seed=int(rng.integers(2**31)))
        points = np.concatenate([surface, mesh.vertices])
        c = _kmeans(points, multiplier * spheres_for_link(robot, name), rng)
        if minimax:
            assign = np.linalg.norm(points[:, None] - c[None], axis=-1).argmin(1)
            c = np.array([_minimax_centre(points[assign == j]) if (assign == j).any() else c[j] for j in range(len(c))])
        # Pull the centres towards the link's interior axis a little: the surface centroid
        # of a thin shell lies inside, but the covering radius is what matters.
        d = np.linalg.norm(points[:, None] - c[None], axis=-1)
        assign = d.argmin(1)
        r = np.array([d[assign == j, j].max() if (assign == j).any() else 0.0 for j in range(len(c))])
        keep = r > 0
        link_index += [li] * int(keep.sum())
        centres.append(c[keep])
        radii.append(r[keep])
    return SphereModel(robot.link_names, np.array(link_index), np.concatenate(centres), np.concatenate(radii))


if __name__ == "__main__":  # python -m viik.robot.spheres: refit and write both frozen models
    from viik.robot import PANDA

    SPHERE_MODEL_PATH.write_text(json.dumps(fit_sphere_model(PANDA).to_json(), indent=1) + "\n")
    SCORING_SPHERE_MODEL_PATH.write_text(json.dumps(fit_sphere_model(PANDA, multiplier=2, minimax=True).to_json(),
                                                    indent=1) + "\n")
    print(f"wrote {SPHERE_MODEL_PATH} and {SCORING_SPHERE_MODEL_PATH}")
