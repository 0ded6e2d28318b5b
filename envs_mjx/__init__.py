"""Vectorized MuJoCo-MJX goal environments of the OUTPACE paper.

    env = envs_mjx.make("PointUMaze")
    state = jax.vmap(env.reset)(jax.random.split(key, 4096))
"""

from envs_mjx.base import (
    GoalEnv,
    GoalEnvSpec,
    State,
    auto_reset,
    make,
    names,
    random_rollout,
    register,
)

# isort: split
# Env modules register themselves on import (add new ones here).
from envs_mjx import point_maze  # noqa: F401

# isort: split
from envs_mjx import ant_maze  # noqa: F401

# isort: split
from envs_mjx import sawyer_peg  # noqa: F401

__all__ = ["GoalEnv", "GoalEnvSpec", "State", "auto_reset", "make", "names", "random_rollout",
           "register"]
