"""GoalGAN (`outpace_jax.curricula.goalgan`): the LSGAN losses against a float64 numpy formula,
a GAN step against finite-difference gradients and hand-written RMSprop, GOID labels and the
buffer's spacing against naive loops, the proposal's bookkeeping, goals free on a maze, jit and
vmap over seeds, the trainer's episodes reaching the tally, and generated goals moving to where
the GOID goals are."""

import dataclasses
import re
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from outpace_jax import curricula
from outpace_jax.config import ENV_CONSTANTS, TrainConfig
from outpace_jax.curricula import goalgan, uniform
from outpace_jax.trainer import Program
from tests.test_curricula import _free_numpy
from tests.test_trainer import TINY

# 4 goal groups of 2 slots; small nets and few iterations keep the compiles short
SMALL = dataclasses.replace(
    TINY, curriculum="goalgan", num_goals=8, pool_trajectories=8, goalgan_rollouts=2,
    goalgan_fit_rate=8, goalgan_gan_iters=10, goalgan_pretrain_iters=20,
    goalgan_generator_hidden=(32, 32), goalgan_discriminator_hidden=(16, 16),
    goalgan_buffer=16)


# ---- numpy references ------------------------------------------------------------------------
def _layers(params):
    p = params["params"]
    return [(np.asarray(p[f"Dense_{i}"]["kernel"], np.float64),
             np.asarray(p[f"Dense_{i}"]["bias"], np.float64)) for i in range(len(p))]


def _mlp_np(layers, x, hidden_act, out_act):
    x = np.asarray(x, np.float64)
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        x = hidden_act(x) if i < len(layers) - 1 else out_act(x)
    return x


def _gen_np(layers, z):
    return _mlp_np(layers, z, lambda h: np.maximum(h, 0.0), np.tanh)


def _disc_np(layers, x):
    return _mlp_np(layers, x, lambda h: np.where(h > 0, h, 0.1 * h), lambda h: h)[:, 0]


def _d_loss_np(d_layers, real, labels, fake, a=-1.0, b=1.0):
    """(1/(B+B')) [Σ_real (D − (b·y + a·(1 − y)))² + Σ_fake (D − a)²], written out by hand."""
    total = 0.0
    for x, y in zip(real, labels, strict=True):
        t = b if y > 0.5 else a
        total += (_disc_np(d_layers, x[None])[0] - t) ** 2
    for x in fake:
        total += (_disc_np(d_layers, x[None])[0] - a) ** 2
    return total / (len(real) + len(fake))


def _g_loss_np(g_layers, d_layers, z, c=1.0):
    return float(np.mean((_disc_np(d_layers, _gen_np(g_layers, z)) - c) ** 2))


def _fixed_gan_state(gan, seed):
    """A GAN state with every parameter drawn N(0, 1), biases included (zero at init)."""
    gs = gan.init(jax.random.PRNGKey(seed))
    leaves, tree = jax.tree.flatten((gs.gen, gs.disc))
    keys = jax.random.split(jax.random.PRNGKey(100 + seed), len(leaves))
    leaves = [jax.random.normal(k, x.shape) for k, x in zip(keys, leaves, strict=True)]
    gen, disc = jax.tree.unflatten(tree, leaves)
    opt = gan.optimizer()
    return goalgan.GanState(gen=gen, disc=disc, gen_opt=opt.init(gen), disc_opt=opt.init(disc))


GAN = goalgan.Gan(goal_size=2, noise_size=3, gen_hidden=(6, 5), disc_hidden=(5, 4), lr=1e-3)


def _inputs(seed):
    rng = np.random.default_rng(seed)
    real = rng.uniform(-0.6, 0.6, (7, 2)).astype(np.float32)
    labels = np.array([1, 0, 0, 1, 0, 1, 0], np.float32)
    fake = rng.uniform(-0.6, 0.6, (5, 2)).astype(np.float32)
    z = rng.normal(size=(6, 3)).astype(np.float32)
    return real, labels, fake, z


