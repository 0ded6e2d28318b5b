"""SAC: squashed-Gaussian log-prob, critic targets, vmap == loop, and a tiny task solved."""

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from outpace_jax import sac

OBS, A = 6, 2


def _np_mlp(params, x, act=lambda z: np.maximum(z, 0.0)):
    """float64 forward pass; a hidden layer with a LayerNorm_i entry is normalised over its
    features (biased variance, ε 1e-5), then scaled and shifted, before the activation."""
    layers = jax.tree.map(lambda v: np.asarray(v, np.float64), params["params"])
    n = sum(name.startswith("Dense_") for name in layers)
    for i in range(n):
        x = x @ layers[f"Dense_{i}"]["kernel"] + layers[f"Dense_{i}"]["bias"]
        if i < n - 1:
            if f"LayerNorm_{i}" in layers:
                ln = layers[f"LayerNorm_{i}"]
                x = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-5)
                x = x * ln["scale"] + ln["bias"]
            x = act(x)
    return x


def _batch(key, b=16, o=OBS, a=A):
    k = jax.random.split(key, 5)
    return sac.Transition(
        obs=jax.random.normal(k[0], (b, o)),
        action=jax.random.uniform(k[1], (b, a), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (b,)),
        next_obs=jax.random.normal(k[3], (b, o)),
        done=(jax.random.uniform(k[4], (b,)) < 0.3).astype(jnp.float32),
    )


@pytest.fixture(scope="module")
def small_state():
    cfg = sac.SACConfig(hidden=(32, 32))
    return sac.init(jax.random.PRNGKey(0), cfg, OBS, A)


def test_log_prob_matches_numerical_change_of_variables(small_state):
    cfg = small_state.config
    obs = jax.random.normal(jax.random.PRNGKey(1), (8, OBS))
    noise = jax.random.normal(jax.random.PRNGKey(2), (8, A))
    _, logp = sac.sample_action(cfg, small_state.actor_params, obs, noise)
    mu, log_std = sac._actor_dist(cfg, small_state.actor_params, obs)
    mu, std = np.asarray(mu, np.float64), np.exp(np.asarray(log_std, np.float64))
    a = np.tanh(mu + std * np.asarray(noise, np.float64))
    # density of a = tanh(u) per dim by finite differences of its CDF Φ((atanh(a) − μ)/σ)
    h = 1e-7 * (1.0 - np.abs(a))
    cdf = lambda x: norm.cdf((np.arctanh(x) - mu) / std)
    dens = (cdf(a + h) - cdf(a - h)) / (2.0 * h)
    ref = np.sum(np.log(dens), axis=-1)
    np.testing.assert_allclose(np.asarray(logp), ref, rtol=2e-3, atol=2e-3)


def test_log_prob_integrates_to_one():
    # wide σ so the mass is spread over (−1, 1): set the log-std bounds to pin σ = e^{-0.5}
    cfg = sac.SACConfig(hidden=(8,), log_std_min=-0.5, log_std_max=-0.5 + 1e-6)
    st = sac.init(jax.random.PRNGKey(3), cfg, 3, 1)
    obs = jnp.ones((1, 3))
    mu, log_std = sac._actor_dist(cfg, st.actor_params, obs)
    a = np.linspace(-1 + 1e-6, 1 - 1e-6, 200001)
    noise = (np.arctanh(a) - float(mu[0, 0])) / math.exp(float(log_std[0, 0]))
    _, logp = sac.sample_action(cfg, st.actor_params, jnp.ones((a.size, 3)),
                                jnp.asarray(noise[:, None], jnp.float32))
    total = np.trapezoid(np.exp(np.asarray(logp, np.float64)), a)
    assert abs(total - 1.0) < 2e-3


