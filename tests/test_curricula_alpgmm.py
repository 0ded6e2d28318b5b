"""ALP-GMM (`outpace_jax.curricula.alpgmm`): the defaults against CURROT's maze setting, the
competence against an explicit sum of discounted sparse rewards, ALP against a naive
nearest-neighbour loop, EM against a float64 numpy EM loop, AIC against scipy's densities and a
hand count of the parameters, goals free on a maze, jit/vmap safety, and goals moving to where
competence changes."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

import envs_mjx
from outpace_jax import curricula
from outpace_jax.config import ENV_CONSTANTS
from outpace_jax.curricula import alpgmm, uniform
from outpace_jax.trainer import Program
from tests.test_curricula import _free_numpy
from tests.test_trainer import TINY

SMALL = dataclasses.replace(TINY, curriculum="alpgmm", alpgmm_fit_rate=40, alpgmm_bootstrap=40,
                            alpgmm_history=200)


def empty_state(H, G=2, M=4):
    mix = alpgmm.Mixture(weights=jnp.zeros((M,)), means=jnp.zeros((M, G + 1)),
                         covs=jnp.broadcast_to(jnp.eye(G + 1), (M, G + 1, G + 1)))
    z = jnp.zeros((), jnp.int32)
    return alpgmm.AlpGmmState(goal=jnp.zeros((H, G)), competence=jnp.zeros((H,)),
                              alp=jnp.zeros((H,)), valid=jnp.zeros((H,), bool), ptr=z, count=z,
                              fit_count=z, components=z, mixture=mix)


# ---- ALP and the ring ------------------------------------------------------------------------
def test_alp_matches_a_nearest_neighbour_loop():
    """Batches of 3, 5, 12, 1, 7 episodes into a ring of 8: every ALP equals a loop that adds
    the episodes one at a time to a list of the last 8 and searches it by brute force."""
    H = 8
    rng = np.random.default_rng(0)
    sizes = (3, 5, 12, 1, 7)
    goals = rng.uniform(-2, 10, (sum(sizes), 2)).astype(np.float32)
    comp = rng.uniform(size=sum(sizes)) > 0.5
    comp[:6] = [False] * 5 + [True]  # episode 5 would have ALP 1 if 5 predecessors sufficed
    hist, want = [], []
    for i in range(sum(sizes)):
        a = 0.0
        if i > alpgmm.ALP_MIN_HISTORY:  # i episodes precede episode i
            d = [np.sum((goals[i].astype(np.float64) - g) ** 2) for g, _ in hist]
            a = abs(float(comp[i]) - float(hist[int(np.argmin(d))][1]))
        want.append(a)
        hist = (hist + [(goals[i].astype(np.float64), comp[i])])[-H:]
    record = jax.jit(alpgmm.record_episodes)
    cs, got, start = empty_state(H), [], 0
    for n in sizes:
        cs, a = record(cs, jnp.asarray(goals[start:start + n]), jnp.asarray(comp[start:start + n]))
        got.append(np.asarray(a))
        start += n
    got = np.concatenate(got)
    np.testing.assert_allclose(got, want, atol=1e-7)
    assert 0 < np.sum(got) < len(got)  # both outcomes occur, so a wrong neighbour shows
    # the ring holds the last 8 episodes, episode i in slot i mod 8
    last = np.arange(sum(sizes) - H, sum(sizes))
    np.testing.assert_array_equal(np.asarray(cs.goal)[last % H], goals[last])
    np.testing.assert_array_equal(np.asarray(cs.competence)[last % H], comp[last])
    np.testing.assert_allclose(np.asarray(cs.alp)[last % H], np.asarray(want)[last])
    assert bool(cs.valid.all()) and int(cs.count) == sum(sizes) and int(cs.ptr) == sum(sizes) % H
    g, a, v = alpgmm.window(cs, 5)  # newest first
    np.testing.assert_array_equal(np.asarray(g), goals[::-1][:5])
    np.testing.assert_allclose(np.asarray(a), np.asarray(want)[::-1][:5])
    assert bool(v.all())
    with pytest.raises(ValueError, match="n=9"):
        alpgmm.window(cs, 9)


# ---- EM --------------------------------------------------------------------------------------
EPS32 = 10 * float(np.finfo(np.float32).eps)


def _em_numpy(x, means0, k, iters, tol, reg):
    """Float64 EM on the rows of x [N, D] with k components: nearest-mean labels, an M-step,
    then (E-step, M-step) until the mean log-likelihood changes by < tol; densities from the
    inverse and determinant of each covariance. Returns (weights, means, covs, total ll,
    iterations run)."""
    x = x.astype(np.float64)
    N, D = x.shape
    lab = np.argmin(((x[None] - means0[:k, None]) ** 2).sum(-1), axis=0)
    resp = np.zeros((k, N))
    resp[lab, np.arange(N)] = 1.0

    def m_step(resp):
        nk = resp.sum(1) + EPS32
        means = resp @ x / nk[:, None]
        covs = np.stack([(resp[j][:, None] * (x - means[j])).T @ (x - means[j]) / nk[j]
                         + reg * np.eye(D) for j in range(k)])
        return nk / nk.sum(), means, covs

    def log_joint(w, means, covs):
        out = np.zeros((k, N))
        for j in range(k):
            diff = x - means[j]
            maha = np.einsum("nd,de,ne->n", diff, np.linalg.inv(covs[j]), diff)
            out[j] = (np.log(w[j]) - 0.5 * (maha + np.log(np.linalg.det(covs[j]))
                                            + D * np.log(2 * np.pi)))
        return out

    w, means, covs = m_step(resp)
    prev, done = -np.inf, 0
    while done < iters:
        lp = log_joint(w, means, covs)
        lse = logsumexp(lp, axis=0)
        w, means, covs = m_step(np.exp(lp - lse[None]))
        done += 1
        if abs(lse.mean() - prev) < tol:
            break
        prev = lse.mean()
    return w, means, covs, logsumexp(log_joint(w, means, covs), axis=0).sum(), done


def _clusters(seed, centres, n, scale=0.03):
    rng = np.random.default_rng(seed)
    x = [c + rng.normal(size=(n, len(c))) @ (scale * rng.normal(size=(len(c), len(c))))
         for c in np.asarray(centres)]
    return np.concatenate(x).astype(np.float32)


def test_em_matches_a_float64_numpy_loop():
    """Three overlapping clusters (so EM runs many iterations), 20 masked-out points, 3 of 5
    slots active, from deliberately poor initial means: the mixture and its log-likelihood
    equal the float64 loop's, and the log-likelihood equals scipy's mixture density."""
    x = _clusters(1, [[0.3, 0.3, 0.2], [0.5, 0.4, 0.5], [0.4, 0.6, 0.3]], 80, scale=0.08)
    mask = np.ones(len(x), bool)
    mask[::12] = False
    means0 = np.array([[0.3, 0.3, 0.3], [0.35, 0.35, 0.35], [0.4, 0.4, 0.4], [9, 9, 9],
                       [-9, -9, -9]], np.float32)
    active = np.arange(5) < 3
    mix, ll = jax.jit(alpgmm.em)(x, mask, means0, active)
    w, m, c, want_ll, iters = _em_numpy(x[mask], means0, 3, alpgmm.EM_ITERS, alpgmm.EM_TOL,
                                        alpgmm.REG_COVAR)
    assert 10 < iters < alpgmm.EM_ITERS  # many steps, and it converged by the tolerance
    np.testing.assert_array_equal(np.asarray(mix.weights)[3:], 0.0)
    np.testing.assert_allclose(np.asarray(mix.weights)[:3], w, atol=2e-4)
    np.testing.assert_allclose(np.asarray(mix.means)[:3], m, atol=2e-4)
    np.testing.assert_allclose(np.asarray(mix.covs)[:3], c, atol=2e-5)
    np.testing.assert_allclose(float(ll), want_ll, rtol=1e-4)
    # the starting point is far from the answer: the loop did the work
    assert np.max(np.abs(m - means0[:3])) > 0.05
    mw, mm, mc = (np.asarray(a, np.float64) for a in (mix.weights, mix.means, mix.covs))
    dens = np.stack([np.log(mw[j]) + multivariate_normal(mm[j], mc[j]).logpdf(x[mask])
                     for j in range(3)])
    np.testing.assert_allclose(float(ll), logsumexp(dens, axis=0).sum(), rtol=1e-5)


@pytest.mark.parametrize("true_k,max_k,seeds", [(3, 6, (0, 1, 2, 3)), (5, 10, (1, 2))])
def test_aic_picks_the_true_number_of_components(true_k, max_k, seeds):
    """Well-separated clusters (125 points each, random full covariances): the lowest AIC is at
    the true k, and every candidate's AIC is −2·(scipy's log-likelihood of its mixture) + 2·a
    parameter count written out by hand."""
    corners = [[0.15, 0.15, 0.0], [0.85, 0.15, 1.0], [0.15, 0.85, 1.0], [0.85, 0.85, 0.0],
               [0.5, 0.5, 0.5]]
    fit = jax.jit(lambda k, x, m: alpgmm.fit_candidates(k, x, m, max_k))
    for seed in seeds:
        x = _clusters(seed, corners[:true_k], 125)
        mask = np.ones(len(x), bool)
        mixes, ks, scores = fit(jax.random.PRNGKey(seed), x, mask)
        np.testing.assert_array_equal(np.asarray(ks), np.arange(2, max_k + 1))
        for i, k in enumerate(range(2, max_k + 1)):
            w, m, c = (np.asarray(a[i], np.float64) for a in (mixes.weights, mixes.means,
                                                              mixes.covs))
            assert np.count_nonzero(w) == k
            dens = np.stack([np.log(w[j]) + multivariate_normal(m[j], c[j]).logpdf(x)
                             for j in range(k)])
            n_params = k * 6 + k * 3 + (k - 1)  # 3×3 symmetric covariances, means, weights
            want = -2 * logsumexp(dens, axis=0).sum() + 2 * n_params
            np.testing.assert_allclose(float(scores[i]), want, rtol=1e-4, atol=0.05)
        assert int(ks[np.argmin(np.asarray(scores))]) == true_k, (seed, np.asarray(scores))
        mix, k = alpgmm.lowest_aic(mixes, ks, scores)
        assert int(k) == true_k and np.count_nonzero(np.asarray(mix.weights)) == true_k
        # a failed fit (NaN score) never wins, even where it would sort first
        _, k_nan = alpgmm.lowest_aic(mixes, ks, scores.at[0].set(jnp.nan))
        assert int(k_nan) == true_k


# ---- goals -----------------------------------------------------------------------------------
def _one_component(mean, cov, M=4):
    """A mixture with one active slot over (goal, ALP): mean [3], cov [3, 3]."""
    w = np.zeros(M, np.float32)
    w[0] = 1.0
    means = np.zeros((M, 3), np.float32)
    means[0] = mean
    covs = np.tile(np.eye(3, dtype=np.float32), (M, 1, 1))
    covs[0] = cov
    return alpgmm.Mixture(weights=jnp.asarray(w), means=jnp.asarray(means),
                          covs=jnp.asarray(covs))


@pytest.mark.parametrize("env_name", ["PointUMaze", "AntUMaze"])
def test_mixture_goals_are_free(env_name):
    """A component straddling the U maze's inner wall: without the free test a share of its
    draws fall into the wall or out of the box; with it, every goal is free (the independent
    wall-cell loop) and most still come from the mixture."""
    env = envs_mjx.make(env_name)
    prog = types.SimpleNamespace(env=env, c=ENV_CONSTANTS[env_name])
    layout = env.layout
    lo, hi = uniform.goal_box(prog)
    off, width = alpgmm.goal_scale(lo, hi)
    centre = (np.array([4.0, 3.0]) - off) / width  # the wall block's lower edge, inside the U
    mix = _one_component(np.r_[centre, 0.5], np.diag([0.04, 0.04, 0.01]))
    n = 1000
    use = jnp.ones((n,), bool)
    draw = jax.jit(lambda k, f: alpgmm.sample_goals(k, mix, n, lo, hi, f, use),
                   static_argnums=1)
    raw, _ = draw(jax.random.PRNGKey(0), None)
    raw = np.asarray(raw)
    assert np.mean(~_free_numpy(layout, raw, uniform.FREE_MARGIN)) > 0.3
    goals, from_mix = draw(jax.random.PRNGKey(0), uniform.free_test(env))
    goals, from_mix = np.asarray(goals), np.asarray(from_mix)
    assert _free_numpy(layout, goals, uniform.FREE_MARGIN).all()
    assert np.all((goals >= lo) & (goals <= hi))
    assert from_mix.mean() > 0.95
    # a mixture goal is a draw of the component: near its centre, not a uniform goal
    near = np.linalg.norm(goals[from_mix] - np.array([4.0, 3.0]), axis=-1)
    assert np.median(near) < 4.0


@pytest.fixture(scope="module")
def base_state():
    prog = Program(SMALL)
    return jax.device_get(jax.jit(prog.init)(jax.random.PRNGKey(0), prog.default_hparams()))


SUCCESS_STEPS = 10  # an episode's transitions on its goal when it succeeds (10th step)


def _episodes(goal, success, prog, steps=None):
    """Episodes of goal [E, G] and success [E]; steps [E] defaults to SUCCESS_STEPS for a
    success and the whole episode, T, for a failure."""
    E = goal.shape[0]
    success = np.asarray(success)
    if steps is None:
        steps = np.where(success, SUCCESS_STEPS, prog.T)
    return curricula.Episodes(goal=jnp.asarray(goal), success=jnp.asarray(success),
                              obs=jnp.zeros((E, prog.T + 1, prog.O)),
                              ag=jnp.zeros((E, prog.T + 1, 2)),
                              slot=jnp.full((E,), 8, jnp.int32),
                              steps=jnp.asarray(steps, jnp.int32))


def _return_np(steps, success, gamma):
    """(1 − γ) Σ_t γ^t r_t over an episode's transitions on its goal, float64: r = −1 on each,
    except 0 on the last when the episode succeeds there."""
    r = -np.ones(int(steps))
    if success:
        r[-1] = 0.0
    return (1.0 - gamma) * float(np.sum(gamma ** np.arange(len(r)) * r))


def test_competence_is_the_discounted_sparse_return(base_state):
    """Through `observe`, each episode's stored competence equals the explicit discounted sum
    of its sparse rewards, scaled by 1 − γ; "success" gives 0/1."""
    prog = Program(SMALL)
    gamma = float(base_state.hp.gamma)
    steps = np.array([1, 7, 100, 100, 55, 3, 100, 20])
    success = np.array([True, True, False, False, True, True, False, True])
    goal = np.random.default_rng(4).uniform(0, 8, (8, 2)).astype(np.float32)
    state = _with_history(prog, base_state, goal, success, 0, steps=steps)
    want = [_return_np(n, ok, gamma) for n, ok in zip(steps, success, strict=True)]
    np.testing.assert_allclose(np.asarray(state.curriculum_state.competence)[:8], want,
                               rtol=1e-5, atol=1e-6)
    assert want[0] == 0.0 and min(want) == pytest.approx(-(1 - gamma ** 100))
    ep = _episodes(goal, success, prog, steps)
    np.testing.assert_array_equal(np.asarray(alpgmm.competence(ep, gamma, "success")),
                                  success.astype(np.float32))


def _with_history(prog, state, goal, success, seed, batch=20, steps=None):
    """state with a fresh ALP-GMM state that has observed the episodes goal [N, G],
    success [N] (and steps [N], `_episodes`' default when None) in batches."""
    cs, goals = prog.curriculum.init(prog, jax.random.PRNGKey(seed), jnp.asarray(state.goals))
    state = state.replace(curriculum_state=cs, goals=goals, rng=jax.random.PRNGKey(50 + seed))
    observe = jax.jit(lambda s, e: prog.curriculum.observe(prog, s, e))
    for i in range(0, goal.shape[0], batch):
        state = observe(state, _episodes(goal[i:i + batch], success[i:i + batch], prog,
                                         None if steps is None else steps[i:i + batch]))
    return state


def test_bootstrap_then_fit(base_state):
    """Before `alpgmm_bootstrap` episodes every goal is uniform and nothing is fitted; the first
    proposal after it fits, about 1 − random_fraction of the goals come from the mixture, and
    the next proposal (fewer than fit_rate new episodes) keeps that mixture."""
    cfg = dataclasses.replace(SMALL, num_goals=64, pool_trajectories=64)
    prog = Program(cfg)
    rng = np.random.default_rng(3)
    goal = np.asarray(uniform.sample_free(jax.random.PRNGKey(3), 80, *uniform.goal_box(prog),
                                          uniform.free_test(prog.env)))
    success = rng.uniform(size=80) > 0.5
    propose = jax.jit(prog.propose)
    early = _with_history(prog, base_state, goal[:39], success[:39], 0)
    new, m = propose(early)
    assert int(new.curriculum_state.components) == 0
    assert float(m["curriculum/mixture_share"]) == 0.0
    state = _with_history(prog, base_state, goal, success, 0)
    new, m = propose(state)
    cs = new.curriculum_state
    assert 2 <= int(cs.components) <= cfg.alpgmm_max_components
    assert int(cs.fit_count) == 80
    assert 0.65 < float(m["curriculum/mixture_share"]) < 0.95
    again, _ = propose(new)
    np.testing.assert_array_equal(np.asarray(again.curriculum_state.mixture.means),
                                  np.asarray(cs.mixture.means))
    assert not np.array_equal(np.asarray(again.goals), np.asarray(new.goals))


def test_observe_and_propose_vmap_equal_each_seed(base_state):
    """Two seeds with their own histories past the bootstrap: vmapped observe and propose
    (which fits) give what each seed gives alone."""
    prog = Program(SMALL)
    lo, hi = uniform.goal_box(prog)
    states, eps = [], []
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        goal = np.asarray(uniform.sample_free(jax.random.PRNGKey(seed), 60, lo, hi,
                                              uniform.free_test(prog.env)))
        goal_b = np.asarray(uniform.sample_free(jax.random.PRNGKey(9 + seed), 4, lo, hi,
                                                uniform.free_test(prog.env)))
        success = rng.uniform(size=60) < 0.5 + 0.05 * goal[:, 0]
        states.append(_with_history(prog, base_state, goal, success, seed))
        eps.append(_episodes(goal_b, rng.uniform(size=4) > 0.5, prog))
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731

    def step(s, e):
        return prog.propose(prog.curriculum.observe(prog, s, e))

    alone = [jax.device_get(jax.jit(step)(s, e)) for s, e in zip(states, eps, strict=True)]
    batched = jax.device_get(jax.jit(jax.vmap(step))(stack(states), stack(eps)))
    for i, (s_i, m_i) in enumerate(alone):
        assert int(s_i.curriculum_state.components) >= 2
        got = jax.tree.map(lambda x: x[i], (batched[0].goals, batched[0].curriculum_state,
                                            batched[0].rng, batched[1]))
        for a, b in zip(jax.tree.leaves((s_i.goals, s_i.curriculum_state, s_i.rng, m_i)),
                        jax.tree.leaves(got), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    assert not np.array_equal(alone[0][0].goals, alone[1][0].goals)


@pytest.mark.parametrize("jump", [True, False])
def test_goals_go_where_competence_changes(base_state, jump):
    """100 episodes near the start (A) and 100 in the far corner (B), interleaved; B always
    succeeds, in the same number of steps; A fails for the first half and, with `jump`,
    succeeds from then on. With the jump, A's episodes have ALP and B's none: most goals go to
    A, almost none to B. Without it no episode has ALP, the components are chosen uniformly,
    and B gets its share."""
    cfg = dataclasses.replace(SMALL, num_goals=64, pool_trajectories=64, alpgmm_fit_rate=100,
                              alpgmm_bootstrap=100, alpgmm_history=400)
    prog = Program(cfg)
    rng = np.random.default_rng(7)
    a = rng.uniform(-1.0, 1.0, (100, 2))
    b = rng.uniform(7.0, 9.0, (100, 2))
    goal = np.stack([a, b], axis=1).reshape(200, 2).astype(np.float32)  # A, B, A, B, …
    in_a = np.tile([True, False], 100)
    late = np.arange(200) >= 100
    success = ~in_a | (late & jump)
    state = _with_history(prog, base_state, goal, success, 0)
    alp = np.asarray(state.curriculum_state.alp)[:200]
    gamma = float(base_state.hp.gamma)
    gap = _return_np(SUCCESS_STEPS, True, gamma) - _return_np(prog.T, False, gamma)  # > 0
    assert (alp[in_a & late].mean() > 0.3 * gap) == jump and alp[~in_a].max() == 0.0
    propose = jax.jit(prog.propose)
    goals = []
    for _ in range(4):
        state, m = propose(state)
        goals.append(np.asarray(state.goals))
    goals = np.concatenate(goals)
    assert _free_numpy(prog.env.layout, goals, uniform.FREE_MARGIN).all()
    near_a = np.mean(np.all(np.abs(goals) <= 1.5, axis=-1))
    near_b = np.mean(np.all(np.abs(goals - 8.0) <= 1.5, axis=-1))
    if jump:
        assert near_a > 0.6 and near_b < 0.1, (near_a, near_b)
    else:
        assert near_b > 0.2, (near_a, near_b)


# ---- config ----------------------------------------------------------------------------------
@pytest.mark.parametrize("field,value", [("alpgmm_max_components", 1), ("alpgmm_fit_rate", 5),
                                         ("alpgmm_bootstrap", 3), ("alpgmm_history", 100),
                                         ("alpgmm_random_fraction", 1.5),
                                         ("alpgmm_random_fraction", -0.1)])
def test_bad_alpgmm_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"{field}={value}"):
        dataclasses.replace(TINY, **{field: value})


def test_config_defaults_and_registry():
    """CURROT's maze setting for SAC: AG_FIT_RATE 200 (and nb_random = fit_rate), AG_P_RAND 0.2,
    AG_MAX_SIZE 500; its teacher's potential_ks 2 … 10; competence the episode's return."""
    config = dataclasses.replace(TINY, curriculum="alpgmm")
    assert curricula.get("alpgmm").name == "alpgmm"
    assert (config.alpgmm_fit_rate, config.alpgmm_bootstrap, config.alpgmm_max_components,
            config.alpgmm_random_fraction, config.alpgmm_history,
            config.alpgmm_competence) == (200, 200, 10, 0.2, 500, "return")
    assert Program(config).config.reward == "sparse"
