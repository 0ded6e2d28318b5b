"""ALP-GMM (Portelas et al., CoRL 2019, "Teacher algorithms for curriculum learning of Deep RL
in continuously parameterized environments"): goals are drawn where the absolute learning
progress (ALP) is high, as a Gaussian mixture over (goal, ALP) models it.

The OUTPACE appendix runs this baseline with the default setting of the CURROT code
(github.com/psclklnk/currot, `deep_sprl/teachers/alp_gmm/` as its maze experiment sets it up for
SAC), a copy of the authors' teacher (github.com/flowersteam/teachDeepRL) with other constants;
the defaults (`TrainConfig.alpgmm_*`) are CURROT's, each config field states the authors' value
in brackets.

The teacher's data are (goal, competence) pairs, one per episode. Competence (`competence`,
`alpgmm_competence`): "return", (1 − γ) × the episode's discounted sparse return on its own goal,
Σ_t γ^t r_t with r_t = −1 before its first success and 0 at it (CURROT: the discounted return of
its maze's −1 / 0 reward, the episode ending at success); "success", `Episodes.success` as 0/1.
Either is read before any post-success goal switch. The factor 1 − γ maps the return to
[−1, 0]: the ALP scales with it and the component choice ∝ mean ALP does not change.

1. ALP of a new episode: |competence − competence of the nearest previous episode| (Euclidean
   nearest neighbour in goal space over the history; 0 while at most `ALP_MIN_HISTORY`
   episodes precede it). Episodes of one `collect` count in order, so an episode's neighbour
   may be an earlier one of the same batch.
2. Fit (every `alpgmm_fit_rate` episodes, from `alpgmm_bootstrap` on): Gaussian mixtures with
   k = `MIN_COMPONENTS` … `alpgmm_max_components` full-covariance components, one per k, fitted
   by EM to the (goal, ALP) points of the last `alpgmm_fit_rate` episodes; the one of lowest
   AIC = −2 log L + 2·#params is kept.
3. Goals: each of the K goals is, with probability `alpgmm_random_fraction` (and always before
   the first fit), uniform on the free goal space (`uniform.sample_free`); otherwise a component
   is chosen with probability ∝ its mean ALP (uniform when every mean is 0) and the goal drawn
   from its goal marginal, clipped to the goal box. Episodes use the goals as they are.

The fit, fixed shapes under jit and vmap: every candidate k is fitted at once as a mixture of
`alpgmm_max_components` components whose extra ones are masked off (weight 0); initial means
by k-means++ seeding and `LLOYD_ITERS` Lloyd steps, then at most `EM_ITERS` EM iterations that
freeze once the mean log-likelihood changes by less than `EM_TOL`; covariances get
`REG_COVAR`·I. Goals enter the fit mapped to [0, 1] per coordinate by the goal box: a
full-covariance mixture's maximum-likelihood fit and its AIC ranking are unchanged by an affine
map of the data, and the unit scale keeps float32 covariances well conditioned next to the ALP
coordinate's (ALP ∈ [0, 1], often 0 for most points: a near zero-variance direction).

Simplifications (docs/REFERENCE.md "Baseline curricula"): the history is a ring of the last
`alpgmm_history` episodes (CURROT's k-d tree holds its last 500 and searches up to 500 newer ones
buffered beside it as well, so 501 to 1,000; the authors keep all); the fit runs at the first
proposal after `alpgmm_fit_rate` new episodes (both codes: exactly every `fit_rate` episodes),
on the last `alpgmm_fit_rate` of them; K goals per proposal (every `goal_every_rounds` rounds),
each episode picking one of them, instead of a fresh draw per episode; uniform goals are free
goals and a mixture draw that is not free is redrawn (`SAMPLE_TRIES` draws, then a uniform free
goal), where both codes draw in their context box and only clip to it (CURROT's maze box spans
its walls, the authors' parameter space has none); the goal is the env's (x, y) where CURROT's
maze context adds a success tolerance that the curriculum also chooses.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from outpace_jax import batching
from outpace_jax.curricula.base import Curriculum, Episodes
from outpace_jax.curricula.uniform import free_test, goal_box, sample_free

if TYPE_CHECKING:
    from outpace_jax.trainer import Program, TrainState

__all__ = ["ALPGMM", "ALP_MIN_HISTORY", "EM_ITERS", "EM_TOL", "LLOYD_ITERS", "MIN_COMPONENTS",
           "REG_COVAR", "SAMPLE_TRIES", "AlpGmmState", "Mixture", "aic", "competence", "em",
           "fit_candidates", "goal_scale", "kmeans_means", "lowest_aic",
           "mixture_log_likelihood", "num_parameters", "record_episodes", "sample_goals",
           "window"]

# Both codes: candidate component counts 2 … 10 (np.arange(2, 11)); ALP is 0 until more than 5
# tasks are in its nearest-neighbour history.
MIN_COMPONENTS = 2
ALP_MIN_HISTORY = 5
# Both codes fit with scikit-learn's GaussianMixture at its defaults: max_iter 100, tol 1e-3 on
# the mean log-likelihood, reg_covar 1e-6, k-means initial labels, one initialisation.
EM_ITERS = 100
EM_TOL = 1e-3
REG_COVAR = 1e-6
LLOYD_ITERS = 10  # a static cap in place of k-means run to convergence
SAMPLE_TRIES = 16  # mixture draws per goal before the uniform free fallback
_NK_EPS = 10 * float(np.finfo(np.float32).eps)  # keeps an emptied component's mass positive
_HIGHEST = jax.lax.Precision.HIGHEST  # no TF32 in the covariance sums on GPUs


@struct.dataclass
class Mixture:
    """A Gaussian mixture of M slots in D dimensions: weights [M] (0 on the masked-off slots),
    means [M, D], covs [M, D, D]."""

    weights: jax.Array
    means: jax.Array
    covs: jax.Array


@struct.dataclass
class AlpGmmState:
    """The ring of the last H episodes — goal [H, G], competence [H] float32, alp [H] float32,
    valid [H] bool, ptr int32 [] (the next slot) — count int32 [] (episodes seen), fit_count
    int32 [] (count at the last fit), components int32 [] (k of the kept mixture; 0 before the
    first fit) and mixture (M = `alpgmm_max_components` slots over D = G + 1: the goal mapped
    by `goal_scale`, then ALP)."""

    goal: jax.Array
    competence: jax.Array
    alp: jax.Array
    valid: jax.Array
    ptr: jax.Array
    count: jax.Array
    fit_count: jax.Array
    components: jax.Array
    mixture: Mixture


# ---- history and ALP -------------------------------------------------------------------------
def competence(episodes: Episodes, gamma: float | jax.Array, kind: str) -> jax.Array:
    """Competence [E] float32 of the E episodes (module docstring): kind "success", 0/1;
    "return", (1 − γ) Σ_{t<m} γ^t · (−1) = −(1 − γ^m) with m the episode's sparse rewards of −1,
    its transitions on its own goal (`Episodes.steps`, the success step included) less the
    success step. An episode cut by a NaN-recovery jump counts its transitions up to the jump."""
    success = episodes.success.astype(jnp.float32)
    if kind == "success":
        return success
    if kind != "return":
        raise ValueError(f"competence kind={kind!r}; expected 'return' or 'success'")
    misses = jnp.maximum(episodes.steps.astype(jnp.float32) - success, 0.0)
    return -(1.0 - jnp.power(jnp.asarray(gamma, jnp.float32), misses))


def record_episodes(cs: AlpGmmState, goal: jax.Array, competence: jax.Array
                    ) -> tuple[AlpGmmState, jax.Array]:
    """(cs with the E episodes goal [E, G], competence [E] written into its ring, their ALP
    [E]). The same as recording them one at a time: episode e's neighbour is searched among
    the ring as it was plus episodes 0 … e−1 of the batch, less what those overwrote."""
    H, E = cs.competence.shape[0], goal.shape[0]
    competence = competence.astype(jnp.float32)
    e = jnp.arange(E, dtype=jnp.int32)
    # ring slot s is overwritten by the batch's episode (s − ptr) mod H, so episode e still
    # sees it while that index is ≥ e
    age = (jnp.arange(H, dtype=jnp.int32) - cs.ptr) % H
    old_seen = cs.valid[None, :] & (age[None, :] >= e[:, None])  # [E, H]
    new_seen = (e[None, :] < e[:, None]) & (e[None, :] >= e[:, None] - H)  # [E, E]
    d_old = jnp.sum(jnp.square(goal[:, None] - cs.goal[None]), axis=-1)
    d_new = jnp.sum(jnp.square(goal[:, None] - goal[None]), axis=-1)
    d = jnp.concatenate([jnp.where(old_seen, d_old, jnp.inf),
                         jnp.where(new_seen, d_new, jnp.inf)], axis=1)  # [E, H + E]
    nearest = jnp.concatenate([cs.competence, competence])[jnp.argmin(d, axis=1)]
    enough = cs.count + e > ALP_MIN_HISTORY
    alp = jnp.where(enough, jnp.abs(competence - nearest), 0.0)
    slot = jnp.where(e >= E - H, (cs.ptr + e) % H, H)  # H: out of range, dropped
    cs = cs.replace(goal=cs.goal.at[slot].set(goal, mode="drop"),
                    competence=cs.competence.at[slot].set(competence, mode="drop"),
                    alp=cs.alp.at[slot].set(alp, mode="drop"),
                    valid=cs.valid.at[slot].set(True, mode="drop"),
                    ptr=(cs.ptr + E) % H, count=cs.count + E)
    return cs, alp


def window(cs: AlpGmmState, n: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The last n ≤ H episodes of the ring: goal [n, G], alp [n], valid [n] (False past the
    episodes seen), newest first."""
    H = cs.competence.shape[0]
    if not 0 < n <= H:
        raise ValueError(f"window: n={n} must be in [1, H={H}]")
    slot = (cs.ptr - 1 - jnp.arange(n, dtype=jnp.int32)) % H
    return cs.goal[slot], cs.alp[slot], cs.valid[slot]


