"""PLR (`outpace_jax.curricula.plr`): the replay distribution against a naive numpy formula,
draw frequencies within binomial tolerances, the buffer update against a naive Python loop,
the score against a float64 numpy forward pass of the critic and actor with an explicit GAE
sum, the trainer's episodes, valid goals, vmap over seeds, and the behaviour PLR relies on:
high scores are replayed more often, and stale entries come back."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from outpace_jax import curricula
from outpace_jax.config import resolve
from outpace_jax.curricula import plr, uniform
from outpace_jax.trainer import Program
from tests.test_curricula import _free_numpy
from tests.test_curricula_vds import _forward, _layers, _perturb
from tests.test_trainer import TINY

PLR_TINY = dataclasses.replace(TINY, curriculum="plr", plr_buffer_size=8)


def _buffer(goal, score, last, valid):
    return plr.LevelBuffer(goal=jnp.asarray(goal, jnp.float32),
                           score=jnp.asarray(score, jnp.float32),
                           last=jnp.asarray(last, jnp.int32), valid=jnp.asarray(valid, bool))


# ---- the replay distribution -----------------------------------------------------------------
def _naive_distribution(score, last, valid, count, beta, rho):
    """(1 − ρ)·rank^{−1/β}/Σ + ρ·staleness/Σ over the valid slots, by loops in float64; a
    group of equal scores shares the mean weight of the ranks it occupies."""
    idx = [i for i in range(len(score)) if valid[i]]
    p = np.zeros(len(score))
    if not idx:
        return p
    w = {}
    for i in idx:
        higher = sum(score[j] > score[i] for j in idx)
        tied = sum(score[j] == score[i] for j in idx)
        w[i] = np.mean([float(r) ** (-1.0 / beta) for r in range(higher + 1, higher + tied + 1)])
    stale = {i: float(count - last[i]) for i in idx}
    total_w, total_s = sum(w.values()), sum(stale.values())
    for i in idx:
        p_stale = stale[i] / total_s if total_s > 0 else 1.0 / len(idx)
        p[i] = (1 - rho) * w[i] / total_w + rho * p_stale
    return p


@pytest.mark.parametrize("beta,rho", [(0.15, 0.45), (1.0, 0.1), (0.5, 0.0), (0.3, 1.0)])
def test_replay_distribution_equals_the_formula(beta, rho):
    """Distinct scores: exactly (1 − ρ)·rank^{−1/β}/Σ + ρ·(c − C_i)/Σ on the valid slots, 0 on
    the empty ones (whose fields hold junk that must not count)."""
    rng = np.random.default_rng(0)
    B, count = 12, 40
    score = rng.normal(size=B)
    last = rng.integers(0, count, B)
    valid = np.ones(B, bool)
    valid[[2, 7, 11]] = False
    score[7], last[7] = 99.0, -500  # junk in an empty slot
    levels = _buffer(np.zeros((B, 2)), score, last, valid)
    got = np.asarray(jax.jit(plr.replay_distribution)(levels, count, beta, rho))
    # the formula written out for distinct scores
    order = sorted((i for i in range(B) if valid[i]), key=lambda i: -score[i])
    rank = {i: r + 1 for r, i in enumerate(order)}
    h = np.array([rank[i] ** (-1.0 / beta) if valid[i] else 0.0 for i in range(B)])
    st = np.where(valid, count - last, 0).astype(np.float64)
    want = (1 - rho) * h / h.sum() + rho * st / st.sum()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got, _naive_distribution(score, last, valid, count, beta, rho),
                               rtol=1e-5, atol=1e-7)
    assert got[~valid].max() == 0.0 and abs(got.sum() - 1.0) < 1e-5


def test_replay_distribution_with_ties_and_edge_cases():
    """Equal scores share the weight of their ranks; a lone entry just played (staleness 0)
    gets all the mass; an empty buffer gives all zeros."""
    score = np.array([0.0, 0.5, 0.0, 0.0, 0.5, 2.0, 0.0, 7.0])
    last = np.array([3, 1, 4, 1, 5, 9, 2, 6])
    valid = np.array([True, True, True, True, True, True, True, False])
    levels = _buffer(np.zeros((8, 2)), score, last, valid)
    for beta, rho in ((0.15, 0.45), (0.7, 0.2)):
        got = np.asarray(plr.replay_distribution(levels, 10, beta, rho))
        want = _naive_distribution(score, last, valid, 10, beta, rho)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
        # the four zeros: equal score part; ranks 4 … 7 averaged, not rank 4 for slot 0
        p_score = np.asarray(plr.score_distribution(levels.score, levels.valid, beta))
        np.testing.assert_allclose(p_score[[0, 2, 3, 6]], p_score[0], rtol=1e-6)
        np.testing.assert_allclose(p_score[1], p_score[4], rtol=1e-6)
    one = _buffer(np.zeros((4, 2)), [0.3, 0, 0, 0], [5, 0, 0, 0], [True, False, False, False])
    np.testing.assert_allclose(np.asarray(plr.replay_distribution(one, 5, 0.15, 0.45)),
                               [1.0, 0, 0, 0], atol=1e-7)
    empty = plr.empty_buffer(4, 2)
    np.testing.assert_array_equal(np.asarray(plr.replay_distribution(empty, 5, 0.15, 0.45)), 0.0)


def test_draw_frequencies_match_the_distribution():
    """n = 20,000 draws at replay rate 0.7: each slot's share within 4 binomial standard
    errors of 0.7·P_i, the fresh goals' share of 0.3, the empty slot never; an empty buffer
    never replays."""
    n, p_replay, count = 20_000, 0.7, 30
    score = np.array([0.9, 0.1, 0.5, 0.0, 0.3, 0.0])
    last = np.array([29, 3, 10, 0, 25, 0])
    valid = np.array([True, True, True, True, True, False])
    goal = np.arange(12, dtype=np.float32).reshape(6, 2)
    levels = _buffer(goal, score, last, valid)
    fresh = jnp.full((n, 2), -7.0)
    draw = jax.jit(lambda k, lv: plr.draw_goals(k, lv, count, fresh, p_replay, 0.5, 0.45))
    goals, replayed, slot = (np.asarray(a) for a in draw(jax.random.PRNGKey(0), levels))
    p = p_replay * _naive_distribution(score, last, valid, count, 0.5, 0.45)
    for i in range(6):
        freq = np.mean(np.all(goals == goal[i], axis=-1))
        tol = 4.0 * np.sqrt(p[i] * (1 - p[i]) / n)
        assert abs(freq - p[i]) <= tol + 1e-12, (i, freq, p[i])
    fresh_share = np.mean(goals[:, 0] == -7.0)
    assert abs(fresh_share - 0.3) <= 4.0 * np.sqrt(0.21 / n)
    np.testing.assert_array_equal(replayed, goals[:, 0] != -7.0)
    np.testing.assert_array_equal(goals[replayed], goal[slot[replayed]])
    assert not np.any(np.all(goals == goal[5], axis=-1))
    g_empty, r_empty, _ = draw(jax.random.PRNGKey(1), plr.empty_buffer(6, 2))
    assert not np.asarray(r_empty).any() and np.all(np.asarray(g_empty) == -7.0)


# ---- the buffer update ---------------------------------------------------------------------
def _naive_record(slots, count, goals, scores, oks):
    """The update as a Python loop over a list of B slots (None or (goal tuple, score, last))."""
    slots = list(slots)
    for g, s, ok in zip(goals, scores, oks, strict=True):
        count += 1
        if not ok:
            continue
        g = tuple(float(x) for x in g)
        match = [i for i, e in enumerate(slots) if e is not None and e[0] == g]
        empty = [i for i, e in enumerate(slots) if e is None]
        if match:
            slots[match[0]] = (g, float(s), count)
        elif empty:
            slots[empty[0]] = (g, float(s), count)
        else:
            low = min(range(len(slots)), key=lambda i: (slots[i][1], i))
            if s > slots[low][1]:
                slots[low] = (g, float(s), count)
    return slots, count


def test_record_equals_a_naive_loop():
    """Batches of 3, 5, 1, 6, 4 episodes into a buffer of 5, goals from a pool of 9 (so goals
    repeat and the buffer fills), scores on a coarse grid (ties for the lowest), some
    episodes not ok: every field after every batch equals the loop's."""
    B = 5
    rng = np.random.default_rng(1)
    pool = rng.uniform(-1, 9, (9, 2)).astype(np.float32)
    record = jax.jit(plr.record_levels)
    levels, count = plr.empty_buffer(B, 2), jnp.zeros((), jnp.int32)
    slots, n = [None] * B, 0
    replaced = updated = 0
    for size in (3, 5, 1, 6, 4, 6, 5):
        g = pool[rng.integers(0, 9, size)]
        s = np.round(rng.uniform(0, 1, size), 1).astype(np.float32)
        ok = rng.uniform(size=size) > 0.15
        before = list(slots)
        levels, count = record(levels, count, jnp.asarray(g), jnp.asarray(s), jnp.asarray(ok))
        slots, n = _naive_record(slots, n, g, s, ok)
        replaced += sum(a is not None and b is not None and a[0] != b[0]
                        for a, b in zip(before, slots, strict=True))
        updated += sum(a is not None and b is not None and a[0] == b[0] and a[2] != b[2]
                       for a, b in zip(before, slots, strict=True))
        assert int(count) == n
        np.testing.assert_array_equal(np.asarray(levels.valid), [e is not None for e in slots])
        for i, e in enumerate(slots):
            if e is not None:
                np.testing.assert_array_equal(np.asarray(levels.goal[i]), e[0])
                assert float(levels.score[i]) == np.float32(e[1])
                assert int(levels.last[i]) == e[2]
    assert replaced > 0 and updated > 0  # both branches ran