def _target_case(small_state):
    """(state with α 0.7 and distinct target params, batch, noise, float64 numpy target)."""
    st = small_state.replace(log_alpha=jnp.log(jnp.float32(0.7)))
    # distinct target params so the test notices online/target mix-ups
    st = st.replace(target_critic_params=jax.tree.map(lambda p: 0.9 * p + 0.01,
                                                      st.critic_params))
    batch = _batch(jax.random.PRNGKey(4))
    noise = jax.random.normal(jax.random.PRNGKey(5), batch.action.shape)
    cfg = st.config
    x = np.asarray(batch.next_obs, np.float64)
    out = _np_mlp(st.actor_params, x)
    mu, raw = out[:, :A], out[:, A:]
    lo, hi = cfg.log_std_min, cfg.log_std_max
    log_std = lo + 0.5 * (hi - lo) * (np.tanh(raw) + 1)
    u = mu + np.exp(log_std) * np.asarray(noise, np.float64)
    a = np.tanh(u)
    logp = np.sum(norm.logpdf(u, mu, np.exp(log_std)) - np.log(1 - a**2), axis=-1)
    xa = np.concatenate([x, a], axis=-1)
    qs = []
    for i in range(2):
        p_i = jax.tree.map(lambda v, i=i: v[i], st.target_critic_params)
        qs.append(_np_mlp(p_i, xa)[:, 0])
    v = np.minimum(qs[0], qs[1]) - 0.7 * logp
    return st, batch, noise, np.asarray(batch.reward) + 0.99 * (1 - np.asarray(batch.done)) * v


def test_critic_target_matches_hand_computation(small_state):
    st, batch, noise, ref = _target_case(small_state)
    y = np.asarray(sac.critic_target(st, batch, noise), np.float64)
    np.testing.assert_allclose(y, ref, rtol=1e-4, atol=1e-4)