# ---- Gaussian mixtures -----------------------------------------------------------------------
def _log_gauss(x: jax.Array, means: jax.Array, covs: jax.Array) -> jax.Array:
    """log N(x_n | means_m, covs_m) [M, N] for x [N, D], means [M, D], covs [M, D, D]."""
    D = x.shape[-1]
    chol = jnp.linalg.cholesky(covs)  # [M, D, D]
    diff = (x[None] - means[:, None]).swapaxes(1, 2)  # [M, D, N]
    z = jax.scipy.linalg.solve_triangular(chol, diff, lower=True)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)  # [M]
    return -0.5 * (jnp.sum(jnp.square(z), axis=1) + logdet[:, None] + D * math.log(2 * math.pi))


def _joint_log(x: jax.Array, mix: Mixture) -> jax.Array:
    """log w_m + log N(x_n | m) [M, N]; −inf on the slots of weight 0."""
    logw = jnp.where(mix.weights > 0, jnp.log(jnp.maximum(mix.weights, 1e-30)), -jnp.inf)
    return logw[:, None] + _log_gauss(x, mix.means, mix.covs)


def mixture_log_likelihood(x: jax.Array, mask: jax.Array, mix: Mixture) -> jax.Array:
    """Σ_n mask_n · log p(x_n) [] under mix, for x [N, D], mask [N] bool."""
    lse = jax.nn.logsumexp(_joint_log(x, mix), axis=0)
    return jnp.sum(jnp.where(mask, lse, 0.0))