# ---- the score -------------------------------------------------------------------------------
def _gae_loop(values, reward, done, steps, gamma, lam):
    """(1/n) Σ_{t<n} max(Σ_{u≥t} (γλ)^{u−t} δ_u, 0), the sum stopping after a done step."""
    out = []
    for v, r, d, n in zip(values, reward, done, steps, strict=True):
        delta = [r[u] + gamma * (1 - d[u]) * v[u + 1] - v[u] for u in range(len(r))]
        total = 0.0
        for t in range(n):
            a, disc = 0.0, 1.0
            for u in range(t, n):
                a += disc * delta[u]
                if d[u]:
                    break
                disc *= gamma * lam
            total += max(a, 0.0)
        out.append(total / max(n, 1))
    return np.array(out)


def test_positive_value_loss_equals_the_explicit_sum():
    rng = np.random.default_rng(2)
    E, T = 6, 9
    values = rng.uniform(-5, 0, (E, T + 1))
    reward = -(rng.uniform(size=(E, T)) > 0.2).astype(np.float64)
    done = np.zeros((E, T), bool)
    done[1, 3] = done[4, 0] = done[5, 7] = True
    steps = np.array([9, 9, 4, 0, 6, 2])
    for gamma, lam in ((0.9, 0.95), (0.99, 0.0), (0.8, 1.0)):
        got = np.asarray(plr.positive_value_loss(
            jnp.asarray(values, jnp.float32), jnp.asarray(reward, jnp.float32),
            jnp.asarray(done), jnp.asarray(steps, jnp.int32), gamma, lam))
        want = _gae_loop(values, reward, done, steps, gamma, lam)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
        assert got[3] == 0.0 and (want > 0).sum() >= 4


