"""VDS (Zhang, Abbeel, Pinto, NeurIPS 2020, "Automatic Curriculum Learning through Value
Disagreement"): goals are drawn where an ensemble of goal-conditioned Q-functions, trained
beside the agent, disagrees most about the value of the start.

The OUTPACE appendix runs this baseline with the default setting of the CURROT code
(github.com/psclklnk/currot, `deep_sprl/teachers/vds/vds.py` as its maze experiment sets it up),
so the defaults (`TrainConfig.vds_*`) are that setting; each config field states the VDS
authors' value (github.com/zzyunzhi/vds) in brackets, and the switches below reproduce their
structure where it differs.

The ensemble: M = `vds_ensemble` Q-networks (`Member`: input [obs, ag, g] scaled ⊕ action,
`vds_hidden` widths, `vds_activation`, torch.nn.Linear's default initialisation as CURROT's
ensemble layers have it), each with a target copy, stacked on a leading member axis and
evaluated with `jax.vmap`. Every SAC update block hands its batches to `VDS.learn` (the
trainer's `learns_values` hook), where member e takes one Adam step on

    mean_b (Q_e(s_b, a_b, g_b) − y_eb)²,   y_eb = r_b + γ (1 − done_b) Q̄_e(s′_b, π(s′_b, g_b), g_b)

with Q̄_e its own target network, y clipped to the sparse return range [−1/(1 − γ), 0] when
`vds_clip`, and π the SAC actor's action: sampled (`vds_sampled_action`, CURROT's) or tanh μ.
Every `vds_target_every` updates each target moves to Q̄_e ← (1 − τ) Q̄_e + τ Q_e; the default,
τ = 1 after every update, makes Q̄_e the member itself as it was before the step: CURROT has no
target network and takes its TD target from the ensemble without gradient.

A proposal draws N candidate goals c_n uniform on the free goal space (`uniform.sample_free`;
on the whole goal box, walls included, with `vds_free_candidates=False`, as CURROT's teacher),
fresh resets s₀, and the disagreement δ = std_e Q_e(s₀, π(s₀, c), c) (population std, of the
clipped values when `vds_clip`):

- `vds_start_per_candidate` (CURROT): one start s₀_n per candidate, δ_n [N], and each of the K
  goals drawn from the candidates with probability δ_n / Σ δ;
- otherwise: one start s₀_k per goal, δ(k, n) [K, N], goal k drawn with probability
  δ(k, n) / Σ_n δ(k, n), each goal weighing the candidates at its own start as the authors'
  per-episode draw does.

A row whose Σ δ ≤ `ZERO_SUM` draws uniformly (the authors' sampler; CURROT divides by the sum).
Episodes use the goals as they are.

Simplifications (docs/REFERENCE.md "Baseline curricula" lists them): CURROT trains the ensemble
on a FIFO buffer of its own (the last 50,000 env transitions, without hindsight relabelling,
time-outs counted as terminal), 800 Adam steps every 10,000 env steps, each member on its own
batch of (buffer size) // 80 + 1 transitions; here every member takes one step per SAC critic
update on a bootstrap resample (rows drawn with replacement) of SAC's own batch, relabelled
goals, f_φ-shaped reward when configured and the done mask included. CURROT draws one goal per
episode from candidates refreshed at each ensemble training, uniform until the first one; here
K goals per proposal (every `goal_every_rounds` rounds) from fresh candidates, from the first
proposal on. The first goals, before any proposal, are uniform. CURROT's candidates are uniform
in its maze's (x, y, success tolerance) context box, walls included; here free (x, y) goals.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from outpace_jax import sac
from outpace_jax.curricula.base import Curriculum
from outpace_jax.curricula.uniform import free_test, goal_box, sample_free
from outpace_jax.networks import get_activation

if TYPE_CHECKING:
    from outpace_jax.trainer import Program, TrainState

__all__ = ["ADAM_EPS", "VDS", "Member", "VDSState", "ZERO_SUM", "disagreement", "ensemble_init",
           "ensemble_q", "member_net", "member_q", "pick_candidates", "td_loss", "td_update"]

ADAM_EPS = 1e-8  # both codes' Adam ε (torch's default in CURROT, baselines' MpiAdam's)
# Below this total disagreement a row's draw is uniform: the authors' sampler treats a sum that
# np.allclose calls 0 (|Σ| ≤ 1e-8) as "no signal" and falls back to uniform goals.
ZERO_SUM = 1e-8


@struct.dataclass
class VDSState:
    """The value ensemble. params, target_params: member Q-network parameters, every leaf with a
    leading member axis M; opt_state: Adam's state of params; step: int32 [] updates done."""

    params: Any
    target_params: Any
    opt_state: Any
    step: jax.Array