def _m_step(x: jax.Array, resp: jax.Array, active: jax.Array) -> Mixture:
    """Maximum-likelihood mixture for responsibilities resp [M, N] (0 on masked points and
    slots) of x [N, D]; active [M] bool: the slots in use."""
    D = x.shape[-1]
    nk = jnp.sum(resp, axis=1) + _NK_EPS  # [M]
    means = jnp.einsum("mn,nd->md", resp, x, precision=_HIGHEST) / nk[:, None]
    diff = x[None] - means[:, None]  # [M, N, D]
    covs = jnp.einsum("mn,mnd,mne->mde", resp, diff, diff, precision=_HIGHEST)
    covs = covs / nk[:, None, None] + REG_COVAR * jnp.eye(D, dtype=x.dtype)[None]
    w = jnp.where(active, nk, 0.0)
    return Mixture(weights=w / jnp.sum(w), means=means, covs=covs)


def _responsibilities(x: jax.Array, mask: jax.Array, mix: Mixture
                      ) -> tuple[jax.Array, jax.Array]:
    """(resp [M, N], mean log-likelihood [] over the unmasked points)."""
    lp = _joint_log(x, mix)
    lse = jax.nn.logsumexp(lp, axis=0)  # [N]
    resp = jnp.where(mask[None], jnp.exp(lp - lse[None]), 0.0)
    n = jnp.maximum(jnp.sum(mask), 1)
    return resp, jnp.sum(jnp.where(mask, lse, 0.0)) / n