def test_critic_target_bounds_clip_the_hand_computed_target(small_state):
    st, batch, noise, ref = _target_case(small_state)
    lo, hi = np.quantile(ref, [0.3, 0.7])
    st = st.replace(hparams=st.hparams.replace(target_min=jnp.float32(lo),
                                               target_max=jnp.float32(hi)))
    y = np.asarray(sac.critic_target(st, batch, noise), np.float64)
    assert (ref < lo).sum() >= 3 and (ref > hi).sum() >= 3  # both bounds bind
    np.testing.assert_allclose(y, np.clip(ref, lo, hi), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("r_min,r_max", [(-2.0, -0.4), (-1.0, 0.5), (0.3, 1.5)])
def test_return_band_spans_every_discounted_reward_sequence(r_min, r_max):
    """Against enumeration: every sequence of 1..12 rewards, each r_min or r_max (the extremes
    of a sum linear in each reward lie on those), γ = 0.5, whose tail beyond 12 steps is below
    3e-4 of the largest reward."""
    gamma = 0.5
    returns = [sum(r * gamma**t for t, r in enumerate(seq))
               for n in range(1, 13) for seq in itertools.product((r_min, r_max), repeat=n)]
    lo, hi = sac.return_band(jnp.float32(r_min), jnp.float32(r_max), jnp.float32(gamma))
    tail = gamma**12 * 2 * max(abs(r_min), abs(r_max))
    assert min(returns) - tail <= float(lo) <= min(returns) + 1e-6
    assert max(returns) - 1e-6 <= float(hi) <= max(returns) + tail


def test_critic_layer_norm_matches_numpy():
    """q_values with LayerNorm on the hidden layers against a float64 forward pass: each
    hidden pre-activation normalised over its features (biased variance, ε 1e-5), then
    scaled and shifted by the learned parameters (random here, so both matter)."""
    cfg = sac.SACConfig(hidden=(16, 8), critic_layer_norm=True)
    st = sac.init(jax.random.PRNGKey(7), cfg, OBS, A)
    keys = iter(jax.random.split(jax.random.PRNGKey(8), 16))
    params = jax.tree.map(lambda p: p + 0.3 * jax.random.normal(next(keys), p.shape),
                          st.critic_params)
    assert "LayerNorm_0" in params["params"] and "LayerNorm_1" in params["params"]
    batch = _batch(jax.random.PRNGKey(9))
    q = np.asarray(sac.q_values(cfg, params, batch.obs, batch.action), np.float64)
    x0 = np.concatenate([np.asarray(batch.obs), np.asarray(batch.action)], -1).astype(np.float64)
    for i in range(2):
        twin = jax.tree.map(lambda v, i=i: v[i], params)
        np.testing.assert_allclose(q[i], _np_mlp(twin, x0)[:, 0], rtol=1e-4, atol=1e-4)
    # without the flag the same weights give other values (the norm is really applied)
    plain = sac.SACConfig(hidden=(16, 8))
    dense_only = {"params": {k: v for k, v in params["params"].items() if k.startswith("Dense")}}
    q_plain = np.asarray(sac.q_values(plain, dense_only, batch.obs, batch.action))
    assert np.max(np.abs(q_plain - q)) > 0.1


def _assert_trees_close(a, b, rtol=1e-4, atol=1e-5):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


def test_vmap_over_seeds_and_hparams_equals_loop():
    cfg = sac.SACConfig(hidden=(16, 16))
    keys = jax.random.split(jax.random.PRNGKey(6), 4)
    lrs = jnp.array([1e-4, 3e-4, 1e-3, 3e-3])
    n_steps = 3
    batches = [jax.vmap(_batch)(jax.random.split(jax.random.PRNGKey(10 + t), 4))
               for t in range(n_steps)]
    ukeys = [jax.random.split(jax.random.PRNGKey(20 + t), 4) for t in range(n_steps)]

    init = jax.jit(lambda k, lr: sac.init(k, cfg, OBS, A, sac.SACHParams(lr=lr)))
    vs = jax.jit(jax.vmap(init))(keys, lrs)
    vupdate = jax.jit(jax.vmap(sac.update))
    for t in range(n_steps):
        vs, vm = vupdate(vs, batches[t], ukeys[t])

    update = jax.jit(sac.update)
    for i in range(4):
        s = init(keys[i], lrs[i])
        for t in range(n_steps):
            s, m = update(s, jax.tree.map(lambda x, i=i: x[i], batches[t]), ukeys[t][i])
        _assert_trees_close(jax.tree.map(lambda x, i=i: x[i], vs), s)
        assert float(vm["critic_loss"][i]) == pytest.approx(float(m["critic_loss"]), rel=1e-4)


def test_update_block_equals_repeated_update(small_state):
    n = 4
    batches = jax.vmap(_batch)(jax.random.split(jax.random.PRNGKey(7), n))
    rng = jax.random.PRNGKey(8)
    sb, mb = jax.jit(sac.update_block)(small_state, batches, rng)
    s = small_state
    update = jax.jit(sac.update)
    for i, k in enumerate(jax.random.split(rng, n)):
        s, m = update(s, jax.tree.map(lambda x, i=i: x[i], batches), k)
        # actor/α only on even steps
        assert float(m["actor_updated"]) == float(i % 2 == 0)
    _assert_trees_close(sb, s)
    assert int(sb.step) == n


def test_bfloat16_compute_tracks_float32(small_state):
    """compute_dtype='bfloat16' keeps float32 params and outputs; the same params give actions
    and Q close to float32 (bf16 has 8 mantissa bits), and an update stays finite."""
    cfg16 = sac.SACConfig(hidden=(32, 32), compute_dtype="bfloat16")
    obs = jax.random.normal(jax.random.PRNGKey(3), (64, OBS))
    a32 = sac.act(small_state, obs, jax.random.PRNGKey(4), True)
    a16 = sac.act(small_state.actor_params, obs, jax.random.PRNGKey(4), True, cfg16)
    assert a16.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(a16), np.asarray(a32), atol=3e-2)
    assert not np.allclose(np.asarray(a16), np.asarray(a32), atol=1e-7, rtol=0)  # really bf16
    st16 = small_state.replace(config=cfg16)
    new, m = sac.update(st16, _batch(jax.random.PRNGKey(5)), jax.random.PRNGKey(6))
    assert all(np.isfinite(float(v)) for v in m.values())
    assert jax.tree.leaves(new.critic_params)[0].dtype == jnp.float32
    with pytest.raises(ValueError, match="compute_dtype"):
        sac.SACConfig(compute_dtype="float16")


