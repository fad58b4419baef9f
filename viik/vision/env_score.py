"""Environment-collision scores of configurations from a distance grid and link spheres.

For a configuration q with link spheres (c_s(q), r_s) (:mod:`viik.robot.spheres`, the links
that can touch the environment) and a signed-distance grid D of the workcell (predicted
from the images by :mod:`viik.vision.scene_field`, or exact), the score is the largest predicted
penetration, in metres:

    score(q) = max_s ( r_s + margin - D(c_s(q)) )          < 0: predicted free

with D read by trilinear interpolation of the grid's nodes (outside the grid the distance
is taken as its truncation: nothing is known to be there). ``margin`` trades the recall of
free configurations against the collisions among those called free; the model card holds
the value chosen on validation scenes. A calibrated probability is
sigmoid(score / temperature), also from the model card.

Example:
    >>> from viik.vision.grid import GridSpec
    >>> spec = GridSpec((-1.0, -1.0, -0.1), 0.05, (43, 43, 31))
    >>> free_space = np.full(spec.shape, 0.15, np.float32)
    >>> float(environment_scores(free_space, spec, np.zeros((1, 7)), margin=0.0, robot=PANDA)[0]) < 0
    True
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from viik.robot import PANDA, Robot
from viik.robot.sphere_kernels import max_penetrations, trilinear
from viik.robot.spheres import SphereModel
from viik.vision.grid import GridSpec

__all__ = ["interpolate_grid", "environment_scores", "sphere_penetrations", "FieldScorer", "ENV_SPHERE_LINKS",
           "ARM_LINKS", "HAND_LINKS"]

#: The Panda's links scored against the environment: all but panda_link0, bolted to the table
#: (a robot's ``env_links``).
ENV_SPHERE_LINKS = PANDA.env_links
#: The arm (links 1-6) differs between the IK solutions of one target; link 7, the hand and
#: the fingers are rigid with the TCP, so they sit at the target in every solution and are
#: judged once per target (a robot's ``arm_links`` and ``tcp_rigid_links``).
ARM_LINKS = PANDA.arm_links
HAND_LINKS = PANDA.tcp_rigid_links


def interpolate_grid(grid: np.ndarray, spec: GridSpec, points: np.ndarray, outside: float | None = None) -> np.ndarray:
    """Trilinear interpolation of grid (X, Y, Z) at points (..., 3); ``outside`` beyond the
    outermost nodes, or the edge values extended where ``outside`` is None.

    With ``outside``: :func:`viik.robot.sphere_kernels.trilinear`, the numbers of scipy's
    ``map_coordinates`` (order 1, mode "constant") in a quarter of the time; without:
    ``map_coordinates`` (order 1, mode "nearest").
    """
    if outside is not None:
        flat = np.ascontiguousarray(np.reshape(points, (-1, 3)), dtype=float)
        out = trilinear(np.ascontiguousarray(grid, np.float32), np.asarray(spec.lo, float), float(spec.step), flat,
                        float(outside))
        return out.reshape(np.shape(points)[:-1])
    from scipy.ndimage import map_coordinates

    flat = (np.asarray(points, np.float32).reshape(-1, 3) - np.asarray(spec.lo, np.float32)) / np.float32(spec.step)
    # "nearest" extends the edge values.
    out = map_coordinates(np.asarray(grid, np.float32), flat.T, order=1, mode="nearest", prefilter=False)
    return out.astype(np.float64).reshape(np.shape(points)[:-1])


def sphere_penetrations(grid: np.ndarray, spec: GridSpec, transforms: np.ndarray, margin: float,
                        spheres: SphereModel, outside: float = 0.15,
                        links: tuple[int, ...] = ENV_SPHERE_LINKS) -> tuple[np.ndarray, np.ndarray]:
    """(N, S') predicted penetrations r_s + margin - D(c_s) of the spheres on ``links``, and their
    link indices (S',): one grid lookup per sphere, from which any subset's score is a max."""
    idx = spheres.subset(links)
    centres = spheres.world_centres_from_transforms(transforms, links)[:, idx]
    return spheres.radii[idx] + margin - interpolate_grid(grid, spec, centres, outside), spheres.link[idx]


def environment_scores(grid: np.ndarray, spec: GridSpec, q: np.ndarray, margin: float = 0.0,
                       spheres: SphereModel | None = None, outside: float = 0.15,
                       transforms: np.ndarray | None = None, links: tuple[int, ...] = ENV_SPHERE_LINKS,
                       *, robot: Robot) -> np.ndarray:
    """(N,) scores (metres, < 0 predicted free) of (N, dof) configurations; see the module docstring.

    ``transforms`` (N, L, 4, 4), when the caller already has the link frames, skips FK;
    ``links`` restricts the score to some links (indices into the sphere model's links).
    """
    spheres = spheres or robot.sphere_model()
    idx = spheres.subset(links)
    if transforms is None:
        centres = spheres.world_centres(q, robot)[:, idx]
    else:
        centres = spheres.world_centres_from_transforms(transforms)[:, idx]
    d = interpolate_grid(grid, spec, centres, outside)
    return (spheres.radii[idx] + margin - d).max(-1)


@dataclass(frozen=True)
class FieldScorer:
    """The score above for one workcell's grid, whole robot and arm alone: everything needed
    to score configurations, small enough (a 43 x 43 x 31 float32 grid, about 230 KB) to hand
    to the check workers, so that map mode scores the configurations it keeps where it checked
    them.

    Example:
        >>> from viik.vision.grid import GridSpec
        >>> from viik.robot.spheres import load_sphere_model
        >>> spec = GridSpec((-1.0, -1.0, -0.1), 0.05, (43, 43, 31))
        >>> scorer = FieldScorer(np.full(spec.shape, 0.15, np.float32), spec, 0.0, load_sphere_model(), 0.15,
        ...                      PANDA.env_links, PANDA.arm_links)
        >>> env, arm = scorer.scores(PANDA.frames(np.zeros((2, 7)))[:, :len(PANDA.link_names)])
        >>> bool((env < 0).all() and (arm <= env).all())
        True
    """

    grid: np.ndarray
    spec: GridSpec
    margin: float
    spheres: SphereModel
    truncation: float
    env_links: tuple[int, ...]
    arm_links: tuple[int, ...]
    #: Names this scorer's grid for the check workers' caches (unique per image code in the
    #: serving process; "" for none), so that the grid crosses to each worker once.
    token: str = field(default="", compare=False)

    @functools.cached_property
    def _grid32(self) -> np.ndarray:
        return np.ascontiguousarray(self.grid, np.float32)

    @functools.cached_property
    def _sphere_sets(self) -> dict:
        return {}

    def _spheres_on(self, links: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(link, link-frame centre, radius + margin, on the arm) of the spheres on ``links``,
        kept per link set (a scorer serves many batches)."""
        hit = self._sphere_sets.get(links)
        if hit is None:
            idx = self.spheres.subset(links)
            link = self.spheres.link[idx]
            hit = self._sphere_sets[links] = (
                np.ascontiguousarray(link), np.ascontiguousarray(self.spheres.centre[idx], float),
                self.spheres.radii[idx] + self.margin, np.isin(link, self.arm_links))
        return hit

    def _max_penetrations(self, transforms: np.ndarray, links: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        link, local, radii, arm = self._spheres_on(links)
        return max_penetrations(np.asarray(transforms, float), link, local, radii, arm, self._grid32,
                                np.asarray(self.spec.lo, float), float(self.spec.step), float(self.truncation))

    def scores(self, transforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(whole-robot score (N,), arm score (N,)) from (N, L, 4, 4) link transforms: the max of
        :func:`sphere_penetrations` over all scored spheres, and over the arm's (-inf without
        any); one compiled pass (:func:`viik.robot.sphere_kernels.max_penetrations`)."""
        return self._max_penetrations(transforms, self.env_links)

    def arm_scores(self, transforms: np.ndarray) -> np.ndarray:
        """The arm score of :meth:`scores` alone (N,): only the arm's spheres are read (64 of
        the Panda's 92), for callers that judge the arm without the hand."""
        if not self.arm_links:
            return np.full(len(transforms), -np.inf)
        return self._max_penetrations(transforms, tuple(self.arm_links))[0]

    def scores_at_one_pose(self, transforms: np.ndarray, rigid_links: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`scores` of configurations that all put the TCP at one pose (exact solutions of
        one target): the ``rigid_links`` (rigid with the TCP: the Panda's link 7, hand and
        fingers) sit at the same place in every one, so their spheres are read once, from the
        first configuration, and only the rest per configuration (equal to :meth:`scores` to
        the solutions' pose error)."""
        moving = tuple(link for link in self.env_links if link not in rigid_links)
        fixed = tuple(link for link in self.env_links if link in rigid_links)
        if not len(transforms) or not fixed or not set(self.arm_links) <= set(moving):
            return self.scores(transforms)
        whole, arm_score = self._max_penetrations(transforms, moving)
        hand, _ = self._max_penetrations(transforms[:1], fixed)
        return np.maximum(whole, hand[0]), arm_score
