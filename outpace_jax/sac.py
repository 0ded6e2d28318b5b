"""Goal-conditioned SAC (REFERENCE §2) in pure JAX.

    state = sac.init(rng, sac.SACConfig(), obs_size, action_size, sac.SACHParams(adam_eps=1e-2))
    state, metrics = jax.jit(sac.update)(state, batch, rng)        # one critic update (+ actor …)
    action = sac.act(state, obs, rng, deterministic=True)  # or (state.actor_params, …, config)

`obs` everywhere is the *policy input*: the caller concatenates observation, achieved goal and
goal ([obs, ag, g]) and applies the input scaling of REFERENCE §2 before calling this module.

Reference constants: 3×512 ReLU actor and twin critics, orthogonal init (gain 1, zero bias),
tanh-squashed Gaussian with log σ = min + ½(max − min)(tanh(raw) + 1) ∈ [−10, 2], γ 0.99,
Adam lr 1e-4 (per-env eps: `config.ENV_CONSTANTS[env].adam_eps`, the one table of per-env
constants), batch 512, actor / temperature / soft-target (τ 0.01) updates every 2 critic updates,
α_init 0.3, target entropy −|A|.

Temperature (`SACConfig.temperature_rule`):
- "sac" (paper, default): Adam on log α with loss mean(log α · sg(−log π − H̄)).
- "clipped" (reference code): α ← clip(α − alpha_step · mean(−log π − H̄), alpha_min, alpha_max).

Scheduling: one `update` call is one critic update; with `s = state.step` before the call, the
actor and α are updated when `s % actor_update_every == 0` and the target when
`s % target_update_every == 0` (the reference's order: critic, actor+α, target). `update` uses
`lax.cond` on that predicate: under `jit` with an unbatched step the skipped branch costs
nothing, but under `vmap` over states the step is batched and `cond` lowers to a select that runs
both branches every call. `update_block` (N updates in one scan, the period unrolled with static
flags) never pays for skipped branches, also under `vmap`: prefer it in trainers/benchmarks. The two
give the same numbers (tested) when `state.step` is a multiple of the period at entry.

Every hyperparameter a sweep varies is a leaf of `SACHParams` stored in the state, and the
optimisers are built from those leaves inside `update` (Adam's state — count, μ, ν — does not
depend on lr/eps), so `jax.vmap(update)` over a batch of states with different hparams works.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.struct as struct
import jax
import jax.numpy as jnp
import optax

from outpace_jax.networks import MLP

__all__ = [
    "SACConfig",
    "SACHParams",
    "SACState",
    "Transition",
    "init",
    "update",
    "update_block",
    "act",
    "sample_action",
    "critic_target",
    "q_values",
]

_TEMPERATURE_RULES = ("sac", "clipped")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Static SAC configuration (network shapes, schedules, rule names)."""

    hidden: tuple[int, ...] = (512, 512, 512)
    activation: str = "relu"
    actor_update_every: int = 2
    target_update_every: int = 2
    temperature_rule: str = "sac"  # "sac" (paper) | "clipped" (reference code)
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    target_entropy: float | None = None  # None -> −action_size
    compute_dtype: str = "float32"  # "bfloat16": bf16 matmuls, float32 params/optimiser/losses
    critic_layer_norm: bool = False  # LayerNorm in the critics' hidden layers (not reference)

    def __post_init__(self):
        if self.temperature_rule not in _TEMPERATURE_RULES:
            raise ValueError(
                f"temperature_rule={self.temperature_rule!r}; expected one of {_TEMPERATURE_RULES}"
            )
        if self.actor_update_every < 1 or self.target_update_every < 1:
            raise ValueError(
                f"update periods must be >= 1, got actor_update_every={self.actor_update_every}, "
                f"target_update_every={self.target_update_every}"
            )
        if not self.log_std_min < self.log_std_max:
            raise ValueError(f"log_std bounds ({self.log_std_min}, {self.log_std_max}) are empty")
        if len(self.hidden) == 0 or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden={self.hidden} must be a non-empty tuple of positive widths")
        object.__setattr__(self, "hidden", tuple(self.hidden))
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype={self.compute_dtype!r}; expected float32 or bfloat16")

    @property
    def matmul_dtype(self):
        """The networks' matmul dtype (flax `dtype`): bf16, or None for the params' float32."""
        return jnp.bfloat16 if self.compute_dtype == "bfloat16" else None

    @property
    def period(self) -> int:
        """Length of the static update pattern used by `update_block`."""
        return math.lcm(self.actor_update_every, self.target_update_every)


