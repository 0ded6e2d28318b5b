"""Replay: a transition FIFO (window = the last N transitions, whatever the episode cuts),
uniform sampling (chi-square), HER 'future' goals from later transitions of the same segment
(checked against a naive list-of-segments model), done flags, empty buffers, 80/20 mixing,
memory formula."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import binomtest, chi2, chisquare

from outpace_jax import replay

N, T, OB, G, A = 40, 8, 3, 2, 2
RADIUS = 0.5
RANGES = [(0, 8), (2, 5), (3, 3), (0, 1), (5, 8), (1, 7)]  # (3, 3): empty, never stored
IDS = [10, 11, 12, 13, 14, 15]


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


def _cells(ids, ranges):
    """The naive model: the stored (id, t) transitions in write order."""
    return [(i, t) for i, (a, b) in zip(ids, ranges, strict=True) for t in range(a, b)]


@pytest.fixture(scope="module")
def filled():
    buf = replay.init(N, OB, G, A)
    return jax.jit(replay.add_episodes)(buf, *map(jnp.asarray, _episodes(IDS, RANGES)))


@pytest.fixture(scope="module")
def big_sample(filled):
    f = jax.jit(replay.sample, static_argnums=2, static_argnames="success_radius")
    s = f(filled, jax.random.PRNGKey(0), 120_000, 0.8, success_radius=RADIUS)
    return jax.tree.map(np.asarray, s)


def test_transitions_are_stored_in_order(filled):
    cells = _cells(IDS, RANGES)
    n = len(cells)
    assert int(filled.size) == n and int(filled.ptr) == n
    got = [(int(i), int(t)) for i, t in np.asarray(filled.obs[:n, :2])]
    assert got == cells
    np.testing.assert_array_equal(np.asarray(filled.next_obs[:n, 1]), [t + 1 for _, t in cells])
    np.testing.assert_array_equal(np.asarray(filled.next_ag[:n]),
                                  np.asarray(filled.next_obs[:n, :2]))
    ends = {i: b for i, (_, b) in zip(IDS, RANGES, strict=True)}
    np.testing.assert_array_equal(np.asarray(filled.remaining[:n]),
                                  [ends[i] - 1 - t for i, t in cells])


def test_sample_fields_are_consistent(big_sample):
    s = big_sample
    np.testing.assert_array_equal(s.next_obs[:, 1], s.obs[:, 1] + 1)
    np.testing.assert_array_equal(s.next_obs[:, 0], s.obs[:, 0])
    np.testing.assert_array_equal(s.ag, s.obs[:, :2])
    np.testing.assert_array_equal(s.next_ag, s.next_obs[:, :2])
    np.testing.assert_array_equal(s.action, s.obs[:, :2])
    assert s.valid.all()


def test_sampling_is_uniform_over_stored_transitions(big_sample):
    s = big_sample
    cells = _cells(IDS, RANGES)
    index = {c: i for i, c in enumerate(cells)}
    keys = [(int(i), int(t)) for i, t in s.obs[:, :2]]
    assert all(k in index for k in keys), "sampled a transition outside its valid range"
    counts = np.bincount([index[k] for k in keys], minlength=len(cells))
    assert chisquare(counts).pvalue > 1e-3
    # and a non-uniform law would be caught: weight episodes equally instead
    per_ep = np.array([dict(zip(IDS, [b - a for a, b in RANGES], strict=True))[i]
                       for i, _ in cells], float)
    skewed = 1.0 / per_ep
    skewed = skewed / skewed.sum() * counts.sum()
    assert chisquare(counts, skewed).pvalue < 1e-6


def test_future_goals_come_from_later_transitions_of_the_segment(big_sample, filled):
    s = big_sample
    rel = s.relabelled
    assert binomtest(int(rel.sum()), rel.size, 0.8).pvalue > 1e-3
    ep_id, t = s.obs[:, 0], s.obs[:, 1].astype(int)
    np.testing.assert_array_equal(s.goal[rel, 0], ep_id[rel])  # same episode
    goal_t = s.goal[rel, 1].astype(int)  # the goal is ag[goal_t] of the same episode
    ends = dict(zip(IDS, [b for _, b in RANGES], strict=True))
    end = np.array([ends[int(i)] for i in ep_id[rel]])
    last = t[rel] + 1 == end
    # a segment's last transition relabels with its own next_ag; the others with a strictly
    # later transition's next_ag: goal_t ∈ {t+2, …, end}
    np.testing.assert_array_equal(goal_t[last], t[rel][last] + 1)
    assert (goal_t[~last] >= t[rel][~last] + 2).all() and (goal_t[~last] <= end[~last]).all()
    # uniform over those: pooled chi-square over (episode, t) groups
    stat, dof = 0.0, 0
    for key in set(zip(ep_id[rel][~last].tolist(), t[rel][~last].tolist(), strict=True)):
        m = (ep_id[rel][~last] == key[0]) & (t[rel][~last] == key[1])
        k = ends[int(key[0])] - key[1] - 1
        if k < 2:
            continue
        obs_counts = np.bincount(goal_t[~last][m] - key[1] - 2, minlength=k)
        exp = m.sum() / k
        stat += float(((obs_counts - exp) ** 2 / exp).sum())
        dof += k - 1
    assert dof > 10 and chi2.sf(stat, dof) > 1e-3
    # non-relabelled rows keep the stored goal
    nr = ~rel
    np.testing.assert_array_equal(s.goal[nr], np.asarray(filled.goal)[s.index[nr]])
    np.testing.assert_array_equal(s.ahead[nr], 0)


def test_done_flags_match_success_radius(big_sample):
    s = big_sample
    want = (np.linalg.norm(s.next_ag - s.goal, axis=-1) <= RADIUS).astype(np.float32)
    np.testing.assert_array_equal(s.success, want)
    np.testing.assert_array_equal(s.done, want)
    # both kinds of success occur: relabelled with the own next_ag, and stored near goals
    assert s.success[s.relabelled].mean() > 0.05
    assert s.success[~s.relabelled].sum() > 0 and s.success[~s.relabelled].mean() < 1
    rel_hit = s.success[s.relabelled] == 1
    np.testing.assert_array_equal(rel_hit, s.ahead[s.relabelled] == 0)


def test_fifo_keeps_the_last_n_transitions():
    """Short and long segments alike: the window is the last N transitions (naive model),
    partially overwritten segments included, and their relabelled goals stay inside them."""
    add = jax.jit(replay.add_episodes)
    buf = replay.init(N, OB, G, A)
    model = []
    rng = np.random.default_rng(0)
    for call in range(12):
        e = 3
        ids = [100 + 3 * call + k for k in range(e)]
        ranges = []
        for _ in range(e):
            a = int(rng.integers(0, T))
            ranges.append((a, int(rng.integers(a, T + 1))))
        buf = add(buf, *map(jnp.asarray, _episodes(ids, ranges)))
        model += _cells(ids, ranges)
    window = model[-N:]
    assert int(buf.size) == N
    order = (int(buf.ptr) + np.arange(N)) % N  # oldest first
    got = [(int(i), int(t)) for i, t in np.asarray(buf.obs)[order, :2]]
    assert got == window
    s = jax.tree.map(np.asarray, replay.sample(buf, jax.random.PRNGKey(4), 20_000, 1.0,
                                               success_radius=RADIUS))
    stored = set(window)
    for (i, t), gt in zip(s.obs[:, :2].astype(int).tolist(),
                          s.goal[:, 1].astype(int).tolist(), strict=True):
        assert (i, t) in stored and (i, gt - 1) in stored  # goal = next_ag of a stored one
    # more than N in one call: the newest N of the call
    big = replay.add_episodes(replay.init(10, OB, G, A),
                              *map(jnp.asarray, _episodes([1, 2], [(0, 8), (0, 8)])))
    got = sorted((int(i), int(t)) for i, t in np.asarray(big.obs[:, :2]))
    assert got == _cells([1, 2], [(0, 8), (0, 8)])[-10:]
    with pytest.raises(ValueError, match="obs shape"):
        ep = _episodes([1], [(0, 8)])
        replay.add_episodes(buf, jnp.zeros((1, T, OB)), *map(jnp.asarray, ep[1:]))


def test_empty_buffer_samples_zeros_not_nan():
    buf = replay.init(4, OB, G, A)
    s = replay.sample(buf, jax.random.PRNGKey(1), 32, success_radius=RADIUS)
    for leaf in jax.tree.leaves(s):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    assert not np.asarray(s.valid).any()
    # episodes whose ranges are all empty add nothing
    buf = replay.add_episodes(buf, *map(jnp.asarray, _episodes([1, 2], [(4, 4), (0, 0)])))
    s = replay.sample(buf, jax.random.PRNGKey(1), 32, success_radius=RADIUS)
    assert not np.asarray(s.valid).any()
    assert int(replay.num_transitions(buf)) == 0


def test_sample_mixed(filled):
    f = jax.jit(replay.sample_mixed, static_argnums=(3, 4), static_argnames="success_radius")
    buf_b = replay.add_episodes(replay.init(30, OB, G, A),
                                *map(jnp.asarray, _episodes([90, 91], [(0, 8), (4, 8)])))
    s = f(filled, buf_b, jax.random.PRNGKey(2), 50, 0.2, success_radius=RADIUS)
    from_b = np.asarray(s.obs[:, 0]) >= 90
    assert from_b.sum() == 10 and from_b[40:].all()
    assert np.asarray(s.valid).all()
    # b holds 12 transitions, fewer than a 100-row share of 500: all rows come from a
    s = f(filled, buf_b, jax.random.PRNGKey(2), 500, 0.2, success_radius=RADIUS)
    assert (np.asarray(s.obs[:, 0]) < 90).all() and np.asarray(s.valid).all()


def test_first_success():
    obs, ag, goal, action, _, _ = _episodes([10, 11], RANGES[:2])
    k = np.asarray(replay.first_success(jnp.asarray(ag), jnp.asarray(goal), RADIUS))
    np.testing.assert_array_equal(k, [T, 0])  # id 10: never; id 11: at t = 0


def test_memory_formula_matches_allocation():
    buf = replay.init(7, 4, 3, 2)
    got = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(buf))
    assert got == replay.nbytes(7, 4, 3, 2)
    # the reference 3M-transition point-maze main buffer: 3M · 84 bytes
    assert replay.nbytes(3_000_000, 6, 2, 2) == 252_000_008


def test_sample_achieved(filled):
    ag = np.asarray(replay.sample_achieved(filled, jax.random.PRNGKey(3), 4000))
    cells = _cells(IDS, RANGES)
    got = {(int(i), int(t)) for i, t in ag}
    assert got == set(cells)
