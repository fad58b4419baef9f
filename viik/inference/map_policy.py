"""Map mode's search policy as one frozen value: every tuning constant with its reason.

Map mode (``collision_free_only`` with ``refine``, ``verify``, a scene and a closed form,
docs/map-mode.md) searches two pools of candidates, the flow's and the closed form's, and
lets the exact checks say which pays. How it sizes probes, chunks and rounds, when it tries
the flow, how it guides the closed form's draws and when it gives up is decided by the
numbers below and nothing else. Each field says why it has its value and, where a benchmark
chose it, the figure (the full history: docs/experiments.md). An :class:`viik.inference.Engine`
holds one (``Engine(..., policy=MapModePolicy(...))``); benchmarks and tests that switch a
heuristic off build another with :func:`dataclasses.replace` (``bench.heuristics`` times each
one off; every heuristic here earned its place there).

Example:
    >>> from dataclasses import replace
    >>> fixed_prior = replace(MapModePolicy(), adaptive_cells=False)
    >>> fixed_prior.adaptive_cells, MapModePolicy().adaptive_cells
    (False, True)
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["MapModePolicy"]


@dataclass(frozen=True)
class MapModePolicy:
    """The constants of map mode's search (module docstring)."""

    #: Uniform closed-form candidates checked first for each target (the probe); on hard
    #: targets those 64 checks in this process cost less than a round trip to the workers.
    probe_size: int = 64
    #: At this free share or more among the probe's candidates the flow is not run for the
    #: target and its closed-form pool stays uniform: the set is nearly all free, a prior has
    #: nothing to save.
    probe_all_free: float = 0.9
    #: Needs of at most ``probe_size`` draw the probe's q7 directly (no sweep first): K = 10,
    #: 6 targets a scene, summed: random 21 -> 14, 29 -> 19, 23 -> 15 ms; hard 54 -> 50,
    #: 50 -> 33, 43 -> 34 ms.
    small_direct: bool = True
    #: Two or more targets each needing at most ``many_probes_need`` goals are probed for
    #: their whole need at once, one task per worker: 64 poses x 100 goals 277 / 380 / 247 ->
    #: 124 / 151 / 97 ms (env-1 / env-5 / an unseen workcell).
    many_probes: int = 2
    many_probes_need: int = 256
    #: A target none of whose draws was ever free stops once its whole solution set has had
    #: this many draws per radian of q7: a free band 0.005 rad wide is then missed with chance
    #: about e^-6.4 = 0.2 % (a box around the robot: 110 344 draws and 2.0 s before).
    blocked_draws_per_rad: float = 1280.0
    #: ``collision_free_only`` judged by the predictions (no scene or no verify): a target none
    #: of whose samples was kept after this many draws stops; a target 1 in 4000 free is
    #: stopped with chance e^-5 = 0.7 % (1000 goals inside a shelf: 1.5 s -> 0.45 s).
    predicted_give_up_draws: int = 20_000
    #: A closed-form chunk draws up to this many times its expected need; its checks stop
    #: once the need is met, so the slack costs only where the rate was lower than measured.
    chunk_draw_slack: float = 1.25
    #: The largest chunk of closed-form draws: about 0.1 s of checks on hard targets (5 % less
    #: time over the 15 hard targets than at 2048).
    uniform_chunk: int = 8192
    #: The flow's share of the first round's need where the probe found the set not all free.
    flow_first_share: float = 0.25
    #: A flow candidate's cost relative to a closed-form one's (sampling, refinement and scores
    #: against drawing; both are then checked exactly, 10-60 us): the flow is the better pool
    #: only where its checked candidates are this many times as often free.
    flow_cost_ratio: float = 1.5
    #: The flow is first tried once this many closed-form candidates were checked and fewer
    #: than ``flow_try_rate`` of them were free: at 0.3 it ran on 3 of the 15 hard targets and
    #: made all three slower (305 -> 274, 119 -> 89, 159 -> 120 ms without it).
    flow_try_after: int = 256
    flow_try_rate: float = 0.05
    #: Once tried, the flow gets this share of a round's need while it is the better pool per
    #: cost, else ``flow_explore_share`` of it (at least ``flow_explore_min``), to keep measuring.
    flow_share: float = 0.9
    flow_explore_share: float = 0.1
    flow_explore_min: int = 32
    #: The guided pool (cells weighted by what is known before any map): the field's factor
    #: sigmoid(-arm_score / guide_temperature_m) + guide_floor, times guide_self_floor for a
    #: cell whose centre self-collides; the floors keep every cell drawable.
    guide_temperature_m: float = 0.01
    guide_floor: float = 0.02
    guide_self_floor: float = 0.05
    #: The guided pool's two factors (``bench.prior_free_rate`` measures each left out).
    guide_field: bool = True
    guide_self_screen: bool = True
    #: A guided pool whose checked candidates are less than this share as often free as the
    #: probe's uniform ones misleads: back to uniform draws.
    guide_mislead_ratio: float = 0.5
    #: Re-weight the closed-form cells by what the exact checks found (:mod:`viik.inference.cell_posterior`;
    #: ``bench.adaptive_cells`` measures it off).
    adaptive_cells: bool = True
    #: Chunk sizing: ``need_slack`` x need / rate, the rate floored at ``chunk_rate_floor``, at
    #: least ``min_chunk``; a pool not yet checked is taken as ``unseen_rate`` free.
    need_slack: float = 1.05
    chunk_rate_floor: float = 0.05
    min_chunk: int = 64
    unseen_rate: float = 0.95
    #: A round of ``collision_free_only`` draws ``round_slack`` x the shortfall / the acceptance
    #: rate so far (floored at ``round_rate_floor``), at least the shortfall + ``round_extra``,
    #: at most ``round_max``; the closed form's budget is ``closed_form_base`` +
    #: ``closed_form_slack`` x shortfall / its rate (a small shortfall at a low rate is not left
    #: to the luck of one chunk).
    round_slack: float = 1.25
    round_rate_floor: float = 0.02
    round_extra: int = 16
    round_max: int = 10_000
    closed_form_base: int = 256
    closed_form_slack: float = 2.5
    #: The cells' re-weighting (:mod:`viik.inference.cell_posterior`): the prior counts as
    #: ``posterior_prior_weight`` draws of its cell (a), an adjacent cell's draws count
    #: ``posterior_neighbour_weight`` (k), priors are clipped to [floor, 1 - floor].
    posterior_prior_weight: float = 1.0
    posterior_neighbour_weight: float = 0.5
    posterior_prior_floor: float = 0.02
    #: beta, the draw weights' power of the posterior free rate: 2 concentrates on cells shown
    #: free but starves those the prior marks down (worst hard target's coverage 70 % against
    #: 94 %, ``bench.adaptive_cells --sharpness 2``).
    posterior_sharpness: float = 1.0
