"""meta-NML: fast == naive == float64 numpy loop, MAML meta-gradient vs finite differences,
the Fig. 2 behaviour on a 2-D toy, curriculum quantities, shapes / jit / vmap / errors."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from outpace_jax import cnml

# --------------------------------------------------------------------------------------------
# independent float64 numpy reference (manual backprop, plain Python loop over queries)


def np_params(params):
    return [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in params]


def np_forward(params, x):
    hs, zs = [x], []
    h = x
    for i, (w, b) in enumerate(params):
        z = h @ w + b
        zs.append(z)
        h = np.maximum(z, 0.0) if i < len(params) - 1 else z
        if i < len(params) - 1:
            hs.append(h)
    return hs, zs


def np_log_softmax(z):
    z = z - z.max(-1, keepdims=True)
    return z - np.log(np.exp(z).sum(-1, keepdims=True))


def np_wce(params, x, y, w):
    _, zs = np_forward(params, x)
    ce = -np_log_softmax(zs[-1])[np.arange(len(y)), y]
    return float((w * ce).sum() / w.sum())


def np_wce_grad(params, x, y, w):
    hs, zs = np_forward(params, x)
    p = np.exp(np_log_softmax(zs[-1]))
    dz = (w / w.sum())[:, None] * (p - np.eye(2)[y])
    grads = [None] * len(params)
    for i in range(len(params) - 1, -1, -1):
        grads[i] = (hs[i].T @ dz, dz.sum(0))
        if i > 0:
            dz = (dz @ params[i][0].T) * (zs[i - 1] > 0)
    return grads


def np_sgd(params, grads, lr):
    return [(w - lr * gw, b - lr * gb) for (w, b), (gw, gb) in zip(params, grads, strict=True)]


def np_predict_loop(params, queries, cx, cy, idx, cfg):
    s = cfg.input_scale
    out = []
    for qi in range(queries.shape[0]):
        q = queries[qi] * s
        logp = []
        for c in (0, 1):
            ii = idx[qi, c]  # each label has its own context points
            xc = cx[ii] * s
            wc = np.exp(-cfg.dist_scale * np.linalg.norm(xc - q[None, :], axis=1))
            x = np.concatenate([q[None], xc])
            y = np.concatenate([[c], cy[ii]]).astype(int)
            w = np.concatenate([[cfg.query_weight], wc])
            adapted = np_sgd(params, np_wce_grad(params, x, y, w), cfg.inner_lr)
            logp.append(np_log_softmax(np_forward(adapted, q[None])[1][-1])[0, c])
        out.append(1.0 / (1.0 + np.exp(logp[0] - logp[1])))
    return np.array(out)


# --------------------------------------------------------------------------------------------
# predict: fast == naive == loop


def _problem(seed, hidden, n_pool=80, n_q=23, dim=2):
    rng = np.random.default_rng(seed)
    params = cnml.init_params(jax.random.PRNGKey(seed), cnml.CNMLConfig(hidden=hidden), dim)
    # Larger weights than init, so the one-step adaptation visibly moves p.
    params = [(w * 2.0, b) for w, b in params]
    cx = rng.normal(size=(n_pool, dim)).astype(np.float32)
    cy = rng.integers(0, 2, n_pool).astype(np.int32)
    q = (rng.normal(size=(n_q, dim)) * 1.5).astype(np.float32)
    return params, cx, cy, q


CASES = [
    # hidden, input_scale, n_context, chunk sizes (naive, fast), Q
    ((32, 32), 1.0, 63, (8, 16), 23),
    ((16, 32, 24), 2.0, 15, (4, 64), 9),
    ((24,), 0.5, 7, (5, 6), 1),
]


@pytest.mark.parametrize("case", CASES)
def test_fast_equals_naive_equals_loop(case):
    hidden, scale, k, (ch, fch), nq = case
    params, cx, cy, q = _problem(len(hidden) * 7 + nq, hidden, n_q=nq)
    cfg = cnml.CNMLConfig(hidden=hidden, input_scale=scale, n_context=k, inner_lr=0.05,
                          chunk_size=ch, fast_chunk_size=fch)
    idx = cnml.sample_context_indices(jax.random.PRNGKey(3), nq, cx.shape[0], k)
    outs = {}
    for impl, pool in (("naive", "dense"), ("fast", "dense"), ("fast", "gather"),
                       ("fast", "fused")):
        c = dataclasses.replace(cfg, impl=impl, pool_mode=pool)
        outs[impl, pool] = np.asarray(cnml.predict(params, jnp.asarray(q), (cx, cy), None, c,
                                                   context_idx=idx))
        assert outs[impl, pool].shape == (nq,)
    ref = np_predict_loop(np_params(params), q.astype(np.float64), cx.astype(np.float64), cy,
                          np.asarray(idx), cfg)
    # The adaptation must matter, or this test would not test the inner step.
    p_unadapted = jax.nn.softmax(cnml.mlp_apply(params, jnp.asarray(q) * scale))[:, 1]
    assert np.max(np.abs(ref - np.asarray(p_unadapted))) > 1e-3
    for key, val in outs.items():
        np.testing.assert_allclose(val, ref, atol=2e-5, err_msg=str(key))
    np.testing.assert_allclose(outs["fast", "dense"], outs["naive", "dense"], atol=1e-5)
    np.testing.assert_allclose(outs["fast", "gather"], outs["naive", "dense"], atol=1e-5)
    np.testing.assert_allclose(outs["fast", "fused"], outs["naive", "dense"], atol=1e-5)


def test_context_indices_are_distinct_uniform_and_per_label():
    from scipy.stats import chisquare
    m, k, nq = 50, 20, 4000
    idx = np.asarray(cnml.sample_context_indices(jax.random.PRNGKey(9), nq, m, k))
    assert idx.shape == (nq, 2, k) and idx.min() >= 0 and idx.max() < m
    rows = np.sort(idx.reshape(-1, k), axis=1)
    assert (np.diff(rows, axis=1) > 0).all(), "an index repeats within one draw"
    assert chisquare(np.bincount(idx.reshape(-1), minlength=m)).pvalue > 1e-3
    assert np.mean(np.any(idx[:, 0] != idx[:, 1], axis=1)) > 0.99  # labels draw separately
    with pytest.raises(ValueError, match="n_context"):
        cnml.sample_context_indices(jax.random.PRNGKey(0), 3, 10, 11)


def test_fast_equals_naive_random_sampling_and_shared_pool():
    hidden = (32, 32)
    params, cx, cy, q = _problem(11, hidden, n_pool=100, n_q=37)
    cfg = cnml.CNMLConfig(hidden=hidden, inner_lr=0.05, chunk_size=16, fast_chunk_size=10)
    key = jax.random.PRNGKey(5)
    f = lambda impl, pool, **kw: np.asarray(cnml.predict(
        params, jnp.asarray(q), (cx, cy), key,
        dataclasses.replace(cfg, impl=impl, pool_mode=pool), **kw))
    naive = f("naive", "dense")
    np.testing.assert_allclose(f("fast", "dense"), naive, atol=1e-5)
    np.testing.assert_allclose(f("fast", "gather"), naive, atol=1e-5)
    # Deterministic shared pool: the same 63 points for every query.
    shared = jnp.arange(63, dtype=jnp.int32)
    naive_s = f("naive", "dense", context_idx=shared)
    np.testing.assert_allclose(f("fast", "dense", context_idx=shared), naive_s, atol=1e-5)
    np.testing.assert_allclose(f("fast", "fused", context_idx=shared), naive_s, atol=1e-5)
    # A pool prepared once gives the same numbers (both implementations).
    prep = cnml.prepare_context(params, (cx, cy), cfg)
    g = lambda impl: np.asarray(cnml.predict(params, jnp.asarray(q), prep, key,
                                             dataclasses.replace(cfg, impl=impl)))
    np.testing.assert_allclose(g("fast"), naive, atol=1e-5)
    np.testing.assert_allclose(g("naive"), naive, atol=1e-6)
    # Same seed → same numbers; another seed → other context → other numbers.
    np.testing.assert_array_equal(f("fast", "dense"), f("fast", "dense"))
    other = np.asarray(cnml.predict(params, jnp.asarray(q), (cx, cy), jax.random.PRNGKey(6),
                                    dataclasses.replace(cfg, impl="fast")))
    assert np.max(np.abs(other - naive)) > 1e-6


def test_predict_jit_vmap_over_seeds():
    hidden = (32,)
    params, cx, cy, q = _problem(2, hidden, n_q=10)
    cfg = cnml.CNMLConfig(hidden=hidden, impl="fast", fast_chunk_size=4)
    fn = jax.jit(lambda k: cnml.predict(params, jnp.asarray(q), (cx, cy), k, cfg))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    batched = jax.vmap(fn)(keys)
    assert batched.shape == (3, 10)
    np.testing.assert_allclose(batched[1], fn(keys[1]), atol=1e-6)
    assert np.all((batched > 0) & (batched < 1))


def test_predict_errors():
    params, cx, cy, q = _problem(0, (8,), n_q=4)
    cfg = cnml.CNMLConfig(hidden=(8,))
    with pytest.raises(ValueError, match="queries"):
        cnml.predict(params, jnp.zeros((4, 3)), (cx, cy), jax.random.PRNGKey(0), cfg)
    with pytest.raises(ValueError, match="context y"):
        cnml.predict(params, jnp.asarray(q), (cx, cy[:-1]), jax.random.PRNGKey(0), cfg)
    with pytest.raises(ValueError, match="rng"):
        cnml.predict(params, jnp.asarray(q), (cx, cy), None, cfg)
    # The config is required: its input_scale (Sawyer: 20) is not in the params, and a default
    # would silently query the model at scale 1.
    for fn, args in ((cnml.predict, (params, jnp.asarray(q), (cx, cy), jax.random.PRNGKey(0))),
                     (cnml.prepare_context, (params, (cx, cy)))):
        with pytest.raises(TypeError, match="config"):
            fn(*args)
    with pytest.raises(ValueError, match="context_idx"):
        cnml.predict(params, jnp.asarray(q), (cx, cy), None, cfg,
                     context_idx=jnp.zeros((3, 5), jnp.int32))
    with pytest.raises(ValueError, match="context_idx"):
        cnml.predict(params, jnp.asarray(q), (cx, cy), None, cfg,
                     context_idx=jnp.zeros((4, 3, 5), jnp.int32))
    with pytest.raises(ValueError, match="impl"):
        cnml.CNMLConfig(impl="slow")
    with pytest.raises(ValueError, match="hidden"):
        cnml.CNMLConfig(hidden=())


# --------------------------------------------------------------------------------------------
# MAML meta-gradient


def _tiny_task(seed):
    rng = np.random.default_rng(seed)
    cfg = cnml.CNMLConfig(hidden=(5, 4), inner_lr=0.5)
    params = [(w * 3.0, b) for w, b in cnml.init_params(jax.random.PRNGKey(seed), cfg, 2)]
    ix = rng.normal(size=(6, 2)).astype(np.float32)
    iy = rng.integers(0, 2, 6).astype(np.int32)
    iw = np.concatenate([[1 / 32], np.exp(-2.3 * np.linalg.norm(ix[1:] - ix[:1], axis=1))])
    ox = np.concatenate([ix[:1], rng.normal(size=(9, 2))]).astype(np.float32)
    oy = np.concatenate([iy[:1], rng.integers(0, 2, 9)]).astype(np.int32)
    ow = np.concatenate([[0.5], np.exp(-2.3 * np.linalg.norm(ox[1:] - ox[:1], axis=1))])
    return cfg, params, (ix, iy, iw.astype(np.float32), ox, oy, ow.astype(np.float32))


def _np_task_loss(p64, task, lr):
    ix, iy, iw, ox, oy, ow = (np.asarray(t, np.float64) if t.dtype.kind == "f" else t
                              for t in task)
    adapted = np_sgd(p64, np_wce_grad(p64, ix, iy, iw), lr)
    return np_wce(adapted, ox, oy, ow), adapted


@pytest.mark.parametrize("seed", [0, 1])
def test_maml_meta_gradient_matches_finite_differences(seed):
    cfg, params, task = _tiny_task(seed)
    grad_so = jax.grad(cnml.task_loss)(params, *map(jnp.asarray, task), cfg.inner_lr, True)
    grad_fo = jax.grad(cnml.task_loss)(params, *map(jnp.asarray, task), cfg.inner_lr, False)
    p64 = np_params(params)
    eps = 1e-6
    fd = []
    for li in range(len(p64)):
        for pi in range(2):
            arr = p64[li][pi]
            g = np.zeros_like(arr)
            for j in np.ndindex(arr.shape):
                vals = []
                for sgn in (1, -1):
                    pert = [(w.copy(), b.copy()) for w, b in p64]
                    pert[li][pi][j] += sgn * eps
                    vals.append(_np_task_loss(pert, task, cfg.inner_lr)[0])
                g[j] = (vals[0] - vals[1]) / (2 * eps)
            fd.append(g)
    so = [np.asarray(x) for wb in grad_so for x in wb]
    for a, b in zip(so, fd, strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-5)
    # First-order MAML = outer gradient at the adapted weights (hand-unrolled).
    _, adapted = _np_task_loss(p64, task, cfg.inner_lr)
    ox, oy, ow = (np.asarray(task[3], np.float64), task[4], np.asarray(task[5], np.float64))
    fo_ref = [x for wb in np_wce_grad(adapted, ox, oy, ow) for x in wb]
    fo = [np.asarray(x) for wb in grad_fo for x in wb]
    for a, b in zip(fo, fo_ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-5)
    # The second-order term is present and not negligible here.
    assert max(np.max(np.abs(a - b)) for a, b in zip(so, fo, strict=True)) > 1e-3


# --------------------------------------------------------------------------------------------
# meta-training: shapes, jit, vmap; behaviour on a 2-D toy (paper Fig. 2)


def _toy_data():
    rng = np.random.default_rng(0)
    pos = jnp.asarray(rng.normal(size=(256, 2)) * 0.3 + 2.0, jnp.float32)
    neg = jnp.asarray(rng.normal(size=(256, 2)) * 0.3 - 2.0, jnp.float32)
    return cnml.MetaNMLData(pos, neg)


TOY_CFG = cnml.CNMLConfig(hidden=(64, 64), n_outer=63, fast_chunk_size=256)


@pytest.fixture(scope="module")
def toy_trained():
    data = _toy_data()
    state = cnml.init(jax.random.PRNGKey(0), TOY_CFG, 2)
    epoch = jax.jit(lambda s, k: cnml.meta_train_epoch(s, data, k, TOY_CFG, n_points=128))
    metrics = []
    for e in range(6):
        state, m = epoch(state, jax.random.PRNGKey(e + 1))
        metrics.append({k: float(v) for k, v in m.items()})
    return data, state, metrics


def test_meta_train_epoch_learns(toy_trained):
    _, state, metrics = toy_trained
    assert int(state.step) == 6 * 2 * 128 // TOY_CFG.tasks_per_step
    losses = [m["cnml/meta_loss"] for m in metrics]
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.5 * losses[0]


def test_toy_fig2_property(toy_trained):
    data, state, _ = toy_trained
    ctx = cnml.context_from_data(data)
    assert ctx[0].shape == (512, 2) and int(ctx[1].sum()) == 256
    rng = np.random.default_rng(1)
    on_pos = jnp.asarray(rng.normal(size=(16, 2)) * 0.3 + 2.0, jnp.float32)
    on_neg = jnp.asarray(rng.normal(size=(16, 2)) * 0.3 - 2.0, jnp.float32)
    far = jnp.asarray([[6.0, -6.0], [-6.0, 6.0], [5.0, -5.5]], jnp.float32)
    q = jnp.concatenate([on_pos, on_neg, far])
    p = np.asarray(cnml.predict(state.params, q, ctx, jax.random.PRNGKey(9), TOY_CFG))
    assert np.median(p[:16]) > 0.9 and p[:16].min() > 0.75, p[:16]
    assert np.median(p[16:32]) < 0.1 and p[16:32].max() < 0.25, p[16:32]
    assert np.all(np.abs(p[32:] - 0.5) < 0.1), p[32:]


def test_meta_train_step_jit_vmap_over_seeds_and_lr():
    cfg = cnml.CNMLConfig(hidden=(8, 8), n_outer=7, n_context=7, tasks_per_step=4)
    data = _toy_data()
    state = cnml.init(jax.random.PRNGKey(0), cfg, 2)
    step = jax.jit(jax.vmap(lambda s, k: cnml.meta_train_step(s, data, k, cfg)))
    # A batch of states with different meta learning rates and seeds in one jitted call.
    states = jax.vmap(lambda lr: state.replace(meta_lr=lr))(jnp.array([0.0, 1e-3, 1e-2]))
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    out, m = step(states, keys)
    out_b, _ = step(states, keys)
    np.testing.assert_array_equal(out.params[0][0], out_b.params[0][0])
    np.testing.assert_array_equal(out.step, [1, 1, 1])
    assert m["cnml/meta_loss"].shape == (3,) and np.all(np.isfinite(m["cnml/meta_loss"]))
    assert jax.tree.map(lambda x: x.shape[1:], out.params) == jax.tree.map(jnp.shape,
                                                                          state.params)
    np.testing.assert_allclose(out.params[0][0][0], state.params[0][0], atol=0)
    d1 = float(jnp.abs(out.params[0][0][1] - state.params[0][0]).max())
    d2 = float(jnp.abs(out.params[0][0][2] - state.params[0][0]).max())
    assert 0 < d1 < d2
    with pytest.raises(ValueError, match="data.pos"):
        cnml.meta_train_step(state, cnml.MetaNMLData(jnp.zeros((4, 3)), data.neg),
                             jax.random.PRNGKey(0), cfg)
    with pytest.raises(ValueError, match="n_points"):
        cnml.meta_train_epoch(state, data, jax.random.PRNGKey(0), cfg, n_points=3)
    for fn in (cnml.meta_train_step, cnml.meta_train_epoch):  # no default config
        with pytest.raises(TypeError, match="config"):
            fn(state, data, jax.random.PRNGKey(0))


def test_first_order_option_differs():
    cfg = cnml.CNMLConfig(hidden=(8,), n_outer=3, n_context=3, tasks_per_step=2,
                          inner_lr=0.5)
    data = _toy_data()
    state = cnml.init(jax.random.PRNGKey(0), cfg, 2)
    gn = {}
    for so in (True, False):
        c = dataclasses.replace(cfg, second_order=so)
        _, m = jax.jit(lambda s, k, c=c: cnml.meta_train_step(s, data, k, c))(
            state, jax.random.PRNGKey(1))
        gn[so] = float(m["cnml/grad_norm"])
    assert np.isfinite(gn[True]) and abs(gn[True] - gn[False]) > 1e-6 * gn[True]


# --------------------------------------------------------------------------------------------
# curriculum quantities


def test_eta_terms_closed_form():
    p = jnp.array([0.0, 0.2, 0.5, 0.7, 1.0])
    np.testing.assert_allclose(cnml.eta_ucert(p), [0.0, 0.4, 1.0, 0.6, 0.0], atol=1e-6)
    np.testing.assert_allclose(cnml.eta_guidance(p), [0.0, 0.0, 0.0, 0.2, 0.5], atol=1e-6)
    # Appendix derivation: with c = 4 the per-state objective is log(2p).
    pp = jnp.linspace(0.05, 0.95, 19)
    np.testing.assert_allclose(cnml.curriculum_objective(pp, 4.0), np.log(2 * np.asarray(pp)),
                               atol=1e-5)


def test_curriculum_cost_matrix():
    rng = np.random.default_rng(0)
    p_c = np.concatenate([[0.0, 1.0], rng.uniform(size=5)]).astype(np.float32)
    p_g = np.array([1.0, 0.9, 0.3], np.float32)
    f = rng.normal(size=7).astype(np.float32)
    w = np.asarray(cnml.curriculum_cost(jnp.asarray(p_c), jnp.asarray(p_g), jnp.asarray(f), 0.02))
    assert w.shape == (3, 7) and np.all(np.isfinite(w))
    pc = np.clip(p_c, np.float32(1e-6), np.float32(1 - 1e-6)).astype(np.float64)
    ref = (-(p_g[:, None] * np.log(pc[None]) + (1 - p_g[:, None]) * np.log(1 - pc[None]))
           - 0.02 * f[None])
    np.testing.assert_allclose(w, ref, rtol=1e-4, atol=1e-4)
    ce = np.asarray(cnml.soft_cross_entropy(jnp.asarray(p_c), jnp.asarray(p_g)))
    np.testing.assert_allclose(ce, ref + 0.02 * f[None], rtol=1e-4, atol=1e-4)
    # A candidate the classifier calls a success costs less against a success goal.
    assert w[0, 1] < w[0, 0]
    with pytest.raises(ValueError, match="p_candidates"):
        cnml.curriculum_cost(jnp.zeros(3), jnp.zeros(2), jnp.zeros(4), 0.02)
    with pytest.raises(ValueError, match="p_goals"):
        cnml.soft_cross_entropy(jnp.zeros(3), jnp.zeros((2, 1)))
