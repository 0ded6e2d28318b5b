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

        def v_of(s0: jax.Array, s: jax.Array) -> jax.Array:  # temporal distance s0 → s
            s = program.scale_goal(s)
            v = -potential.value(state.potential, program.scale_goal(s0), s)
            if cfg.cost_form != "official":  # anchored at f(s, s): see TrainConfig.cost_form
                v = v + potential.value(state.potential, s, s)
            return v

        v_goals = None
        if cfg.cost_v_cap:  # the G+ examples' own distance from the pool's mean start
            w = state.pool.valid.astype(jnp.float32)[:, None]
            s0 = jnp.sum(state.pool.ag[:, 0] * w, axis=0) / jnp.maximum(jnp.sum(w), 1.0)
            v_goals = v_of(jnp.broadcast_to(s0, goals_plus.shape), goals_plus)
        cost = curriculum.goal_costs(p_cand, v_of(start, flat), p_goals, state.hp.L,
                                     cost=cfg.cost, form=cfg.cost_form,
                                     f_scale=program.c.max_dis * (1.0 - state.hp.gamma),
                                     c=state.hp.guidance_c, v_goals=v_goals)
        goals, total = curriculum.propose_goals(cost.reshape(cfg.num_goals, P, S), states,
                                                state.pool.valid, cfg.matcher)
        # Until a trajectory has moved there is nothing to propose: keep the old goals.
        any_valid = jnp.any(state.pool.valid)
        goals = jnp.where(any_valid, goals, state.goals)
        total = jnp.where(any_valid, total, 0.0)  # all-+inf costs otherwise
        return state.replace(goals=goals, rng=rng), {"curriculum/cost": total}