def em(x: jax.Array, mask: jax.Array, means0: jax.Array, active: jax.Array,
       iters: int = EM_ITERS, tol: float = EM_TOL) -> tuple[Mixture, jax.Array]:
    """EM for a full-covariance mixture of x [N, D] (mask [N] bool: the points in use) on the
    slots active [M] bool, from initial means means0 [M, D]: each point starts wholly in the
    slot of its nearest active mean (an M-step from those labels), then at most `iters`
    iterations (E-step, M-step), frozen once the mean log-likelihood of an E-step differs from
    the previous one's by less than tol. Returns (mixture, Σ log-likelihood [] at its end)."""
    M = active.shape[0]
    d2 = jnp.sum(jnp.square(x[None] - means0[:, None]), axis=-1)  # [M, N]
    label = jnp.argmin(jnp.where(active[:, None], d2, jnp.inf), axis=0)
    resp = ((label[None] == jnp.arange(M)[:, None]) & mask[None]).astype(x.dtype)
    mix = _m_step(x, resp, active)

    def body(_, carry):
        mix, prev, done = carry
        resp, ll = _responsibilities(x, mask, mix)
        new = _m_step(x, resp, active)
        mix = jax.tree.map(lambda a, b: jnp.where(done, a, b), mix, new)
        prev, done = jnp.where(done, prev, ll), done | (jnp.abs(ll - prev) < tol)
        return mix, prev, done

    mix, _, _ = jax.lax.fori_loop(0, iters, body,
                                  (mix, jnp.asarray(-jnp.inf, x.dtype), jnp.asarray(False)))
    return mix, mixture_log_likelihood(x, mask, mix)


def kmeans_means(rng: jax.Array, x: jax.Array, mask: jax.Array, active: jax.Array,
                 iters: int = LLOYD_ITERS) -> jax.Array:
    """Initial means [M, D] for the active [M] slots: k-means++ seeding (each new centre a
    point drawn ∝ its squared distance to the nearest centre so far) among the masked-in
    points of x [N, D], then `iters` Lloyd steps (an emptied cluster keeps its centre). The
    inactive slots get seeds too; `em` ignores them."""
    M = active.shape[0]
    keys = jax.random.split(rng, M)
    anywhere = jnp.where(mask, 0.0, -jnp.inf)
    first = x[jax.random.categorical(keys[0], anywhere)]
    centres = jnp.zeros((M, x.shape[-1]), x.dtype).at[0].set(first)
    d2 = jnp.sum(jnp.square(x - first[None]), axis=-1)

    def seed(j, carry):
        centres, d2 = carry
        far = mask & (d2 > 0)
        # every point on a centre already (duplicates): any point
        logits = jnp.where(jnp.any(far), jnp.where(far, jnp.log(jnp.where(far, d2, 1.0)),
                                                   -jnp.inf), anywhere)
        c = x[jax.random.categorical(keys[j], logits)]
        return centres.at[j].set(c), jnp.minimum(d2, jnp.sum(jnp.square(x - c[None]), axis=-1))

    centres, _ = jax.lax.fori_loop(1, M, seed, (centres, d2))

    def lloyd(_, c):
        d2 = jnp.sum(jnp.square(x[None] - c[:, None]), axis=-1)  # [M, N]
        label = jnp.argmin(jnp.where(active[:, None], d2, jnp.inf), axis=0)
        onehot = ((label[None] == jnp.arange(M)[:, None]) & mask[None]).astype(x.dtype)
        n = jnp.sum(onehot, axis=1)
        new = jnp.einsum("mn,nd->md", onehot, x, precision=_HIGHEST) / jnp.maximum(n, 1.0)[:, None]
        return jnp.where((n > 0)[:, None], new, c)

    return jax.lax.fori_loop(0, iters, lloyd, centres)