def _fan_in_uniform(key: jax.Array, shape: Sequence[int], dtype=jnp.float32,
                    fan_in: int = 1) -> jax.Array:
    bound = 1.0 / math.sqrt(fan_in)
    return jax.random.uniform(key, shape, dtype, -bound, bound)


class Member(nn.Module):
    """One Q-network: x [..., D] → [..., 1] through `hidden` widths with `activation` between
    the layers. Every kernel and bias starts U(−1/√fan_in, 1/√fan_in), fan_in the layer's input
    width: torch.nn.Linear's default (Kaiming-uniform with a = √5), which CURROT's ensemble
    layers use. dtype: matmul dtype (None: float32); the output is float32 either way."""

    hidden: tuple[int, ...]
    activation: str = "tanh"
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = get_activation(self.activation)
        widths = (*self.hidden, 1)
        for i, width in enumerate(widths):
            init = functools.partial(_fan_in_uniform, fan_in=x.shape[-1])
            x = nn.Dense(width, kernel_init=init, bias_init=init, dtype=self.dtype,
                         name=f"Dense_{i}")(x)
            if i < len(widths) - 1:
                x = act(x)
        return x.astype(jnp.float32)


def _adam(lr: float) -> optax.GradientTransformation:
    return optax.adam(lr, b1=0.9, b2=0.999, eps=ADAM_EPS)


def ensemble_init(rng: jax.Array, net: Member, obs_size: int, action_size: int, members: int,
                  lr: float) -> VDSState:
    """A fresh ensemble of `members` copies of `net` on inputs [obs_size + action_size], each
    from its own key (different initialisations are the ensemble's prior disagreement)."""
    if members < 1 or obs_size < 1 or action_size < 1:
        raise ValueError(f"members={members}, obs_size={obs_size}, action_size={action_size} "
                         "must be positive")
    x0 = jnp.zeros((1, obs_size + action_size), jnp.float32)
    params = jax.vmap(net.init, in_axes=(0, None))(jax.random.split(rng, members), x0)
    return VDSState(params=params,
                    # a copy, not an alias: the trainer donates its state
                    target_params=jax.tree.map(jnp.copy, params),
                    opt_state=_adam(lr).init(params), step=jnp.zeros((), jnp.int32))


