"""The goal-env contract shared by every MJX environment of this package.

A `GoalEnv` is a brax `Env` (so brax wrappers accept it) whose `State.info` carries
`achieved_goal`, `goal`, `success` and `t` (the env's own step counter; brax's wrappers own
`steps`, `truncation` and the `metrics` entries they add). Subclasses implement only the physics:

    _reset_physics(rng) -> (pipeline_state, raw_obs [obs_size], achieved_goal [goal_size])
    _step_physics(pipeline_state, action) -> (pipeline_state, raw_obs, achieved_goal)

and everything goal-related (goal injection, success, sparse reward, time limit, action
sanitising, the [obs, achieved_goal, goal] policy observation) lives here, once.
"""

from __future__ import annotations

import abc
import ast
import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from mujoco import mjx

__all__ = ["GoalEnv", "GoalEnvSpec", "State", "register", "make", "names", "auto_reset",
           "select", "parse_options", "SOLVERS", "check_solver"]


@dataclasses.dataclass(frozen=True)
class GoalEnvSpec:
    """Static facts of a goal env (REFERENCE §1). Tuples so that the spec is hashable."""

    name: str
    obs_size: int  # raw observation, without achieved goal and goal
    action_size: int
    goal_size: int
    horizon: int
    success_radius: float
    final_goal: tuple[float, ...]
    goal_low: tuple[float, ...]
    goal_high: tuple[float, ...]
    action_low: tuple[float, ...]  # the action box (random warm-up actions are drawn from it)
    action_high: tuple[float, ...]
    # What `step` clips actions to; None: the action box. The point mazes apply a wider range
    # than their box, as the reference does (its policy's output reaches the physics
    # unclipped up to the policy's own clamp to [−1, 1]).
    clip_low: tuple[float, ...] | None = None
    clip_high: tuple[float, ...] | None = None

    def __post_init__(self):
        for field in ("final_goal", "goal_low", "goal_high"):
            if len(getattr(self, field)) != self.goal_size:
                raise ValueError(
                    f"{self.name}: {field} must have goal_size={self.goal_size} entries"
                )
        for field in ("action_low", "action_high", "clip_low", "clip_high"):
            if getattr(self, field) is not None and len(getattr(self, field)) != self.action_size:
                raise ValueError(
                    f"{self.name}: {field} must have action_size={self.action_size} entries"
                )


# MuJoCo constraint solvers that MJX implements (MJCF `solver` names). Newton factorises a
# Hessian every iteration (batched Cholesky on the GPU); CG needs none, at more iterations.
SOLVERS = ("Newton", "CG")


def check_solver(solver: str, iterations: int, ls_iterations: int) -> None:
    """The solver options every env config shares: raise ValueError naming the bad value unless
    MJX implements `solver` and both iteration counts are ≥ 1."""
    if solver not in SOLVERS:
        raise ValueError(f"solver {solver!r} not in {SOLVERS}")
    if iterations < 1 or ls_iterations < 1:
        raise ValueError(f"solver_iterations={iterations}, ls_iterations={ls_iterations} "
                         "must be ≥ 1")


def _physics_context():
    """MJX itself relies on implicit rank promotion (e.g. `ximat * inert` in smooth.com_pos), so
    the physics is traced with promotion allowed even where the caller (tests) sets "raise"."""
    return jax.numpy_rank_promotion("allow")


