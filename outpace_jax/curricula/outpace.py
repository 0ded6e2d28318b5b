"""OUTPACE's curriculum (paper Eq. 9–11, Alg. 1 line 3): candidates of the trajectory pool,
costed by meta-NML's uncertainty and f_φ's temporal distance, matched to G+ per trajectory.

It uses the trainer's meta-NML prediction (`Program.p_cnml`, whose context the rollout's
post-success exploration shares) and goal-space scaling (`Program.scale_goal`).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from outpace_jax import curriculum, potential
from outpace_jax.curricula.base import Curriculum

if TYPE_CHECKING:
    from outpace_jax.trainer import Program, TrainState

__all__ = ["Outpace"]


@dataclasses.dataclass(frozen=True)
class Outpace(Curriculum):
    name: str = "outpace"
    learns_potential: bool = True
    learns_cnml: bool = True

    def propose(self, program: Program, state: TrainState) -> tuple[TrainState, dict]:
        """Eq. 11 costs of the pool's candidate states (or the reference's), matched to G+
        per trajectory; the old goals stay until some trajectory has moved."""
        cfg = program.config
        rng, k1, k2 = jax.random.split(state.rng, 3)
        states = curriculum.candidate_states(state.pool, program.candidate_stride)  # [P, S, G]
        P, S, G = states.shape
        flat = states.reshape(P * S, G)
        goals_plus = state.outcomes[
            jax.random.choice(k1, state.outcomes.shape[0], (cfg.num_goals,), replace=False)]
        p_all = program.p_cnml(state, jnp.concatenate([flat, goals_plus], axis=0), k2)
        p_cand, p_goals = p_all[: P * S], p_all[P * S:]
        start = jnp.broadcast_to(state.pool.ag[:, :1], (P, S, G)).reshape(P * S, G)

        def v_of(s0: jax.Array, s: jax.Array) -> tuple[jax.Array, jax.Array]:
            """The temporal distance s0 → s: as the cost form takes it, and anchored at
            f(s, s) (the paper's; see TrainConfig.cost_form)."""
            raw, anchored = potential.temporal_distance(state.potential, program.scale_goal(s0),
                                                        program.scale_goal(s))
            return (raw if cfg.cost_form == "official" else anchored), anchored

        v_goals = None
        if cfg.cost_v_cap:  # the G+ examples' own distance from the pool's mean start
            w = state.pool.valid.astype(jnp.float32)[:, None]
            s0 = jnp.sum(state.pool.ag[:, 0] * w, axis=0) / jnp.maximum(jnp.sum(w), 1.0)
            v_goals, _ = v_of(jnp.broadcast_to(s0, goals_plus.shape), goals_plus)
        # The anchored v is logged in every form: in the official form's log it tells how
        # Eq. 11's temporal-distance term would have weighed the same candidates.
        v_cand, v_anchored = v_of(start, flat)
        cost = curriculum.goal_costs(p_cand, v_cand, p_goals, state.hp.L,
                                     cost=cfg.cost, form=cfg.cost_form,
                                     f_scale=program.c.max_dis * (1.0 - state.hp.gamma),
                                     c=state.hp.guidance_c, v_goals=v_goals)
        traj, step, total = curriculum.match_states(cost.reshape(cfg.num_goals, P, S),
                                                    state.pool.valid, cfg.matcher)
        goals = states[traj, step]
        # Until a trajectory has moved there is nothing to propose: keep the old goals.
        any_valid = jnp.any(state.pool.valid)
        goals = jnp.where(any_valid, goals, state.goals)
        total = jnp.where(any_valid, total, 0.0)  # all-+inf costs otherwise
        metrics = {"curriculum/cost": total,
                   **_diagnostics(program, states, state.pool.valid, p_cand.reshape(P, S),
                                  v_cand.reshape(P, S), v_anchored.reshape(P, S), traj, step)}
        return state.replace(goals=goals, rng=rng), metrics


def _diagnostics(program: Program, states: jax.Array, valid: jax.Array, p: jax.Array,
                 v: jax.Array, v_anchored: jax.Array, traj: jax.Array, step: jax.Array) -> dict:
    """What a proposal chose from, so that a run's log tells why its goals moved or fell back:
    the pool's size and how near to the final goal its candidates get, and the CNML term p
    (p_CNML(e=1|s)) and the temporal distance v from the trajectory's start (the cost's, before
    the official form's min-max scaling; and anchored, as Eq. 11 takes it) of the matched states
    against the best of all valid candidates. states [P, S, G]; valid [P];
    p, v, v_anchored [P, S]; traj, step [K]
    (`curriculum.match_states`). All 0 while no trajectory is valid (pool_size 0): a
    non-finite metric marks a sweep member failed."""
    ok = jnp.broadcast_to(valid[:, None], p.shape)
    any_valid = jnp.any(valid)
    to_final = jnp.linalg.norm(states - program.env.final_goal[None, None], axis=-1)

    def over_valid(x: jax.Array, reduce, fill: float) -> jax.Array:
        return jnp.where(any_valid, reduce(jnp.where(ok, x, fill)), 0.0)

    def matched(x: jax.Array) -> jax.Array:
        return jnp.where(any_valid, jnp.mean(x[traj, step]), 0.0)

    return {"curriculum/pool_size": jnp.sum(valid).astype(jnp.float32),
            "curriculum/pool_to_final_min": over_valid(to_final, jnp.min, jnp.inf),
            "curriculum/goal_p": matched(p),
            "curriculum/candidate_p_max": over_valid(p, jnp.max, -jnp.inf),
            # with the max, whether p ranks the pool at all: meta-NML can give every
            # candidate ≈ 0.5, leaving the choice to the v term
            "curriculum/candidate_p_min": over_valid(p, jnp.min, jnp.inf),
            "curriculum/goal_v": matched(v),
            "curriculum/candidate_v_max": over_valid(v, jnp.max, -jnp.inf),
            "curriculum/goal_v_anchored": matched(v_anchored),
            "curriculum/candidate_v_anchored_max": over_valid(v_anchored, jnp.max, -jnp.inf)}