def num_parameters(k: int | jax.Array, d: int) -> int | jax.Array:
    """Free parameters of a k-component full-covariance mixture in d dimensions: k·d(d+1)/2
    covariance, k·d mean and k − 1 weight parameters."""
    return k * (d * (d + 1) // 2) + k * d + k - 1


def aic(log_likelihood: jax.Array, k: int | jax.Array, d: int) -> jax.Array:
    """Akaike's information criterion −2 log L + 2·#params [] (lower is better)."""
    return -2.0 * log_likelihood + 2.0 * num_parameters(k, d)


def fit_candidates(rng: jax.Array, x: jax.Array, mask: jax.Array, max_components: int
                   ) -> tuple[Mixture, jax.Array, jax.Array]:
    """A mixture for every k = MIN_COMPONENTS … max_components, fitted at once to x [N, D]
    (mask [N] bool): (mixtures with leaves stacked over the C = max_components − 1 candidates,
    [C, M, …] with M = max_components slots, k [C] int32, AIC [C])."""
    if max_components < MIN_COMPONENTS:
        raise ValueError(f"max_components={max_components} must be >= {MIN_COMPONENTS}")
    M = max_components
    ks = jnp.arange(MIN_COMPONENTS, M + 1, dtype=jnp.int32)

    def one(key, k):
        active = jnp.arange(M) < k
        mix, ll = em(x, mask, kmeans_means(key, x, mask, active), active)
        return mix, aic(ll, k, x.shape[-1])

    mixes, scores = jax.vmap(one)(jax.random.split(rng, ks.shape[0]), ks)
    return mixes, ks, scores


def lowest_aic(mixes: Mixture, ks: jax.Array, scores: jax.Array) -> tuple[Mixture, jax.Array]:
    """(the candidate of lowest AIC among `fit_candidates`' outputs, its k [] int32)."""
    # a NaN score (a failed fit) must never win
    best = jnp.argmin(jnp.where(jnp.isnan(scores), jnp.inf, scores))
    return jax.tree.map(lambda a: a[best], mixes), ks[best]


# ---- goals -----------------------------------------------------------------------------------
def goal_scale(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(offset [G], width [G]) of the map goal → (goal − offset) / width onto [0, 1]^G; a
    coordinate of zero or unbounded width keeps its units."""
    width = high - low
    ok = np.isfinite(width) & (width > 0)
    return (np.where(ok, low, 0.0).astype(np.float32),
            np.where(ok, width, 1.0).astype(np.float32))


def sample_goals(rng: jax.Array, mix: Mixture, n: int, low: np.ndarray, high: np.ndarray,
                 is_free: Callable[[jax.Array], jax.Array] | None, use_mixture: jax.Array,
                 tries: int = SAMPLE_TRIES) -> tuple[jax.Array, jax.Array]:
    """n goals [n, G] and whether each came from the mixture [n] bool. mix: M slots over
    D = G + 1 dimensions (goal as `goal_scale` maps it, then ALP); use_mixture [n] bool: the
    goals to draw from it, the others uniform on the free box (`sample_free`). A mixture goal:
    a slot ∝ its mean ALP (uniform over the weighted slots when all are 0), then its goal
    marginal, clipped to [low, high]; the first free of `tries` such draws, else the uniform
    goal. is_free None: no walls, the first draw stands."""
    G = low.shape[0]
    k1, k2, k3 = jax.random.split(rng, 3)
    uniform_goals = sample_free(k1, n, low, high, is_free)
    active = mix.weights > 0
    alp = jnp.where(active, jnp.maximum(mix.means[:, G], 0.0), 0.0)
    p = jnp.where(jnp.sum(alp) > 0, alp, active.astype(jnp.float32))
    logits = jnp.where(p > 0, jnp.log(jnp.where(p > 0, p, 1.0)), -jnp.inf)
    comp = jax.random.categorical(k2, logits, shape=(n, tries))
    chol = jnp.linalg.cholesky(mix.covs[:, :G, :G])  # [M, G, G]
    z = jax.random.normal(k3, (n, tries, G))
    offset, width = goal_scale(low, high)
    u = mix.means[comp, :G] + jnp.einsum("ntgh,nth->ntg", chol[comp], z, precision=_HIGHEST)
    g = jnp.clip(offset[None, None] + width[None, None] * u, low[None, None], high[None, None])
    ok = (jnp.ones((n, tries), bool) if is_free is None else is_free(g)) & jnp.all(
        jnp.isfinite(g), axis=-1)
    first = g[jnp.arange(n), jnp.argmax(ok, axis=1)]
    from_mix = use_mixture & jnp.any(ok, axis=1)
    return jnp.where(from_mix[:, None], first, uniform_goals), from_mix


@dataclasses.dataclass(frozen=True)
class ALPGMM(Curriculum):
    name: str = "alpgmm"
    observes: bool = True
    episode_noise: bool = False  # the authors' task is the sampled parameter itself

    def init(self, program: Program, rng: jax.Array, start_goals: jax.Array
             ) -> tuple[Any, jax.Array]:
        cfg = program.config
        H, M, G = cfg.alpgmm_history, cfg.alpgmm_max_components, start_goals.shape[-1]
        D = G + 1
        mix = Mixture(weights=jnp.zeros((M,), jnp.float32), means=jnp.zeros((M, D), jnp.float32),
                      covs=jnp.broadcast_to(jnp.eye(D, dtype=jnp.float32), (M, D, D)))
        cs = AlpGmmState(goal=jnp.zeros((H, G), jnp.float32),
                         competence=jnp.zeros((H,), jnp.float32),
                         alp=jnp.zeros((H,), jnp.float32), valid=jnp.zeros((H,), bool),
                         ptr=jnp.zeros((), jnp.int32), count=jnp.zeros((), jnp.int32),
                         fit_count=jnp.zeros((), jnp.int32),
                         components=jnp.zeros((), jnp.int32), mixture=mix)
        low, high = goal_box(program)
        return cs, sample_free(rng, cfg.num_goals, low, high, free_test(program.env))

    def observe(self, program: Program, state: TrainState, episodes: Episodes) -> TrainState:
        c = competence(episodes, state.hp.gamma, program.config.alpgmm_competence)
        cs, _ = record_episodes(state.curriculum_state, episodes.goal, c)
        return state.replace(curriculum_state=cs)

    def propose(self, program: Program, state: TrainState) -> tuple[TrainState, dict]:
        cfg = program.config
        cs = state.curriculum_state
        rng, k_fit, k_mix, k_goal = jax.random.split(state.rng, 4)
        low, high = goal_box(program)
        offset, width = goal_scale(low, high)
        goal, alp, valid = window(cs, cfg.alpgmm_fit_rate)
        x = jnp.concatenate([(goal - offset[None]) / width[None], alp[:, None]], axis=1)
        due = (cs.count >= cfg.alpgmm_bootstrap) & (
            (cs.components == 0) | (cs.count - cs.fit_count >= cfg.alpgmm_fit_rate))

        def fit(cs):
            mix, k = lowest_aic(*fit_candidates(k_fit, x, valid, cfg.alpgmm_max_components))
            return cs.replace(mixture=mix, components=k, fit_count=cs.count)

        # Lazy under the sweep's member vmap: the EM fits run only when some member is due.
        cs = batching.cond_any(due, fit, lambda cs: cs, cs)
        K = cfg.num_goals
        use = (jax.random.uniform(k_mix, (K,)) >= cfg.alpgmm_random_fraction) & (
            cs.components > 0)
        goals, from_mix = sample_goals(k_goal, cs.mixture, K, low, high, free_test(program.env),
                                       use)
        n_valid = jnp.maximum(jnp.sum(valid), 1)
        metrics = {
            "curriculum/components": cs.components.astype(jnp.float32),
            "curriculum/window_alp": jnp.sum(jnp.where(valid, alp, 0.0)) / n_valid,
            "curriculum/mixture_share": jnp.mean(from_mix.astype(jnp.float32)),
        }
        return state.replace(goals=goals, rng=rng, curriculum_state=cs), metrics
