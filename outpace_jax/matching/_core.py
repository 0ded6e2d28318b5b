"""Shared pieces of `outpace_jax.matching`: the result type, input checks, the preprocessing
every backend shares, and the rigorous dual certificate.

Problem: cost C [K, N] (K goals, N candidates, K <= N); choose distinct cols [K] minimising
sum_i C[i, cols[i]]. Its LP dual is  max sum_i v_i - sum_j P_j  s.t.  v_i - P_j <= C[i, j],
P >= 0, so for ANY prices P >= 0 the value D(P) = sum_i min_j (C[i, j] + P_j) - sum_j P_j is a
lower bound on the optimum, and total_cost - D(P) an upper bound on the gap. Every method
reports this (or 0 for exact methods) as `gap_bound`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

__all__ = ["Assignment", "dual_gap_bound"]

_U = 2.0**-24  # unit roundoff of float32


@struct.dataclass
class Assignment:
    """Result of `assign`.

    cols: int32 [K], distinct candidate per goal; total_cost: [] sum_i cost[i, cols[i]] (float32,
    +inf if a forbidden/invalid entry had to be used); gap_bound: [] valid upper bound on
    total_cost - optimum, in cost units (0 for exact methods); converged: [] bool;
    iterations / max_iterations: [] int32, the loop iterations the method ran and its cap
    (auction: bidding rounds, cap max_rounds; sinkhorn: Sinkhorn iterations + rounding rounds,
    cap max_iterations + max_rounds; exact methods: K augmentations of K); capped: [] bool,
    a cap ended the solve before its own stopping rule (the answer is then still a valid
    assignment with a valid gap_bound, and `report()` says so); info: dict of method
    diagnostics (arrays), see each backend.
    """

    cols: jax.Array
    total_cost: jax.Array
    gap_bound: jax.Array
    converged: jax.Array
    iterations: jax.Array
    max_iterations: jax.Array
    capped: jax.Array
    info: dict[str, Any]

    def report(self) -> str:
        """One line for a host-side log (one unbatched result): how the solve ended."""
        it, cap = int(self.iterations), int(self.max_iterations)
        end = (f"hit its iteration cap ({it} of at most {cap})" if bool(self.capped)
               else f"stopped after {it} of at most {cap} iterations")
        state = "converged" if bool(self.converged) else "NOT converged"
        extra = " (cap hit; solved exactly by the fallback)" if bool(
            self.info.get("fallback_used", False)) else ""
        return (f"{end}; {state}{extra}; total_cost={float(self.total_cost):.6g}, "
                f"gap_bound={float(self.gap_bound):.3g}")


def check_shape(cost: Any) -> tuple[int, int]:
    """Static checks (trace time): 2-D, non-empty, K <= N. Returns (K, N)."""
    shape = tuple(np.shape(cost))
    if len(shape) != 2:
        raise ValueError(f"cost must be a [K, N] matrix, got shape {shape}")
    k, n = shape
    if k == 0 or n == 0:
        raise ValueError(f"cost must be non-empty, got shape {shape}")
    if k > n:
        raise ValueError(
            f"more goals than candidates: K={k} goals > N={n} candidates (cost shape {shape}); "
            "every goal needs a distinct candidate"
        )
    return k, n


def check_values(cost: Any, validate: bool) -> None:
    """NaN / -inf policy, host side: a concrete cost with NaN or -inf raises ValueError.
    (+inf is allowed: it marks a forbidden pair.) Under tracing nothing can be checked here;
    the in-graph code then treats NaN and -inf as forbidden and counts them in
    info['n_invalid']."""
    if not validate or isinstance(cost, jax.core.Tracer):
        return
    arr = jnp.asarray(cost)
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        return
    bad = jnp.isnan(arr) | (arr == -jnp.inf)
    n_bad = int(jnp.sum(bad))
    if n_bad:
        first = tuple(int(x) for x in np.argwhere(np.asarray(bad))[0])
        value = float(np.asarray(arr)[first])
        raise ValueError(
            f"cost has {n_bad} NaN/-inf entries (first at {first}: {value}); "
            "use +inf for forbidden pairs"
        )


def as_cost(cost: Any) -> jax.Array:
    cost = jnp.asarray(cost)
    if not jnp.issubdtype(cost.dtype, jnp.floating) or cost.dtype == jnp.float16:
        cost = cost.astype(jnp.float32)
    return cost.astype(jnp.float32) if cost.dtype == jnp.bfloat16 else cost


def sanitize(cost: jax.Array) -> tuple[jax.Array, jax.Array]:
    """NaN and -inf -> +inf (forbidden). Returns (cost, n_invalid [] int32 = NaN/-inf count)."""
    bad = jnp.isnan(cost) | (cost == -jnp.inf)
    return jnp.where(bad, jnp.inf, cost), jnp.sum(bad, dtype=jnp.int32)


@struct.dataclass
class Prepared:
    """Row-shifted, clipped, range-normalised problem shared by the iterative backends.

    cs: [K, N] sanitised original cost (forbidden = +inf); cn: [K, N] normalised cost, finite
    entries in [0, 1], forbidden ones above every finite assignment's total;
    rowmin: [K]; scale: [] (cost units per normalised unit); n_invalid, n_forbidden: [] int32;
    topk_cols: [K] the candidates with the K smallest goal-averaged costs (a feasible answer);
    topk_prices: [N] normalised prices certifying topk_cols when rows are equal up to a constant.
    """

    cs: jax.Array
    cn: jax.Array
    rowmin: jax.Array
    scale: jax.Array
    n_invalid: jax.Array
    n_forbidden: jax.Array
    topk_cols: jax.Array
    topk_prices: jax.Array


def prepare(cost: jax.Array) -> Prepared:
    """Sanitise, subtract row minima, clip, normalise by R (see below), build the top-K answer.

    Row offsets do not change which assignment is optimal, so every row is shifted to min 0.
    The scale R is the finite cost range, but at most 2 x the cost T of the top-K answer when
    that is finite: an entry above T can be in no assignment that beats it, so entries are
    clipped to 2T without changing the optimum. Forbidden (+inf) pairs become a normalised
    cost that every finite assignment beats. Pass +inf, not a big sentinel, for masked
    pairs: a sentinel that some goal cannot avoid sets R itself and swamps the float32
    resolution of the real costs.
    """
    k, n = cost.shape
    cs, n_invalid = sanitize(cost)
    fin = jnp.isfinite(cs)
    n_forbidden = jnp.sum(~fin, dtype=jnp.int32) - n_invalid
    rowmin = jnp.min(jnp.where(fin, cs, jnp.inf), axis=1)
    rowmin = jnp.where(jnp.isfinite(rowmin), rowmin, 0.0)
    s = cs - rowmin[:, None]
    rng = jnp.max(jnp.where(fin, s, 0.0))
    s_fill = jnp.where(fin, s, rng + 1.0)
    # Goal-averaged cost: exact base row when rows are equal up to a constant.
    b = jnp.mean(s_fill, axis=0)
    _, top = jax.lax.top_k(-b, k)
    top = top.astype(jnp.int32)
    t_feas = jnp.sum(s[jnp.arange(k), top])  # +inf when top-K needs a forbidden pair
    feasible = jnp.isfinite(t_feas)
    scale = jnp.where(feasible, jnp.minimum(rng, 2.0 * t_feas), rng)
    scale = jnp.where(scale > 0, scale, jnp.maximum(rng, 1.0))
    # Forbidden pairs must lose to every finite assignment: above 2T when the top-K answer is
    # a finite witness, else above K x (largest entry).
    # When some goals cannot avoid one, every forbidden pair gets the same cost in original
    # units, so the goals that take them are the ones whose finite options cost most.
    forbid = jnp.where(feasible, jnp.maximum(2.0 * t_feas / scale, 1.0),
                       k + 1.0 + (jnp.max(rowmin) - rowmin) / scale)
    cn = jnp.where(fin, jnp.minimum(s, scale) / scale, jnp.broadcast_to(forbid, (k,))[:, None])
    bn = jnp.minimum(b, scale) / scale
    tau = bn[top[-1]]
    prices = jnp.maximum(tau - bn, 0.0)
    return Prepared(cs=cs, cn=cn, rowmin=rowmin, scale=scale, n_invalid=n_invalid,
                    n_forbidden=n_forbidden, topk_cols=top, topk_prices=prices)


def total_cost(cs: jax.Array, cols: jax.Array) -> jax.Array:
    """sum_i cs[i, cols[i]]: cs [K, N], cols [K] -> []."""
    return jnp.sum(cs[jnp.arange(cs.shape[0]), cols])


def quick_gap(cn: jax.Array, cols: jax.Array, prices: jax.Array) -> jax.Array:
    """Float32 dual gap in normalised units, for decisions inside loops (not a certificate).
    cn [K, N], cols [K] distinct, prices [N] -> []."""
    k, n = cn.shape
    p = prices - jnp.min(prices)
    v = jnp.min(cn + p[None, :], axis=1)
    slack = cn[jnp.arange(k), cols] + p[cols] - v
    assigned = jnp.zeros(n, bool).at[cols].set(True)
    return jnp.sum(jnp.maximum(slack, 0.0)) + jnp.sum(jnp.where(assigned, 0.0, p))


def two_sum(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Knuth's error-free sum: s + e == a + b exactly (s = fl(a + b))."""
    s = a + b
    bb = s - a
    e = (a - (s - bb)) + (b - bb)
    return s, e