# ---- losses and one GAN step -----------------------------------------------------------------
def test_lsgan_losses_equal_a_float64_formula():
    """L_D and L_G on fixed parameters and inputs equal the hand-written float64 sums, with the
    code's labels (a = −1, b = 1, c = 1) and with others, so that a swapped a/b or a c read as
    b shows."""
    gs = _fixed_gan_state(GAN, 0)
    real, labels, fake, z = _inputs(0)
    d, g = _layers(gs.disc), _layers(gs.gen)
    scores = _disc_np(d, np.concatenate([real, fake]))
    assert np.ptp(scores) > 0.3  # the parameters matter: scores far from constant
    got = float(jax.jit(GAN.disc_loss)(gs.disc, real, labels, fake))
    np.testing.assert_allclose(got, _d_loss_np(d, real, labels, fake), rtol=1e-5)
    got = float(GAN.disc_loss(gs.disc, real, labels, fake, a=0.3, b=2.0))
    np.testing.assert_allclose(got, _d_loss_np(d, real, labels, fake, a=0.3, b=2.0), rtol=1e-5)
    got = float(jax.jit(GAN.gen_loss)(gs.gen, gs.disc, z))
    np.testing.assert_allclose(got, _g_loss_np(g, d, z), rtol=1e-5)
    got = float(GAN.gen_loss(gs.gen, gs.disc, z, c=-0.5))
    np.testing.assert_allclose(got, _g_loss_np(g, d, z, c=-0.5), rtol=1e-5)
    # the generator's goals are the tanh network's outputs
    np.testing.assert_allclose(np.asarray(GAN.generate(gs.gen, z)), _gen_np(g, z), atol=1e-6)


def _fd_grad(f, layers, h=1e-6):
    """Central finite differences of f(layers) over every weight and bias (float64)."""
    out = []
    for i, (w, b) in enumerate(layers):
        grads = []
        for arr in (w, b):
            g = np.zeros_like(arr)
            for idx in np.ndindex(arr.shape):
                old = arr[idx]
                arr[idx] = old + h
                up = f(layers)
                arr[idx] = old - h
                down = f(layers)
                arr[idx] = old
                g[idx] = (up - down) / (2 * h)
            grads.append(g)
        out.append(tuple(grads))
        del i
    return out


def _rmsprop(layers, grads, sq, lr=1e-3, rho=0.99, eps=1e-8):
    """torch's RMSprop: v ← ρ v + (1 − ρ) g², p ← p − lr · g / (√v + ε)."""
    new, new_sq = [], []
    for (w, b), (gw, gb), (vw, vb) in zip(layers, grads, sq, strict=True):
        vw, vb = rho * vw + (1 - rho) * gw**2, rho * vb + (1 - rho) * gb**2
        new.append((w - lr * gw / (np.sqrt(vw) + eps), b - lr * gb / (np.sqrt(vb) + eps)))
        new_sq.append((vw, vb))
    return new, new_sq


def test_gan_step_equals_finite_differences_and_rmsprop():
    """Two `Gan.step`s: each a discriminator step on real + G(z) (generator before its step),
    then a generator step on the same z against the updated discriminator, both RMSprop with
    torch's defaults; equal to float64 finite-difference gradients and the update written out.
    Two steps, so the update depends on the gradients' size and not only their sign."""
    gs = _fixed_gan_state(GAN, 1)
    d, g = _layers(gs.disc), _layers(gs.gen)
    d_sq = [(np.zeros_like(w), np.zeros_like(b)) for w, b in d]
    g_sq = [(np.zeros_like(w), np.zeros_like(b)) for w, b in g]
    step = jax.jit(GAN.step)
    for t in range(2):
        real, labels, _, z = _inputs(10 + t)
        z = z[:5]
        gs, d_loss, g_loss = step(gs, real, labels, z)
        fake = _gen_np(g, z)
        np.testing.assert_allclose(float(d_loss), _d_loss_np(d, real, labels, fake), rtol=1e-5)
        grads = _fd_grad(lambda ls: _d_loss_np(ls, real, labels, fake), d)
        d, d_sq = _rmsprop(d, grads, d_sq)
        np.testing.assert_allclose(float(g_loss), _g_loss_np(g, d, z), rtol=1e-5)
        grads = _fd_grad(lambda ls: _g_loss_np(ls, d, z), g)
        g, g_sq = _rmsprop(g, grads, g_sq)
        for got, want in ((_layers(gs.disc), d), (_layers(gs.gen), g)):
            for (gw, gb), (ww, wb) in zip(got, want, strict=True):
                np.testing.assert_allclose(gw, ww, atol=2e-6)
                np.testing.assert_allclose(gb, wb, atol=2e-6)


# ---- labels, ring and buffer -----------------------------------------------------------------
@pytest.fixture(scope="module")
def program():
    return Program(SMALL)