def _values_np(prog, state, raw, ag, goal):
    """V(s, g) in float64: min over the twin critics at tanh(μ) of the actor, clipped."""
    x = (np.concatenate([raw, ag, goal], -1) - prog._obs_offset) / prog._obs_width
    a = np.tanh(_forward(_layers(state.sac.actor_params), x)[-1][:, :prog.A])
    xa = np.concatenate([x, a], -1)
    q = [_forward(_layers(state.sac.critic_params, m), xa)[-1][:, 0] for m in (0, 1)]
    gamma = float(state.hp.gamma)
    return np.clip(np.minimum(*q), -1.0 / (1.0 - gamma), 0.0)


def _scores_np(prog, state, eps):
    """The score of every episode, float64 (sparse reward, success as done)."""
    obs, ag = np.asarray(eps.obs, np.float64), np.asarray(eps.ag, np.float64)
    goal = np.asarray(eps.goal, np.float64)
    E, T1, _ = obs.shape
    v = np.stack([_values_np(prog, state, obs[e], ag[e], np.tile(goal[e], (T1, 1)))
                  for e in range(E)])
    succ = np.linalg.norm(ag[:, 1:] - goal[:, None], axis=-1) <= prog.env.success_radius
    return _gae_loop(v, succ - 1.0, succ, np.asarray(eps.steps), float(state.hp.gamma),
                     PLR_TINY.plr_gae_lambda), v


@pytest.fixture(scope="module")
def prog():
    return Program(PLR_TINY)


