"""Replay: uniform sampling (chi-square), HER 'future' goals from the same episode, done flags,
ring overwrite, empty buffers, 80/20 mixing, memory formula."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import binomtest, chi2, chisquare

from outpace_jax import replay

C, T, OB, G, A = 6, 8, 3, 2, 2
RADIUS = 0.5
RANGES = [(0, 8), (2, 5), (3, 3), (0, 1), (5, 8), (1, 7)]  # (3, 3): empty, never sampled


def _episodes(ids, ranges):
    """Values encode (episode id, t): ag[t] = (id, t), obs[t] = (id, t, 0), action[t] = (id, t).
    Original goals sit far away except for even t of odd ids, where goal[t] = ag[t+1] + 0.3
    (inside the success radius)."""
    ids = np.asarray(ids, np.float32)
    e = len(ids)
    tt = np.arange(T + 1, dtype=np.float32)
    ag = np.stack([np.broadcast_to(ids[:, None], (e, T + 1)),
                   np.broadcast_to(tt[None], (e, T + 1))], -1)
    obs = np.concatenate([ag, np.zeros((e, T + 1, 1), np.float32)], -1)
    action = ag[:, :T].copy()
    goal = np.stack([-ids[:, None] - 50 + 0 * tt[None, :T], -tt[None, :T] - 50 + 0 * ids[:, None]],
                    -1)
    near = (ids[:, None] % 2 == 1) & (np.arange(T)[None] % 2 == 0)
    goal = np.where(near[..., None], ag[:, 1:] + np.float32(0.3), goal).astype(np.float32)
    start = np.array([r[0] for r in ranges], np.int32)
    end = np.array([r[1] for r in ranges], np.int32)
    return obs, ag, goal, action, start, end


@pytest.fixture(scope="module")
def filled():
    buf = replay.init(C, T, OB, G, A)
    ids = [10, 11, 12, 13, 14, 15]
    buf = jax.jit(replay.add_episodes)(buf, *map(jnp.asarray, _episodes(ids, RANGES)))
    return buf, ids


@pytest.fixture(scope="module")
def big_sample(filled):
    buf, _ = filled
    f = jax.jit(replay.sample, static_argnums=2, static_argnames="success_radius")
    s = f(buf, jax.random.PRNGKey(0), 120_000, 0.8, success_radius=RADIUS)
    return jax.tree.map(np.asarray, s)


def test_sample_fields_are_consistent(big_sample, filled):
    s = big_sample
    _, ids = filled
    ep_id = s.obs[:, 0]
    t = s.obs[:, 1].astype(int)
    np.testing.assert_array_equal(ep_id, np.asarray(ids)[s.episode])
    np.testing.assert_array_equal(t, s.t)
    np.testing.assert_array_equal(s.next_obs[:, 1], t + 1)
    np.testing.assert_array_equal(s.ag, s.obs[:, :2])
    np.testing.assert_array_equal(s.next_ag, s.next_obs[:, :2])
    np.testing.assert_array_equal(s.action, s.obs[:, :2])
    assert s.valid.all()


def test_sampling_is_uniform_over_valid_transitions(big_sample):
    s = big_sample
    cells = [(e, t) for e, (a, b) in enumerate(RANGES) for t in range(a, b)]
    index = {c: i for i, c in enumerate(cells)}
    keys = list(zip(s.episode.tolist(), s.t.tolist(), strict=True))
    assert all(k in index for k in keys), "sampled a transition outside its valid range"
    counts = np.bincount([index[k] for k in keys], minlength=len(cells))
    assert chisquare(counts).pvalue > 1e-3
    # and a non-uniform law would be caught: weight episodes equally instead
    per_ep = np.array([RANGES[e][1] - RANGES[e][0] for e, _ in cells], float)
    skewed = 1.0 / per_ep
    skewed = skewed / skewed.sum() * counts.sum()
    assert chisquare(counts, skewed).pvalue < 1e-6


def test_future_goals_come_from_same_episode_future(big_sample, filled):
    s = big_sample
    rel = s.relabelled
    assert binomtest(int(rel.sum()), rel.size, 0.8).pvalue > 1e-3
    ep_id, t = s.obs[:, 0], s.t
    np.testing.assert_array_equal(s.goal[rel, 0], ep_id[rel])  # same episode
    gt = s.goal[rel, 1].astype(int)
    np.testing.assert_array_equal(gt, s.goal_t[rel])
    ends = np.array([r[1] for r in RANGES])[s.episode[rel]]
    assert (gt > t[rel]).all() and (gt <= ends).all()
    # t' uniform on {t+1, …, end}: pooled chi-square over (episode, t) groups
    stat, dof = 0.0, 0
    for key in set(zip(s.episode[rel].tolist(), t[rel].tolist(), strict=True)):
        m = (s.episode[rel] == key[0]) & (t[rel] == key[1])
        k = RANGES[key[0]][1] - key[1]
        if k < 2:
            continue
        obs_counts = np.bincount(gt[m] - key[1] - 1, minlength=k)
        exp = m.sum() / k
        stat += float(((obs_counts - exp) ** 2 / exp).sum())
        dof += k - 1
    assert chi2.sf(stat, dof) > 1e-3
    # non-relabelled rows keep the stored goal
    nr = ~rel
    stored = np.asarray(filled[0].goal)[s.episode[nr], t[nr]]
    np.testing.assert_array_equal(s.goal[nr], stored)
    np.testing.assert_array_equal(s.goal_t[nr], t[nr])


def test_done_flags_match_success_radius(big_sample):
    s = big_sample
    want = (np.linalg.norm(s.next_ag - s.goal, axis=-1) <= RADIUS).astype(np.float32)
    np.testing.assert_array_equal(s.success, want)
    np.testing.assert_array_equal(s.done, want)
    # both kinds of success occur: relabelled at t' = t+1, and stored near goals
    assert s.success[s.relabelled].mean() > 0.1
    assert s.success[~s.relabelled].sum() > 0 and s.success[~s.relabelled].mean() < 1
    rel_hit = s.success[s.relabelled] == 1
    np.testing.assert_array_equal(rel_hit, s.goal_t[s.relabelled] == s.t[s.relabelled] + 1)


def test_ring_overwrites_oldest(filled):
    buf, _ = filled
    add = jax.jit(replay.add_episodes)
    buf = add(buf, *map(jnp.asarray, _episodes([20, 21, 22, 23], [(0, 8)] * 4)))
    assert int(buf.size) == C and int(buf.ptr) == 4
    np.testing.assert_array_equal(np.asarray(buf.ag[:, 0, 0]), [20, 21, 22, 23, 14, 15])
    np.testing.assert_array_equal(np.asarray(buf.end), [8, 8, 8, 8, 8, 7])
    with pytest.raises(ValueError, match="exceed capacity"):
        replay.add_episodes(buf, *map(jnp.asarray, _episodes(list(range(C + 1)),
                                                             [(0, 8)] * (C + 1))))
    with pytest.raises(ValueError, match="obs shape"):
        ep = _episodes([1], [(0, 8)])
        replay.add_episodes(buf, jnp.zeros((1, T, OB)), *map(jnp.asarray, ep[1:]))


def test_empty_buffer_samples_zeros_not_nan():
    buf = replay.init(4, T, OB, G, A)
    s = replay.sample(buf, jax.random.PRNGKey(1), 32, success_radius=RADIUS)
    for leaf in jax.tree.leaves(s):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    assert not np.asarray(s.valid).any()
    # a buffer whose episodes all have empty ranges counts as empty too
    buf = replay.add_episodes(buf, *map(jnp.asarray, _episodes([1, 2], [(4, 4), (0, 0)])))
    s = replay.sample(buf, jax.random.PRNGKey(1), 32, success_radius=RADIUS)
    assert not np.asarray(s.valid).any()
    assert int(replay.num_transitions(buf)) == 0


def test_sample_mixed(filled):
    buf_a, _ = filled
    buf_b = replay.add_episodes(replay.init(3, T, OB, G, A),
                                *map(jnp.asarray, _episodes([90, 91], [(0, 8), (4, 8)])))
    f = jax.jit(replay.sample_mixed, static_argnums=(3, 4), static_argnames="success_radius")
    s = f(buf_a, buf_b, jax.random.PRNGKey(2), 500, 0.2, success_radius=RADIUS)
    from_b = np.asarray(s.obs[:, 0]) >= 90
    assert from_b.sum() == 100 and from_b[400:].all()
    assert np.asarray(s.valid).all()
    empty_b = replay.init(3, T, OB, G, A)
    s = f(buf_a, empty_b, jax.random.PRNGKey(2), 500, 0.2, success_radius=RADIUS)
    assert (np.asarray(s.obs[:, 0]) < 90).all() and np.asarray(s.valid).all()


def test_first_success():
    obs, ag, goal, action, _, _ = _episodes([10, 11], RANGES[:2])
    k = np.asarray(replay.first_success(jnp.asarray(ag), jnp.asarray(goal), RADIUS))
    np.testing.assert_array_equal(k, [T, 0])  # id 10: never; id 11: at t = 0


def test_memory_formula_matches_allocation():
    buf = replay.init(7, 5, 4, 3, 2)
    got = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(buf))
    assert got == replay.nbytes(7, 5, 4, 3, 2)
    # the reference 3M-transition point-maze main buffer
    assert replay.nbytes(30_000, 100, 6, 2, 2) == 145_200_008


def test_sample_achieved(filled):
    buf, _ = filled
    ag = np.asarray(replay.sample_achieved(buf, jax.random.PRNGKey(3), 4000))
    ids, t = ag[:, 0].astype(int) - 10, ag[:, 1].astype(int)
    for e, tt in zip(ids.tolist(), t.tolist(), strict=True):
        assert RANGES[e][0] <= tt < RANGES[e][1]
    assert len(set(zip(ids.tolist(), t.tolist(), strict=True))) == sum(b - a for a, b in RANGES)
