"""The cells' posterior free rates (viik.inference.cell_posterior): the formula, the neighbours, the floor."""

import numpy as np

from viik.ik.analytic_ik import cell_solutions, sweep_cells
from viik.inference.cell_posterior import CellPosterior
from viik.inference.map_policy import MapModePolicy
from viik.robot import PANDA

_P = MapModePolicy()
NEIGHBOUR_WEIGHT, PRIOR_FLOOR = _P.posterior_neighbour_weight, _P.posterior_prior_floor
PRIOR_WEIGHT, SHARPNESS = _P.posterior_prior_weight, _P.posterior_sharpness


def test_rates_follow_the_formula_with_neighbours_on_the_same_branch_only():
    # cells 0-1-2 contiguous on branch 0; cell 3 on branch 0 after a gap; cell 4 on branch 1 at cell 1's q7
    first, last, branch = np.array([0, 10, 20, 40, 10]), np.array([9, 19, 29, 49, 19]), np.array([0, 0, 0, 0, 1])
    prior = np.array([0.3, 0.5, 0.7, 0.5, 0.5])
    post = CellPosterior(first, last, branch, prior)
    N, F = np.array([3, 0, 2, 4, 0]), np.array([3, 0, 0, 1, 0])
    post.update(N, F)
    k = NEIGHBOUR_WEIGHT
    expected = np.array([
        (PRIOR_WEIGHT * 0.3 + 3 + k * 0) / (PRIOR_WEIGHT + 3 + k * 0),
        (PRIOR_WEIGHT * 0.5 + k * (3 + 0)) / (PRIOR_WEIGHT + k * (3 + 2)),
        (PRIOR_WEIGHT * 0.7 + 0 + k * 0) / (PRIOR_WEIGHT + 2 + k * 0),
        (PRIOR_WEIGHT * 0.5 + 1) / (PRIOR_WEIGHT + 4),          # after a gap: no neighbours
        0.5,                                                    # another branch: nothing seen
    ])
    np.testing.assert_allclose(post.rates(), expected)
    np.testing.assert_allclose(post.weights(), 10 * expected ** SHARPNESS)
    w = 10 * expected ** SHARPNESS
    assert abs(post.expected_rate() - (w * expected).sum() / w.sum()) < 1e-12


def test_no_cell_is_ever_ruled_out_and_the_prior_is_clipped():
    post = CellPosterior(np.array([0, 5]), np.array([4, 9]), np.array([0, 3]), prior=np.array([0.0, 1.0]))
    np.testing.assert_allclose(post.prior, [PRIOR_FLOOR, 1 - PRIOR_FLOOR])
    post.update(np.array([1000, 0]), np.array([0, 0]))
    assert (post.weights() > 0).all()
    post.set_prior(0.5)     # the back-off: a new prior, the counts kept
    assert post.checked.sum() == 1000 and post.rates()[1] == 0.5


def test_draws_concentrate_where_the_checks_found_free_cells():
    """A target's real cells, runs of them "seen free" and runs "seen colliding": the next
    draws land in the free half far more often than the prior alone would put them."""
    T = PANDA.tcp_transform(PANDA.ready[None])[0]
    first, last, branch = sweep_cells(T)
    post = CellPosterior(first, last, branch, 0.5)
    seen_free = (np.arange(len(first)) // 6) % 2 == 0     # runs of 6 cells (collisions are coherent in q7)
    post.update(np.full(len(first), 2), np.where(seen_free, 2, 0))
    _, cell = cell_solutions(T, 4000, np.random.default_rng(0), *post.cells(), return_cells=True)
    share = seen_free[cell].mean()
    width = last - first + 1
    prior_share = width[seen_free].sum() / width.sum()
    assert share > 0.75 and share > prior_share + 0.2, (share, prior_share)
