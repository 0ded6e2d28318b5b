"""The potential f_φ(ag, g) of OUTPACE (paper Eq. 5, REFERENCE §2) and its intrinsic reward.

    f = potential.init(rng, potential.PotentialConfig(), goal_size=2, hparams=PotentialHParams())
    f, metrics = potential.train_block(f, batches, rng)          # 10 steps of Eq. 5
    f = potential.refresh_stats(f, values)       # reward statistics, from `batch_values`
    r = potential.reward(f, next_ag, goal)                       # [...]

An ensemble (default 5) of MLPs on concat(ag, goal); `value` is the ensemble mean. Each member m
minimises its own Eq. 5 loss (the sum over members is minimised, so members stay independent):

    L_m = mean f_m(s′, g) − mean f_m(s_g, g) + λ · mean(max(|f_m(s′, g) − f_m(s, g)| − b, 0)²)

with s = ag, s′ = next_ag of a (relabelled) batch and target samples s_g = g + N(0, noise²)
(REFERENCE §2: noise 0.1 mazes/Ant, 0.01 Sawyer). f is pushed up at the goal and down on
visited states, while consecutive states may differ by at most b, so
f(·, g) ≈ f(g, g) − b·(steps to g).

Paper vs reference code (REFERENCE §2):
- activation "relu", bound b = 1 (paper, default) | "tanh", b = 0.1 (reference; config/hparams);
- reward_form "paper": r = f(s′, g) − f(g, g) (the potential difference r = f(s) − f(s_g))
  | "official": r = (f(s′, g) − (max + m)) / (2(std + 0.1)), m = 0.1, with max and std of f
  over a sample, set by `refresh_stats` (call it after each training block)
  | "scaled" (ours, not in either): the paper's difference on the official scale,
  r = (f(s′, g) − (f(g, g) + m)) / (2(std + 0.1)), m = 0.3 by default (`default_margin`
  says why). With b = 1 the paper form
  grows like the number of steps to the goal (tens per step in a maze), which a γ = 0.99
  critic struggles to regress; this keeps the paper's reference point f(g, g) and removes the
  scale. The margin m (`reward`'s argument, any form) raises the reference point: a constant
  cost of m / (2(std + 0.1)) per step on top of f's difference. The official form has such a
  cost anyway: its reference point, the sample max over all goals, lies above f(g, g) (and its
  m = 0.1 adds to that), which keeps the official reward near −1 per step.

Inputs are whatever the caller passes (the trainer first applies the goal-space scaling of
REFERENCE §2).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from outpace_jax.networks import ACTIVATIONS, MLP

__all__ = [
    "PotentialConfig",
    "PotentialHParams",
    "PotentialState",
    "Batch",
    "init",
    "value",
    "temporal_distance",
    "members",
    "loss",
    "train_step",
    "train_block",
    "refresh_stats",
    "reward",
    "default_margin",
    "default_reward_max",
]

_REWARD_FORMS = ("paper", "official", "scaled")


def default_margin(form: str) -> float:
    """The reward form's own margin: the reference's max + 0.1 for "official"; 0.3 for "scaled"
    (the paper preset's), a cost per step of the official form's size (≈ 1 at the measured
    σ ≈ 0.05); none for the raw "paper" form.

    Why "scaled" needs one: a success ends the episode for the critic (done = success), so the
    goal is worth reaching only while the per-step cost exceeds what continuing earns. With
    f(s′, g) − f(g, g) alone the reward is ≈ −0.1 per step while f is far from its Lipschitz
    bound: at first below SAC's entropy bonus α·H, later no larger than the critic's own
    error, and the agent learns to linger. On the CPU (docs/RESULTS.md) the curriculum
    stalled with m = 0 and m = 0.1 and moved with 0.3 and 1.0 in every seed."""
    return {"official": 0.1, "scaled": 0.3}.get(form, 0.0)


def default_reward_max(form: str) -> float:
    """The reward form's own upper clip: none for "official" (the reference clips nothing);
    0 for "paper" and "scaled", whose reward f(s′, g) − f(g, g) is ≤ 0 where f is exact."""
    return math.inf if form == "official" else 0.0


@dataclasses.dataclass(frozen=True)
class PotentialConfig:
    """Static structure of f_φ."""

    ensemble: int = 5
    hidden: tuple[int, ...] = (64, 64)
    activation: str = "relu"  # paper; the reference code ends up with "tanh"
    reward_form: str = "paper"  # "paper" | "official" | "scaled"

    def __post_init__(self):
        if self.ensemble < 1:
            raise ValueError(f"ensemble={self.ensemble} must be >= 1")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation={self.activation!r}; expected one of "
                             f"{sorted(ACTIVATIONS)}")
        if self.reward_form not in _REWARD_FORMS:
            raise ValueError(f"reward_form={self.reward_form!r}; expected one of {_REWARD_FORMS}")
        object.__setattr__(self, "hidden", tuple(self.hidden))


@struct.dataclass
class PotentialHParams:
    """Sweepable f_φ hyperparameters (pytree leaves)."""

    lr: float = 1e-4
    lam: float = 25.0  # λ (REFERENCE §2: 50 for Spiral)
    bound: float = 1.0  # Lipschitz bound b (reference code: 0.1)
    target_noise: float = 0.1  # s_g = g + N(0, noise²) (Sawyer: 0.01)
    adam_eps: float = 1e-8


@struct.dataclass
class Batch:
    """ag, next_ag, goal: [B, G] (or stacked [N, B, G] for `train_block`)."""

    ag: jax.Array
    next_ag: jax.Array
    goal: jax.Array


@struct.dataclass
class PotentialState:
    params: Any  # ensemble-stacked MLP params (leading axis `ensemble`)
    opt_state: Any
    stat_max: jax.Array  # [] max of f over the last `refresh_stats` sample
    stat_std: jax.Array  # [] std of f over that sample
    step: jax.Array  # [] int32
    hparams: PotentialHParams
    config: PotentialConfig = struct.field(pytree_node=False)
    goal_size: int = struct.field(pytree_node=False)


def _net(config: PotentialConfig) -> MLP:
    return MLP(config.hidden, 1, config.activation)


def _adam(hp: PotentialHParams) -> optax.GradientTransformation:
    return optax.adam(hp.lr, eps=hp.adam_eps)


def init(rng: jax.Array, config: PotentialConfig, goal_size: int,
         hparams: PotentialHParams | None = None) -> PotentialState:
    """Fresh ensemble on inputs concat(ag, goal) of width 2·goal_size."""
    if goal_size < 1:
        raise ValueError(f"goal_size={goal_size} must be >= 1")
    hp = PotentialHParams() if hparams is None else hparams
    hp = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), hp)
    x0 = jnp.zeros((1, 2 * goal_size), jnp.float32)
    params = jax.vmap(_net(config).init, in_axes=(0, None))(
        jax.random.split(rng, config.ensemble), x0)
    return PotentialState(
        params=params,
        opt_state=_adam(hp).init(params),
        stat_max=jnp.zeros((), jnp.float32),
        stat_std=jnp.zeros((), jnp.float32),
        step=jnp.zeros((), jnp.int32),
        hparams=hp,
        config=config,
        goal_size=goal_size,
    )


def _inputs(goal_size: int, ag: jax.Array, goal: jax.Array) -> jax.Array:
    if ag.ndim != goal.ndim:
        raise ValueError(f"ag {ag.shape} and goal {goal.shape} must have the same rank")
    if ag.shape[-1] != goal_size or goal.shape[-1] != goal_size:
        raise ValueError(f"ag {ag.shape} / goal {goal.shape}: last axis must be {goal_size}")
    shape = np.broadcast_shapes(ag.shape, goal.shape)
    return jnp.concatenate([jnp.broadcast_to(ag, shape), jnp.broadcast_to(goal, shape)], -1)


def _members(config: PotentialConfig, goal_size: int, params, ag, goal) -> jax.Array:
    x = _inputs(goal_size, ag, goal)
    return jax.vmap(_net(config).apply, in_axes=(0, None))(params, x)[..., 0]


def members(state: PotentialState, ag: jax.Array, goal: jax.Array) -> jax.Array:
    """Per-member values: ag [..., G], goal [..., G] -> [ensemble, ...]."""
    return _members(state.config, state.goal_size, state.params, ag, goal)


def value(state: PotentialState, ag: jax.Array, goal: jax.Array) -> jax.Array:
    """Ensemble-mean potential f(ag, goal): ag [..., G], goal [..., G] -> [...]."""
    return jnp.mean(members(state, ag, goal), axis=0)


def temporal_distance(state: PotentialState, s0: jax.Array,
                      s: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The temporal distance from s0 to s [..., G] (inputs as f_φ takes them) -> two [...]:
    −f(s0, s) as the reference's cost takes it, and −f(s0, s) + f(s, s), anchored at each
    state's own offset as the paper's Eq. 11 takes it (REFERENCE §2)."""
    raw = -value(state, s0, s)
    return raw, raw + value(state, s, s)


def _target_states(state: PotentialState, batch: Batch, rng: jax.Array) -> jax.Array:
    """s_g = g + N(0, target_noise²): [B, G], the draw `train_step` uses for this rng."""
    noise = jax.random.normal(rng, batch.goal.shape, jnp.float32)
    return batch.goal + state.hparams.target_noise * noise


def loss(state: PotentialState, params, batch: Batch, target: jax.Array):
    """Eq. 5 summed over members. batch: [B, G] fields; target [B, G] the target states s_g.
    -> (loss [], metrics)."""
    hp, cfg, g = state.hparams, state.config, state.goal_size
    # one forward pass over [s; s′; s_g] (3B rows) instead of three
    b = batch.goal.shape[0]
    f_all = _members(cfg, g, params, jnp.concatenate([batch.ag, batch.next_ag, target], 0),
                     jnp.concatenate([batch.goal] * 3, 0))  # [E, 3B]
    f_s, f_next, f_goal = f_all[:, :b], f_all[:, b:2 * b], f_all[:, 2 * b:]
    gap = jnp.abs(f_next - f_s)
    penalty = jnp.mean(jnp.square(jnp.maximum(gap - hp.bound, 0.0)), axis=1)  # [E]
    w = jnp.mean(f_next, axis=1) - jnp.mean(f_goal, axis=1)  # [E]
    per_member = w + hp.lam * penalty
    metrics = {
        "loss": jnp.mean(per_member),
        "wasserstein": -jnp.mean(w),
        "penalty": jnp.mean(penalty),
        "lipschitz_gap": jnp.mean(gap),
        "f_next": jnp.mean(f_next),
        "f_target": jnp.mean(f_goal),
    }
    return jnp.sum(per_member), metrics


def _check_batch(state: PotentialState, batch: Batch, ndim: int) -> None:
    for name in ("ag", "next_ag", "goal"):
        x = getattr(batch, name)
        if x.ndim != ndim or x.shape[-1] != state.goal_size:
            raise ValueError(f"batch.{name} shape {x.shape}: expected rank {ndim} with last "
                             f"axis {state.goal_size}")
    if not batch.ag.shape == batch.next_ag.shape == batch.goal.shape:
        raise ValueError(f"batch shapes differ: ag {batch.ag.shape}, next_ag "
                         f"{batch.next_ag.shape}, goal {batch.goal.shape}")


def train_step(state: PotentialState, batch: Batch, rng: jax.Array):
    """One Adam step on Eq. 5. batch: any object with ag, next_ag, goal [B, G] (a `Batch` or a
    `replay.Sample`). -> (state, metrics of scalars)."""
    _check_batch(state, batch, 2)
    batch = Batch(ag=batch.ag, next_ag=batch.next_ag, goal=batch.goal)
    target = _target_states(state, batch, rng)
    (_, metrics), grads = jax.value_and_grad(
        lambda p: loss(state, p, batch, target), has_aux=True)(state.params)
    updates, opt_state = _adam(state.hparams).update(grads, state.opt_state)
    params = optax.apply_updates(state.params, updates)
    return state.replace(params=params, opt_state=opt_state, step=state.step + 1), metrics


def train_block(state: PotentialState, batches: Batch | Callable[[jax.Array], Any],
                rng: jax.Array, n_steps: int = 10):
    """`n_steps` train steps in one scan (the reference trains 10 per block).

    batches: stacked Batch [n_steps, B, G] (n_steps is then read from it), a single Batch
    [B, G] reused every step (fresh target noise), or a sampler `key -> batch` (e.g.
    `lambda k: replay.sample(bf, k, 512, success_radius=r)`). -> (state, metrics averaged).
    Does not refresh the reward statistics: call `refresh_stats` after it.
    """
    if callable(batches):
        sampler = batches
        xs = jax.random.split(rng, n_steps)

        def body(s, k):
            kb, kt = jax.random.split(k)
            return train_step(s, sampler(kb), kt)
    else:
        stacked = batches.ag.ndim == 3
        if stacked:
            n_steps = batches.ag.shape[0]
        keys = jax.random.split(rng, n_steps)
        xs = (batches, keys) if stacked else keys

        def body(s, x):
            b, k = x if stacked else (batches, x)
            return train_step(s, b, k)

    state, ms = jax.lax.scan(body, state, xs)
    return state, jax.tree.map(jnp.mean, ms)


def batch_values(state: PotentialState, batch: Batch, rng: jax.Array) -> jax.Array:
    """The values the reference's reward statistics are taken from, for the batch and rng of
    one `train_step` (call it with the state that step returned): the ensemble-mean f on the
    step's target states f(s_g, g) and on its policy states f(s, g) → [2B]."""
    _check_batch(state, batch, 2)
    target = _target_states(state, batch, rng)
    return jnp.concatenate([value(state, target, batch.goal), value(state, batch.ag, batch.goal)])


def refresh_stats(state: PotentialState, values: jax.Array) -> PotentialState:
    """Set the reward statistics (used by the "official" and "scaled" forms) to max and std of
    `values` [...] — in the reference, every `batch_values` of the block just trained
    (10 steps × 2 × 512 values). Target states are where f is highest, so the max sits above
    almost every f(s′, g) and the official reward is rarely positive."""
    return state.replace(stat_max=jnp.max(values), stat_std=jnp.std(values))


def reward(state: PotentialState, next_ag: jax.Array, goal: jax.Array,
           margin: float | jax.Array | None = None) -> jax.Array:
    """Intrinsic reward: next_ag [..., G], goal [..., G] -> [...] (form from the config), with
    the reference point raised by `margin` [] (None: the form's own, `default_margin`)."""
    form = state.config.reward_form
    if margin is None:
        margin = default_margin(form)
    f = value(state, next_ag, goal)
    ref = state.stat_max if form == "official" else value(state, goal, goal)
    if form == "paper":
        return f - (ref + margin)
    return (f - (ref + margin)) / (2.0 * (state.stat_std + 0.1))
