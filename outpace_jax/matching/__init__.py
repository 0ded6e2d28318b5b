"""Goal-to-candidate matching: given cost [K, N] (K goals <= N candidates), choose a distinct
candidate per goal minimising the total cost, with a certificate of the distance to optimal.

All backends are pure, jittable and vmappable and return an `Assignment` (cols, total_cost,
gap_bound, converged, iterations, max_iterations, capped, info; `report()` for a log line).
Every method terminates on every shape from 1 x 1: its loops are capped and the result says
whether a cap ended it:
  auction   - Bertsekas forward auction (Jacobi bids) + reverse steps, eps-scaling; certified
              gap <= K eps_final (default: 1e-4 of the cost scale). The default.
  sinkhorn  - ott-jax entropic OT on a balanced formulation; soft plan + certified rounding.
  hungarian - optax's jittable Hungarian: exact, in-graph.
  scipy     - scipy.optimize.linear_sum_assignment on the host (pure_callback): the oracle.

Invalid input (see `_core.check_values`): a concrete cost with NaN or -inf raises ValueError;
+inf marks a forbidden pair (avoided when possible, total_cost = inf when not). Under jit
NaN and -inf cannot raise: they are treated as forbidden and counted in info['n_invalid'].
K > N raises ValueError naming both sizes.
"""

from __future__ import annotations

from outpace_jax.matching._core import Assignment, dual_gap_bound
from outpace_jax.matching.auction import assign_auction
from outpace_jax.matching.exact import assign_hungarian, assign_scipy
from outpace_jax.matching.sinkhorn import assign_sinkhorn, greedy_round
from outpace_jax.matching.trajectories import (
    TrajectoryMatch,
    match_trajectories,
    trajectory_costs,
)

__all__ = [
    "METHODS",
    "Assignment",
    "TrajectoryMatch",
    "assign",
    "assign_auction",
    "assign_hungarian",
    "assign_scipy",
    "assign_sinkhorn",
    "dual_gap_bound",
    "greedy_round",
    "match_trajectories",
    "trajectory_costs",
]

METHODS = {
    "auction": assign_auction,
    "sinkhorn": assign_sinkhorn,
    "hungarian": assign_hungarian,
    "scipy": assign_scipy,
}


def assign(cost, method: str = "auction", **options) -> Assignment:
    """Minimum-cost assignment of cost [K, N] (K <= N) by `method` ('auction', 'sinkhorn',
    'hungarian', 'scipy'); options go to that backend (`assign_<method>`)."""
    try:
        fn = METHODS[method]
    except KeyError:
        raise ValueError(f"matching method {method!r}; choose one of {sorted(METHODS)}") from None
    return fn(cost, **options)
