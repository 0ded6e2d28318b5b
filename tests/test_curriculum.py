"""Curriculum pieces against independent references (numpy loops, scipy's assignment)."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.optimize import linear_sum_assignment

from outpace_jax import curriculum


def test_outcome_examples_laws():
    g = jnp.array([0.0, 8.0])
    u = curriculum.outcome_examples(jax.random.PRNGKey(0), g, 4000, 0.5, "uniform")
    n = curriculum.outcome_examples(jax.random.PRNGKey(0), g, 4000, 0.5, "normal")
    assert u.shape == n.shape == (4000, 2)
    du, dn = np.asarray(u - g[None], np.float64), np.asarray(n - g[None], np.float64)
    for i in range(2):  # the laws themselves, per coordinate (KS), not only their range
        assert stats.kstest(du[:, i], stats.uniform(-0.5, 1.0).cdf).pvalue > 1e-3
        assert stats.kstest(dn[:, i], stats.norm(0.0, 0.5).cdf).pvalue > 1e-3
        # the test has the power to tell them apart (and a wrong scale)
        assert stats.kstest(du[:, i], stats.norm(0.0, du[:, i].std()).cdf).pvalue < 1e-6
        assert stats.kstest(du[:, i], stats.uniform(-0.4, 0.8).cdf).pvalue < 1e-6
    with pytest.raises(ValueError, match="laplace"):
        curriculum.outcome_examples(jax.random.PRNGKey(0), g, 4, 0.5, "laplace")


def test_pool_keeps_only_moved_and_newest():
    pool = curriculum.pool_init(3, 4, 2)
    rng = np.random.default_rng(0)
    expected = []  # naive ring of the trajectories that moved
    for _ in range(4):
        ag = rng.normal(size=(5, 5, 2)).astype(np.float32)
        ag[::2, -1] = ag[::2, 0]  # every other trajectory did not move
        pool = curriculum.pool_add(pool, jnp.asarray(ag), 0.2)
        for e in range(5):
            if np.linalg.norm(ag[e, -1] - ag[e, 0]) > 0.2:
                expected.append(ag[e])
    assert bool(jnp.all(pool.valid))
    got = {tuple(np.asarray(t).ravel().round(5)) for t in pool.ag}
    want = {tuple(t.ravel().round(5)) for t in expected[-3:]}
    assert got == want


def test_candidate_indices():
    assert curriculum.candidate_indices(100, 4) == (*range(50, 99, 4), 100)
    assert curriculum.candidate_indices(10, 4) == (5, 9, 10)


def test_goal_costs_paper_formula():
    p = jnp.array([0.1, 0.5, 0.9])
    v = jnp.array([1.0, 2.0, 3.0])
    pg = jnp.array([0.8, 0.2])
    c = curriculum.goal_costs(p, v, pg, jnp.float32(0.5), cost="outpace", form="paper",
                              f_scale=1.0)
    ref = np.array([[-(y * np.log(q) + (1 - y) * np.log(1 - q)) - 0.5 * vv
                     for q, vv in zip(np.asarray(p), np.asarray(v), strict=True)]
                    for y in np.asarray(pg)])
    np.testing.assert_allclose(np.asarray(c), ref, rtol=1e-5)
    only_f = curriculum.goal_costs(p, v, pg, jnp.float32(0.5), cost="only_f", form="paper",
                                   f_scale=1.0)
    np.testing.assert_allclose(np.asarray(only_f), np.broadcast_to(-0.5 * np.asarray(v), (2, 3)))
    off = curriculum.goal_costs(p, v, pg, jnp.float32(0.5), cost="outpace", form="official",
                                f_scale=2.0)
    # official: −log p − L·f_scale·v̂ with v̂ = min-max to [−1, 1]; no dependence on the goal
    ref_off = -np.log(np.asarray(p)) - 1.0 * np.array([-1.0, 0.0, 1.0])
    np.testing.assert_allclose(np.asarray(off), np.broadcast_to(ref_off, (2, 3)), rtol=1e-5)
    # Eq. 10 per state with guidance c; with c = 4 it equals −log(2p) for p ≥ 0.5 (paper A.2)
    for c in (4.0, 1.0):
        obj = curriculum.goal_costs(p, v, pg, jnp.float32(0.5), cost="outpace",
                                    form="objective", f_scale=1.0, c=jnp.float32(c))
        pp = np.asarray(p, np.float64)
        eta = 1 - np.abs(1 - 2 * pp) + c * np.where(pp >= 0.5, pp - 0.5, 0.0)
        ref_obj = -np.log(eta) - 0.5 * np.asarray(v)
        np.testing.assert_allclose(np.asarray(obj), np.broadcast_to(ref_obj, (2, 3)), rtol=1e-5)


def test_goal_costs_cap_the_v_term_at_each_goal():
    """cost_v_cap: edge (g+_k, s_n) gets min(v(s_n), v(g+_k)) in place of v(s_n); official
    scales both with the candidates' min-max. Naive per-edge loop as the reference."""
    p = jnp.array([0.3, 0.99, 0.98, 0.97])
    v = jnp.array([1.0, 2.0, 4.0, 5.0])
    pg = jnp.array([0.99, 0.6])
    vg = jnp.array([3.0, 1.5])
    L = 0.5
    paper = np.asarray(curriculum.goal_costs(p, v, pg, jnp.float32(L), cost="outpace",
                                             form="paper", f_scale=1.0, v_goals=vg))
    off = np.asarray(curriculum.goal_costs(p, v, pg, jnp.float32(L), cost="outpace",
                                           form="official", f_scale=2.0, v_goals=vg))
    scale = lambda x: 2 * (x - 1.0) / 4.0 - 1  # noqa: E731  (v's min 1, max 5)
    for k, (y, gv) in enumerate(zip(np.asarray(pg, np.float64), np.asarray(vg), strict=True)):
        for n, (q, sv) in enumerate(zip(np.asarray(p, np.float64), np.asarray(v), strict=True)):
            ce = -(y * np.log(q) + (1 - y) * np.log(1 - q))
            np.testing.assert_allclose(paper[k, n], ce - L * min(sv, gv), rtol=1e-5)
            np.testing.assert_allclose(off[k, n], -np.log(q) - L * 2.0 * min(scale(sv), scale(gv)),
                                       rtol=1e-5, atol=1e-6)
    # Without the cap the corner state (v = 5) wins goal 0 on the f term alone; with it, the
    # state of highest p among those at least as far as the goal does.
    uncapped = np.asarray(curriculum.goal_costs(p, v, pg, jnp.float32(L), cost="outpace",
                                                form="paper", f_scale=1.0))
    assert uncapped[0].argmin() == 3 and paper[0].argmin() == 2


