"""Entropic (Sinkhorn, ott-jax) assignment with certified rounding.

Balanced formulation: N candidate rows of mass 1/N; K goal columns of mass 1/N and, when
K < N, one zero-cost dummy column of mass (N - K)/N that absorbs the unused candidates. ott
solves it with an absolute epsilon (cost units) and a marginal threshold given per unit of
1/N (one candidate's mass). The soft plan is returned as plan [K, N] (rows sum to ~1).
Hard assignment: greedy rounding of the plan, and the auction warm-started from the
candidate potentials (prices = -f); both certified by the dual bound.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from outpace_jax.matching import _core
from outpace_jax.matching.auction import auction_solve, check_params

__all__ = ["assign_sinkhorn", "greedy_round"]


def greedy_round(plan: jax.Array) -> jax.Array:
    """Hard assignment from a soft plan [K, N]: goals in decreasing order of their largest plan
    entry each take their most-weighted still-free candidate. Returns cols int32 [K]."""
    k, n = plan.shape
    order = jnp.argsort(-jnp.max(plan, axis=1))

    def body(t, carry):
        cols, used = carry
        g = order[t]
        j = jnp.argmax(jnp.where(used, -jnp.inf, plan[g])).astype(jnp.int32)
        return cols.at[g].set(j), used.at[j].set(True)

    cols, _ = lax.fori_loop(0, k, body, (jnp.zeros(k, jnp.int32), jnp.zeros(n, bool)))
    return cols


@partial(jax.jit, static_argnames=("max_iterations", "rounding", "sparse"))
def _sinkhorn_impl(cost, epsilon, threshold, tolerance, max_rounds, *, max_iterations,
                   rounding, sparse):
    # Imported here: ott pulls in jaxopt, slow to import and unneeded by the other backends.
    from ott.geometry import geometry
    from ott.problems.linear import linear_problem
    from ott.solvers.linear import sinkhorn as ott_sinkhorn

    k, n = cost.shape
    pr = _core.prepare(cost)
    c = pr.cn * pr.scale  # row-shifted, clipped, finite: same optimum, cost units
    eps = 1e-2 * pr.scale if epsilon is None else jnp.asarray(epsilon, jnp.float32)
    m = c.T  # [N, K] candidates x goals
    if n > k:
        m = jnp.concatenate([m, jnp.zeros((n, 1), m.dtype)], axis=1)
        b = jnp.concatenate([jnp.full(k, 1.0 / n), jnp.full(1, (n - k) / n)])
    else:
        b = jnp.full(k, 1.0 / n)
    a = jnp.full(n, 1.0 / n)
    geom = geometry.Geometry(cost_matrix=m, epsilon=eps)
    prob = linear_problem.LinearProblem(geom, a=a, b=b)
    solver = ott_sinkhorn.Sinkhorn(threshold=threshold / n, max_iterations=max_iterations)
    # ott relies on implicit rank promotion; allow it for ott's code only.
    with jax.numpy_rank_promotion("allow"):
        out = solver(prob)
        plan_full = out.matrix
    plan = plan_full[:, :k].T * n  # [K, N]
    prices = -out.f  # candidate prices (cost units); v_i - P_j <= C_ij <=> f_j + g_i <= C_ij
    prices = jnp.where(jnp.isfinite(prices), prices, jnp.nanmax(prices))
    g_cols = greedy_round(plan)
    g_cost = _core.total_cost(pr.cs, g_cols)
    g_gap = _core.dual_gap_bound(pr.cs, g_cols, prices)
    # Auction rounding from the Sinkhorn potentials: eps starts at Sinkhorn's own scale.
    st, eps_final = auction_solve(
        pr.cn, (prices - jnp.min(prices)) / pr.scale, jnp.full(k, n, jnp.int32),
        jnp.asarray(False), eps / pr.scale, tolerance, 5.0, max_rounds, sparse=sparse)
    a_ok = ~st.capped & jnp.all(st.obj < n)
    a_cols = jnp.where(a_ok, st.obj, g_cols)
    a_prices = jnp.where(a_ok, st.p * pr.scale, prices)
    a_gap = _core.dual_gap_bound(pr.cs, a_cols, a_prices)
    a_cost = _core.total_cost(pr.cs, a_cols)
    use_auction = rounding == "auction"
    cols = a_cols if use_auction else g_cols
    info = {
        "plan": plan, "sinkhorn_converged": out.converged, "sinkhorn_iterations": out.n_iters,
        "epsilon": eps, "prices": prices,
        "greedy_cols": g_cols, "greedy_cost": g_cost, "greedy_gap_bound": g_gap,
        "auction_cols": a_cols, "auction_cost": a_cost, "auction_gap_bound": a_gap,
        "auction_rounds": st.rounds, "auction_converged": a_ok,
        "n_invalid": pr.n_invalid, "n_forbidden": pr.n_forbidden,
    }
    conv = out.converged & (a_ok if use_auction else True)
    # Both loops are capped: Sinkhorn by max_iterations (ott stops there unconverged), the
    # rounding auction by max_rounds.
    iters = out.n_iters.astype(jnp.int32) + (st.rounds if use_auction else 0)
    cap = max_iterations + (jnp.asarray(max_rounds, jnp.int32) if use_auction else 0)
    capped = ~out.converged & (out.n_iters >= max_iterations)
    capped = capped | (st.capped if use_auction else False)
    return _core.Assignment(cols=cols, total_cost=a_cost if use_auction else g_cost,
                            gap_bound=a_gap if use_auction else g_gap,
                            converged=conv, iterations=iters,
                            max_iterations=jnp.asarray(cap, jnp.int32), capped=capped, info=info)


def assign_sinkhorn(cost, *, epsilon=None, threshold=1e-2, max_iterations=2000,
                    rounding="auction", tolerance=1e-4, max_rounds=20_000, sparse=32,
                    validate=True) -> _core.Assignment:
    """Entropic assignment of cost [K, N] (K <= N) by ott-jax Sinkhorn, then rounding.

    epsilon: absolute entropic regularisation in cost units (None: 1% of the cost scale);
    threshold: marginal error target per unit of one candidate's mass 1/N (ott sees
    threshold / N); max_iterations: static (ott's loop bound). rounding: 'auction' (warm-started
    from the potentials; tolerance / max_rounds as in `assign_auction`) or 'greedy'.
    epsilon, threshold, tolerance, max_rounds are traced (no recompiles).

    info: plan [K, N] (soft assignment, rows ~sum 1), sinkhorn_converged, sinkhorn_iterations,
    epsilon, prices [N] (= -f), greedy_* and auction_* (cols, cost, gap_bound) for both
    roundings, auction_rounds, auction_converged, n_invalid, n_forbidden.
    iterations: Sinkhorn iterations (+ rounding rounds with 'auction'), max_iterations their
    caps' sum; capped: Sinkhorn stopped at max_iterations unconverged, or the rounding auction
    at max_rounds. Any shape from 1 x 1 terminates.
    """
    _core.check_shape(cost)
    _core.check_values(cost, validate)
    if rounding not in ("auction", "greedy"):
        raise ValueError(f"rounding {rounding!r}; choose 'auction' or 'greedy'")
    if not (isinstance(max_iterations, int) and max_iterations >= 1):
        raise ValueError(f"max_iterations={max_iterations!r} must be an int >= 1")
    check_params(tolerance=tolerance, max_rounds=max_rounds)
    cost = _core.as_cost(cost)
    eps = None if epsilon is None else jnp.asarray(epsilon, jnp.float32)
    return _sinkhorn_impl(cost, eps, threshold, tolerance, max_rounds,
                          max_iterations=max_iterations, rounding=rounding, sparse=sparse)