def ensemble_q(net: Member, params, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Every member on the same inputs: obs [B, O], action [B, A] → Q [M, B]."""
    x = jnp.concatenate([obs, action], axis=-1)
    return jax.vmap(net.apply, in_axes=(0, None))(params, x)[..., 0]


def member_q(net: Member, params, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Member e on its own inputs: obs [M, B, O], action [M, B, A] → Q [M, B]."""
    x = jnp.concatenate([obs, action], axis=-1)
    return jax.vmap(net.apply)(params, x)[..., 0]


def _clip(q: jax.Array, gamma: float | jax.Array, clip: bool) -> jax.Array:
    return jnp.clip(q, -1.0 / (1.0 - gamma), 0.0) if clip else q


def td_loss(net: Member, params, target_params, batch: sac.Transition, next_action: jax.Array,
            gamma: float | jax.Array, clip: bool
            ) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """(Σ_e loss_e, (loss_e [M], Q [M, B])) of the module docstring's TD regression.

    batch: one Transition per member (obs [M, B, O], action [M, B, A], reward [M, B], next_obs
    [M, B, O], done [M, B]); next_action: [M, B, A], π at next_obs; clip (static): clip the
    targets to [−1/(1 − γ), 0]. The sum over members keeps each member's gradient its own
    loss's (CURROT averages over members too, a factor Adam does not see)."""
    q_next = member_q(net, target_params, batch.next_obs, next_action)
    y = batch.reward + gamma * (1.0 - batch.done) * q_next
    y = jax.lax.stop_gradient(_clip(y, gamma, clip))
    q = member_q(net, params, batch.obs, batch.action)
    per_member = jnp.mean(jnp.square(q - y), axis=-1)
    return jnp.sum(per_member), (per_member, q)


def td_update(net: Member, cs: VDSState, batch: sac.Transition, next_action: jax.Array,
              gamma: float | jax.Array, lr: float, tau: float, target_every: int, clip: bool
              ) -> tuple[VDSState, dict]:
    """One Adam step of every member on `td_loss` (shapes there), then, when the new step count
    is a multiple of target_every, the soft target move of the module docstring."""
    (_, (per_member, q)), grads = jax.value_and_grad(td_loss, argnums=1, has_aux=True)(
        net, cs.params, cs.target_params, batch, next_action, gamma, clip)
    updates, opt_state = _adam(lr).update(grads, cs.opt_state)
    params = optax.apply_updates(cs.params, updates)
    step = cs.step + 1
    move = step % target_every == 0
    target = jax.tree.map(lambda t, p: jnp.where(move, (1.0 - tau) * t + tau * p, t),
                          cs.target_params, params)
    metrics = {"curriculum/ensemble_loss": jnp.mean(per_member),
               "curriculum/ensemble_q": jnp.mean(q)}
    return VDSState(params=params, target_params=target, opt_state=opt_state, step=step), metrics


def disagreement(net: Member, params, obs: jax.Array, action: jax.Array,
                 gamma: float | jax.Array, clip: bool) -> jax.Array:
    """δ [Q]: the population std over members of Q_e(obs, action) (clipped to
    [−1/(1 − γ), 0] when clip) for policy inputs obs [Q, O] (s₀ ⊕ ag₀ ⊕ g, scaled) and the
    policy's actions there, action [Q, A]."""
    return jnp.std(_clip(ensemble_q(net, params, obs, action), gamma, clip), axis=0)


def pick_candidates(rng: jax.Array, weights: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One candidate per row, with probability ∝ weights [K, N] (≥ 0): (index int32 [K],
    uniform bool [K], the rows whose total ≤ ZERO_SUM, drawn uniformly instead)."""
    flat = jnp.sum(weights, axis=-1) <= ZERO_SUM
    # log 0 = −inf: a candidate without disagreement is never drawn from a row that has some
    logits = jnp.where(flat[:, None], 0.0, jnp.log(weights))
    return jax.random.categorical(rng, logits, axis=-1).astype(jnp.int32), flat


def member_net(program: Program) -> Member:
    """The members' network of `program`'s config (matmuls in SAC's dtype)."""
    cfg = program.config
    return Member(tuple(cfg.vds_hidden), cfg.vds_activation, program.sac_config.matmul_dtype)


def candidate_test(program: Program) -> Callable[[jax.Array], jax.Array] | None:
    """The free-space test the candidates must pass: the env's (`free_test`), or None (the whole
    goal box) when `vds_free_candidates` is off."""
    return free_test(program.env) if program.config.vds_free_candidates else None


@dataclasses.dataclass(frozen=True)
class VDS(Curriculum):
    name: str = "vds"
    learns_values: bool = True
    episode_noise: bool = False

    def init(self, program: Program, rng: jax.Array, start_goals: jax.Array
             ) -> tuple[Any, jax.Array]:
        del start_goals
        cfg = program.config
        k_net, k_goal = jax.random.split(rng)
        cs = ensemble_init(k_net, member_net(program), program.env.observation_size, program.A,
                           cfg.vds_ensemble, cfg.vds_lr)
        low, high = goal_box(program)
        return cs, sample_free(k_goal, cfg.num_goals, low, high, candidate_test(program))

    def learn(self, program: Program, state: TrainState, batches: sac.Transition,
              rng: jax.Array) -> tuple[TrainState, dict]:
        """One `td_update` per batch of `batches` [N, B, …] (see `Curriculum.learn`), each
        member on its own bootstrap resample of the batch (B rows drawn with replacement)."""
        cfg = program.config
        M, B = cfg.vds_ensemble, batches.obs.shape[1]
        net = member_net(program)

        def step(cs, xs):
            batch, key = xs
            k_idx, k_act = jax.random.split(key)
            # π(s′) once per row; each member then gets its bootstrap rows of the batch
            next_action = sac.act(state.sac, batch.next_obs, k_act, not cfg.vds_sampled_action)
            idx = jax.random.randint(k_idx, (M, B), 0, B)
            rows = jax.tree.map(lambda x: x[idx], batch)
            return td_update(net, cs, rows, next_action[idx], state.hp.gamma, cfg.vds_lr,
                             cfg.vds_tau, cfg.vds_target_every, cfg.vds_clip)

        cs, metrics = jax.lax.scan(step, state.curriculum_state,
                                   (batches, jax.random.split(rng, batches.obs.shape[0])))
        return state.replace(curriculum_state=cs), jax.tree.map(jnp.mean, metrics)

    def propose(self, program: Program, state: TrainState) -> tuple[TrainState, dict]:
        """Goals [K, G]: each one of N free candidates, drawn with probability ∝ its
        disagreement δ, at one start per candidate (`vds_start_per_candidate`: δ [N] shared by
        the K goals) or at one start per goal (δ(k, ·) [N] for goal k)."""
        cfg, env = program.config, program.env
        K, N, D, G = cfg.num_goals, cfg.vds_candidates, program.O, program.G  # D: raw obs width
        rng, k_reset, k_cand, k_act, k_pick = jax.random.split(state.rng, 5)
        low, high = goal_box(program)
        cand = sample_free(k_cand, N, low, high, candidate_test(program))  # [N, G]
        if cfg.vds_start_per_candidate:
            start = jax.vmap(env.reset)(jax.random.split(k_reset, N))
            raw, ag0 = start.obs[None, :, :D], start.info["achieved_goal"][None]  # [1, N, ·]
        else:
            start = jax.vmap(env.reset)(jax.random.split(k_reset, K))
            raw = jnp.broadcast_to(start.obs[:, None, :D], (K, N, D))
            ag0 = jnp.broadcast_to(start.info["achieved_goal"][:, None], (K, N, G))
        R = raw.shape[0]  # rows of δ: 1 (shared) or K
        obs = program.policy_obs(raw, ag0, jnp.broadcast_to(cand[None], (R, N, G)))
        obs = obs.reshape(R * N, -1)
        action = sac.act(state.sac, obs, k_act, not cfg.vds_sampled_action)
        d = disagreement(member_net(program), state.curriculum_state.params, obs, action,
                         state.hp.gamma, cfg.vds_clip).reshape(R, N)
        d = jnp.broadcast_to(d, (K, N))
        idx, flat = pick_candidates(k_pick, d)
        metrics = {"curriculum/disagreement": jnp.mean(d),
                   "curriculum/disagreement_goals": jnp.mean(d[jnp.arange(K), idx]),
                   "curriculum/uniform_draws": jnp.mean(flat.astype(jnp.float32))}
        return state.replace(goals=cand[idx], rng=rng), metrics
