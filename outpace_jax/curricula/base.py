"""The curriculum protocol: what the trainer asks of a goal-proposing method.

A curriculum is a frozen dataclass (static structure only, hashable, so a jitted piece may close
over it) whose methods are pure functions of the trainer's `Program` (static: env, sizes,
config) and `TrainState` (the pytree, with the curriculum's own state in
`TrainState.curriculum_state`, whose structure the curriculum chooses). Every method must be
jittable and vmappable over seeds: the trainer's `Runner` jits and vmaps them with the rest of
a round. The generic loop never branches on a curriculum's name, only on the flags below.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

from outpace_jax import sac

if TYPE_CHECKING:  # the trainer imports the curricula, not the other way round
    from outpace_jax.trainer import Program, TrainState

__all__ = ["Curriculum", "Episodes", "policy_value"]


def policy_value(program: Program, state: TrainState, x: jax.Array) -> jax.Array:
    """V [N] of policy inputs x [N, D] (`Program.policy_obs`): the minimum of the twin critics
    at the actor's deterministic action. With the sparse reward it is clipped to the range of
    that reward's returns, [−1/(1 − γ), 0]: a value outside it is the critic's error, not
    information about the goal. The shaped reward's returns have no fixed range: unclipped."""
    action = sac.act(state.sac, x, jax.random.PRNGKey(0), True)  # deterministic: key unused
    v = jnp.min(sac.q_values(state.sac.config, state.sac.critic_params, x, action), axis=0)
    if program.config.reward == "sparse":
        v = jnp.clip(v, -1.0 / (1.0 - state.hp.gamma), 0.0)
    return v


@struct.dataclass
class Episodes:
    """What one `collect` saw, for curricula that learn from outcomes (E episodes).

    goal: [E, G] the goal each episode started with; success: [E] bool, whether the episode
    reached that goal (before any post-success goal switch); obs: [E, T+1, O] raw observations
    of every step; ag: [E, T+1, G] achieved goals; slot: int32 [E] the trajectory pool slot
    each episode was written to (`curriculum.pool_slots`; P where the pool dropped it); steps:
    int32 [E] the transitions made on the episode's own goal, those the main buffer gets (up to
    and including the first success, none from a NaN-recovery jump on)."""

    goal: jax.Array
    success: jax.Array
    obs: jax.Array
    ag: jax.Array
    slot: jax.Array
    steps: jax.Array

    @property
    def obs0(self) -> jax.Array:
        """[E, O] the raw observation at t = 0."""
        return self.obs[:, 0]


@dataclasses.dataclass(frozen=True)
class Curriculum:
    """Base of every curriculum; the defaults describe a fixed goal set.

    Flags (read by the trainer's schedule and rollout, static):
      learns_potential: f_φ must train (its blocks are scheduled even with the sparse reward);
      learns_cnml: meta-NML must train (its epochs are scheduled, and the rollout's
        post-success exploration may filter by p_CNML);
      proposes: `propose` runs on the proposal rounds (False: the goals of `init` stay);
      observes: `observe` runs after every `collect`;
      learns_values: `learn` runs inside every SAC update block, on the batches SAC just used
        (a learner of the curriculum's own that needs the agent's replay data);
      episode_noise: each episode's goal gets the trainer's goal noise (`HParams.goal_noise`) on
        top of a proposed goal; False: the episode's goal is a proposed goal as it is.
    """

    name: str = "base"
    learns_potential: bool = False
    learns_cnml: bool = False
    proposes: bool = True
    observes: bool = False
    learns_values: bool = False
    episode_noise: bool = True

    def init(self, program: Program, rng: jax.Array, start_goals: jax.Array
             ) -> tuple[Any, jax.Array]:
        """(curriculum state, first goals [K, G]). start_goals [K, G]: achieved goals of K
        resets, the trainer's goals before any proposal."""
        del program, rng
        return (), start_goals

    def propose(self, program: Program, state: TrainState) -> tuple[TrainState, dict]:
        """New curriculum goals in `state.goals` [K, G] (and state / rng updates); metrics are
        scalars named "curriculum/…"."""
        del program
        return state, {}

    def observe(self, program: Program, state: TrainState, episodes: Episodes) -> TrainState:
        """Learn from the episodes a `collect` just added (only called when `observes`).
        Deterministic: it must not draw from `state.rng`, which `collect` replaces after it."""
        del program, episodes
        return state

    def learn(self, program: Program, state: TrainState, batches: sac.Transition,
              rng: jax.Array) -> tuple[TrainState, dict]:
        """Learn from SAC's batches (only called when `learns_values`): batches: the N batches
        of one SAC update block, in order (obs [N, B, O+2G] …, the network inputs SAC saw);
        state: after that block's SAC update; rng: a key of its own (`state.rng` must stay
        untouched). Metrics: scalars named "curriculum/…", averaged over the round's blocks."""
        del program, batches, rng
        return state, {}