@pytest.fixture(scope="module")
def states(prog):
    """Two fresh PLR_TINY states (seeds 0, 1) whose critics read values that vary along a
    trajectory by more than a step's reward, some beyond the clip range (weights perturbed
    by N(0, 1), the outputs shifted by −30), host copies."""
    init = jax.jit(prog.init)
    out = []
    for s in (0, 1):
        st = init(jax.random.PRNGKey(s), prog.default_hparams())
        critic = _perturb(st.sac.critic_params, jax.random.PRNGKey(10 + s), 1.0)
        last = f"Dense_{len(PLR_TINY.sac_hidden)}"
        p = critic["params"]
        critic = {"params": {**p, last: {**p[last], "bias": p[last]["bias"] - 30.0}}}
        actor = _perturb(st.sac.actor_params, jax.random.PRNGKey(20 + s), 0.3)
        out.append(jax.device_get(st.replace(sac=st.sac.replace(critic_params=critic,
                                                                actor_params=actor))))
    return out


def _episodes(prog, seed, E=6, on_walk=True):
    """E random-walk episodes of the point (ag = the first two obs coordinates) with free
    goals, two of them moved onto the walk when on_walk (episode 1 reaches its goal by step
    40, episode 2 at step 0); episode 4 walks 6× farther (out where the critic's values leave
    the clip range); steps as the trainer would give them, except episode 3 (a cut at 37 at
    most) and episode 5 (0 steps)."""
    T = prog.T
    rng = np.random.default_rng(seed)
    step = np.where(np.arange(E) == 4, 0.9, 0.15)[:, None, None]
    obs = np.cumsum(step * rng.normal(size=(E, T + 1, prog.O)), axis=1).astype(np.float32)
    ag = obs[..., :2].copy()
    goal = np.array(uniform.sample_free(jax.random.PRNGKey(seed), E, *uniform.goal_box(prog),
                                        uniform.free_test(prog.env)))
    if on_walk:
        goal[1] = ag[1, 41] + 0.1
        goal[2] = ag[2, 1]
    succ = np.linalg.norm(ag[:, 1:] - goal[:, None], axis=-1) <= prog.env.success_radius
    first = np.where(succ.any(1), np.argmax(succ, axis=1) + 1, T)
    steps = first.copy()
    steps[3], steps[5] = min(37, first[3]), 0
    return curricula.Episodes(goal=jnp.asarray(goal), success=jnp.asarray(succ.any(1)),
                              obs=jnp.asarray(obs), ag=jnp.asarray(ag),
                              slot=jnp.full((E,), 8, jnp.int32),
                              steps=jnp.asarray(steps, jnp.int32))


def test_score_equals_a_float64_forward_pass(prog, states):
    """The critic's positive value loss of 6 episodes (a success by step 40, one at step 0, a
    cut, one through clipped values, an empty one) equals a float64 numpy forward pass of the
    actor and twin critics and the explicit GAE sum."""
    state = jax.device_put(states[0])
    eps = _episodes(prog, 0)
    got = np.asarray(jax.jit(lambda s, e: plr.level_scores(prog, s, e))(state, eps))
    want, v = _scores_np(prog, states[0], eps)
    lo = -1.0 / (1.0 - float(np.float32(0.99)))
    seen = np.arange(prog.T + 1)[None] <= np.asarray(eps.steps)[:, None]  # V the score reads
    clipped = (np.isclose(v, 0.0) | np.isclose(v, lo)) & seen
    assert 0.05 < clipped.sum() / seen.sum() < 0.5, clipped.sum()  # the clip acts, not always
    assert np.ptp(v[seen & ~clipped]) > 10.0
    assert np.all(want[:5] > 0) and want[5] == 0.0
    assert 1 < np.asarray(eps.steps)[1] <= 41 and np.asarray(eps.steps)[2] == 1
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-5)
    # λ matters: the one-step score (λ = 0) differs
    one_step = Program(dataclasses.replace(PLR_TINY, plr_gae_lambda=0.0))
    got0 = np.asarray(plr.level_scores(one_step, state, eps))
    assert np.max(np.abs(got0 - got)) > 1e-2


# ---- the trainer ---------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Spy(plr.PLR):
    """PLR that also hands back the `Episodes` it observed."""

    def observe(self, program, state, episodes):
        state = super().observe(program, state, episodes)
        return state.replace(curriculum_state=(state.curriculum_state, episodes))