@pytest.fixture(scope="module")
def base_state(program):
    return jax.device_get(jax.jit(program.init)(jax.random.PRNGKey(0),
                                                program.default_hparams()))


def test_goid_labels_equal_a_naive_loop(base_state):
    """Six groups, 34 episodes in three batches (4 with goals 1e-3 off any group, ignored):
    the tallies and the done / GOID / mastered labels equal a loop over the episodes. Rates
    land on both GOID bounds (1/4, 3/4), which count as GOID."""
    r, low, high = 4, 0.25, 0.75
    groups = np.array([[0.0, 0.0], [1.0, 0.0], [8.0, 0.0], [8.0, 8.0], [0.0, 8.0], [4.0, 0.5]],
                      np.float32)
    plan = [(4, 1), (4, 3), (5, 5), (6, 0), (3, 2), (8, 4)]  # (episodes, successes) per group
    goal, success = [], []
    for d, (n, s) in enumerate(plan):
        goal += [groups[d]] * n
        success += [True] * s + [False] * (n - s)
    goal += [groups[0] + np.float32(1e-3)] * 4
    success += [True] * 4
    rng = np.random.default_rng(0)
    order = rng.permutation(len(goal))
    goal, success = np.asarray(goal)[order], np.asarray(success)[order]

    cs = base_state.curriculum_state.replace(goal=jnp.asarray(groups),
                                             episodes=jnp.zeros((6,), jnp.int32),
                                             successes=jnp.zeros((6,), jnp.int32))
    tally = jax.jit(goalgan.tally)
    for lo_, hi_ in ((0, 10), (10, 20), (20, 34)):
        cs = tally(cs, jnp.asarray(goal[lo_:hi_]), jnp.asarray(success[lo_:hi_]))
    n_want, s_want = np.zeros(6, int), np.zeros(6, int)
    for g, s in zip(goal, success, strict=True):
        for d in range(6):
            if np.array_equal(g, groups[d]):
                n_want[d] += 1
                s_want[d] += int(s)
                break
    np.testing.assert_array_equal(np.asarray(cs.episodes), n_want)
    np.testing.assert_array_equal(np.asarray(cs.successes), s_want)
    done, goid, mastered = (np.asarray(a) for a in goalgan.label_groups(
        cs.episodes, cs.successes, r, low, high))
    for d in range(6):
        rate = s_want[d] / n_want[d] if n_want[d] else 0.0
        assert done[d] == (n_want[d] >= r)
        assert goid[d] == (n_want[d] >= r and low <= rate <= high)
        assert mastered[d] == (n_want[d] >= r and rate > high)
    np.testing.assert_array_equal(goid, [True, True, False, False, False, True])
    np.testing.assert_array_equal(mastered, [False, False, True, False, False, False])


def test_buffer_spacing_equals_a_naive_loop():
    """Offering 3 batches of goals, some within the spacing of buffered or earlier ones, to a
    ring of 5: the buffer and the `added` flags equal a loop that keeps a list and overwrites
    its oldest entry."""
    M, spacing = 5, 0.3
    rng = np.random.default_rng(1)
    buf, valid, ptr = jnp.zeros((M, 2)), jnp.zeros((M,), bool), jnp.zeros((), jnp.int32)
    ref, ref_ptr = [None] * M, 0
    add = jax.jit(goalgan.add_spaced)
    n_added = 0
    for b in range(3):
        cand = rng.uniform(0, 2.0, (6, 2)).astype(np.float32)
        cand[3] = cand[1] + np.float32(0.1)  # near an earlier goal of the same batch
        mask = rng.uniform(size=6) > 0.2
        buf, valid, ptr, added = add(buf, valid, ptr, jnp.asarray(cand), jnp.asarray(mask),
                                     spacing)
        want = []
        for g, m in zip(cand, mask, strict=True):
            ok = m and all(e is None or np.linalg.norm(e - g) > spacing for e in ref)
            want.append(ok)
            if ok:
                ref[ref_ptr] = g
                ref_ptr = (ref_ptr + 1) % M
        np.testing.assert_array_equal(np.asarray(added), want)
        n_added += sum(want)
        assert not (mask[1] and want[1] and want[3]), b
    got_valid = np.asarray(valid)
    np.testing.assert_array_equal(got_valid, [e is not None for e in ref])
    for i, e in enumerate(ref):
        if e is not None:
            np.testing.assert_array_equal(np.asarray(buf)[i], e)
    assert int(ptr) == ref_ptr and n_added > M  # the ring wrapped


