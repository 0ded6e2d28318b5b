"""No curriculum (the paper's "SAC + HER" baseline): every episode's goal is the env's final
goal, from the first episode on; nothing is proposed and neither f_φ nor meta-NML trains.
With `reward=None` the run uses the sparse reward (the baseline's), see `TrainConfig.reward`.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp

from outpace_jax.curricula.base import Curriculum

if TYPE_CHECKING:
    from outpace_jax.trainer import Program

__all__ = ["NoCurriculum"]


@dataclasses.dataclass(frozen=True)
class NoCurriculum(Curriculum):
    name: str = "none"
    proposes: bool = False
    episode_noise: bool = False  # the final goal itself, not a noisy copy

    def init(self, program: Program, rng: jax.Array, start_goals: jax.Array
             ) -> tuple[Any, jax.Array]:
        """Goals [K, G]: K copies of the final goal."""
        del rng
        final = program.env.final_goal.astype(start_goals.dtype)
        return (), jnp.broadcast_to(final[None], start_goals.shape)