class GoalEnv(Env, abc.ABC):
    """Goal-conditioned MJX env. `reset`/`step` are pure and `jax.vmap`-able."""

    spec: GoalEnvSpec

    # ---- physics, per subclass -------------------------------------------------------------
    @abc.abstractmethod
    def _reset_physics(self, rng: jax.Array) -> tuple[Any, jax.Array, jax.Array]: ...

    @abc.abstractmethod
    def _step_physics(
        self, pipeline_state: Any, action: jax.Array
    ) -> tuple[Any, jax.Array, jax.Array]: ...

    # ---- brax Env contract ------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        """Size of the policy observation [obs, achieved_goal, goal]."""
        return self.spec.obs_size + 2 * self.spec.goal_size

    @property
    def action_size(self) -> int:
        return self.spec.action_size

    @property
    def backend(self) -> str:
        return "mjx"

    def reset(self, rng: jax.Array) -> State:
        """Fresh random start with the env's final goal."""
        return self.reset_with_goal(rng, self.final_goal)

    def reset_with_goal(self, rng: jax.Array, goal: jax.Array) -> State:
        """Fresh random start with `goal` [goal_size]."""
        goal = self._check_goal(goal)
        with _physics_context():
            pipeline_state, raw_obs, ag = self._reset_physics(rng)
        success = self.is_success(ag, goal)
        zero = jnp.zeros((), jnp.float32)
        return State(
            pipeline_state=pipeline_state,
            obs=self._policy_obs(raw_obs, ag, goal),
            reward=zero,
            done=zero,
            metrics={"nan_actions": zero},
            info={
                "achieved_goal": ag,
                "goal": goal,
                "success": success.astype(jnp.float32),
                "t": jnp.zeros((), jnp.int32),
            },
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One env step. Actions are clipped to `clip_low`/`clip_high` (default: the action
        box); NaN actions become zeros (counted in
        `metrics["nan_actions"]`; under `jax_debug_nans` they raise instead).

        `info["t"]` counts the steps of the episode (1 … horizon) and `done` is set at t = horizon.
        A state whose counter has reached the horizon starts counting again from 1: brax's
        AutoResetWrapper restores the physics and obs of a done env but not our info, so without
        this every step after its first episode would be `done`. brax wrappers own `info["steps"]`
        and `info["truncation"]` (EpisodeWrapper) and may add `metrics` entries (EvalWrapper adds
        "reward"): those are carried through untouched, so the state keeps the tree structure
        that their `lax.scan` loops require."""
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (self.spec.action_size,):
            raise ValueError(
                f"{self.spec.name}: action shape {action.shape} != ({self.spec.action_size},); "
                "vmap the env for batches"
            )
        bad = jnp.any(jnp.isnan(action))
        action = jnp.where(jnp.isnan(action), 0.0, action)
        action = jnp.clip(action, self._clip_low, self._clip_high)
        with _physics_context():
            pipeline_state, raw_obs, ag = self._step_physics(state.pipeline_state, action)
        goal = state.info["goal"]
        success = self.is_success(ag, goal).astype(jnp.float32)
        t = state.info["t"]
        t = jnp.where(t >= self.spec.horizon, 0, t) + 1
        return state.replace(
            pipeline_state=pipeline_state,
            obs=self._policy_obs(raw_obs, ag, goal),
            reward=success - 1.0,  # sparse: 0 on success, −1 otherwise (HER convention)
            done=(t >= self.spec.horizon).astype(jnp.float32),
            metrics={
                **state.metrics,
                "nan_actions": state.metrics["nan_actions"] + bad.astype(jnp.float32),
            },
            info={**state.info, "achieved_goal": ag, "success": success, "t": t},
        )

    # ---- goal-env extras --------------------------------------------------------------------
    def with_goal(self, state: State, goal: jax.Array) -> State:
        """Replace the goal; only the goal part of obs and the success flag change."""
        goal = self._check_goal(goal)
        ag = state.info["achieved_goal"]
        raw = state.obs[..., : self.spec.obs_size]
        return state.replace(
            obs=self._policy_obs(raw, ag, goal),
            info={
                **state.info,
                "goal": goal,
                "success": self.is_success(ag, goal).astype(jnp.float32),
            },
        )

    def is_success(self, achieved_goal: jax.Array, goal: jax.Array) -> jax.Array:
        """‖ag − g‖ ≤ success_radius, over the last axis (broadcasts over leading axes)."""
        return jnp.linalg.norm(achieved_goal - goal, axis=-1) <= self.spec.success_radius

    @property
    def goal_size(self) -> int:
        return self.spec.goal_size

    @property
    def horizon(self) -> int:
        return self.spec.horizon

    @property
    def success_radius(self) -> float:
        return self.spec.success_radius

    @property
    def final_goal(self) -> jax.Array:
        return jnp.asarray(self.spec.final_goal, jnp.float32)

    @property
    def goal_low(self) -> jax.Array:
        return jnp.asarray(self.spec.goal_low, jnp.float32)

    @property
    def goal_high(self) -> jax.Array:
        return jnp.asarray(self.spec.goal_high, jnp.float32)

    @property
    def action_low(self) -> jax.Array:
        return jnp.asarray(self.spec.action_low, jnp.float32)

    @property
    def action_high(self) -> jax.Array:
        return jnp.asarray(self.spec.action_high, jnp.float32)

    @property
    def _clip_low(self) -> jax.Array:
        return jnp.asarray(self.spec.clip_low or self.spec.action_low, jnp.float32)

    @property
    def _clip_high(self) -> jax.Array:
        return jnp.asarray(self.spec.clip_high or self.spec.action_high, jnp.float32)

    def _policy_obs(self, raw_obs: jax.Array, ag: jax.Array, goal: jax.Array) -> jax.Array:
        return jnp.concatenate([raw_obs, ag, goal], axis=-1).astype(jnp.float32)

    def _check_goal(self, goal: jax.Array) -> jax.Array:
        goal = jnp.asarray(goal, jnp.float32)
        if goal.shape[-1:] != (self.spec.goal_size,):
            raise ValueError(
                f"{self.spec.name}: goal shape {goal.shape} must end in "
                f"goal_size={self.spec.goal_size}"
            )
        return goal


def auto_reset(
    env: GoalEnv, state: State, rng: jax.Array, goals: jax.Array
) -> State:
    """Batched auto-reset for a curriculum: every env whose `done` is set gets a fresh random
    start and the caller's goal (brax's AutoResetWrapper would restore its first cached start).

    state: batched State with leading axis [E]; rng: key; goals: [E, goal_size].
    """
    n = state.done.shape[0]
    if goals.shape != (n, env.goal_size):
        raise ValueError(f"goals shape {goals.shape} != ({n}, {env.goal_size})")
    fresh = jax.vmap(env.reset_with_goal)(jax.random.split(rng, n), goals)
    return select(state.done > 0, fresh, state)


def random_rollout(env: GoalEnv, key: jax.Array, batch: int, steps: int,
                   record: Callable[[State], Any] = lambda state: None
                   ) -> tuple[State, State, Any]:
    """Reset `batch` envs, then `steps` uniform random actions in the action box →
    (reset State, final State, `record` of the State after each step, stacked [steps, ...]).
    What random exploration reaches: the envs' benchmarks, the candidate "moved" check and
    GoalGAN's pretraining data."""
    k_reset, k_act = jax.random.split(key)
    start = jax.vmap(env.reset)(jax.random.split(k_reset, batch))

    def body(state, k):
        a = jax.random.uniform(k, (batch, env.action_size), minval=env.action_low[None],
                               maxval=env.action_high[None])
        state = jax.vmap(env.step)(state, a)
        return state, record(state)

    final, recorded = jax.lax.scan(body, start, jax.random.split(k_act, steps))
    return start, final, recorded