def test_propose_goals_matches_bruteforce():
    rng = np.random.default_rng(1)
    K, P, S = 3, 5, 4
    cost = rng.normal(size=(K, P, S)).astype(np.float32)
    states = rng.normal(size=(P, S, 2)).astype(np.float32)
    valid = np.array([True, True, False, True, True])
    goals, total = curriculum.propose_goals(jnp.asarray(cost), jnp.asarray(states),
                                            jnp.asarray(valid), "hungarian")
    best = None
    for perm in itertools.permutations(np.flatnonzero(valid), K):
        t = sum(cost[k, p].min() for k, p in enumerate(perm))
        if best is None or t < best[0]:
            best = (t, perm)
    np.testing.assert_allclose(float(total), best[0], rtol=1e-5)
    want = np.stack([states[p, cost[k, p].argmin()] for k, p in enumerate(best[1])])
    np.testing.assert_allclose(np.asarray(goals), want)
    traj, step, total2 = curriculum.match_states(jnp.asarray(cost), jnp.asarray(valid),
                                                 "hungarian")
    np.testing.assert_array_equal(np.asarray(traj), best[1])
    np.testing.assert_array_equal(np.asarray(step), [cost[k, p].argmin()
                                                     for k, p in enumerate(best[1])])
    assert float(total2) == float(total)
    # scipy on the trajectory-level matrix agrees
    traj = np.where(valid[None], cost.min(-1), 1e6)
    r, c = linear_sum_assignment(traj)
    np.testing.assert_allclose(traj[r, c].sum(), best[0], rtol=1e-5)