@struct.dataclass
class SACHParams:
    """Sweepable SAC hyperparameters (all pytree leaves; scalars or, under vmap, batched)."""

    lr: float = 1e-4  # actor and critic Adam learning rate
    alpha_lr: float = 1e-4  # Adam lr on log α ("sac" rule)
    adam_eps: float = 1e-8  # REFERENCE §2: 1e-2 U, N, Sawyer; 1e-8 Spiral, Ant (ENV_CONSTANTS)
    adam_b1: float = 0.9
    adam_b2: float = 0.999
    gamma: float = 0.99
    tau: float = 0.01
    alpha_init: float = 0.3
    alpha_step: float = 1e-5  # "clipped" rule step
    alpha_min: float = 1e-3  # "clipped" rule bounds
    alpha_max: float = 0.5
    # Bounds of the critic's TD target (±inf: none, the reference). A target outside what the
    # rewards allow, e.g. [r_min, r_max] / (1 − γ), can only come from the critic's own error.
    target_min: float = -math.inf
    target_max: float = math.inf


@struct.dataclass
class Transition:
    """A batch of transitions. obs/next_obs are policy inputs (obs ⊕ ag ⊕ goal, scaled).

    obs: [B, O], action: [B, A] in [−1, 1], reward: [B], next_obs: [B, O],
    done: [B] float (1.0 where the (relabelled) goal is reached at next_obs → no bootstrap).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array


@struct.dataclass
class SACState:
    """Learner state. Critic params are stacked twins (leading axis 2)."""

    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    log_alpha: jax.Array  # []
    actor_opt_state: Any
    critic_opt_state: Any
    alpha_opt_state: Any
    step: jax.Array  # [] int32, critic updates done so far
    hparams: SACHParams
    config: SACConfig = struct.field(pytree_node=False)
    obs_size: int = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)

    @property
    def alpha(self) -> jax.Array:
        return jnp.exp(self.log_alpha)

    @property
    def target_entropy(self) -> float:
        t = self.config.target_entropy
        return -float(self.action_size) if t is None else float(t)


# ----------------------------------------------------------------------------- networks


def _actor_net(config: SACConfig, action_size: int) -> MLP:
    return MLP(config.hidden, 2 * action_size, config.activation, dtype=config.matmul_dtype)


def _critic_net(config: SACConfig) -> MLP:
    return MLP(config.hidden, 1, config.activation, dtype=config.matmul_dtype,
               layer_norm=config.critic_layer_norm)


def _hidden_from_params(params) -> tuple[int, ...]:
    layers = params["params"]
    n = len(layers)
    try:
        return tuple(int(layers[f"Dense_{i}"]["kernel"].shape[-1]) for i in range(n - 1))
    except KeyError as e:
        raise ValueError(f"actor params are not an MLP param tree (missing {e})") from None


def _out_size(params) -> int:
    layers = params["params"]
    return int(layers[f"Dense_{len(layers) - 1}"]["kernel"].shape[-1])


def _actor_dist(config: SACConfig, actor_params, obs: jax.Array):
    """obs [..., O] -> (mu [..., A], log_std [..., A])."""
    out_size = _out_size(actor_params)
    net = MLP(_hidden_from_params(actor_params), out_size, config.activation,
              dtype=config.matmul_dtype)
    out = net.apply(actor_params, obs)
    mu, raw = jnp.split(out, 2, axis=-1)
    lo, hi = config.log_std_min, config.log_std_max
    log_std = lo + 0.5 * (hi - lo) * (jnp.tanh(raw) + 1.0)
    return mu, log_std


def _squash_log_det(u: jax.Array) -> jax.Array:
    """log(1 − tanh(u)²), stable for large |u|: 2(log 2 − u − softplus(−2u))."""
    return 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def sample_action(config: SACConfig, actor_params, obs: jax.Array, noise: jax.Array):
    """Reparameterised squashed-Gaussian sample.

    obs: [..., O], noise: [..., A] standard normal -> (action [..., A] in (−1, 1), log π [...]).
    log π(a) = Σ_i [log N(u_i; μ_i, σ_i) − log(1 − tanh(u_i)²)], u = μ + σ·noise.
    """
    mu, log_std = _actor_dist(config, actor_params, obs)
    if noise.shape != mu.shape:
        raise ValueError(f"noise shape {noise.shape} != action shape {mu.shape}")
    u = mu + jnp.exp(log_std) * noise
    log_normal = -0.5 * jnp.square(noise) - log_std - 0.5 * math.log(2.0 * math.pi)
    logp = jnp.sum(log_normal - _squash_log_det(u), axis=-1)
    return jnp.tanh(u), logp


def q_values(config: SACConfig, critic_params, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Twin critics: obs [B, O], action [B, A] -> [2, B]."""
    net = _critic_net(config)
    x = jnp.concatenate([obs, action], axis=-1)
    q = jax.vmap(net.apply, in_axes=(0, None))(critic_params, x)
    return q[..., 0]


