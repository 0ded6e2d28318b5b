"""Trajectory-level candidates (reference OUTPACE / HGG graph): one candidate per trajectory,
costed by its best state, so each trajectory serves at most one goal."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

from outpace_jax.matching import _core

__all__ = ["TrajectoryMatch", "match_trajectories", "trajectory_costs"]


@struct.dataclass
class TrajectoryMatch:
    """assignment: the goal -> trajectory `Assignment` (cols = trajectories); traj: int32 [K];
    state: int32 [K] index of the best state in that trajectory; states: [K, D] those states."""

    assignment: _core.Assignment
    traj: jax.Array
    state: jax.Array
    states: jax.Array


def trajectory_costs(state_cost: jax.Array, valid: jax.Array | None = None
                     ) -> tuple[jax.Array, jax.Array]:
    """C[j, i] = min over valid states s of trajectory i of state_cost[j, i, s].

    state_cost: [K, T, S]; valid: [T, S] bool or None (all valid). A trajectory without a valid
    state gets +inf (forbidden). Returns (C [K, T], best_state int32 [K, T])."""
    if state_cost.ndim != 3:
        raise ValueError(f"state_cost must be [K, T, S], got shape {state_cost.shape}")
    if valid is not None:
        if valid.shape != state_cost.shape[1:]:
            raise ValueError(f"valid must be [T, S] = {state_cost.shape[1:]}, got {valid.shape}")
        state_cost = jnp.where(valid[None, :, :], state_cost, jnp.inf)
    return jnp.min(state_cost, axis=-1), jnp.argmin(state_cost, axis=-1).astype(jnp.int32)


def match_trajectories(goals: jax.Array, states: jax.Array,
                       w: Callable[[jax.Array, jax.Array], jax.Array],
                       valid: jax.Array | None = None, method: str = "auction",
                       **options) -> TrajectoryMatch:
    """Match K goals to distinct trajectories by their best states.

    goals: [K, Dg]; states: [T, S, Ds] (T trajectories of S states); w(s [Ds], g [Dg]) -> []
    the state-goal cost; valid: [T, S] bool or None. Builds C[j, i] = min_s w(s, g_j) and calls
    `assign(C, method, **options)`. Requires K <= T."""
    from outpace_jax.matching import assign

    wk = jax.vmap(jax.vmap(jax.vmap(w, in_axes=(0, None)), in_axes=(0, None)),
                  in_axes=(None, 0))
    c, best = trajectory_costs(wk(states, goals), valid)
    res = assign(c, method=method, **options)
    k = goals.shape[0]
    s = best[jnp.arange(k), res.cols]
    return TrajectoryMatch(assignment=res, traj=res.cols, state=s, states=states[res.cols, s])