def test_episode_goals_redraws_satisfied_and_clips():
    goals = jnp.zeros((1, 2))
    low, high = jnp.array([-2.0, -2.0]), jnp.array([10.0, 10.0])
    start = jnp.zeros((256, 2))
    g = curriculum.episode_goals(jax.random.PRNGKey(3), goals, 256, jnp.float32(0.5), low, high,
                                 start, 0.5, tries=10)
    # P(|N(0, .5²)|² ≤ .25) = 1 − e^{−1/2} ≈ 0.39 per draw: after 11 draws ≈ 3e-5 remain
    assert float(jnp.mean(jnp.linalg.norm(g, axis=-1) <= 0.5)) < 0.01
    assert bool(jnp.all((g >= low[None]) & (g <= high[None])))
    # A curriculum goal near the upper bound: the clip must trigger (P(N(0, .5²) > .2) ≈ 0.34
    # per coordinate) and put those draws exactly on the bound, the rest untouched below it.
    near = jnp.array([[9.8, 9.8]])
    g = np.asarray(curriculum.episode_goals(jax.random.PRNGKey(4), near, 2000, jnp.float32(0.5),
                                            low, high, start[:1].repeat(2000, 0), 0.5))
    at_bound = g == 10.0
    assert 0.28 < at_bound.mean() < 0.40 and np.all(g <= 10.0)
    # below the bound, the draws are 9.8 + N(0, .5²) truncated at 10 (KS on the conditional law)
    tail = stats.norm(9.8, 0.5)
    below = g[~at_bound]
    assert stats.kstest(below, lambda x: tail.cdf(x) / tail.cdf(10.0)).pvalue > 1e-3


def test_episode_goals_per_coordinate_noise_and_push_table_clip():
    """A push goal stays on the table (reference): no z-noise, z clipped to [0.0147, 0.0148];
    x and y get N(0, 0.05²)."""
    from outpace_jax.config import ENV_CONSTANTS

    c = ENV_CONSTANTS["SawyerPegPush"]
    goals = jnp.array([[0.1, 0.6, 0.3]])  # z above the table: clipped back onto it
    noise = jnp.float32(c.goal_noise) * jnp.asarray(c.noise_axes, jnp.float32)
    low, high = (jnp.asarray(b, jnp.float32) for b in c.goal_clip)
    g = np.asarray(curriculum.episode_goals(jax.random.PRNGKey(5), goals, 4000, noise, low,
                                            high, jnp.full((4000, 3), 9.0), 0.05))
    assert np.all((g[:, 2] >= 0.0147 - 1e-7) & (g[:, 2] <= 0.0148 + 1e-7))
    for axis in (0, 1):
        assert stats.kstest((g[:, axis] - goals[0, axis]) / 0.05, "norm").pvalue > 1e-3
    pick = ENV_CONSTANTS["SawyerPegPickPlace"]
    assert pick.goal_clip[0] == (-np.inf,) * 3 and not pick.noise_axes


def test_explore_goals_threshold_and_softmax():
    ag = jnp.zeros((2000, 1))
    low, high = jnp.array([-10.0]), jnp.array([10.0])

    def p_fn(q):  # p rises with x: candidates with x ≥ 1 reach 0.4 and must be chosen
        return jnp.clip(q[:, 0] / 2.5, 0.0, 1.0)

    g = curriculum.explore_goals(jax.random.PRNGKey(0), ag, p_fn, 2.5, 10, low, high,
                                 jnp.asarray(True))
    p = np.asarray(p_fn(g))
    # a row has no candidate ≥ 0.4 with probability 0.7^10 ≈ 0.03; there the threshold drops
    assert np.mean(p >= 0.4) > 0.93
    g_uniform = curriculum.explore_goals(jax.random.PRNGKey(0), ag, p_fn, 2.5, 10, low, high,
                                         jnp.asarray(False))
    assert stats.kstest(np.asarray(g_uniform[:, 0], np.float64),
                        stats.uniform(-2.5, 5.0).cdf).pvalue > 1e-3
    # ag next to the upper bound: U(±2.5) around 9 is clipped at 10 with probability 0.3
    g_clip = np.asarray(curriculum.explore_goals(jax.random.PRNGKey(1), ag + 9.0, p_fn, 2.5, 10,
                                                 low, high, jnp.asarray(False)))[:, 0]
    at_bound = g_clip == 10.0
    assert 0.26 < at_bound.mean() < 0.34 and np.all(g_clip <= 10.0)
    assert stats.kstest(g_clip[~at_bound], stats.uniform(6.5, 3.5).cdf).pvalue > 1e-3
    # a per-coordinate radius of 0 keeps that coordinate (the push's z)
    ag2 = jnp.zeros((500, 2))
    g2 = curriculum.explore_goals(jax.random.PRNGKey(1), ag2, lambda q: q[:, 0] * 0 + 0.5,
                                  jnp.array([0.1, 0.0]), 10, jnp.array([-1.0, -1.0]),
                                  jnp.array([1.0, 1.0]), jnp.asarray(False))
    assert float(jnp.max(jnp.abs(g2[:, 1]))) == 0.0 and float(jnp.max(jnp.abs(g2[:, 0]))) > 0.09
