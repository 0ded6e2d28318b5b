"""PLR (Jiang, Grefenstette, Rocktäschel, ICML 2021, "Prioritized Level Replay") with goals as
levels: goals on which the agent's value estimate was most wrong in its favour are replayed,
the rest are fresh uniform goals.

The level buffer holds up to B goals, each with a score S_i and the episode count C_i at
which an episode last played it (staleness c − C_i, c the episodes observed so far).

1. Proposal: each of the K goals is, with probability p = `plr_replay_rate` (and only once the
   buffer holds a goal), replayed: entry i drawn with probability

       P_i = (1 − ρ)·h_i^{1/β} / Σ_j h_j^{1/β} + ρ·(c − C_i) / Σ_j (c − C_j),
       h_i = 1 / rank(S_i)   (rank 1: the highest score)

   over the valid entries (equal scores share their ranks' weight evenly; the staleness part
   is uniform over the entries while every staleness is 0); otherwise it is a new goal,
   uniform on the free goal space (`uniform.sample_free`). Episodes use the goals as they are
   (no goal noise), so a replayed goal is an exact copy of its entry.
2. Score of an episode (`level_scores`): the positive value loss of the critic along the
   transitions on the episode's own goal g (`Episodes.steps` of them: up to its first
   success, before any post-success goal switch),

       S = (1/n) Σ_{t<n} max(Â_t, 0),   Â_t = Σ_{k=0}^{n−1−t} (γλ)^k δ_{t+k},
       δ_t = r_t + γ(1 − d_t)·V(s_{t+1}, g) − V(s_t, g),

   r_t and d_t SAC's reward and done (success) of the transition, V(s, g) the minimum of the
   twin critics at the actor's deterministic action (clipped to the sparse return range
   [−1/(1 − γ), 0] with the sparse reward: `base.policy_value`), λ = `plr_gae_lambda`; a
   transition cut by the horizon bootstraps from V(s_n, g), as SAC's target does. The
   positive part, because with the sparse reward a negative error mostly means a critic
   optimistic about a goal the agent does not reach, while Â > 0 means the agent did better
   there than its critic expects: a goal it can reach and has not yet learned.
3. Buffer update (`record_levels`), the episodes of a `collect` one at a time in order: c
   grows by 1 per episode; an episode whose goal equals a valid entry's sets that entry's
   score to S and C_i = c (its staleness to 0); any other goal is new: it takes the first
   empty slot, or, with the buffer full, the slot of the lowest score if S exceeds it, and is
   dropped otherwise.

Constants (`TrainConfig.plr_*`, docs/REFERENCE.md "Baseline curricula" lists them with their
sources and the simplifications): B = 100, p = 0.55, β = 0.15, ρ = 0.45, the maze setting of
the PLR implementation the OUTPACE paper's baseline follows; λ = 0.95, the PLR authors' GAE λ.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

from outpace_jax.curricula.base import Curriculum, Episodes, policy_value
from outpace_jax.curricula.uniform import free_test, goal_box, sample_free

if TYPE_CHECKING:
    from outpace_jax.trainer import Program, TrainState

__all__ = ["PLR", "LevelBuffer", "PLRState", "draw_goals", "empty_buffer", "episode_values",
           "level_scores", "positive_value_loss", "record_levels",
           "replay_distribution", "score_distribution", "staleness_distribution"]


@struct.dataclass
class LevelBuffer:
    """B level slots: goal [B, G] float32, score [B] float32, last int32 [B] (the episode count
    when an episode last played the slot's goal; staleness = count − last) and valid [B] bool
    (False: an empty slot, whose other fields mean nothing)."""

    goal: jax.Array
    score: jax.Array
    last: jax.Array
    valid: jax.Array


@struct.dataclass
class PLRState:
    """levels: the `LevelBuffer`; count int32 []: the episodes observed so far (c)."""

    levels: LevelBuffer
    count: jax.Array


def empty_buffer(size: int, goal_size: int) -> LevelBuffer:
    """A buffer of `size` empty slots for goals of `goal_size` coordinates."""
    if size < 1 or goal_size < 1:
        raise ValueError(f"empty_buffer: size={size} and goal_size={goal_size} must be positive")
    return LevelBuffer(goal=jnp.zeros((size, goal_size), jnp.float32),
                       score=jnp.zeros((size,), jnp.float32),
                       last=jnp.zeros((size,), jnp.int32), valid=jnp.zeros((size,), bool))


# ---- the replay distribution -----------------------------------------------------------------
def score_distribution(score: jax.Array, valid: jax.Array, beta: float | jax.Array
                       ) -> jax.Array:
    """P_score [B]: h^{1/β} / Σ h^{1/β} over the valid slots, h = 1/rank; 0 on the empty ones
    and everywhere while none is valid. Equal scores share the weight of the ranks they
    occupy evenly: the expectation over a uniformly random order among them. (A fresh critic
    gives many goals the score 0 exactly; ranked by slot, β = 0.15 would hand the lowest of
    their slots ~99% of the score part.)"""
    B = score.shape[0]
    key = jnp.where(valid, -score, jnp.inf)
    order = jnp.argsort(key, stable=True)
    sorted_key = key[order]
    rank = jnp.arange(1, B + 1, dtype=jnp.float32)
    # h^{1/β} = rank^{−1/β} ≤ 1 (rank 1 gives 1, so the sum never vanishes); a tiny β only
    # underflows the weights of far ranks to 0
    w = jnp.where(jnp.isfinite(sorted_key), rank ** (-1.0 / beta), 0.0)
    group = jnp.cumsum(jnp.concatenate([jnp.zeros((1,), jnp.int32),
                                        (sorted_key[1:] != sorted_key[:-1]).astype(jnp.int32)]))
    size = jax.ops.segment_sum(jnp.ones((B,), jnp.float32), group, num_segments=B)
    mean = jax.ops.segment_sum(w, group, num_segments=B) / jnp.maximum(size, 1.0)
    w_sorted = jnp.where(jnp.isfinite(sorted_key), mean[group], 0.0)
    w = jnp.zeros((B,), jnp.float32).at[order].set(w_sorted)
    total = jnp.sum(w)
    return jnp.where(total > 0, w / jnp.where(total > 0, total, 1.0), 0.0)


def staleness_distribution(levels: LevelBuffer, count: jax.Array) -> jax.Array:
    """P_staleness [B]: (c − C_i) / Σ_j (c − C_j) over the valid slots; uniform on them while
    every staleness is 0 (a lone entry just played), so P still sums to 1; 0 while none is
    valid."""
    valid = levels.valid
    stale = jnp.where(valid, (count - levels.last).astype(jnp.float32), 0.0)
    total = jnp.sum(stale)
    n_valid = jnp.maximum(jnp.sum(valid), 1).astype(jnp.float32)
    return jnp.where(total > 0, stale / jnp.where(total > 0, total, 1.0),
                     valid.astype(jnp.float32) / n_valid)


def replay_distribution(levels: LevelBuffer, count: jax.Array, beta: float | jax.Array,
                        rho: float | jax.Array) -> jax.Array:
    """P [B] = (1 − ρ)·P_score + ρ·P_staleness (the module docstring's formula), 0 on the
    empty slots; all 0 while the buffer is empty."""
    return ((1.0 - rho) * score_distribution(levels.score, levels.valid, beta)
            + rho * staleness_distribution(levels, count))


def draw_goals(rng: jax.Array, levels: LevelBuffer, count: jax.Array, fresh: jax.Array,
               replay_rate: float | jax.Array, beta: float | jax.Array, rho: float | jax.Array
               ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(goals [K, G], replayed bool [K], slot int32 [K]): goal k is, with probability
    replay_rate while the buffer holds a goal, the goal of slot[k] ~ `replay_distribution`
    (independent draws), else fresh[k] (fresh [K, G]: new goals)."""
    K = fresh.shape[0]
    k_coin, k_pick = jax.random.split(rng)
    p = replay_distribution(levels, count, beta, rho)
    replayed = (jax.random.uniform(k_coin, (K,)) < replay_rate) & jnp.any(levels.valid)
    logits = jnp.where(p > 0, jnp.log(jnp.where(p > 0, p, 1.0)), -jnp.inf)
    slot = jax.random.categorical(k_pick, logits, shape=(K,)).astype(jnp.int32)
    goals = jnp.where(replayed[:, None], levels.goal[slot], fresh)
    return goals, replayed, slot


# ---- the buffer update ---------------------------------------------------------------------
def record_levels(levels: LevelBuffer, count: jax.Array, goal: jax.Array, score: jax.Array,
                  ok: jax.Array) -> tuple[LevelBuffer, jax.Array]:
    """(levels, count) after the E episodes goal [E, G], score [E], ok [E] bool one at a time
    in order (step 3 of the module docstring). An episode that is not ok (no transition on its
    goal, or a non-finite score) counts in c but writes nothing."""
    E = goal.shape[0]

    def one(e, carry):
        levels, count = carry
        count = count + 1
        g, s = goal[e], score[e]
        match = levels.valid & jnp.all(levels.goal == g[None], axis=-1)
        found = jnp.any(match)
        full = jnp.all(levels.valid)
        lowest = jnp.argmin(jnp.where(levels.valid, levels.score, jnp.inf))
        slot = jnp.where(found, jnp.argmax(match),
                         jnp.where(full, lowest, jnp.argmin(levels.valid)))  # first empty
        write = ok[e] & (found | ~full | (s > levels.score[lowest]))
        B = levels.valid.shape[0]
        slot = jnp.where(write, slot, B)  # B: out of range, dropped
        levels = LevelBuffer(goal=levels.goal.at[slot].set(g, mode="drop"),
                             score=levels.score.at[slot].set(s, mode="drop"),
                             last=levels.last.at[slot].set(count, mode="drop"),
                             valid=levels.valid.at[slot].set(True, mode="drop"))
        return levels, count

    return jax.lax.fori_loop(0, E, one, (levels, count))


# ---- the score -----------------------------------------------------------------------------
def episode_values(program: Program, state: TrainState, obs: jax.Array, ag: jax.Array,
                   goal: jax.Array) -> jax.Array:
    """V(s, g) [N]: raw observations obs [N, O], achieved goals ag [N, G], goals goal [N, G];
    `base.policy_value` (clipped to [−1/(1 − γ), 0] with the sparse reward)."""
    return policy_value(program, state, program.policy_obs(obs, ag, goal))


def positive_value_loss(values: jax.Array, reward: jax.Array, done: jax.Array,
                        steps: jax.Array, gamma: float | jax.Array, lam: float | jax.Array
                        ) -> jax.Array:
    """S [E]: (1/n) Σ_{t<n} max(Â_t, 0) for values [E, T+1] = V(s_t), reward and done [E, T]
    (done 0/1: no bootstrap after t), steps int32 [E] = n ≤ T (0 gives 0); Â the GAE of the
    module docstring, truncated at n."""
    T = reward.shape[1]
    done = done.astype(jnp.float32)
    delta = reward + gamma * (1.0 - done) * values[:, 1:] - values[:, :-1]  # [E, T]
    t = jnp.arange(T, dtype=jnp.int32)
    live = t[None] < steps[:, None]
    # Â_t continues into Â_{t+1} unless t is terminal or the last live transition
    cont = (1.0 - done) * (t[None] + 1 < steps[:, None]).astype(jnp.float32)

    def back(a_next, xs):
        d, c = xs
        a = d + gamma * lam * c * a_next
        return a, a

    _, adv = jax.lax.scan(back, jnp.zeros(delta.shape[:1], delta.dtype),
                          (delta.T, cont.T), reverse=True)
    pos = jnp.where(live, jnp.maximum(adv.T, 0.0), 0.0)
    return jnp.sum(pos, axis=1) / jnp.maximum(steps, 1).astype(jnp.float32)


def level_scores(program: Program, state: TrainState, episodes: Episodes) -> jax.Array:
    """S [E] of the E episodes (`positive_value_loss` on the critic's values of their own
    goal, SAC's reward `Program.rewards` and success as done)."""
    E, T1, D = episodes.obs.shape  # D: the raw observation's width
    G = episodes.goal.shape[-1]
    goal = jnp.broadcast_to(episodes.goal[:, None], (E, T1, G))
    v = episode_values(program, state, episodes.obs.reshape(E * T1, D),
                       episodes.ag.reshape(E * T1, G), goal.reshape(E * T1, G)).reshape(E, T1)
    next_ag = episodes.ag[:, 1:]
    success = jnp.linalg.norm(next_ag - goal[:, 1:], axis=-1) <= program.env.success_radius
    reward = program.rewards(state, success, next_ag, goal[:, 1:])
    return positive_value_loss(v, reward, success, episodes.steps, state.hp.gamma,
                               program.config.plr_gae_lambda)


@dataclasses.dataclass(frozen=True)
class PLR(Curriculum):
    name: str = "plr"
    observes: bool = True
    episode_noise: bool = False  # a replayed level is its goal exactly

    def init(self, program: Program, rng: jax.Array, start_goals: jax.Array
             ) -> tuple[Any, jax.Array]:
        cfg = program.config
        K, G = cfg.num_goals, start_goals.shape[-1]
        cs = PLRState(levels=empty_buffer(cfg.plr_buffer_size, G),
                      count=jnp.zeros((), jnp.int32))
        low, high = goal_box(program)
        return cs, sample_free(rng, K, low, high, free_test(program.env))

    def observe(self, program: Program, state: TrainState, episodes: Episodes) -> TrainState:
        cs = state.curriculum_state
        score = level_scores(program, state, episodes)
        ok = (episodes.steps > 0) & jnp.isfinite(score)
        levels, count = record_levels(cs.levels, cs.count, episodes.goal, score, ok)
        return state.replace(curriculum_state=cs.replace(levels=levels, count=count))

    def propose(self, program: Program, state: TrainState) -> tuple[TrainState, dict]:
        cfg = program.config
        cs = state.curriculum_state
        rng, k_new, k_draw = jax.random.split(state.rng, 3)
        low, high = goal_box(program)
        fresh = sample_free(k_new, cfg.num_goals, low, high, free_test(program.env))
        goals, replayed, slot = draw_goals(k_draw, cs.levels, cs.count, fresh,
                                           cfg.plr_replay_rate, cfg.plr_beta, cfg.plr_rho)
        lv = cs.levels
        n_valid = jnp.sum(lv.valid)
        per_valid = jnp.maximum(n_valid, 1).astype(jnp.float32)
        n_replayed = jnp.maximum(jnp.sum(replayed), 1).astype(jnp.float32)
        metrics = {
            "curriculum/buffer_fill": n_valid.astype(jnp.float32) / lv.valid.shape[0],
            "curriculum/replay_share": jnp.mean(replayed.astype(jnp.float32)),
            "curriculum/score_mean": jnp.sum(jnp.where(lv.valid, lv.score, 0.0)) / per_valid,
            "curriculum/score_replayed": jnp.sum(
                jnp.where(replayed, lv.score[slot], 0.0)) / n_replayed,
            "curriculum/staleness_mean": jnp.sum(
                jnp.where(lv.valid, cs.count - lv.last, 0)).astype(jnp.float32) / per_valid,
        }
        return state.replace(goals=goals, rng=rng), metrics
