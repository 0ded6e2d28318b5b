"""Uniform goals: each proposal draws K goals uniformly from the env's free goal space.

Free space: the mazes' free cells (`is_free` of the point mazes and of the ant's U maze), at
least `FREE_MARGIN` from a wall (the OUTPACE reference's uniform feasible-goal sampler keeps 0.5
from the walls); elsewhere (Sawyer) the goal box, intersected with the env's per-episode goal
clip (push goals stay on the table). Fixed shapes under jit:
`DRAWS_PER_GOAL` × K uniform draws in the box, K of the free ones picked uniformly (a draw
that is not free is never picked unless no draw is free, which the mazes' free fractions make
vanishingly unlikely: ≥ 1/3 free per draw, 64 draws per goal). Episodes use the proposed
goals as they are (no extra goal noise, which would reach into the walls).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from outpace_jax.curricula.base import Curriculum

if TYPE_CHECKING:
    from outpace_jax.trainer import Program, TrainState

__all__ = ["FREE_MARGIN", "Uniform", "free_test", "goal_box", "sample_free"]

FREE_MARGIN = 0.5
DRAWS_PER_GOAL = 64


def free_test(env) -> Callable[[jax.Array], jax.Array] | None:
    """xy [..., G] → bool [...] free-space test of a maze env (None: no walls to avoid)."""
    if hasattr(env, "is_free"):
        return lambda g: env.is_free(g, FREE_MARGIN)
    return None


def goal_box(program: Program) -> tuple[np.ndarray, np.ndarray]:
    """(low [G], high [G]): the env's goal bounds projected into the per-episode goal clip
    (where they do not overlap, as the push goal's z, the clip wins: it is what episodes get)."""
    env = program.env
    clip_lo, clip_hi = (np.asarray(b, np.float32) for b in
                        program.c.goal_clip or (env.spec.goal_low, env.spec.goal_high))
    # numpy from the spec's tuples: static constants, even while a caller is being traced
    return (np.clip(np.asarray(env.spec.goal_low, np.float32), clip_lo, clip_hi),
            np.clip(np.asarray(env.spec.goal_high, np.float32), clip_lo, clip_hi))


def sample_free(rng: jax.Array, n: int, low: np.ndarray, high: np.ndarray,
                is_free: Callable[[jax.Array], jax.Array] | None,
                draws_per_goal: int = DRAWS_PER_GOAL) -> jax.Array:
    """n goals [n, G] uniform on {g in [low, high] : is_free(g)} (the whole box when is_free is
    None). Pure, fixed shapes: n·draws_per_goal draws, n of the free ones without replacement."""
    if n <= 0 or draws_per_goal <= 0:
        raise ValueError(f"sample_free: n={n} and draws_per_goal={draws_per_goal} must be "
                         "positive")
    k1, k2 = jax.random.split(rng)
    m = n * draws_per_goal
    draws = jax.random.uniform(k1, (m, low.shape[0]), minval=low[None], maxval=high[None])
    if is_free is None:
        return draws[:n]
    ok = is_free(draws)
    # Free draws first in a random order (a free draw's key is in [0, 1), others in [1, 2)):
    # the first n are n distinct uniform free draws.
    key = jax.random.uniform(k2, (m,)) + (~ok).astype(jnp.float32)
    return draws[jnp.argsort(key)[:n]]


@dataclasses.dataclass(frozen=True)
class Uniform(Curriculum):
    name: str = "uniform"
    episode_noise: bool = False

    def _draw(self, program: Program, rng: jax.Array) -> jax.Array:
        low, high = goal_box(program)
        return sample_free(rng, program.config.num_goals, low, high, free_test(program.env))

    def init(self, program: Program, rng: jax.Array, start_goals: jax.Array
             ) -> tuple[Any, jax.Array]:
        del start_goals
        return (), self._draw(program, rng)

    def propose(self, program: Program, state: TrainState) -> tuple[TrainState, dict]:
        rng, key = jax.random.split(state.rng)
        goals = self._draw(program, key)
        return state.replace(goals=goals, rng=rng), {}