def dual_gap_bound(cost: jax.Array, cols: jax.Array, prices: jax.Array) -> jax.Array:
    """Certified upper bound on sum_i cost[i, cols[i]] - optimum, valid for ANY prices.

    cost: [K, N] (+inf = forbidden, no NaN); cols: int32 [K] distinct; prices: [N] candidate
    prices in cost units (shifted here to min 0). Returns [] float32 (+inf when cols uses a
    forbidden pair).

    gap <= sum_i (C[i,c_i] + P_{c_i} - min_j (C[i,j] + P_j)) + sum_{j unused} P_j. Each sum
    C + P is formed exactly as a float32 pair (two_sum) and the row minimum is taken
    lexicographically on the pair, so the only rounding left is in small non-negative terms,
    covered by a relative factor; huge offsets in the costs cost no precision.
    """
    k, n = cost.shape
    p = prices - jnp.min(prices)
    p = jnp.where(jnp.isfinite(p), p, 0.0)
    hi, lo = two_sum(cost, p[None, :])
    vh = jnp.min(hi, axis=1)
    vl = jnp.min(jnp.where(hi == vh[:, None], lo, jnp.inf), axis=1)
    rows = jnp.arange(k)
    ah, al = hi[rows, cols], lo[rows, cols]
    finite_row = jnp.isfinite(vh)
    slack = jnp.where(ah == vh, al - vl, (ah - vh) + (al - vl))
    slack = jnp.where(finite_row, slack, jnp.where(jnp.isfinite(ah), 0.0, jnp.inf))
    slack = jnp.maximum(slack, 0.0)
    assigned = jnp.zeros(n, bool).at[cols].set(True)
    raw = jnp.sum(slack) + jnp.sum(jnp.where(assigned, 0.0, p))
    mag = jnp.max(jnp.where(jnp.isfinite(hi), jnp.abs(hi), 0.0))
    # Worst-case summation error of k + n + 4 non-negative float32 terms, plus the rounding of
    # the tiny low parts.
    return raw * (1.0 + (k + n + 4) * 2.0 * _U) + k * mag * _U * _U * 4.0