def select(mask: jax.Array, new: Any, old: Any) -> Any:
    """`new` where `mask` is set, else `old`, leaf by leaf over two pytrees of the same structure
    (States, `mjx.Data`); `mask` is the leaves' leading shape ([E] for a batch, [] per env
    inside `vmap`). MJX-Warp data keeps one contact pool shared by all envs (leaves without an
    env axis; MJX's own `Data.where` leaves them alone too), so those come from `old`."""

    def pick(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (b.ndim - mask.ndim)), a, b)

    def leaf(a, b):
        if not _is_warp_data(b):
            return pick(a, b)
        from mujoco.mjx._src.types import tree_path_to_attr_str  # noqa: PLC0415
        from mujoco.mjx.warp.types import _BATCH_DIM  # noqa: PLC0415

        per_env = _BATCH_DIM["Data"]
        return jax.tree_util.tree_map_with_path(
            lambda p, x, y: pick(x, y) if per_env.get(tree_path_to_attr_str(p), True) else y,
            a, b,
        )

    return jax.tree.map(leaf, new, old, is_leaf=_is_warp_data)


def _is_warp_data(x: Any) -> bool:
    return isinstance(x, mjx.Data) and x.impl == mjx.Impl.WARP


# ---- registry -------------------------------------------------------------------------------
_REGISTRY: dict[str, Callable[..., GoalEnv]] = {}


def register(name: str, factory: Callable[..., GoalEnv]) -> None:
    if name in _REGISTRY:
        raise ValueError(f"env {name!r} is already registered")
    _REGISTRY[name] = factory


def config_factory(name: str, env_cls: type, config_cls: type) -> Callable[..., GoalEnv]:
    """Registry factory `**overrides -> env_cls(name, config_cls(**overrides))`; unknown keys
    raise ValueError listing the valid ones."""
    fields = {f.name for f in dataclasses.fields(config_cls)}

    def factory(**overrides: Any) -> GoalEnv:
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise ValueError(
                f"{name}: unknown config keys {unknown}; valid keys: {', '.join(sorted(fields))}"
            )
        return env_cls(name, config_cls(**overrides))

    return factory


def names() -> tuple[str, ...]:
    """Registered env names, sorted."""
    return tuple(sorted(_REGISTRY))


def parse_options(items: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """['a=1', 'b=(2, 3)', 'c=text'] → {'a': 1, 'b': (2, 3), 'c': 'text'}: Python literals, else
    the bare string; an item without KEY= raises ValueError naming it."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"option {item!r} must be KEY=VALUE")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def make(name: str, **overrides: Any) -> GoalEnv:
    """Build the env `name`; `overrides` go to its config (unknown keys raise)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown env {name!r}; known envs: {', '.join(names())}")
    return _REGISTRY[name](**overrides)