def test_propose_labels_buffers_trains_and_replaces(program, base_state):
    """One proposal on hand-set tallies of the 4 groups (r = 2, fit rate 8): the done generated
    groups enter the label ring in order with their GOID labels, the mastered generated one the
    buffer; the replayed group is replaced unlabelled; the pending one stays (age + 1) unless
    past MAX_WAIT; the GAN trains once the ring is full, and slot k holds group k mod 4."""
    cs = base_state.curriculum_state
    g0 = np.asarray(cs.goal)
    cs = cs.replace(new=jnp.array([True, True, False, True]),
                    episodes=jnp.array([2, 3, 4, 1], jnp.int32),
                    successes=jnp.array([1, 3, 1, 0], jnp.int32),
                    label_ptr=jnp.asarray(3, jnp.int32), since_fit=jnp.asarray(6, jnp.int32),
                    label=jnp.zeros((8,), bool).at[0].set(True))
    state = jax.device_put(base_state).replace(curriculum_state=cs)
    propose = jax.jit(program.propose)
    new, m = propose(state)
    c = new.curriculum_state
    # groups 0 (rate 1/2, GOID) and 1 (3/3, mastered) are labelled, in that order, at 3 and 4
    np.testing.assert_array_equal(np.asarray(c.label_goal)[[3, 4]], g0[[0, 1]])
    np.testing.assert_array_equal(np.asarray(c.label)[[3, 4]], [True, False])
    assert int(c.label_ptr) == 5 and int(c.labelled) == 2 and float(m["curriculum/labelled"]) == 2
    # 6 + 2 = 8 labelled since the last training: the GAN trained and the count restarts
    assert int(c.since_fit) == 0 and int(c.fits) == 1
    assert not np.array_equal(np.asarray(c.gan.gen["params"]["Dense_0"]["kernel"]),
                              np.asarray(cs.gan.gen["params"]["Dense_0"]["kernel"]))
    # it trained on the ring's goals with their own labels, oldest (slot 5) first
    gan = goalgan._gan(program)
    centre, width = goalgan.box_scale(*uniform.goal_box(program))
    order = (5 + np.arange(8)) % 8
    want, _ = jax.jit(gan.train, static_argnums=4)(
        cs.gan, (c.label_goal[order] - centre[None]) / width[None],
        c.label[order].astype(jnp.float32), jax.random.split(state.rng, 3)[1],
        SMALL.goalgan_gan_iters)
    for a, b in zip(jax.tree.leaves(c.gan), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(c.old_goal)[0], g0[1])
    assert np.asarray(c.old_valid).tolist() == [True] + [False] * 15
    replaced = [True, True, True, False]
    goals = np.asarray(c.goal)
    for d in range(4):
        assert np.array_equal(goals[d], g0[d]) != replaced[d], d
    np.testing.assert_array_equal(np.asarray(c.episodes), [0, 0, 0, 1])
    np.testing.assert_array_equal(np.asarray(c.age), [0, 0, 0, 1])
    np.testing.assert_array_equal(np.asarray(new.goals), goals[np.arange(8) % 4])
    # a proposal with nothing new labelled does not train; a group past MAX_WAIT is replaced
    c2 = c.replace(age=jnp.array([0, 0, 0, goalgan.MAX_WAIT - 1], jnp.int32))
    newer, _ = propose(new.replace(curriculum_state=c2))
    c3 = newer.curriculum_state
    assert int(c3.fits) == 1 and int(c3.labelled) == 2
    assert not np.array_equal(np.asarray(c3.goal)[3], goals[3])
    np.testing.assert_array_equal(np.asarray(c3.goal)[:3], goals[:3])
    assert int(np.asarray(c3.age)[3]) == 0


