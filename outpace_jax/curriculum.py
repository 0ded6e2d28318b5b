"""Curriculum pieces of OUTPACE (paper §4.2–4.3, Alg. 1 lines 3 and 8–9) as pure functions:
the desired-outcome examples G+, the pool of recent trajectories that moved, the candidate
states taken from it, the cost of paper Eq. 11 (or the reference's), the trajectory-level
assignment, per-episode goal sampling and the post-success exploration goals.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from outpace_jax import cnml, matching

__all__ = [
    "TrajectoryPool",
    "candidate_states",
    "episode_goals",
    "explore_goals",
    "match_states",
    "outcome_examples",
    "pool_add",
    "pool_init",
    "pool_slots",
    "propose_goals",
]


def outcome_examples(rng: jax.Array, final_goal: jax.Array, n: int, scale: float,
                     law: str) -> jax.Array:
    """G+: `n` samples of final_goal [G] + noise; law "uniform" (paper: U(±scale)) or "normal"
    (reference: N(0, scale²)). Returns [n, G]."""
    shape = (n, final_goal.shape[-1])
    if law == "uniform":
        noise = jax.random.uniform(rng, shape, minval=-scale, maxval=scale)
    elif law == "normal":
        noise = scale * jax.random.normal(rng, shape)
    else:
        raise ValueError(f"outcome noise law {law!r}; choose 'uniform' or 'normal'")
    return final_goal[None, :] + noise


@struct.dataclass
class TrajectoryPool:
    """Ring of the last P achieved-goal trajectories that moved. ag: [P, T+1, G]."""

    ag: jax.Array
    valid: jax.Array  # [P] bool
    ptr: jax.Array  # int32 scalar


def pool_init(size: int, horizon: int, goal_size: int) -> TrajectoryPool:
    return TrajectoryPool(
        ag=jnp.zeros((size, horizon + 1, goal_size), jnp.float32),
        valid=jnp.zeros((size,), bool),
        ptr=jnp.zeros((), jnp.int32),
    )


def pool_slots(pool: TrajectoryPool, ag: jax.Array, threshold: float,
               keep: jax.Array | None = None) -> jax.Array:
    """Where `pool_add` writes each of the trajectories ag [E, T+1, G]: int32 [E] slots, P (out
    of range) for those it drops. What a curriculum that keeps per-trajectory data of its own
    beside the pool (HGG's start observations) aligns that data with."""
    size = pool.valid.shape[0]
    moved = jnp.linalg.norm(ag[:, -1] - ag[:, 0], axis=-1) > threshold
    if keep is not None:
        moved = moved & keep
    offset = jnp.cumsum(moved.astype(jnp.int32)) - 1
    # Several of a batch may wrap onto one slot when E > P: keep only the newest of them.
    kept = moved & (offset >= jnp.sum(moved) - size)
    return jnp.where(kept, (pool.ptr + offset) % size, size).astype(jnp.int32)


def pool_add(pool: TrajectoryPool, ag: jax.Array, threshold: float,
             keep: jax.Array | None = None) -> TrajectoryPool:
    """Insert the trajectories ag [E, T+1, G] whose ‖ag_0 − ag_T‖ > threshold (reference
    candidates: only those that moved) and, if given, keep [E] is True, oldest overwritten
    first."""
    size = pool.valid.shape[0]
    moved = jnp.linalg.norm(ag[:, -1] - ag[:, 0], axis=-1) > threshold
    if keep is not None:
        moved = moved & keep
    slot = pool_slots(pool, ag, threshold, keep)  # `size` is out of range: dropped
    return TrajectoryPool(
        ag=pool.ag.at[slot].set(ag, mode="drop"),
        valid=pool.valid.at[slot].set(True, mode="drop"),
        ptr=(pool.ptr + jnp.sum(moved)) % size,
    )


def candidate_indices(horizon: int, stride: int) -> tuple[int, ...]:
    """Time indices of a trajectory's candidates: its last half every `stride`-th state plus
    the final state (REFERENCE §2 Curriculum)."""
    idx = list(range(horizon // 2, horizon + 1, stride))
    if idx[-1] != horizon:
        idx.append(horizon)
    return tuple(idx)


def candidate_states(pool: TrajectoryPool, stride: int) -> jax.Array:
    """Candidate states [P, S, G] (static S) of every pool trajectory."""
    horizon = pool.ag.shape[1] - 1
    return pool.ag[:, jnp.asarray(candidate_indices(horizon, stride))]


def goal_costs(p_cand: jax.Array, v_cand: jax.Array, p_goals: jax.Array, L: jax.Array,
               *, cost: str, form: str, f_scale: float, c: jax.Array = 4.0,
               v_goals: jax.Array | None = None) -> jax.Array:
    """Cost matrix [K, N] of candidates (p_cand [N] = p_CNML(e=1|s), v_cand [N] = temporal
    distance from the start, −f(ag_0, s)) against goals (p_goals [K] = p_CNML(e=1|g+)).

    paper (Eq. 11):   w = CE(p(s); y = p(g+)) − L·v(s)
    objective (Eq. 10 per state, any guidance constant c):
                      w = −log(η_ucert(s) + c·η_guidance(s)) − L·v(s)  (Eq. 11 assumes c = 4)
    official:         w = −log p(s) − L·f_scale·v̂(s), v̂ min-max scaled to [−1, 1]
    cost="only_cnml" drops the v term, cost="only_f" the CNML term (paper §5.2 ablations).
    v_goals [K] (the goals' own temporal distance, same units as v_cand): each edge's v term
    becomes min(v(s), v(g+)), so a state temporally beyond its goal gains nothing over one
    level with it (see TrainConfig.cost_v_cap).
    """
    if cost not in ("outpace", "only_cnml", "only_f"):
        raise ValueError(f"cost {cost!r}; choose 'outpace', 'only_cnml' or 'only_f'")
    k, n = p_goals.shape[0], p_cand.shape[0]
    v, vg, weight = v_cand, v_goals, L
    if form == "objective":
        term = -cnml.curriculum_objective(p_cand, c)[None, :]
    elif form == "paper":
        term = cnml.soft_cross_entropy(p_cand, p_goals)
    elif form == "official":
        lo, hi = jnp.min(v_cand), jnp.max(v_cand)
        scale = lambda x: 2.0 * (x - lo) / jnp.maximum(hi - lo, 1e-8) - 1.0  # noqa: E731
        v, vg, weight = scale(v_cand), None if v_goals is None else scale(v_goals), L * f_scale
        # CE with target 1 is −log p(s), whatever the goal
        term = cnml.soft_cross_entropy(p_cand, jnp.ones_like(p_goals))
    else:
        raise ValueError(f"cost form {form!r}; choose 'paper', 'objective' or 'official'")
    v = v[None, :] if vg is None else jnp.minimum(v[None, :], vg[:, None])
    if cost == "only_f":
        term = jnp.zeros_like(term)
    elif cost == "only_cnml":
        weight = 0.0 * weight
    return jnp.broadcast_to(term - weight * v, (k, n))


def match_states(cost: jax.Array, valid: jax.Array, method: str
                 ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Trajectory-level matching (reference graph: each trajectory used at most once).

    cost: [K, P, S] cost of state s of trajectory p for goal k; valid: [P] which pool slots
    hold a trajectory. Returns (trajectory [K], state [K], total cost []): goal k takes state
    `state[k]` of trajectory `trajectory[k]`. When fewer than K trajectories are valid, the
    surplus goals take the cheapest states of the valid ones (a trajectory may then serve
    twice).
    """
    k = cost.shape[0]
    # Empty slots get +inf: forbidden for the matchers (a finite sentinel would set their scale).
    traj_cost, best_s = matching.trajectory_costs(
        cost, jnp.broadcast_to(valid[:, None], cost.shape[1:]))  # [K, P] each
    traj = matching.assign(traj_cost, method=method).cols
    # Goals matched to empty slots fall back to their cheapest valid trajectory.
    traj = jnp.where(valid[traj], traj, jnp.argmin(traj_cost, axis=-1))
    rows = jnp.arange(k)
    return traj, best_s[rows, traj], jnp.sum(traj_cost[rows, traj])


def propose_goals(cost: jax.Array, states: jax.Array, valid: jax.Array, method: str
                  ) -> tuple[jax.Array, jax.Array]:
    """The states `match_states` picks: (goals [K, G], total cost []); states: [P, S, G], the
    other arguments as there."""
    traj, s, total = match_states(cost, valid, method)
    return states[traj, s], total


def episode_goals(rng: jax.Array, goals: jax.Array, n: int, noise: jax.Array,
                  low: jax.Array, high: jax.Array, start_ag: jax.Array, radius: float,
                  tries: int = 10) -> jax.Array:
    """Per-episode goals [n, G]: a random curriculum goal + N(0, noise²) (noise [] or per
    coordinate [G]), clipped to [low, high] [G], redrawn up to `tries` times while already
    satisfied at the start start_ag [n, G]."""
    g = goals.shape[-1]
    scale = jnp.broadcast_to(noise, (g,))[None]

    def draw(key):
        k1, k2 = jax.random.split(key)
        pick = goals[jax.random.randint(k1, (n,), 0, goals.shape[0])]
        return jnp.clip(pick + scale * jax.random.normal(k2, (n, g)), low[None], high[None])

    def body(carry, key):
        out = carry
        fresh = draw(key)
        bad = jnp.linalg.norm(out - start_ag, axis=-1) <= radius
        return jnp.where(bad[:, None], fresh, out), None

    keys = jax.random.split(rng, tries + 1)
    out, _ = jax.lax.scan(body, draw(keys[0]), keys[1:])
    return out


def explore_goals(rng: jax.Array, ag: jax.Array, p_fn, radius: float | jax.Array,
                  n_candidates: int, low: jax.Array, high: jax.Array, use_p: jax.Array
                  ) -> jax.Array:
    """Post-success goals (Alg. 1 line 9) for a batch: ag [E, G] → goals [E, G].

    `n_candidates` points ag + U(±radius) (radius [] or per coordinate [G]; clipped to bounds);
    when `use_p`, keep those with p ≥ 0.4 (threshold lowered by 0.02 until one qualifies) and
    sample with softmax(p/0.1); otherwise uniformly. p_fn: [Q, G] → [Q].
    """
    e, g = ag.shape
    k1, k2 = jax.random.split(rng)
    r = jnp.broadcast_to(jnp.asarray(radius, jnp.float32), (g,))[None, None]
    cand = ag[:, None, :] + r * jax.random.uniform(k1, (e, n_candidates, g), minval=-1.0,
                                                   maxval=1.0)
    cand = jnp.clip(cand, low[None, None], high[None, None])
    p = p_fn(cand.reshape(e * n_candidates, g)).reshape(e, n_candidates)
    pmax = jnp.max(p, axis=-1, keepdims=True)
    lowered = 0.4 - 0.02 * jnp.ceil(jnp.maximum(0.4 - pmax, 0.0) / 0.02 - 1e-6)
    ok = p >= jnp.minimum(lowered, pmax)
    logits = jnp.where(ok, p / 0.1, -jnp.inf)
    logits = jnp.where(use_p, logits, jnp.zeros_like(logits))
    choice = jax.random.categorical(k2, logits, axis=-1)
    return cand[jnp.arange(e), choice]