def test_collect_passes_trajectories_and_scores_them(states):
    """Through `Program.collect`: Episodes.obs holds every step (the point's position as
    ag), Σ steps is what the main buffer received, each episode's steps run to
    its first success (or T), and the buffer holds the float64 scores of those episodes as
    the naive update loop places them."""
    prog = Program(PLR_TINY)
    prog.curriculum = _Spy()
    state = jax.device_put(states[0])
    # goals near the start, so some random-action episodes reach theirs
    state = state.replace(goals=jnp.array([[0.6, 0.3], [1.0, -0.2], [2.5, 0.0], [0.3, 0.9]]))
    new, _ = jax.jit(functools.partial(prog.collect, random_actions=True))(state)
    cs, eps = jax.device_get(new.curriculum_state)
    obs, ag, steps = np.asarray(eps.obs), np.asarray(eps.ag), np.asarray(eps.steps)
    E, T = PLR_TINY.num_envs, prog.T
    assert obs.shape == (E, T + 1, prog.O) and steps.dtype == np.int32
    np.testing.assert_array_equal(obs[..., :2], ag)
    assert int(new.main.size) - int(state.main.size) == steps.sum()
    goal = np.asarray(eps.goal)
    succ = np.linalg.norm(ag[:, 1:] - goal[:, None], axis=-1) <= prog.env.success_radius
    np.testing.assert_array_equal(steps, np.where(succ.any(1), np.argmax(succ, 1) + 1, T))
    np.testing.assert_array_equal(np.asarray(eps.success), succ.any(1))
    want, _ = _scores_np(prog, states[0], eps)
    slots, n = _naive_record([None] * PLR_TINY.plr_buffer_size, 0, goal, want, steps > 0)
    assert int(cs.count) == n == E
    lv = cs.levels
    np.testing.assert_array_equal(np.asarray(lv.valid), [e is not None for e in slots])
    for i, e in enumerate(slots):
        if e is not None:
            np.testing.assert_array_equal(np.asarray(lv.goal[i]), np.float32(e[0]))
            np.testing.assert_allclose(float(lv.score[i]), e[1], rtol=2e-4, atol=1e-5)
            assert int(lv.last[i]) == e[2]
    # every episode's goal is one of the curriculum goals, unchanged (no goal noise)
    assert all(np.any(np.all(np.asarray(state.goals) == g, axis=-1)) for g in goal)


# ---- goals, vmap ------------------------------------------------------------------------------
def _observed(prog, state, seeds):
    """state after observing the synthetic episodes of each seed in turn."""
    observe = jax.jit(lambda s, e: prog.curriculum.observe(prog, s, e))
    state = jax.device_put(state)
    for s in seeds:
        state = observe(state, _episodes(prog, s, on_walk=False))
    return state


