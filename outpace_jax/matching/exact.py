"""Exact backends: optax's jittable Hungarian (in-graph) and scipy on the host (the oracle)."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import linear_sum_assignment

from outpace_jax.matching import _core
from outpace_jax.matching.auction import hungarian_cols

__all__ = ["assign_hungarian", "assign_scipy"]


def _exact_info(pr: _core.Prepared) -> dict:
    return {"n_invalid": pr.n_invalid, "n_forbidden": pr.n_forbidden}


@jax.jit
def _hungarian_impl(cost):
    pr = _core.prepare(cost)
    # On the clipped, normalised cost: same optimum (see prepare), finite, O(1) magnitudes.
    cols = hungarian_cols(pr.cn)
    tc = _core.total_cost(pr.cs, cols)
    return _exact_result(pr, cols, tc)


def _exact_result(pr: _core.Prepared, cols: jax.Array, tc: jax.Array) -> _core.Assignment:
    # Exact methods run a fixed K augmentations: never capped.
    k = jnp.int32(cols.shape[0])
    return _core.Assignment(cols=cols, total_cost=tc,
                            gap_bound=jnp.where(jnp.isfinite(tc), 0.0, jnp.inf),
                            converged=jnp.asarray(True), iterations=k, max_iterations=k,
                            capped=jnp.asarray(False), info=_exact_info(pr))


def assign_hungarian(cost, *, validate=True) -> _core.Assignment:
    """Exact assignment of cost [K, N] (K <= N) by optax's Hungarian algorithm, in-graph
    (O(K^2 N), sequential over goals). gap_bound = 0 (float32 arithmetic)."""
    _core.check_shape(cost)
    _core.check_values(cost, validate)
    return _hungarian_impl(_core.as_cost(cost))


def _lsa_host(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, np.float64)
    lead = c.shape[:-2]
    flat = c.reshape((-1,) + c.shape[-2:])
    out = np.empty(flat.shape[:2], np.int32)
    for b, m in enumerate(flat):
        fin = np.isfinite(m)
        if not fin.all():
            # Forbidden pairs: a finite penalty larger than any assignment's spread keeps them
            # out unless unavoidable (scipy rejects infeasible matrices).
            lo, hi = (m[fin].min(), m[fin].max()) if fin.any() else (0.0, 0.0)
            m = np.where(fin, m, hi + (hi - lo + 1.0) * (m.shape[0] + 1))
        rows, cols = linear_sum_assignment(m)
        out[b, rows] = cols
    return out.reshape(lead + (c.shape[-2],))


@partial(jax.jit, static_argnames=("vmap_method",))
def _scipy_impl(cost, vmap_method="broadcast_all"):
    k, n = cost.shape
    pr = _core.prepare(cost)
    cols = jax.pure_callback(_lsa_host, jax.ShapeDtypeStruct((k,), jnp.int32), pr.cs,
                             vmap_method=vmap_method)
    return _exact_result(pr, cols, _core.total_cost(pr.cs, cols))


def assign_scipy(cost, *, validate=True, vmap_method="broadcast_all") -> _core.Assignment:
    """Exact assignment of cost [K, N] by scipy.optimize.linear_sum_assignment (float64) on the
    host through jax.pure_callback; jittable and vmappable (vmap_method: 'broadcast_all' hands
    the whole batch to one callback, 'sequential' calls once per problem). gap_bound = 0."""
    _core.check_shape(cost)
    _core.check_values(cost, validate)
    return _scipy_impl(_core.as_cost(cost), vmap_method=vmap_method)
