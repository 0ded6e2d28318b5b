"""GoalGAN (Florensa, Held, Geng, Abbeel, ICML 2018, "Automatic Goal Generation for
Reinforcement Learning Agents"): a GAN proposes goals of intermediate difficulty (GOID), goals
whose success rate under the current policy lies in [R_min, R_max].

Goals are proposed in D = K // r groups (r = `goalgan_rollouts`), group d filling the slots
k ≡ d (mod D) of the K curriculum goals, so that each goal gets about r of the episodes that
pick a slot uniformly. A group stays in the proposal until r episodes have used it (or
`MAX_WAIT` proposals have passed), then it is replaced:

1. Labels (`label_groups`): a generated goal's success rate is its successes over the
   episodes that used it (`GoalGanState.episodes`, tallied by `observe`); it is GOID when
   R_min ≤ rate ≤ R_max (`goalgan_goid_low`, `goalgan_goid_high`). The labelled goals enter a
   ring of the last `goalgan_fit_rate`; a goal with rate > R_max also enters the old-goal
   buffer when it is farther than `goalgan_spacing` × the box diagonal from every goal there.
2. GAN training, once `goalgan_fit_rate` goals have been labelled since the last one (and
   skipped when none of the ring's goals is GOID): `goalgan_gan_iters` iterations of the
   least-squares GAN, each one discriminator step then one generator step (RMSprop), on
   batches of `BATCH` ring goals (cycled in order) and `BATCH` generated goals:

       L_D = mean over the 2·BATCH rows of (D(x) − t)², t = b for a GOID goal, a for a
             non-GOID or a generated one;
       L_G = mean_z (D(G(z)) − c)²,  z ~ N(0, I), the same z as the discriminator's step.

3. New goals (`draw_goals`): with probability `goalgan_old_fraction` (when the buffer holds
   any) a buffer goal, otherwise a generated one, each plus N(0, σ²) with σ = `goalgan_noise`
   × the box width, clipped to the goal box; on a maze a draw that is not free is redrawn
   (`SAMPLE_TRIES` draws), then replaced by a uniform free goal (`uniform.sample_free`).

Goals enter the GAN centred on the goal box and divided by its width (a goal of the box lies in
[−½, ½] per coordinate; the generator's tanh spans twice the box, the draw is clipped), as
both codes do. Before the first proposal the GAN is pretrained, every goal labelled GOID, on
`PRETRAIN_SAMPLES` free goals drawn uniformly (`goalgan_pretrain="uniform"`) or on the achieved
goals of random-action episodes from resets ("start", the paper's initialisation near the
start). Episodes use the goals as they are (no per-episode goal noise).

Constants: `TrainConfig.goalgan_*` (defaults: the CURROT code's GoalGAN teacher as its maze
experiment configures it for SAC, the implementation the OUTPACE appendix names for this
baseline; the fields give the paper's code's values too) and the module constants below.
docs/REFERENCE.md "Baseline curricula" lists them with the simplifications.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

import envs_mjx
from outpace_jax import batching
from outpace_jax.curricula.base import Curriculum, Episodes
from outpace_jax.curricula.uniform import free_test, goal_box, sample_free

if TYPE_CHECKING:
    from outpace_jax.trainer import Program, TrainState

__all__ = ["BATCH", "Gan", "GanState", "GoalGAN", "GoalGanState", "LSGAN_A", "LSGAN_B",
           "LSGAN_C", "MAX_WAIT", "PRETRAIN_SAMPLES", "SAMPLE_TRIES", "add_spaced",
           "box_scale", "draw_goals", "label_groups", "record_labels", "tally",
           "visited_goals"]

# LSGAN targets of both codes (the paper's and CURROT's, which ports it): the discriminator
# regresses 2y − 1, i.e. b = 1 for a GOID goal and a = −1 for a non-GOID or generated one, and
# the generator regresses its goals' scores onto c = 1.
LSGAN_A = -1.0
LSGAN_B = 1.0
LSGAN_C = 1.0
LEAKY_SLOPE = 0.1  # the discriminator's hidden activation, LeakyReLU(0.1) in both codes
# Both codes' RMSprop; CURROT's torch defaults: ρ 0.99, ε 1e-8 added to √v, no momentum.
RMSPROP_DECAY = 0.99
RMSPROP_EPS = 1e-8
BATCH = 64  # GAN batch: 64 real and 64 generated goals per discriminator step (both codes)
PRETRAIN_SAMPLES = 1000  # CURROT's maze pretrains on 1,000 uniform goals
SAMPLE_TRIES = 16  # draws per goal before the uniform free fallback (walls only)
# A group still short of r episodes after this many proposals is replaced unlabelled: a goal
# that every reset already satisfies is never used (episodes redraw such goals).
MAX_WAIT = 8
MATCH_TOL = 1e-5  # an episode's goal is a group's goal when this close (they are copies)


# ---- networks --------------------------------------------------------------------------------
class _Net(nn.Module):
    """x [N, I] → [N, out]: Dense layers of `hidden` widths with ReLU (leaky=None) or
    LeakyReLU(leaky) between them, tanh on the output when `tanh_out`; Xavier-uniform kernels
    and zero biases (both codes' initialisation)."""

    hidden: tuple[int, ...]
    out: int
    leaky: float | None = None
    tanh_out: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        init = nn.initializers.xavier_uniform()
        for i, width in enumerate(self.hidden):
            x = nn.Dense(width, kernel_init=init, bias_init=nn.initializers.zeros,
                         name=f"Dense_{i}")(x)
            x = nn.relu(x) if self.leaky is None else nn.leaky_relu(x, self.leaky)
        x = nn.Dense(self.out, kernel_init=init, bias_init=nn.initializers.zeros,
                     name=f"Dense_{len(self.hidden)}")(x)
        return jnp.tanh(x) if self.tanh_out else x


@struct.dataclass
class GanState:
    """Generator and discriminator parameters and their RMSprop states."""

    gen: Any
    disc: Any
    gen_opt: Any
    disc_opt: Any


@dataclasses.dataclass(frozen=True)
class Gan:
    """The LSGAN's static structure. Goals are in the GAN's units (`box_scale`): G = goal_size
    coordinates; noise z [N, noise_size] standard normal."""

    goal_size: int
    noise_size: int
    gen_hidden: tuple[int, ...]
    disc_hidden: tuple[int, ...]
    lr: float
    batch: int = BATCH

    @property
    def gen_net(self) -> _Net:
        return _Net(tuple(self.gen_hidden), self.goal_size, None, True)

    @property
    def disc_net(self) -> _Net:
        return _Net(tuple(self.disc_hidden), 1, LEAKY_SLOPE, False)

    def optimizer(self) -> optax.GradientTransformation:
        return optax.rmsprop(self.lr, decay=RMSPROP_DECAY, eps=RMSPROP_EPS, eps_in_sqrt=False)

    def init(self, rng: jax.Array) -> GanState:
        k_g, k_d = jax.random.split(rng)
        gen = self.gen_net.init(k_g, jnp.zeros((1, self.noise_size), jnp.float32))
        disc = self.disc_net.init(k_d, jnp.zeros((1, self.goal_size), jnp.float32))
        opt = self.optimizer()
        return GanState(gen=gen, disc=disc, gen_opt=opt.init(gen), disc_opt=opt.init(disc))

    def generate(self, gen_params, z: jax.Array) -> jax.Array:
        """z [N, Z] → goals [N, G] in the GAN's units (tanh: each coordinate in (−1, 1))."""
        return self.gen_net.apply(gen_params, z)

    def score(self, disc_params, x: jax.Array) -> jax.Array:
        """D(x) [N] for goals x [N, G] in the GAN's units."""
        return self.disc_net.apply(disc_params, x)[:, 0]

    def disc_loss(self, disc_params, real: jax.Array, labels: jax.Array, fake: jax.Array,
                  a: float = LSGAN_A, b: float = LSGAN_B) -> jax.Array:
        """L_D []: real [B, G] labelled goals, labels [B] (1.0 GOID, 0.0 not), fake [B', G]
        generated goals; the mean over all B + B' rows of (D − target)²."""
        target = jnp.concatenate([b * labels + a * (1.0 - labels),
                                  jnp.full((fake.shape[0],), a, jnp.float32)])
        d = self.score(disc_params, jnp.concatenate([real, fake], axis=0))
        return jnp.mean(jnp.square(d - target))

    def gen_loss(self, gen_params, disc_params, z: jax.Array, c: float = LSGAN_C) -> jax.Array:
        """L_G []: the mean over z [B, Z] of (D(G(z)) − c)²."""
        return jnp.mean(jnp.square(self.score(disc_params, self.generate(gen_params, z)) - c))

    def step(self, gs: GanState, real: jax.Array, labels: jax.Array, z: jax.Array
             ) -> tuple[GanState, jax.Array, jax.Array]:
        """One iteration: a discriminator step on real [B, G], labels [B] and G(z) for z
        [B, Z], then a generator step on the same z against the updated discriminator.
        Returns (state, L_D before its step, L_G before its step)."""
        opt = self.optimizer()
        fake = jax.lax.stop_gradient(self.generate(gs.gen, z))
        d_loss, d_grad = jax.value_and_grad(self.disc_loss)(gs.disc, real, labels, fake)
        upd, disc_opt = opt.update(d_grad, gs.disc_opt)
        disc = optax.apply_updates(gs.disc, upd)
        g_loss, g_grad = jax.value_and_grad(self.gen_loss)(gs.gen, disc, z)
        upd, gen_opt = opt.update(g_grad, gs.gen_opt)
        gen = optax.apply_updates(gs.gen, upd)
        return GanState(gen=gen, disc=disc, gen_opt=gen_opt, disc_opt=disc_opt), d_loss, g_loss

    def train(self, gs: GanState, x: jax.Array, labels: jax.Array, rng: jax.Array, iters: int
              ) -> tuple[GanState, tuple[jax.Array, jax.Array]]:
        """`iters` steps on goals x [N, G] with labels [N] (1.0 GOID): batch i holds rows
        (i·B + j) mod N, j < B, so consecutive batches cycle through x in order (both codes'
        feed), and fresh noise. Returns (state, (L_D, L_G) of the last step)."""
        n, B = x.shape[0], self.batch

        def body(gs, i_key):
            i, key = i_key
            rows = (i * B + jnp.arange(B, dtype=jnp.int32)) % n
            z = jax.random.normal(key, (B, self.noise_size))
            gs, d_loss, g_loss = self.step(gs, x[rows], labels[rows], z)
            return gs, (d_loss, g_loss)

        gs, (d_loss, g_loss) = jax.lax.scan(
            body, gs, (jnp.arange(iters, dtype=jnp.int32), jax.random.split(rng, iters)))
        return gs, (d_loss[-1], g_loss[-1])


def box_scale(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre [G], width [G]) of the map goal → (goal − centre) / width into the GAN's units;
    a coordinate of zero or unbounded width keeps its units."""
    width = high - low
    ok = np.isfinite(width) & (width > 0)
    return (np.where(ok, 0.5 * (low + high), 0.0).astype(np.float32),
            np.where(ok, width, 1.0).astype(np.float32))


# ---- goals -----------------------------------------------------------------------------------
def draw_goals(rng: jax.Array, gan: Gan, gen_params, old_goal: jax.Array, old_valid: jax.Array,
               n: int, p_old: float, noise_std: np.ndarray, low: np.ndarray, high: np.ndarray,
               is_free: Callable[[jax.Array], jax.Array] | None, tries: int = SAMPLE_TRIES
               ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """n goals [n, G] (goal units), whether each came from the buffer [n] bool and whether it
    is the uniform fallback [n] bool. old_goal [M, G], old_valid [M] bool: the old-goal buffer.
    A goal is, with probability p_old when any buffer entry is valid, a uniformly chosen valid
    entry, else G(z) mapped to goal units; plus N(0, noise_std²) [G], clipped to [low, high].
    The first free of `tries` such draws is kept (each try a fresh z, or fresh noise around the
    same entry), else a uniform free goal; is_free None: no walls, the first draw stands."""
    G = low.shape[0]
    centre, width = box_scale(low, high)
    k_old, k_pick, k_z, k_noise, k_uni = jax.random.split(rng, 5)
    use_old = (jax.random.uniform(k_old, (n,)) < p_old) & jnp.any(old_valid)
    pick = jax.random.categorical(k_pick, jnp.where(old_valid, 0.0, -jnp.inf), shape=(n,))
    z = jax.random.normal(k_z, (n * tries, gan.noise_size))
    gen = centre[None] + width[None] * gan.generate(gen_params, z)
    base = jnp.where(use_old[:, None, None], old_goal[pick][:, None], gen.reshape(n, tries, G))
    cand = base + noise_std[None, None] * jax.random.normal(k_noise, (n, tries, G))
    cand = jnp.clip(cand, low[None, None], high[None, None])
    ok = jnp.all(jnp.isfinite(cand), axis=-1)
    if is_free is not None:
        ok = ok & is_free(cand)
    first = cand[jnp.arange(n), jnp.argmax(ok, axis=1)]
    found = jnp.any(ok, axis=1)
    fallback = sample_free(k_uni, n, low, high, is_free)
    return jnp.where(found[:, None], first, fallback), use_old, ~found


def visited_goals(program: Program, rng: jax.Array, n: int = PRETRAIN_SAMPLES) -> jax.Array:
    """Achieved goals [R·(T+1), G] of R = ⌈n / (T+1)⌉ episodes of uniform random actions from
    fresh resets, every step's (the paper's pretraining on goals the initial policy reaches)."""
    T = program.T
    R = -(-n // (T + 1))
    start, _, ag = envs_mjx.random_rollout(program.env, rng, R, T,
                                           lambda s: s.info["achieved_goal"])
    first = start.info["achieved_goal"]
    return jnp.concatenate([first[None], ag], axis=0).reshape(R * (T + 1), -1)


# ---- state -----------------------------------------------------------------------------------
@struct.dataclass
class GoalGanState:
    """The GAN (`gan`); the D goal groups of the current proposal — goal [D, G], new [D] bool
    (generated, not from the buffer), episodes [D] int32 and successes [D] int32 since it was
    drawn, age [D] int32 (proposals since) —; the ring of the last N = `goalgan_fit_rate`
    labelled goals — label_goal [N, G], label [N] bool (GOID), label_ptr int32 [] (next slot),
    since_fit int32 [] (labelled since the last GAN training) —; the old-goal buffer of M =
    `goalgan_buffer` entries — old_goal [M, G], old_valid [M] bool, old_ptr int32 [] —; and
    counters: labelled int32 [] (goals labelled), fits int32 [] (GAN trainings), disc_loss and
    gen_loss float32 [] (the last training's last step)."""

    gan: GanState
    goal: jax.Array
    new: jax.Array
    episodes: jax.Array
    successes: jax.Array
    age: jax.Array
    label_goal: jax.Array
    label: jax.Array
    label_ptr: jax.Array
    since_fit: jax.Array
    old_goal: jax.Array
    old_valid: jax.Array
    old_ptr: jax.Array
    labelled: jax.Array
    fits: jax.Array
    disc_loss: jax.Array
    gen_loss: jax.Array


def tally(cs: GoalGanState, goal: jax.Array, success: jax.Array) -> GoalGanState:
    """cs with the E episodes goal [E, G], success [E] bool counted to the group whose goal
    each used (the nearest within MATCH_TOL; an episode matching none is ignored)."""
    D, E = cs.goal.shape[0], goal.shape[0]
    d = jnp.linalg.norm(goal[:, None] - cs.goal[None], axis=-1)  # [E, D]
    j = jnp.argmin(d, axis=1)
    hit = d[jnp.arange(E), j] <= MATCH_TOL
    onehot = (j[:, None] == jnp.arange(D)[None]) & hit[:, None]
    return cs.replace(episodes=cs.episodes + jnp.sum(onehot, axis=0, dtype=jnp.int32),
                      successes=cs.successes + jnp.sum(onehot & success[:, None], axis=0,
                                                       dtype=jnp.int32))


def label_groups(episodes: jax.Array, successes: jax.Array, rollouts: int, low: float,
                 high: float) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(done, goid, mastered) [D] bool from the groups' episodes [D] and successes [D]: done
    once a group has ≥ rollouts episodes; GOID when done and low ≤ rate ≤ high; mastered when
    done and rate > high (rate = successes / episodes)."""
    done = episodes >= rollouts
    rate = successes.astype(jnp.float32) / jnp.maximum(episodes, 1).astype(jnp.float32)
    return done, done & (rate >= low) & (rate <= high), done & (rate > high)


def record_labels(cs: GoalGanState, goal: jax.Array, goid: jax.Array, mask: jax.Array
                  ) -> GoalGanState:
    """cs with the goals goal [D, G] where mask [D] bool, labelled goid [D] bool, written in
    order into the label ring (only the last N of them when more than N)."""
    N = cs.label.shape[0]
    rank = jnp.cumsum(mask.astype(jnp.int32)) - 1  # position among the masked ones
    total = jnp.sum(mask.astype(jnp.int32))
    keep = mask & (rank >= total - N)
    slot = jnp.where(keep, (cs.label_ptr + rank) % N, N)  # N: out of range, dropped
    return cs.replace(label_goal=cs.label_goal.at[slot].set(goal, mode="drop"),
                      label=cs.label.at[slot].set(goid, mode="drop"),
                      label_ptr=(cs.label_ptr + total) % N, since_fit=cs.since_fit + total,
                      labelled=cs.labelled + total)


def add_spaced(old_goal: jax.Array, old_valid: jax.Array, old_ptr: jax.Array, goal: jax.Array,
               mask: jax.Array, spacing: float | jax.Array
               ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The buffer (old_goal [M, G], old_valid [M] bool, old_ptr int32 []) after offering it the
    goals goal [D, G] where mask [D] bool, one at a time in order: a goal is written (at the ring
    pointer) when it is farther than `spacing` from every valid entry, those just added
    included. Returns the buffer's three parts and added [D] bool."""

    def body(carry, x):
        buf, valid, ptr = carry
        g, m = x
        near = valid & (jnp.linalg.norm(buf - g[None], axis=-1) <= spacing)
        add = m & ~jnp.any(near)
        buf = jnp.where(add, buf.at[ptr].set(g), buf)
        valid = valid.at[ptr].set(valid[ptr] | add)
        return (buf, valid, jnp.where(add, (ptr + 1) % buf.shape[0], ptr)), add

    (old_goal, old_valid, old_ptr), added = jax.lax.scan(body, (old_goal, old_valid, old_ptr),
                                                         (goal, mask))
    return old_goal, old_valid, old_ptr, added


def _gan(program: Program) -> Gan:
    cfg = program.config
    return Gan(goal_size=program.G, noise_size=cfg.goalgan_noise_dim or program.G,
               gen_hidden=tuple(cfg.goalgan_generator_hidden),
               disc_hidden=tuple(cfg.goalgan_discriminator_hidden), lr=cfg.goalgan_lr)


def _groups(program: Program) -> int:
    return program.config.num_goals // program.config.goalgan_rollouts


def _slots(program: Program, goal: jax.Array) -> jax.Array:
    """The K curriculum goals [K, G] of the groups goal [D, G]: slot k holds group k mod D."""
    return goal[jnp.arange(program.config.num_goals) % goal.shape[0]]


def _noise_std(program: Program) -> np.ndarray:
    low, high = goal_box(program)
    return (program.config.goalgan_noise * box_scale(low, high)[1]).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class GoalGAN(Curriculum):
    name: str = "goalgan"
    observes: bool = True
    episode_noise: bool = False  # the goal noise is the curriculum's own (`goalgan_noise`)

    def init(self, program: Program, rng: jax.Array, start_goals: jax.Array
             ) -> tuple[Any, jax.Array]:
        del start_goals
        cfg, G = program.config, program.G
        D, N, M = _groups(program), cfg.goalgan_fit_rate, cfg.goalgan_buffer
        gan = _gan(program)
        low, high = goal_box(program)
        centre, width = box_scale(low, high)
        is_free = free_test(program.env)
        k_gan, k_data, k_fit, k_goal = jax.random.split(rng, 4)
        gs = gan.init(k_gan)
        if cfg.goalgan_pretrain == "start":
            data = jnp.clip(visited_goals(program, k_data), low[None], high[None])
        else:
            data = sample_free(k_data, PRETRAIN_SAMPLES, low, high, is_free)
        zero_f = jnp.zeros((), jnp.float32)
        d_loss = g_loss = zero_f
        if cfg.goalgan_pretrain_iters > 0:
            x = (data - centre[None]) / width[None]
            gs, (d_loss, g_loss) = gan.train(gs, x, jnp.ones((x.shape[0],), jnp.float32),
                                             k_fit, cfg.goalgan_pretrain_iters)
        old_goal, old_valid = jnp.zeros((M, G), jnp.float32), jnp.zeros((M,), bool)
        goal, _, _ = draw_goals(k_goal, gan, gs.gen, old_goal, old_valid, D, 0.0,
                                _noise_std(program), low, high, is_free)
        zi = jnp.zeros((), jnp.int32)
        cs = GoalGanState(gan=gs, goal=goal, new=jnp.ones((D,), bool),
                          episodes=jnp.zeros((D,), jnp.int32),
                          successes=jnp.zeros((D,), jnp.int32), age=jnp.zeros((D,), jnp.int32),
                          label_goal=jnp.zeros((N, G), jnp.float32),
                          label=jnp.zeros((N,), bool), label_ptr=zi, since_fit=zi,
                          old_goal=old_goal, old_valid=old_valid, old_ptr=zi, labelled=zi,
                          fits=zi, disc_loss=d_loss, gen_loss=g_loss)
        return cs, _slots(program, goal)

    def observe(self, program: Program, state: TrainState, episodes: Episodes) -> TrainState:
        return state.replace(curriculum_state=tally(state.curriculum_state, episodes.goal,
                                                    episodes.success))

    def propose(self, program: Program, state: TrainState) -> tuple[TrainState, dict]:
        """Label the groups that have their r episodes, train the GAN when due, and replace
        those groups (and the ones past `MAX_WAIT`) with new draws; goals [K, G]."""
        cfg = program.config
        cs = state.curriculum_state
        gan = _gan(program)
        low, high = goal_box(program)
        centre, width = box_scale(low, high)
        rng, k_fit, k_goal = jax.random.split(state.rng, 3)

        done, goid, mastered = label_groups(cs.episodes, cs.successes, cfg.goalgan_rollouts,
                                            cfg.goalgan_goid_low, cfg.goalgan_goid_high)
        # Only generated goals are labelled and buffered (buffer goals are rehearsal), as in
        # CURROT's teacher; the paper's code labels both.
        labelled = done & cs.new
        cs = record_labels(cs, cs.goal, goid, labelled)
        spacing = cfg.goalgan_spacing * float(np.linalg.norm(high - low))
        old_goal, old_valid, old_ptr, added = add_spaced(
            cs.old_goal, cs.old_valid, cs.old_ptr, cs.goal, mastered & cs.new, spacing)
        cs = cs.replace(old_goal=old_goal, old_valid=old_valid, old_ptr=old_ptr)

        due = cs.since_fit >= cfg.goalgan_fit_rate
        train = due & jnp.any(cs.label)  # no GOID goal in the window: nothing to learn

        def fit(gs, x, y, key):
            gs, (d_loss, g_loss) = gan.train(gs, x, y, key, cfg.goalgan_gan_iters)
            return gs, d_loss, g_loss

        # The ring's oldest goal first, the order the goals were labelled in.
        order = (cs.label_ptr + jnp.arange(cfg.goalgan_fit_rate, dtype=jnp.int32)) % (
            cfg.goalgan_fit_rate)
        x = (cs.label_goal[order] - centre[None]) / width[None]
        y = cs.label[order].astype(jnp.float32)
        # Lazy under the sweep's member vmap: the iterations run only when a member trains.
        gs, d_loss, g_loss = batching.cond_any(
            train, fit, lambda gs, x, y, key: (gs, cs.disc_loss, cs.gen_loss), cs.gan, x, y,
            k_fit)
        cs = cs.replace(gan=gs, disc_loss=d_loss, gen_loss=g_loss,
                        since_fit=jnp.where(due, 0, cs.since_fit),
                        fits=cs.fits + train.astype(jnp.int32))

        replace = done | (cs.age + 1 >= MAX_WAIT)
        D = cs.goal.shape[0]
        fresh, from_old, fallback = draw_goals(
            k_goal, gan, cs.gan.gen, cs.old_goal, cs.old_valid, D, cfg.goalgan_old_fraction,
            _noise_std(program), low, high, free_test(program.env))
        zeros = jnp.zeros_like(cs.episodes)
        cs = cs.replace(goal=jnp.where(replace[:, None], fresh, cs.goal),
                        new=jnp.where(replace, ~from_old, cs.new),
                        episodes=jnp.where(replace, zeros, cs.episodes),
                        successes=jnp.where(replace, zeros, cs.successes),
                        age=jnp.where(replace, zeros, cs.age + 1))

        n_lab = jnp.sum(labelled.astype(jnp.float32))
        n_rep = jnp.maximum(jnp.sum(replace.astype(jnp.float32)), 1.0)
        metrics = {
            "curriculum/labelled": n_lab,
            "curriculum/goid_share": jnp.sum((goid & labelled).astype(jnp.float32))
            / jnp.maximum(n_lab, 1.0),
            "curriculum/buffered": jnp.sum(added.astype(jnp.float32)),
            "curriculum/buffer_size": jnp.sum(cs.old_valid.astype(jnp.float32)),
            "curriculum/replaced": jnp.sum(replace.astype(jnp.float32)),
            "curriculum/old_share": jnp.sum((from_old & replace).astype(jnp.float32)) / n_rep,
            "curriculum/fallback_share": jnp.sum((fallback & replace).astype(jnp.float32))
            / n_rep,
            "curriculum/gan_fits": cs.fits.astype(jnp.float32),
            "curriculum/disc_loss": cs.disc_loss,
            "curriculum/gen_loss": cs.gen_loss,
        }
        return state.replace(goals=_slots(program, cs.goal), rng=rng, curriculum_state=cs), metrics