def test_vmap_over_seeds_equals_each_seed(prog, states):
    """Two seeds with their own buffers: vmapped observe + propose give what each gives alone."""
    pre = [_observed(prog, s, (3 + i, 5 + i)) for i, s in enumerate(states)]
    eps = [_episodes(prog, 30 + i, on_walk=False) for i in range(2)]

    def step(s, e):
        return prog.propose(prog.curriculum.observe(prog, s, e))

    alone = [jax.device_get(jax.jit(step)(s, e)) for s, e in zip(pre, eps, strict=True)]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    batched = jax.device_get(jax.jit(jax.vmap(step))(stack(pre), stack(eps)))
    for i, (s_i, m_i) in enumerate(alone):
        got = jax.tree.map(lambda x, i=i: x[i], (batched[0].goals, batched[0].curriculum_state,
                                                 batched[0].rng, batched[1]))
        for a, b in zip(jax.tree.leaves((s_i.goals, s_i.curriculum_state, s_i.rng, m_i)),
                        jax.tree.leaves(got), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        assert int(s_i.curriculum_state.count) == 18
    assert not np.array_equal(alone[0][0].goals, alone[1][0].goals)


def test_goals_are_free_cells_of_the_u_maze(prog, states):
    """Initial goals and 12 proposals (replays and new goals both present) lie in the goal box
    and in the free cells (the independent wall-cell loop); the buffer holds distinct goals."""
    lo, hi = uniform.goal_box(prog)
    state = _observed(prog, states[1], (7, 8))
    propose = jax.jit(prog.propose)
    goals, shares = [np.asarray(states[1].goals)], []
    for _ in range(12):
        state, m = propose(state)
        goals.append(np.asarray(state.goals))
        shares.append(float(m["curriculum/replay_share"]))
    goals = np.concatenate(goals)
    assert np.all((goals >= lo) & (goals <= hi))
    assert _free_numpy(prog.env.layout, goals, uniform.FREE_MARGIN).all()
    assert 0 < np.mean(shares) < 1
    lv = state.curriculum_state.levels
    buf = np.asarray(lv.goal)[np.asarray(lv.valid)]
    assert len(buf) >= 6 and len(np.unique(buf, axis=0)) == len(buf)


# ---- behaviour -------------------------------------------------------------------------------
def _replay_run(rho, beta=0.15, rounds=300, K=4, B=10, seed=0):
    """A buffer of 10 goals whose episodes always score 0.1·slot (slot 9 best), replayed only
    (rate 1): (replays per slot [B], the longest gap in episodes between two plays of each
    slot [B])."""
    goal = jnp.stack([jnp.arange(B, dtype=jnp.float32), jnp.zeros((B,))], axis=1)
    true = jnp.arange(B, dtype=jnp.float32) / B
    levels = _buffer(goal, true, jnp.zeros((B,), jnp.int32), jnp.ones((B,), bool))
    count = jnp.asarray(0, jnp.int32)

    @jax.jit
    def one(levels, count, key):
        goals, _, slot = plr.draw_goals(key, levels, count, jnp.zeros((K, 2)), 1.0, beta, rho)
        levels, count = plr.record_levels(levels, count, goals, true[slot], jnp.ones((K,), bool))
        return levels, count, slot

    hits, last_seen, gap = np.zeros(B, int), np.zeros(B, int), np.zeros(B, int)
    for r, key in enumerate(jax.random.split(jax.random.PRNGKey(seed), rounds)):
        levels, count, slot = one(levels, count, key)
        for k, i in enumerate(np.asarray(slot)):
            hits[i] += 1
            gap[i] = max(gap[i], r * K + k - last_seen[i])
            last_seen[i] = r * K + k
    gap = np.maximum(gap, rounds * K - last_seen)
    return hits, gap


def test_high_scores_are_replayed_more_and_stale_ones_come_back():
    """The defaults (β = 0.15, ρ = 0.45): the best slot is replayed most, and every slot, the
    worst included, comes back within a bounded gap (the staleness term). A flatter β = 1:
    the replays fall with the score rank. ρ = 0, the score ranks alone: the bottom slots are
    never replayed."""
    hits, gap = _replay_run(0.45)
    assert hits[9] == hits.max() and hits[9] > 5 * hits[:9].mean(), hits
    assert hits.min() > 30 and gap.max() < 120, (hits, gap)
    flat, _ = _replay_run(0.45, beta=1.0, rounds=500)
    assert flat[9] > flat[8] > flat[7] > flat[:5].max(), flat
    hits0, gap0 = _replay_run(0.0)
    assert hits0[9] > 0.8 * hits0.sum() and hits0[:5].sum() == 0, hits0
    assert gap0[:5].min() == 1200


# ---- config ----------------------------------------------------------------------------------
@pytest.mark.parametrize("field,value", [("plr_buffer_size", 0), ("plr_replay_rate", 1.5),
                                         ("plr_replay_rate", -0.1), ("plr_beta", 0.0),
                                         ("plr_beta", -1.0), ("plr_rho", 2.0),
                                         ("plr_gae_lambda", -0.5), ("plr_gae_lambda", 1.1)])
def test_bad_plr_config_names_the_value(field, value):
    with pytest.raises(ValueError, match=f"{field}={value}"):
        dataclasses.replace(PLR_TINY, **{field: value})


def test_config_defaults_and_registry():
    cur = curricula.get("plr")
    assert cur.name == "plr" and cur.observes and cur.proposes and not cur.episode_noise
    assert not cur.learns_potential and not cur.learns_cnml and not cur.learns_values
    config = dataclasses.replace(TINY, curriculum="plr")
    assert (config.plr_buffer_size, config.plr_replay_rate, config.plr_beta, config.plr_rho,
            config.plr_gae_lambda) == (100, 0.55, 0.15, 0.45, 0.95)
    assert resolve(config).reward == "sparse"
