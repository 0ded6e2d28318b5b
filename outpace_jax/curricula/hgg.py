"""HGG (Ren et al., NeurIPS 2019, "Exploration via Hindsight Goal Generation"): goals are
achieved states of past trajectories, chosen by a bipartite matching to samples of the target
task distribution.

For K targets (g+_k from G+, s₀'_k the achieved goal of a fresh reset) and every trajectory p
of the pool (the same pool of moved trajectories as OUTPACE: ‖ag_0 − ag_T‖ > the env's
moved_threshold), with ag_t its achieved goals and s₀ its start observation:

    w(k, p) = min_t [ ‖ag_t − g+_k‖ − V(s₀, ag_t) · max_dis · (1 − γ) / L ] + c · ‖ag_0 − s₀'_k‖

and the proposal is the state ag_t* of the trajectory matched to each target by an exact
minimum-cost assignment (each trajectory at most once: `curriculum.propose_goals`). The paper
writes the value term V/L; the HGG code scales V ∈ [−1/(1 − γ), 0] by (1 − γ)·max_dis, so L
is relative to the task's size, and so does this module. V(s₀, g) = min over the twin critics
of Q(s₀, π(s₀, g), g) with the policy's deterministic action (HGG: DDPG's critic and actor),
clipped to [−1/(1 − γ), 0], the range of the sparse reward's returns, with the sparse reward
(this curriculum's default; with `reward="potential"` V is not clipped). Constants:
c = `TrainConfig.hgg_c` (3.0), L = `TrainConfig.hgg_L` (5.0), the HGG paper's defaults.

Simplifications: HGG's pool holds its last 1,000 trajectories and the candidates are every
state of each; here the pool is the trainer's (`pool_trajectories`, 100 by default) and every
state is a candidate too. Matching uses the exact Hungarian solver (HGG solves a min-cost flow,
also exact). Episodes add the trainer's goal noise to a proposed goal, as OUTPACE does.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

from outpace_jax import curriculum
from outpace_jax.curricula.base import Curriculum, Episodes, policy_value

if TYPE_CHECKING:
    from outpace_jax.trainer import Program, TrainState

__all__ = ["HGG", "HGGState", "hgg_costs", "hgg_goals", "start_values"]


@struct.dataclass
class HGGState:
    """start_obs [P, O]: the raw start observation of the trajectory in each pool slot (for
    V(s₀, ·)), written where the pool writes the trajectory."""

    start_obs: jax.Array


def hgg_costs(ag: jax.Array, values: jax.Array, goals_plus: jax.Array, target_start: jax.Array,
              c: float | jax.Array, value_scale: float | jax.Array) -> jax.Array:
    """HGG's state-level cost [K, P, S]: ‖ag[p, s] − g+_k‖ − value_scale·values[p, s]
    + c·‖ag[p, 0] − target_start_k‖.

    ag: [P, S, G] candidate achieved goals (state 0 the trajectory's start); values: [P, S]
    V(s₀_p, ag[p, s]); goals_plus: [K, G]; target_start: [K, G]."""
    if ag.ndim != 3 or values.shape != ag.shape[:2]:
        raise ValueError(f"ag must be [P, S, G] and values [P, S]; got {ag.shape}, "
                         f"{values.shape}")
    dist = jnp.linalg.norm(ag[None] - goals_plus[:, None, None, :], axis=-1)  # [K, P, S]
    start = jnp.linalg.norm(ag[None, :, 0] - target_start[:, None, :], axis=-1)  # [K, P]
    return dist - value_scale * values[None] + c * start[..., None]


def start_values(program: Program, state: TrainState, start_obs: jax.Array,
                 ag: jax.Array) -> jax.Array:
    """V(s₀_p, ag[p, s]) [P, S] for start observations start_obs [P, O] and goals ag [P, S, G]:
    `base.policy_value` (clipped to the sparse return range with the sparse reward only)."""
    P, S, G = ag.shape
    raw = jnp.broadcast_to(start_obs[:, None], (P, S, start_obs.shape[-1]))
    ag0 = jnp.broadcast_to(ag[:, :1], (P, S, G))
    obs = program.policy_obs(raw, ag0, ag).reshape(P * S, -1)
    return policy_value(program, state, obs).reshape(P, S)


def hgg_goals(ag: jax.Array, values: jax.Array, valid: jax.Array, goals_plus: jax.Array,
              target_start: jax.Array, c: float | jax.Array, value_scale: float | jax.Array,
              method: str = "hungarian") -> tuple[jax.Array, jax.Array]:
    """HGG's goals [K, G] and total cost []: each target k gets the best state of a distinct
    valid trajectory under `hgg_costs` (shapes there; valid [P] bool)."""
    cost = hgg_costs(ag, values, goals_plus, target_start, c, value_scale)
    return curriculum.propose_goals(cost, ag, valid, method)


@dataclasses.dataclass(frozen=True)
class HGG(Curriculum):
    name: str = "hgg"
    observes: bool = True
    method: str = "hungarian"  # exact, in-graph (HGG: exact min-cost flow)

    def init(self, program: Program, rng: jax.Array, start_goals: jax.Array
             ) -> tuple[Any, jax.Array]:
        del rng
        P = program.config.pool_trajectories
        return HGGState(start_obs=jnp.zeros((P, program.O), jnp.float32)), start_goals

    def observe(self, program: Program, state: TrainState, episodes: Episodes) -> TrainState:
        cs = state.curriculum_state
        obs = cs.start_obs.at[episodes.slot].set(episodes.obs0, mode="drop")
        return state.replace(curriculum_state=cs.replace(start_obs=obs))

    def propose(self, program: Program, state: TrainState) -> tuple[TrainState, dict]:
        cfg, env = program.config, program.env
        K = cfg.num_goals
        rng, k1, k2 = jax.random.split(state.rng, 3)
        goals_plus = state.outcomes[
            jax.random.choice(k1, state.outcomes.shape[0], (K,), replace=False)]
        target_start = jax.vmap(env.reset)(jax.random.split(k2, K)).info["achieved_goal"]
        pool = state.pool
        values = start_values(program, state, state.curriculum_state.start_obs, pool.ag)
        scale = program.c.max_dis * (1.0 - state.hp.gamma) / cfg.hgg_L
        goals, total = hgg_goals(pool.ag, values, pool.valid, goals_plus, target_start,
                                 cfg.hgg_c, scale, self.method)
        # Until a trajectory has moved there is nothing to propose: keep the old goals.
        any_valid = jnp.any(pool.valid)
        goals = jnp.where(any_valid, goals, state.goals)
        total = jnp.where(any_valid, total, 0.0)
        n_valid = jnp.maximum(jnp.sum(pool.valid), 1)
        mean_v = jnp.sum(jnp.where(pool.valid[:, None], values, 0.0)) / (n_valid * values.shape[1])
        metrics = {"curriculum/cost": total, "curriculum/start_value": mean_v}
        return state.replace(goals=goals, rng=rng), metrics