def test_no_training_without_a_goid_goal(program, base_state):
    """A full ring without a GOID goal skips the training (CURROT's teacher does too) but
    restarts the count."""
    cs = base_state.curriculum_state.replace(
        episodes=jnp.array([2, 2, 0, 0], jnp.int32), successes=jnp.zeros((4,), jnp.int32),
        label_ptr=jnp.asarray(6, jnp.int32), since_fit=jnp.asarray(6, jnp.int32))
    new, _ = jax.jit(program.propose)(jax.device_put(base_state).replace(curriculum_state=cs))
    c = new.curriculum_state
    assert int(c.fits) == 0 and int(c.since_fit) == 0 and not np.asarray(c.label).any()
    for a, b in zip(jax.tree.leaves(c.gan), jax.tree.leaves(cs.gan), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ---- goals on the maze -----------------------------------------------------------------------
def _maze():
    env = envs_mjx.make("PointUMaze")
    prog = types.SimpleNamespace(env=env, c=ENV_CONSTANTS["PointUMaze"])
    return env, *uniform.goal_box(prog)


def _aimed_generator(gan, gs, point, low, high):
    """gs whose generator puts every goal at `point` [G] (zero last kernel, its bias set)."""
    centre, width = goalgan.box_scale(low, high)
    last = f"Dense_{len(gan.gen_hidden)}"
    p = gs.gen["params"]
    out = np.arctanh((np.asarray(point, np.float32) - centre) / width)
    p = {**p, last: {"kernel": jnp.zeros_like(p[last]["kernel"]), "bias": jnp.asarray(out)}}
    return {"params": p}


@pytest.mark.parametrize("source", ["generated", "old"])
def test_goals_are_free_and_in_the_box(source):
    """Goals aimed at the U maze's inner wall (the generator's, or a buffer's goals at the wall's
    edge, with the noise σ = 0.1 × 12): without the free test most draws fall into the wall;
    with it every goal is free (the independent wall-cell loop of test_curricula) and in the box,
    and most still come from the intended source, near their point."""
    env, lo, hi = _maze()
    gan = goalgan.Gan(2, 2, (8,), (8,), 1e-3)
    gs = gan.init(jax.random.PRNGKey(0))
    # inside the wall block (1.5 above its free edge), or in the corridor 0.3 below that edge
    point = np.array([2.0, 3.0]) if source == "generated" else np.array([2.0, 1.2])
    gen = _aimed_generator(gan, gs, point, lo, hi) if source == "generated" else gs.gen
    old_goal = jnp.tile(jnp.asarray(point, jnp.float32)[None], (3, 1))
    old_valid = jnp.array([source == "old"] * 2 + [False])
    noise = np.full(2, 0.1 * 12.0, np.float32)
    n = 2000

    def draw(key, is_free):
        return goalgan.draw_goals(key, gan, gen, old_goal, old_valid, n, 1.0, noise, lo, hi,
                                  is_free)

    raw, from_old, _ = draw(jax.random.PRNGKey(1), None)
    raw = np.asarray(raw)
    assert np.all(np.asarray(from_old) == (source == "old"))
    assert np.mean(~_free_numpy(env.layout, raw, uniform.FREE_MARGIN)) > 0.3
    goals, from_old, fallback = (np.asarray(a) for a in draw(jax.random.PRNGKey(1),
                                                             uniform.free_test(env)))
    assert _free_numpy(env.layout, goals, uniform.FREE_MARGIN).all()
    assert np.all((goals >= lo) & (goals <= hi))
    assert fallback.mean() < 0.5 and (fallback.any() or source == "old")
    near = np.linalg.norm(goals[~fallback] - point, axis=-1)
    assert np.max(near) < 5 * 1.2  # noise draws around the point, not uniform ones


def test_goal_noise_is_a_fraction_of_the_box_width(program):
    """σ = goalgan_noise × the goal box's width: 0.1 × 12 on PointUMaze's box [−2, 10]²."""
    np.testing.assert_allclose(goalgan._noise_std(program), [1.2, 1.2], rtol=1e-6)
    wide = Program(dataclasses.replace(SMALL, goalgan_noise=0.25))
    np.testing.assert_allclose(goalgan._noise_std(wide), [3.0, 3.0], rtol=1e-6)


def test_program_goals_stay_free(program, base_state):
    """Initial and proposed goals of the curriculum on PointUMaze, over 4 proposals with
    tallies that make every group done: in the box and in free cells."""
    layout, lo, hi = program.env.layout, *uniform.goal_box(program)
    propose = jax.jit(program.propose)
    state = jax.device_put(base_state)
    goals = [np.asarray(state.goals)]
    for i in range(4):
        cs = state.curriculum_state
        state = state.replace(curriculum_state=cs.replace(
            episodes=jnp.full((4,), 2, jnp.int32),
            successes=jnp.array([i % 3, 1, 2, 0], jnp.int32)))
        state, _ = propose(state)
        goals.append(np.asarray(state.goals))
    goals = np.concatenate(goals)
    assert np.all((goals >= lo) & (goals <= hi))
    assert _free_numpy(layout, goals, uniform.FREE_MARGIN).all()
    assert len(np.unique(goals, axis=0)) > 4 * 4  # groups are new draws each time


# ---- jit / vmap, the trainer -----------------------------------------------------------------
def _episodes(program, goal, success):
    E = goal.shape[0]
    return curricula.Episodes(goal=jnp.asarray(goal), success=jnp.asarray(success),
                              obs=jnp.zeros((E, program.T + 1, program.O)),
                              ag=jnp.zeros((E, program.T + 1, 2)),
                              slot=jnp.zeros((E,), jnp.int32),
                              steps=jnp.full((E,), program.T, jnp.int32))


def test_observe_and_propose_vmap_equal_each_seed(program, base_state):
    """Two seeds, one whose proposal trains the GAN (its ring fills) and one whose does not:
    vmapped observe + propose give what each seed gives alone (both branches of the lazy
    training run in the batched call)."""
    states, eps = [], []
    for seed, since in ((0, 6), (1, 0)):
        cs, goals = jax.jit(lambda k: program.curriculum.init(program, k, base_state.goals))(
            jax.random.PRNGKey(seed))
        cs = cs.replace(since_fit=jnp.asarray(since, jnp.int32),
                        label=jnp.zeros((8,), bool).at[2].set(True))
        states.append(jax.device_put(base_state).replace(
            curriculum_state=cs, goals=goals, rng=jax.random.PRNGKey(40 + seed)))
        rng = np.random.default_rng(seed)
        g = np.asarray(cs.goal)[rng.integers(0, 4, 12)]
        eps.append(_episodes(program, g, rng.uniform(size=12) > 0.5))

    def step(s, e):
        return program.propose(program.curriculum.observe(program, s, e))

    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    alone = [jax.device_get(jax.jit(step)(s, e)) for s, e in zip(states, eps, strict=True)]
    batched = jax.device_get(jax.jit(jax.vmap(step))(stack(states), stack(eps)))
    assert [int(a[0].curriculum_state.fits) for a in alone] == [1, 0]
    for i, (s_i, m_i) in enumerate(alone):
        got = jax.tree.map(lambda x, i=i: x[i], (batched[0].goals, batched[0].curriculum_state,
                                                 batched[0].rng, batched[1]))
        for a, b in zip(jax.tree.leaves((s_i.goals, s_i.curriculum_state, s_i.rng, m_i)),
                        jax.tree.leaves(got), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    assert not np.array_equal(alone[0][0].goals, alone[1][0].goals)


def test_collect_counts_every_episode_to_its_group(program, base_state):
    """Through `Program.collect`: episodes use the proposed goals exactly (no goal noise), so
    each of the E episodes is counted to one group, and its success to that group too."""
    state, m = jax.jit(lambda s: program.collect(s, True))(jax.device_put(base_state))
    cs = state.curriculum_state
    assert int(jnp.sum(cs.episodes)) == SMALL.num_envs
    assert int(jnp.sum(cs.successes)) == round(float(m["train/curriculum_success"])
                                               * SMALL.num_envs)


# ---- behaviour ---------------------------------------------------------------------------------
def _right_arm(g):
    return (g[:, 0] >= 6.0) & (g[:, 1] >= 1.5) & (g[:, 1] <= 6.5)


def _top_left(g):
    return (g[:, 0] <= 3.0) & (g[:, 1] >= 5.5)


def test_training_moves_generated_goals_to_the_goid_region():
    """The default GAN (256-256 generator, 128-128 discriminator, 250 iterations a training)
    after its uniform pretraining on free U-maze goals spreads its goals (about a fifth in the
    right arm); trained twice on 200 free goals labelled GOID only in the right arm, most of
    its goals land there; trained on GOID goals in the top-left corridor instead, they land
    there and not in the right arm."""
    env, lo, hi = _maze()
    free = uniform.free_test(env)
    centre, width = goalgan.box_scale(lo, hi)
    cfg = TrainConfig()
    gan = goalgan.Gan(2, 2, cfg.goalgan_generator_hidden, cfg.goalgan_discriminator_hidden,
                      cfg.goalgan_lr)
    train = jax.jit(gan.train, static_argnums=4)
    data = uniform.sample_free(jax.random.PRNGKey(1), goalgan.PRETRAIN_SAMPLES, lo, hi, free)
    pre, _ = train(gan.init(jax.random.PRNGKey(0)), (data - centre[None]) / width[None],
                   jnp.ones((data.shape[0],)), jax.random.PRNGKey(2), cfg.goalgan_pretrain_iters)

    def goals(gs):
        z = jax.random.normal(jax.random.PRNGKey(3), (2000, 2))
        return centre + width * np.asarray(gan.generate(gs.gen, z))

    before = goals(pre)
    assert 0.1 < _right_arm(before).mean() < 0.35 and _top_left(before).mean() > 0.05
    for region, other in ((_right_arm, _top_left), (_top_left, _right_arm)):
        gs = pre
        for r in range(2):
            x = np.asarray(uniform.sample_free(jax.random.PRNGKey(10 + r), 200, lo, hi, free))
            y = region(x).astype(np.float32)
            assert 0.05 < y.mean() < 0.4
            gs, _ = train(gs, (x - centre[None]) / width[None], jnp.asarray(y),
                          jax.random.PRNGKey(20 + r),
                          cfg.goalgan_gan_iters)
        after = goals(gs)
        assert region(after).mean() > 0.8, region.__name__
        assert other(after).mean() < 0.05, region.__name__


@pytest.mark.slow  # two 300-iteration GAN pretrainings: a non-default option's behaviour
def test_start_pretraining_keeps_goals_near_the_start():
    """goalgan_pretrain="start": the GAN fits the achieved goals of random-action episodes from
    the resets, so its goals gather near the start (0, 0); after the same pretraining on
    uniform free goals they spread over the maze."""
    cfg = dataclasses.replace(SMALL, goalgan_pretrain="start", goalgan_pretrain_iters=300,
                              goalgan_generator_hidden=(64, 64))
    medians = {}
    for pretrain in ("start", "uniform"):
        prog = Program(dataclasses.replace(cfg, goalgan_pretrain=pretrain))
        if pretrain == "start":
            data = np.asarray(jax.jit(lambda k, p=prog: goalgan.visited_goals(p, k))(
                jax.random.PRNGKey(5)))
            assert data.shape == (10 * (prog.T + 1), 2)  # ⌈1000 / 101⌉ episodes of T + 1
            # random actions stay near the start, every episode starting at it
            assert np.median(np.linalg.norm(data, axis=-1)) < 2.5
            assert np.max(np.linalg.norm(data[:10], axis=-1)) < 0.5
        cs, _ = jax.jit(lambda k, p=prog: p.curriculum.init(p, k, jnp.zeros((8, 2))))(
            jax.random.PRNGKey(0))
        lo, hi = uniform.goal_box(prog)
        centre, width = goalgan.box_scale(lo, hi)
        z = jax.random.normal(jax.random.PRNGKey(6), (1000, 2))
        g = centre + width * np.asarray(goalgan._gan(prog).generate(cs.gan.gen, z))
        medians[pretrain] = np.median(np.linalg.norm(g, axis=-1))
    assert medians["start"] < 3.5 and medians["uniform"] > 6.0, medians


# ---- config ----------------------------------------------------------------------------------
@pytest.mark.parametrize("field,value", [
    ("goalgan_goid_low", 0.8), ("goalgan_goid_high", 1.5), ("goalgan_goid_low", -0.1),
    ("goalgan_rollouts", 0), ("goalgan_old_fraction", 1.5), ("goalgan_noise", -0.1),
    ("goalgan_fit_rate", 0), ("goalgan_gan_iters", 0), ("goalgan_pretrain_iters", -1),
    ("goalgan_lr", 0.0), ("goalgan_buffer", 0), ("goalgan_spacing", -1.0),
    ("goalgan_noise_dim", 0), ("goalgan_generator_hidden", (0, 4)),
    ("goalgan_discriminator_hidden", (4, -1)), ("goalgan_pretrain", "nowhere"),
    ("goalgan_rollouts", 9),  # more than the 8 slots
])
def test_bad_config_values_name_the_value(field, value):
    with pytest.raises(ValueError, match=re.escape(f"{field}={value!r}" if isinstance(value, str)
                                                   else f"{field}={value}")):
        dataclasses.replace(SMALL, **{field: value})


def test_rollouts_bound_only_applies_to_goalgan():
    assert dataclasses.replace(SMALL, curriculum="uniform", goalgan_rollouts=9).num_goals == 8
