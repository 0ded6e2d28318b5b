"""CURROT (Klink et al., ICML 2022, "Curriculum Reinforcement Learning via Constrained Optimal
Transport"): the goal distribution is a set of N particles that an optimal-transport
interpolation moves toward a target distribution, each particle only as far as the learner's
estimated success allows.

Each proposal (its update) does, with the success estimate μ(x) (Nadaraya–Watson regression,
Gaussian kernel of bandwidth ε/2, on the goals and successes of the last N episodes):

1. particles with μ < δ jump to the nearest goal of a successful recent episode plus
   N(0, (RESTART_NOISE·ε)²) (none: they stay): CURROT restarts failing particles from its
   buffer of successful contexts with that search noise (its min_stds), which also keeps the
   restarted particles distinct, so that the transport below has a unique solution;
2. N targets are matched to the particles by an exact assignment on squared distances (the W2
   optimal transport between two equal-weight particle sets). The targets
   (`TrainConfig.currot_target`): "outcomes", N samples of G+ (the OUTPACE setting, the
   default); "uniform", N uniform draws on the free goal space (CURROT's own maze experiment
   targets the uniform distribution over the maze, and the OUTPACE appendix notes that CURROT
   uses a uniform target in practice);
3. CURROT's search: each particle draws SEARCH_SAMPLES points uniform in the ball of radius
   r = min(ε, distance to its target) around it, reflected into the half-ball toward the
   target when the particle meets δ, plus LINE_POINTS evenly spaced points on the segment
   toward the target (r long); it moves to the candidate nearest its target among those with
   μ ≥ δ, and where none has, to the one of highest μ. Its own position is a candidate too
   (CURROT's are not): with μ = 0 everywhere nothing moves, where CURROT would move each
   particle to a random point of its ball;
4. the K curriculum goals are K distinct particles, drawn uniformly; episodes use them as they
   are (CURROT samples a particle per episode).

Constants: δ = `TrainConfig.currot_delta` (0.8, CURROT's maze experiment), ε =
`TrainConfig.currot_epsilon` (None: √1.5 / 18 of the mean goal-box width: CURROT's maze bounds
the squared W2 step by METRIC_EPS = 1.5 on an 18-unit context box, so a particle moves at most
√1.5), N = `TrainConfig.currot_particles` (100; CURROT's maze uses 500).
Initial particles: the mean start achieved goal + U(±outcome_noise) per coordinate (the G+
spread, around the start instead of the final goal), clipped to the goal box.

Simplifications: CURROT keeps a success buffer of size N curated by an assignment to the
particles and trains its estimate (bandwidth 0.3 ε, no floor) on it plus recent failures; here
the estimate sees a plain ring of the last N episodes, with a floor (KERNEL_FLOOR) that makes it
fall to 0 away from them, and the wider bandwidth ε/2. The update runs every proposal (every
`goal_every_rounds` rounds), not every 50 episodes. Distances in goal space ignore maze walls,
as CURROT's Euclidean metric does: toward G+ a particle goes around a wall only where that
brings it nearer its target, and it stops where success stops.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from outpace_jax import curriculum, matching
from outpace_jax.curricula.base import Curriculum, Episodes
from outpace_jax.curricula.uniform import free_test, goal_box, sample_free

if TYPE_CHECKING:
    from outpace_jax.trainer import Program, TrainState

__all__ = ["CURROT", "LINE_POINTS", "RESTART_NOISE", "SEARCH_SAMPLES", "CurrotState", "epsilon",
           "move_particles", "record_episodes", "search_candidates", "success_estimate"]

RESTART_NOISE = 0.005  # CURROT's minimum search noise of a restart, in units of ε
SEARCH_SAMPLES = 100  # CURROT's ball samples per particle and update
LINE_POINTS = 10  # CURROT's points on the segment toward the target (its own position excluded)
# μ = Σ k·s / (Σ k + floor): the weight of one unseen failure at every point, so that μ → 0
# away from the episodes (plain Nadaraya–Watson would copy the nearest episode's outcome out to
# any distance) and one success ε away (k = e⁻²) does not reach δ (0.8; nor 0.6) alone.
KERNEL_FLOOR = 0.1


@struct.dataclass
class CurrotState:
    """particles [N, G]; the ring of the last B episodes: goal [B, G], success [B] float32
    (0/1), valid [B] bool, ptr int32 []."""

    particles: jax.Array
    goal: jax.Array
    success: jax.Array
    valid: jax.Array
    ptr: jax.Array


def epsilon(program: Program) -> float:
    """The trust region ε in goal units (`TrainConfig.currot_epsilon`, or its default)."""
    if program.config.currot_epsilon is not None:
        return float(program.config.currot_epsilon)
    low, high = goal_box(program)
    width = np.where(np.isfinite(high - low), high - low, 0.0)
    return float(np.sqrt(1.5) / 18.0 * np.mean(width))


def record_episodes(cs: CurrotState, goal: jax.Array, success: jax.Array) -> CurrotState:
    """cs with the episodes goal [E, G], success [E] written into its ring (oldest first
    overwritten; of more than B episodes only the last B are kept)."""
    B, E = cs.success.shape[0], goal.shape[0]
    idx = jnp.arange(E, dtype=jnp.int32)
    slot = jnp.where(idx >= E - B, (cs.ptr + idx) % B, B)  # B: out of range, dropped
    return cs.replace(goal=cs.goal.at[slot].set(goal, mode="drop"),
                      success=cs.success.at[slot].set(success.astype(jnp.float32), mode="drop"),
                      valid=cs.valid.at[slot].set(True, mode="drop"),
                      ptr=(cs.ptr + E) % B)


def success_estimate(x: jax.Array, goal: jax.Array, success: jax.Array, valid: jax.Array,
                     bandwidth: float) -> jax.Array:
    """Nadaraya–Watson estimate μ(x) [...] of the success at x [..., G] from episodes goal
    [B, G], success [B], valid [B]: Σ k·s / (Σ k + KERNEL_FLOOR), k Gaussian."""
    lead = (1,) * (x.ndim - 1)  # explicit broadcasting over x's leading axes
    d2 = jnp.sum(jnp.square(x[..., None, :] - goal.reshape(lead + goal.shape)), axis=-1)
    k = jnp.where(valid.reshape(lead + valid.shape), jnp.exp(-0.5 * d2 / bandwidth**2), 0.0)
    s = success.reshape(lead + success.shape)
    return jnp.sum(k * s, axis=-1) / (jnp.sum(k, axis=-1) + KERNEL_FLOOR)  # [...]


def search_candidates(rng: jax.Array, p: jax.Array, target: jax.Array, eps: float,
                      half: jax.Array) -> jax.Array:
    """CURROT's candidates [N, 1 + SEARCH_SAMPLES + LINE_POINTS, G] for particles p [N, G]
    moving toward target [N, G]: its own position, SEARCH_SAMPLES points uniform in the ball of
    radius r = min(ε, |target − p|) (reflected into the half-ball toward the target where half
    [N] is True), LINE_POINTS points at r/LINE_POINTS … r along the segment."""
    N, G = p.shape
    k1, k2 = jax.random.split(rng)
    step = target - p
    dist = jnp.linalg.norm(step, axis=-1, keepdims=True)  # [N, 1]
    unit = step / jnp.maximum(dist, 1e-12)
    r = jnp.minimum(dist, eps)  # [N, 1]
    # uniform in the unit ball: a uniform direction times a radius U^(1/G)
    d = jax.random.normal(k1, (N, SEARCH_SAMPLES, G))
    d = d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    ball = d * jax.random.uniform(k2, (N, SEARCH_SAMPLES, 1)) ** (1.0 / G)
    # a point behind the particle (negative projection on the way to the target) is mirrored
    # across the plane orthogonal to it, into the half-ball in front
    proj = jnp.sum(ball * unit[:, None], axis=-1, keepdims=True)
    mirrored = jnp.where(proj < 0, ball - 2.0 * proj * unit[:, None], ball)
    ball = jnp.where(half[:, None, None], mirrored, ball)
    t = jnp.arange(1, LINE_POINTS + 1, dtype=p.dtype) / LINE_POINTS
    line = t[None, :, None] * unit[:, None]
    offsets = jnp.concatenate([jnp.zeros((N, 1, G), p.dtype), ball, line], axis=1)
    return p[:, None] + r[:, None] * offsets


def move_particles(rng: jax.Array, cs: CurrotState, targets: jax.Array, eps: float,
                   delta: float, low: np.ndarray, high: np.ndarray) -> tuple[jax.Array, dict]:
    """Steps 1–3 of the module docstring: the new particles [N, G] from cs and N targets
    [N, G], with metrics; rng: the restarts' and the search's noise."""
    h = 0.5 * eps
    mu = lambda x: success_estimate(x, cs.goal, cs.success, cs.valid, h)  # noqa: E731
    k_restart, k_search = jax.random.split(rng)
    p = cs.particles
    # 1. failing particles restart from the nearest successful episode goal, if there is one
    good = cs.valid & (cs.success > 0.5)
    d2 = jnp.sum(jnp.square(p[:, None] - cs.goal[None]), axis=-1)  # [N, B]
    nearest = cs.goal[jnp.argmin(jnp.where(good[None], d2, jnp.inf), axis=-1)]
    nearest = nearest + RESTART_NOISE * eps * jax.random.normal(k_restart, nearest.shape)
    restart = (mu(p) < delta) & jnp.any(good)
    p = jnp.where(restart[:, None], nearest, p)
    # 2. W2 optimal transport to the targets (equal weights: an assignment)
    cost = jnp.sum(jnp.square(p[:, None] - targets[None]), axis=-1)
    target = targets[matching.assign(cost, "hungarian").cols]
    # 3. the candidate nearest the target among those with μ ≥ δ (else the one of highest μ)
    cand = search_candidates(k_search, p, target, eps, mu(p) >= delta)
    cand = jnp.clip(cand, low[None, None], high[None, None])  # [N, M, G]
    m = mu(cand)  # [N, M]
    to_target = jnp.linalg.norm(cand - target[:, None], axis=-1)
    ok = m >= delta
    pick = jnp.where(jnp.any(ok, axis=-1), jnp.argmin(jnp.where(ok, to_target, jnp.inf), axis=-1),
                     jnp.argmax(m, axis=-1))
    new = cand[jnp.arange(p.shape[0]), pick]
    metrics = {
        "curriculum/ot_distance": jnp.mean(jnp.linalg.norm(new - target, axis=-1)),
        "curriculum/moved": jnp.mean(jnp.linalg.norm(new - cs.particles, axis=-1)),
        "curriculum/restarted": jnp.mean(restart.astype(jnp.float32)),
        "curriculum/success_estimate": jnp.mean(mu(new)),
    }
    return new, metrics


@dataclasses.dataclass(frozen=True)
class CURROT(Curriculum):
    name: str = "currot"
    observes: bool = True
    episode_noise: bool = False

    def init(self, program: Program, rng: jax.Array, start_goals: jax.Array
             ) -> tuple[Any, jax.Array]:
        cfg = program.config
        N, G = cfg.currot_particles, start_goals.shape[-1]
        k1, k2 = jax.random.split(rng)
        low, high = goal_box(program)
        particles = curriculum.outcome_examples(k1, jnp.mean(start_goals, axis=0), N,
                                                program.c.outcome_noise, "uniform")
        cs = CurrotState(particles=jnp.clip(particles, low[None], high[None]),
                         goal=jnp.zeros((N, G), jnp.float32),
                         success=jnp.zeros((N,), jnp.float32),
                         valid=jnp.zeros((N,), bool), ptr=jnp.zeros((), jnp.int32))
        return cs, self._goals(program, cs.particles, k2)

    @staticmethod
    def _goals(program: Program, particles: jax.Array, rng: jax.Array) -> jax.Array:
        K, N = program.config.num_goals, particles.shape[0]
        return particles[jax.random.choice(rng, N, (K,), replace=N < K)]

    def observe(self, program: Program, state: TrainState, episodes: Episodes) -> TrainState:
        cs = record_episodes(state.curriculum_state, episodes.goal, episodes.success)
        return state.replace(curriculum_state=cs)

    def propose(self, program: Program, state: TrainState) -> tuple[TrainState, dict]:
        cfg = program.config
        cs = state.curriculum_state
        rng, k1, k2, k3 = jax.random.split(state.rng, 4)
        N = cs.particles.shape[0]
        low, high = goal_box(program)
        if cfg.currot_target == "uniform":
            targets = sample_free(k1, N, low, high, free_test(program.env))
        else:
            targets = state.outcomes[jax.random.randint(k1, (N,), 0, state.outcomes.shape[0])]
        particles, metrics = move_particles(k3, cs, targets, epsilon(program),
                                            cfg.currot_delta, low, high)
        goals = self._goals(program, particles, k2)
        return state.replace(goals=goals, rng=rng,
                             curriculum_state=cs.replace(particles=particles)), metrics