def act(actor, obs: jax.Array, rng: jax.Array, deterministic: bool = False,
        config: SACConfig | None = None) -> jax.Array:
    """Policy action in [−1, 1]: obs [..., O] -> [..., A].

    actor: a SACState (which carries its config), or bare `state.actor_params` with their
    `config` (activation and log-std bounds are not in the params; a default would silently
    give another policy, so it is required). Layer widths are read from the params.
    deterministic (static bool): tanh(μ), as in evaluation.
    """
    if isinstance(actor, SACState):
        if config is not None and config != actor.config:
            raise ValueError(f"config {config} differs from the SACState's own {actor.config}")
        config = actor.config
        actor = actor.actor_params
    elif not isinstance(config, SACConfig):
        raise ValueError(f"sac.act on bare actor params needs their SACConfig (got "
                         f"config={config!r}); or pass the SACState")
    if deterministic:
        mu, _ = _actor_dist(config, actor, obs)
        return jnp.tanh(mu)
    a_size = _out_size(actor) // 2
    noise = jax.random.normal(rng, obs.shape[:-1] + (a_size,), dtype=jnp.float32)
    a, _ = sample_action(config, actor, obs, noise)
    return a


# ----------------------------------------------------------------------------- init


def _adam(hp: SACHParams, lr) -> optax.GradientTransformation:
    return optax.adam(lr, b1=hp.adam_b1, b2=hp.adam_b2, eps=hp.adam_eps)


def init(rng: jax.Array, config: SACConfig, obs_size: int, action_size: int,
         hparams: SACHParams | None = None) -> SACState:
    """Fresh learner. obs_size: policy-input width O; action_size: A."""
    if obs_size < 1 or action_size < 1:
        raise ValueError(f"obs_size={obs_size}, action_size={action_size} must be positive")
    hp = SACHParams() if hparams is None else hparams
    hp = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), hp)
    k_actor, k_critic = jax.random.split(rng)
    obs0 = jnp.zeros((1, obs_size), jnp.float32)
    actor_params = _actor_net(config, action_size).init(k_actor, obs0)
    x0 = jnp.zeros((1, obs_size + action_size), jnp.float32)
    critic_params = jax.vmap(_critic_net(config).init, in_axes=(0, None))(
        jax.random.split(k_critic, 2), x0
    )
    log_alpha = jnp.log(hp.alpha_init)
    return SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        # a copy, not an alias: callers donate the state (one buffer may not be donated twice)
        target_critic_params=jax.tree.map(jnp.copy, critic_params),
        log_alpha=log_alpha,
        actor_opt_state=_adam(hp, hp.lr).init(actor_params),
        critic_opt_state=_adam(hp, hp.lr).init(critic_params),
        alpha_opt_state=_adam(hp, hp.alpha_lr).init(log_alpha),
        step=jnp.zeros((), jnp.int32),
        hparams=hp,
        config=config,
        obs_size=obs_size,
        action_size=action_size,
    )


# ----------------------------------------------------------------------------- update


def _check_batch(state: SACState, batch: Transition) -> None:
    o, a = state.obs_size, state.action_size
    if batch.obs.ndim != 2 or batch.obs.shape[-1] != o:
        raise ValueError(f"batch.obs shape {batch.obs.shape}, expected [B, {o}]")
    b = batch.obs.shape[0]
    want = {"action": (b, a), "reward": (b,), "next_obs": (b, o), "done": (b,)}
    for name, shape in want.items():
        got = getattr(batch, name).shape
        if got != shape:
            raise ValueError(f"batch.{name} shape {got}, expected {shape}")