def test_clipped_temperature_rule():
    cfg = sac.SACConfig(hidden=(16,), temperature_rule="clipped")
    hp = sac.SACHParams(alpha_step=0.1, alpha_init=0.3)
    st = sac.init(jax.random.PRNGKey(9), cfg, OBS, A, hp)
    batch = _batch(jax.random.PRNGKey(10))
    st2, m = jax.jit(sac.update)(st, batch, jax.random.PRNGKey(11))
    # The expected α from a float64 numpy closed form of the tanh-Gaussian log-density, on the
    # same actor input and the same reparameterisation noise (update splits its key into
    # critic and actor keys; the actor draws N(0, 1) of the action's shape).
    _, k_actor = jax.random.split(jax.random.PRNGKey(11))
    eps = np.asarray(jax.random.normal(k_actor, batch.action.shape, jnp.float32), np.float64)
    out = _np_mlp(st.actor_params, np.asarray(batch.obs, np.float64))
    mu, raw = out[:, :A], out[:, A:]
    log_std = -10.0 + 0.5 * 12.0 * (np.tanh(raw) + 1.0)  # REFERENCE §2: log σ ∈ [−10, 2]
    u = mu + np.exp(log_std) * eps
    log_pi = np.sum(-0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi)
                    - np.log(1.0 - np.tanh(u) ** 2), axis=-1)
    gap = np.mean(-log_pi) - (-A)  # mean(−log π) − H̄, target entropy −|A|
    want = min(max(0.3 - 0.1 * gap, 1e-3), 0.5)
    assert 1e-3 < want < 0.5  # the clip does not hide the entropy term
    assert float(st2.alpha) == pytest.approx(want, rel=1e-5)
    assert float(m["entropy"]) == pytest.approx(np.mean(-log_pi), rel=1e-4)


def test_bad_batch_raises(small_state):
    batch = _batch(jax.random.PRNGKey(12), o=OBS + 1)
    with pytest.raises(ValueError, match="obs"):
        sac.update(small_state, batch, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="temperature_rule"):
        sac.SACConfig(temperature_rule="nope")


# --------------------------------------------------------------------- tiny goal-reaching task
# 2-D point, p' = clip(p + 0.25 a, −1, 1); success ‖p' − g‖ ≤ 0.2 ends the episode; reward
# success − 1. Data is fully off-policy: uniform states and actions, half of the goals placed
# near p' (hindsight-like) so successes are common.
STEP, RADIUS, HORIZON = 0.25, 0.2, 15


def _point_batch(key, b):
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    p = jax.random.uniform(k1, (b, 2), minval=-1, maxval=1)
    a = jax.random.uniform(k2, (b, 2), minval=-1, maxval=1)
    p2 = jnp.clip(p + STEP * a, -1, 1)
    g_far = jax.random.uniform(k3, (b, 2), minval=-1, maxval=1)
    g_near = jnp.clip(p2 + 0.15 * jax.random.normal(k4, (b, 2)), -1, 1)
    g = jnp.where(jax.random.uniform(k5, (b, 1)) < 0.5, g_near, g_far)
    succ = (jnp.linalg.norm(p2 - g, axis=-1) <= RADIUS).astype(jnp.float32)
    return sac.Transition(obs=jnp.concatenate([p, g], -1), action=a, reward=succ - 1.0,
                          next_obs=jnp.concatenate([p2, g], -1), done=succ)


