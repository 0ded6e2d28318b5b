"""Vectorized MuJoCo-MJX goal environments of the OUTPACE paper.

    env = envs_mjx.make("PointUMaze")
    state = jax.vmap(env.reset)(jax.random.split(key, 4096))
"""

from envs_mjx.base import GoalEnv, GoalEnvSpec, State, auto_reset, make, names, register

# Env modules register themselves on import (add new ones here).

__all__ = ["GoalEnv", "GoalEnvSpec", "State", "auto_reset", "make", "names", "register"]