def return_band(reward_min: jax.Array, reward_max: jax.Array,
                gamma: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The range of discounted returns Σ_{t<n} γ^t r_t, n ≥ 1, with every r_t in
    [reward_min, reward_max]: what a critic's Q may span, entropy term aside (an episode that
    ends on success stops the bootstrap after one step; one that never does sums r/(1 − γ)).

    Scalars or arrays of one shape -> (low, high) of that shape. With every reward negative the
    highest return is reward_max itself (n = 1), not reward_max / (1 − γ).
    """
    h = 1.0 / (1.0 - gamma)
    return jnp.minimum(reward_min, reward_min * h), jnp.maximum(reward_max, reward_max * h)


def critic_target(state: SACState, batch: Transition, noise: jax.Array) -> jax.Array:
    """y = r + γ(1 − done)(min_i Q̄_i(s′, a′) − α log π(a′|s′)), a′ = squash(μ + σ·noise),
    clipped to [target_min, target_max] (the hyperparameters; ±inf leave y as it is).

    batch: Transition with B rows; noise: [B, A] standard normal -> y [B] (no gradient).
    """
    hp, cfg = state.hparams, state.config
    a_next, logp_next = sample_action(cfg, state.actor_params, batch.next_obs, noise)
    q_next = q_values(cfg, state.target_critic_params, batch.next_obs, a_next)
    v_next = jnp.min(q_next, axis=0) - jnp.exp(state.log_alpha) * logp_next
    y = batch.reward + hp.gamma * (1.0 - batch.done) * v_next
    return jax.lax.stop_gradient(jnp.clip(y, hp.target_min, hp.target_max))


def _critic_update(state: SACState, batch: Transition, rng: jax.Array):
    hp, cfg = state.hparams, state.config
    noise = jax.random.normal(rng, batch.action.shape, jnp.float32)
    y = critic_target(state, batch, noise)

    def loss_fn(params):
        q = q_values(cfg, params, batch.obs, batch.action)  # [2, B]
        return jnp.sum(jnp.mean(jnp.square(q - y[None, :]), axis=1)), q

    (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.critic_params)
    updates, opt_state = _adam(hp, hp.lr).update(grads, state.critic_opt_state)
    params = optax.apply_updates(state.critic_params, updates)
    metrics = {"critic_loss": loss, "q_mean": jnp.mean(q), "target_mean": jnp.mean(y)}
    return state.replace(critic_params=params, critic_opt_state=opt_state), metrics


def _actor_alpha_update(state: SACState, batch: Transition, rng: jax.Array):
    hp, cfg = state.hparams, state.config
    noise = jax.random.normal(rng, batch.action.shape, jnp.float32)
    alpha = jnp.exp(state.log_alpha)

    def loss_fn(params):
        a, logp = sample_action(cfg, params, batch.obs, noise)
        q = jnp.min(q_values(cfg, state.critic_params, batch.obs, a), axis=0)
        return jnp.mean(alpha * logp - q), logp

    (actor_loss, logp), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.actor_params)
    updates, actor_opt = _adam(hp, hp.lr).update(grads, state.actor_opt_state)
    actor_params = optax.apply_updates(state.actor_params, updates)

    entropy_gap = jax.lax.stop_gradient(-logp - state.target_entropy)  # [B]
    if cfg.temperature_rule == "sac":
        alpha_loss, g = jax.value_and_grad(lambda la: jnp.mean(la * entropy_gap))(state.log_alpha)
        upd, alpha_opt = _adam(hp, hp.alpha_lr).update(g, state.alpha_opt_state)
        log_alpha = optax.apply_updates(state.log_alpha, upd)
    else:
        alpha_loss = jnp.mean(alpha * entropy_gap)
        new_alpha = jnp.clip(alpha - hp.alpha_step * jnp.mean(entropy_gap),
                             hp.alpha_min, hp.alpha_max)
        log_alpha, alpha_opt = jnp.log(new_alpha), state.alpha_opt_state
    metrics = {
        "actor_loss": actor_loss,
        "alpha_loss": alpha_loss,
        "entropy": -jnp.mean(logp),
        "actor_updated": jnp.ones((), jnp.float32),
    }
    state = state.replace(actor_params=actor_params, actor_opt_state=actor_opt,
                          log_alpha=log_alpha, alpha_opt_state=alpha_opt)
    return state, metrics


_ACTOR_METRICS = ("actor_loss", "alpha_loss", "entropy", "actor_updated")


def _soft_target(state: SACState) -> SACState:
    tau = state.hparams.tau
    target = jax.tree.map(lambda t, p: (1.0 - tau) * t + tau * p,
                          state.target_critic_params, state.critic_params)
    return state.replace(target_critic_params=target)


def _static_step(state: SACState, batch: Transition, rng: jax.Array, do_actor: bool,
                 do_target: bool):
    k_c, k_a = jax.random.split(rng)
    state, metrics = _critic_update(state, batch, k_c)
    if do_actor:
        state, m = _actor_alpha_update(state, batch, k_a)
    else:
        m = {k: jnp.zeros((), jnp.float32) for k in _ACTOR_METRICS}
    metrics.update(m)
    if do_target:
        state = _soft_target(state)
    metrics["alpha"] = jnp.exp(state.log_alpha)
    return state.replace(step=state.step + 1), metrics


def update(state: SACState, batch: Transition, rng: jax.Array):
    """One critic update, plus actor/α (step % actor_update_every == 0) and soft target
    (step % target_update_every == 0), with step = state.step before the call.

    batch: Transition with obs [B, O] … ; rng: key -> (state, metrics: dict of scalars).
    Actor metrics are 0 on steps without an actor update (`actor_updated` says which).
    """
    _check_batch(state, batch)
    cfg = state.config
    k_c, k_a = jax.random.split(rng)
    state, metrics = _critic_update(state, batch, k_c)

    def skip(s):
        return s, {k: jnp.zeros((), jnp.float32) for k in _ACTOR_METRICS}

    state, m = jax.lax.cond(
        state.step % cfg.actor_update_every == 0,
        lambda s: _actor_alpha_update(s, batch, k_a), skip, state,
    )
    metrics.update(m)
    state = jax.lax.cond(state.step % cfg.target_update_every == 0, _soft_target,
                         lambda s: s, state)
    metrics["alpha"] = jnp.exp(state.log_alpha)
    return state.replace(step=state.step + 1), metrics


def update_block(state: SACState, batches: Transition, rng: jax.Array):
    """N consecutive `update`s in one `lax.scan`, with the actor/target schedule unrolled
    statically (no cond, so no wasted work under vmap).

    batches: Transition with a leading axis N (obs [N, B, O] …), N a multiple of
    `config.period`; precondition: state.step % config.period == 0 (true if a trainer only ever
    calls update_block). Same numbers as N calls of `update` with keys
    `jax.random.split(rng, N)`. Returns (state, metrics): critic metrics averaged over the N
    updates, actor metrics over the actor updates.
    """
    cfg = state.config
    n = batches.obs.shape[0]
    p = cfg.period
    if batches.obs.ndim != 3 or n % p != 0:
        raise ValueError(
            f"batches.obs shape {batches.obs.shape}: expected [N, B, O] with N % {p} == 0"
        )
    _check_batch(state, jax.tree.map(lambda x: x[0], batches))
    keys = jax.random.split(rng, n)
    grouped = jax.tree.map(lambda x: x.reshape((n // p, p) + x.shape[1:]), (batches, keys))

    def body(s, xs):
        b, k = xs
        ms = []
        for i in range(p):
            bi = jax.tree.map(lambda x, i=i: x[i], b)
            s, m = _static_step(s, bi, k[i], i % cfg.actor_update_every == 0,
                                i % cfg.target_update_every == 0)
            ms.append(m)
        return s, jax.tree.map(lambda *v: jnp.stack(v), *ms)

    state, ms = jax.lax.scan(body, state, grouped)
    n_actor = jnp.maximum(jnp.sum(ms["actor_updated"]), 1.0)
    metrics = {}
    for k, v in ms.items():
        if k in _ACTOR_METRICS and k != "actor_updated":
            metrics[k] = jnp.sum(v) / n_actor
        else:
            metrics[k] = jnp.mean(v)
    metrics["alpha"] = ms["alpha"][-1, -1]
    return state, metrics