def _eval_success(actor_params, cfg, key, n=512):
    k1, k2 = jax.random.split(key)
    p = jax.random.uniform(k1, (n, 2), minval=-1, maxval=1)
    g = jax.random.uniform(k2, (n, 2), minval=-1, maxval=1)

    def step(carry, _):
        p, done = carry
        a = sac.act(actor_params, jnp.concatenate([p, g], -1), key, True, cfg)
        p = jnp.where(done[:, None], p, jnp.clip(p + STEP * a, -1, 1))
        done = done | (jnp.linalg.norm(p - g, axis=-1) <= RADIUS)
        return (p, done), None

    start_done = jnp.linalg.norm(p - g, axis=-1) <= RADIUS
    (_, done), _ = jax.lax.scan(step, (p, start_done), None, length=HORIZON)
    return jnp.mean(done.astype(jnp.float32))


def test_sac_solves_point_reaching():
    cfg = sac.SACConfig(hidden=(64, 64))
    hp = sac.SACHParams(lr=1e-3, alpha_lr=1e-3)
    n_updates, b = 3000, 256

    @jax.jit
    def train(key):
        k0, k1, k2 = jax.random.split(key, 3)
        st = sac.init(k0, cfg, 4, 2, hp)
        before = _eval_success(st.actor_params, cfg, k2)

        def body(s, k):
            kb, ku = jax.random.split(k)
            s, m = sac.update(s, _point_batch(kb, b), ku)
            return s, m["critic_loss"]

        st, losses = jax.lax.scan(body, st, jax.random.split(k1, n_updates))
        return before, _eval_success(st.actor_params, cfg, k2), losses

    before, after, losses = train(jax.random.PRNGKey(0))
    assert np.all(np.isfinite(np.asarray(losses)))
    assert float(before) < 0.5, float(before)
    assert float(after) > 0.9, (float(before), float(after))


def test_orthogonal_init_matches_lapack_qr():
    """networks.orthogonal (Gram–Schmidt, no LAPACK) gives flax's QR-based orthogonal matrix
    for the same key, for tall, wide and square kernels."""
    import flax.linen as nn

    from outpace_jax.networks import orthogonal

    for shape in [(10, 64), (64, 64), (64, 3)]:
        key = jax.random.PRNGKey(shape[0] + shape[1])
        ours = np.asarray(orthogonal(1.5)(key, shape))
        ref = np.asarray(nn.initializers.orthogonal(1.5)(key, shape))
        np.testing.assert_allclose(ours, ref, atol=2e-6)
        small = min(shape)
        gram = ours.T @ ours if shape[0] >= shape[1] else ours @ ours.T
        np.testing.assert_allclose(gram, 2.25 * np.eye(small), atol=1e-5)


def test_act_requires_the_config_of_bare_params(small_state):
    """Activation and log-std bounds are not in the params: bare params need their config, a
    SACState brings its own (and refuses a different one)."""
    obs = jax.random.normal(jax.random.PRNGKey(3), (4, OBS))
    with pytest.raises(ValueError, match="needs their SACConfig"):
        sac.act(small_state.actor_params, obs, jax.random.PRNGKey(4), True)
    with pytest.raises(ValueError, match="differs from the SACState"):
        sac.act(small_state, obs, jax.random.PRNGKey(4), True,
                sac.SACConfig(hidden=(32, 32), activation="tanh"))
    a = sac.act(small_state.actor_params, obs, jax.random.PRNGKey(4), True, small_state.config)
    np.testing.assert_array_equal(a, sac.act(small_state, obs, jax.random.PRNGKey(4), True))
    # another activation on the same params is another policy: the config matters
    tanh = sac.act(small_state.actor_params, obs, jax.random.PRNGKey(4), True,
                   sac.SACConfig(hidden=(32, 32), activation="tanh"))
    assert not np.allclose(np.asarray(a), np.asarray(tanh))
